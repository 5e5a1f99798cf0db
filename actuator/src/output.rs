//! Output backends: where the held keys go. `log` writes JSON lines, `sim` publishes
//! [`schemas::KeyState`] for the simulated world, `keyboard` sends real OS key events through
//! [`os_keys`] (XTest on X11, scancodes on Windows). [`ReleaseGuard`] releases every key on every exit path.

use std::io::Write;

use schemas::{keys, ActuatorMode, KeyState};
use serde_json::json;

use crate::arbiter::{Decision, KEY_BITS};

#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("cannot write the key log {path}: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
    #[error("cannot publish the key state: {0}")]
    Publish(#[from] schemas::PublishError),
    #[error("cannot open the key state topic: {0}")]
    Open(#[from] schemas::OpenError),
    #[error("output {0:?} is not available in this build: {1}")]
    Unavailable(String, String),
    #[error("keyboard output")]
    Keyboard(#[from] os_keys::KeyError),
}

/// A place key presses go. Every call carries the monotonic time it happened at.
pub trait KeyOutput {
    fn name(&self) -> &'static str;
    /// The held keys changed from `before` to `after` (bits of [`schemas::keys`]).
    fn set_keys(&mut self, now_ns: u64, before: u32, after: u32) -> Result<(), OutputError>;
    /// A control decision was made (once per control period and once per answered frame);
    /// `held` is what is down right now.
    fn decision(&mut self, _now_ns: u64, _d: &Decision, _held: u32) -> Result<(), OutputError> {
        Ok(())
    }
    /// The mode changed.
    fn mode_change(
        &mut self,
        _now_ns: u64,
        _from: ActuatorMode,
        _to: ActuatorMode,
        _reason: &str,
    ) -> Result<(), OutputError> {
        Ok(())
    }
    /// Releases every key the backend may hold; `held` is what the arbiter thinks is down.
    fn release_all(&mut self, now_ns: u64, held: u32, why: &str) -> Result<(), OutputError>;
    /// A free-form event for the record (start, exit counters).
    fn note(&mut self, _now_ns: u64, _event: &str, _fields: serde_json::Value) {}
}

/// JSON lines of every key transition and mode change, flushed line by line so the record
/// survives a kill -9 of the actuator.
pub struct LogOutput {
    path: String,
    out: Box<dyn Write + Send>,
}

impl LogOutput {
    pub fn stdout() -> Self {
        Self {
            path: "<stdout>".to_string(),
            out: Box::new(std::io::stdout()),
        }
    }

    pub fn file(path: &std::path::Path) -> Result<Self, OutputError> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|source| OutputError::Write {
                path: path.display().to_string(),
                source,
            })?;
        Ok(Self {
            path: path.display().to_string(),
            out: Box::new(std::io::LineWriter::new(file)),
        })
    }

    /// A log into any writer (tests).
    pub fn writer(out: Box<dyn Write + Send>) -> Self {
        Self {
            path: "<writer>".to_string(),
            out,
        }
    }

    fn line(&mut self, value: serde_json::Value) -> Result<(), OutputError> {
        writeln!(self.out, "{value}")
            .and_then(|_| self.out.flush())
            .map_err(|source| OutputError::Write {
                path: self.path.clone(),
                source,
            })
    }
}

fn transitions(before: u32, after: u32) -> impl Iterator<Item = (&'static str, bool)> {
    keys::ALL
        .into_iter()
        .filter(move |(bit, _)| (before ^ after) & bit != 0)
        .map(move |(bit, name)| (name, after & bit != 0))
}

impl KeyOutput for LogOutput {
    fn name(&self) -> &'static str {
        "log"
    }

    fn set_keys(&mut self, now_ns: u64, before: u32, after: u32) -> Result<(), OutputError> {
        for (key, down) in transitions(before, after) {
            self.line(json!({
                "t_ns": now_ns,
                "event": "key",
                "key": key,
                "down": down,
                "held": keys::names(after),
            }))?;
        }
        Ok(())
    }

    fn mode_change(
        &mut self,
        now_ns: u64,
        from: ActuatorMode,
        to: ActuatorMode,
        reason: &str,
    ) -> Result<(), OutputError> {
        self.line(json!({
            "t_ns": now_ns,
            "event": "mode",
            "from": from.name(),
            "to": to.name(),
            "reason": reason,
        }))
    }

    fn release_all(&mut self, now_ns: u64, held: u32, why: &str) -> Result<(), OutputError> {
        self.set_keys(now_ns, held, 0)?;
        self.line(json!({"t_ns": now_ns, "event": "release_all", "why": why, "held": ""}))
    }

    fn note(&mut self, now_ns: u64, event: &str, fields: serde_json::Value) {
        let mut value = json!({"t_ns": now_ns, "event": event});
        if let (Some(obj), serde_json::Value::Object(extra)) = (value.as_object_mut(), fields) {
            obj.extend(extra);
        }
        let _ = self.line(value);
    }
}

/// Publishes the key state for the simulator once per decision; on release, a state with no key
/// down.
pub struct SimOutput {
    outbox: schemas::Outbox<KeyState>,
    last: KeyState,
}

impl SimOutput {
    pub fn new(node: &schemas::IpcNode) -> Result<Self, OutputError> {
        let outbox = schemas::key_state(node)?.publisher()?;
        Ok(Self {
            outbox,
            last: KeyState::new(),
        })
    }
}

impl KeyOutput for SimOutput {
    fn name(&self) -> &'static str {
        "sim"
    }

    fn set_keys(&mut self, _now_ns: u64, _before: u32, _after: u32) -> Result<(), OutputError> {
        // The world integrates the duty cycles of each decision; individual transitions within a
        // period are not needed there.
        Ok(())
    }

    fn decision(&mut self, now_ns: u64, d: &Decision, held: u32) -> Result<(), OutputError> {
        let mut state = KeyState::new();
        state.mode = d.mode;
        state.frame_seq = d.frame_seq.unwrap_or(0);
        state.time_ns = now_ns;
        state.keys_held = held;
        state.duty = d.duty;
        state.steer = d.steer;
        state.throttle = d.throttle;
        state.brake = d.brake;
        self.outbox.send(state)?;
        self.last = state;
        Ok(())
    }

    fn release_all(&mut self, now_ns: u64, _held: u32, _why: &str) -> Result<(), OutputError> {
        let mut state = self.last;
        state.time_ns = now_ns;
        state.keys_held = 0;
        state.duty = [0.0; 5];
        state.steer = 0.0;
        state.throttle = 0.0;
        state.brake = 0.0;
        self.outbox.send(state)?;
        Ok(())
    }
}

/// Real OS key events ([`os_keys::KeyboardOutput`]): only transitions are sent, and the OS has
/// them when [`KeyOutput::set_keys`] returns. Dropping it releases what it holds, and
/// [`os_keys::release_all_registered`] (panic hook, signal path) reaches it from any thread.
pub struct KeyboardOutput {
    kb: os_keys::KeyboardOutput,
}

impl KeyboardOutput {
    /// Connects to `display` (`None` = `$DISPLAY`) with `map`.
    pub fn new(display: Option<String>, map: os_keys::KeyMap) -> Result<Self, OutputError> {
        let kb = os_keys::KeyboardOutput::new(os_keys::KeyboardOptions { display, map })?;
        Ok(Self { kb })
    }

    /// The key map in use.
    pub fn map(&self) -> &os_keys::KeyMap {
        self.kb.map()
    }
}

impl KeyOutput for KeyboardOutput {
    fn name(&self) -> &'static str {
        "keyboard"
    }

    fn set_keys(&mut self, _now_ns: u64, _before: u32, after: u32) -> Result<(), OutputError> {
        Ok(self.kb.set_held(after)?)
    }

    fn release_all(&mut self, _now_ns: u64, _held: u32, why: &str) -> Result<(), OutputError> {
        let was = self.kb.held();
        self.kb.release_all()?;
        if was != 0 {
            tracing::debug!(keys = %keys::names(was), why, "keyboard keys released");
        }
        Ok(())
    }
}

/// Several outputs at once (`--output sim --key-log FILE`). Every output is called even when an
/// earlier one fails; the first error is returned.
pub struct Tee(pub Vec<Box<dyn KeyOutput>>);

impl Tee {
    fn each(
        &mut self,
        mut f: impl FnMut(&mut dyn KeyOutput) -> Result<(), OutputError>,
    ) -> Result<(), OutputError> {
        let mut first = None;
        for out in &mut self.0 {
            if let Err(e) = f(out.as_mut()) {
                first.get_or_insert(e);
            }
        }
        first.map_or(Ok(()), Err)
    }
}

impl KeyOutput for Tee {
    fn name(&self) -> &'static str {
        "tee"
    }
    fn set_keys(&mut self, now_ns: u64, before: u32, after: u32) -> Result<(), OutputError> {
        self.each(|o| o.set_keys(now_ns, before, after))
    }
    fn decision(&mut self, now_ns: u64, d: &Decision, held: u32) -> Result<(), OutputError> {
        self.each(|o| o.decision(now_ns, d, held))
    }
    fn mode_change(
        &mut self,
        now_ns: u64,
        from: ActuatorMode,
        to: ActuatorMode,
        reason: &str,
    ) -> Result<(), OutputError> {
        self.each(|o| o.mode_change(now_ns, from, to, reason))
    }
    fn release_all(&mut self, now_ns: u64, held: u32, why: &str) -> Result<(), OutputError> {
        self.each(|o| o.release_all(now_ns, held, why))
    }
    fn note(&mut self, now_ns: u64, event: &str, fields: serde_json::Value) {
        for o in &mut self.0 {
            o.note(now_ns, event, fields.clone());
        }
    }
}

/// Owns the output and the held keys; releases every key when dropped (error return, panic
/// unwinding) unless [`ReleaseGuard::release`] already did.
pub struct ReleaseGuard {
    output: Box<dyn KeyOutput>,
    held: u32,
    released: bool,
}

impl ReleaseGuard {
    pub fn new(output: Box<dyn KeyOutput>) -> Self {
        Self {
            output,
            held: 0,
            released: false,
        }
    }

    pub fn held(&self) -> u32 {
        self.held
    }

    /// Moves the held keys to `after`, reporting transitions.
    pub fn set_keys(&mut self, now_ns: u64, after: u32) -> Result<(), OutputError> {
        if after == self.held {
            return Ok(());
        }
        let before = std::mem::replace(&mut self.held, after);
        self.released = false;
        self.output.set_keys(now_ns, before, after)
    }

    pub fn output(&mut self) -> &mut dyn KeyOutput {
        self.output.as_mut()
    }

    /// Releases everything now and records why.
    pub fn release(&mut self, why: &str) -> Result<(), OutputError> {
        let held = std::mem::take(&mut self.held);
        self.released = true;
        self.output.release_all(schemas::monotonic_ns(), held, why)
    }
}

impl Drop for ReleaseGuard {
    fn drop(&mut self) {
        if !self.released {
            let why = if std::thread::panicking() {
                "panic"
            } else {
                "exit without explicit release"
            };
            if let Err(e) = self.release(why) {
                tracing::error!("releasing keys on {why} failed: {e}");
            }
        }
    }
}

/// Names of keys for a duty array, for logs.
pub fn duty_names(duty: &[f32; 5]) -> String {
    keys::names(
        KEY_BITS
            .iter()
            .zip(duty)
            .filter(|(_, &d)| d > 0.0)
            .fold(0, |acc, (bit, _)| acc | bit),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    #[derive(Clone, Default)]
    struct Shared(Arc<Mutex<Vec<u8>>>);
    impl Write for Shared {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0
                .lock()
                .map_err(|_| std::io::Error::other("poisoned"))?
                .extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    impl Shared {
        fn lines(&self) -> Vec<serde_json::Value> {
            let bytes = self.0.lock().map(|b| b.clone()).unwrap_or_default();
            String::from_utf8_lossy(&bytes)
                .lines()
                .map(|l| serde_json::from_str(l).expect("json line"))
                .collect()
        }
    }

    #[test]
    fn log_records_each_transition() {
        let buf = Shared::default();
        let mut guard = ReleaseGuard::new(Box::new(LogOutput::writer(Box::new(buf.clone()))));
        guard.set_keys(1, keys::W | keys::A).expect("set");
        guard.set_keys(2, keys::W).expect("set");
        guard.release("test").expect("release");
        let lines = buf.lines();
        let keys: Vec<(String, bool)> = lines
            .iter()
            .filter(|l| l["event"] == "key")
            .map(|l| {
                (
                    l["key"].as_str().unwrap_or("").to_string(),
                    l["down"] == true,
                )
            })
            .collect();
        assert_eq!(
            keys,
            vec![
                ("W".to_string(), true),
                ("A".to_string(), true),
                ("A".to_string(), false),
                ("W".to_string(), false)
            ]
        );
        assert_eq!(
            lines.last().map(|l| l["event"].clone()),
            Some(json!("release_all"))
        );
    }

    #[test]
    fn guard_releases_on_panic() {
        let buf = Shared::default();
        let inner = buf.clone();
        let result = std::panic::catch_unwind(move || {
            let mut guard = ReleaseGuard::new(Box::new(LogOutput::writer(Box::new(inner))));
            guard.set_keys(1, keys::W | keys::D).expect("set");
            panic!("boom");
        });
        assert!(result.is_err());
        let lines = buf.lines();
        let last = lines.last().expect("lines");
        assert_eq!(last["event"], "release_all");
        assert_eq!(last["why"], "panic");
        let released: Vec<&str> = lines
            .iter()
            .filter(|l| l["event"] == "key" && l["down"] == false)
            .filter_map(|l| l["key"].as_str())
            .collect();
        assert_eq!(released, vec!["W", "D"]);
    }

    #[test]
    fn guard_releases_on_plain_drop() {
        let buf = Shared::default();
        {
            let mut guard = ReleaseGuard::new(Box::new(LogOutput::writer(Box::new(buf.clone()))));
            guard.set_keys(1, keys::SPACE).expect("set");
        }
        let lines = buf.lines();
        assert_eq!(
            lines.last().map(|l| l["event"].clone()),
            Some(json!("release_all"))
        );
    }
}
