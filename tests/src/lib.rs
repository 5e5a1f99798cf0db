//! Helpers for dualdrive's cross-process system tests: find the release binaries and models,
//! run processes in an isolated iceoryx2 namespace, observe the topics, read the key log.
//!
//! Isolation: every process a test starts runs in a scratch directory holding
//! `config/iceoryx2.toml` with a prefix unique to the test binary (iceoryx2 reads that file from
//! the working directory first), and the test process loads the same file, so tests never see
//! another run's services, and other runs never see the tests'. Tests inside one binary share
//! the services and run one at a time ([`serial`]).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

use schemas::{ActuatorState, BrakeCommand, Frame, SteerCommand};

/// The workspace root (the parent of this crate).
pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

/// `$CARGO_TARGET_DIR/release` or `<workspace>/target/release`.
pub fn release_dir() -> PathBuf {
    match std::env::var_os("CARGO_TARGET_DIR") {
        Some(dir) => {
            let dir = PathBuf::from(dir);
            if dir.is_absolute() {
                dir.join("release")
            } else {
                workspace().join(dir).join("release")
            }
        }
        None => workspace().join("target").join("release"),
    }
}

/// Path of a release binary; panics with the build command when it is missing.
pub fn bin(name: &str) -> PathBuf {
    let path = release_dir().join(name);
    assert!(
        path.exists(),
        "{} is missing: the system tests run the release binaries; build them first with \
         `cargo build --release --workspace --bins` (scripts/test does)",
        path.display()
    );
    path
}

/// Path of a shipped model under `models/`; panics when missing.
pub fn model(name: &str) -> PathBuf {
    let path = workspace().join("models").join(name);
    assert!(path.exists(), "model {} is missing", path.display());
    path
}

static SERIAL: Mutex<()> = Mutex::new(());

/// Serialises the tests of one binary (they share the iceoryx2 services).
pub fn serial() -> MutexGuard<'static, ()> {
    SERIAL
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// The iceoryx2 prefix of this test binary.
pub fn prefix() -> String {
    format!("ddt{}_", std::process::id())
}

/// A scratch directory with the iceoryx2 config; the working directory of every process.
pub struct Scratch {
    pub dir: PathBuf,
}

fn write_config(dir: &Path) {
    let cfg = dir.join("config");
    std::fs::create_dir_all(&cfg).expect("create the scratch config dir");
    std::fs::write(
        cfg.join("iceoryx2.toml"),
        format!("[global]\nprefix = \"{}\"\n", prefix()),
    )
    .expect("write the iceoryx2 config");
}

static CONFIGURED: OnceLock<()> = OnceLock::new();

/// Removes the scratch directories of earlier runs of `test` whose test process is gone.
fn remove_stale_scratch(base: &Path, test: &str) {
    let Some(parent) = base.parent() else { return };
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        let Some(pid) = name
            .strip_prefix(&format!("{test}-"))
            .and_then(|p| p.parse::<i32>().ok())
        else {
            continue;
        };
        // SAFETY: kill with signal 0 only checks whether the process exists.
        if unsafe { libc::kill(pid, 0) } != 0 {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

impl Scratch {
    /// A fresh scratch directory under the target dir, named after the test.
    pub fn new(test: &str) -> Self {
        let base = release_dir()
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(std::env::temp_dir)
            .join("system-tests")
            .join(format!("{test}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        remove_stale_scratch(&base, test);
        std::fs::create_dir_all(&base).expect("create the scratch dir");
        write_config(&base);
        CONFIGURED.get_or_init(|| {
            let file = base.join("config").join("iceoryx2.toml");
            use iceoryx2::prelude::SemanticString;
            let path = iceoryx2::prelude::FilePath::new(file.to_string_lossy().as_bytes())
                .expect("config path");
            iceoryx2::config::Config::setup_global_config_from_file(&path)
                .expect("load the test iceoryx2 config");
        });
        schemas::remove_dead_nodes();
        Self { dir: base }
    }

    pub fn path(&self, file: &str) -> PathBuf {
        self.dir.join(file)
    }
}

/// A child process that is killed (SIGKILL) when dropped, so a failing test leaves nothing.
pub struct Proc {
    pub name: String,
    pub child: Child,
    pub log: PathBuf,
}

impl Proc {
    pub fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    pub fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on our own child.
        unsafe {
            libc::kill(self.pid(), sig);
        }
    }

    pub fn kill9(&mut self) {
        self.signal(libc::SIGKILL);
        let _ = self.child.wait();
    }

    /// SIGTERM, then wait up to `timeout` for the exit status.
    pub fn terminate(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        self.signal(libc::SIGTERM);
        self.wait_exit(timeout)
    }

    pub fn wait_exit(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let end = Instant::now() + timeout;
        loop {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Some(status);
            }
            if Instant::now() >= end {
                return None;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            self.signal(libc::SIGKILL);
            let _ = self.child.wait();
        }
    }
}

/// Starts a release binary in the scratch directory; stdout and stderr go to `<name>.log`.
pub fn spawn(scratch: &Scratch, name: &str, args: &[&str]) -> Proc {
    spawn_as(scratch, name, name, args)
}

/// Like [`spawn`] with a log name of its own (a second instance of a binary).
pub fn spawn_as(scratch: &Scratch, label: &str, binary: &str, args: &[&str]) -> Proc {
    let log = scratch.path(&format!("{label}.log"));
    let out = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log)
        .expect("open the process log");
    let err = out.try_clone().expect("clone the log handle");
    let child = Command::new(bin(binary))
        .args(args)
        .current_dir(&scratch.dir)
        .env("IOX2_LOG_LEVEL", "Error")
        .env(
            "RUST_LOG",
            std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into()),
        )
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {binary}: {e}"));
    Proc {
        name: label.to_string(),
        child,
        log,
    }
}

/// Polls `cond` every 10 ms until it holds or `timeout` passes; returns whether it held.
pub fn wait_for(timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let end = Instant::now() + timeout;
    loop {
        if cond() {
            return true;
        }
        if Instant::now() >= end {
            return false;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// A copy of one actuator state, stamped with when the test received it.
#[derive(Debug, Clone, Copy)]
pub struct SeenState {
    pub rx_ns: u64,
    pub state: ActuatorState,
}

/// Subscribes to the actuator state, the commands and the frames, and keeps what it saw.
pub struct Observer {
    _node: schemas::IpcNode,
    states_in: schemas::Inbox<ActuatorState>,
    steer_in: schemas::Inbox<SteerCommand>,
    brake_in: schemas::Inbox<BrakeCommand>,
    frames_in: Option<schemas::Inbox<Frame>>,
    pub states: Vec<SeenState>,
    pub steer: Vec<(u64, SteerCommand)>,
    pub brake: Vec<(u64, BrakeCommand)>,
    /// (rx time, seq, capture time) of every frame seen.
    pub frames: Vec<(u64, u64, u64)>,
}

impl Observer {
    pub fn new(name: &str, with_frames: bool) -> Self {
        let node = schemas::create_node(name).expect("test node");
        let states_in = schemas::actuator_state(&node)
            .and_then(|t| t.subscriber())
            .expect("actuator state subscriber");
        let steer_in = schemas::steering(&node)
            .and_then(|t| t.subscriber())
            .expect("steering subscriber");
        let brake_in = schemas::braking(&node)
            .and_then(|t| t.subscriber())
            .expect("braking subscriber");
        let frames_in = with_frames.then(|| {
            schemas::frames(&node)
                .and_then(|t| t.subscriber())
                .expect("frames subscriber")
        });
        Self {
            _node: node,
            states_in,
            steer_in,
            brake_in,
            frames_in,
            states: Vec::new(),
            steer: Vec::new(),
            brake: Vec::new(),
            frames: Vec::new(),
        }
    }

    /// Takes everything pending.
    pub fn poll(&mut self) {
        let now = schemas::monotonic_ns();
        while let Ok(Some(s)) = self.states_in.receive() {
            self.states.push(SeenState {
                rx_ns: now,
                state: *s,
            });
        }
        while let Ok(Some(s)) = self.steer_in.receive() {
            self.steer.push((now, *s));
        }
        while let Ok(Some(s)) = self.brake_in.receive() {
            self.brake.push((now, *s));
        }
        if let Some(f) = &self.frames_in {
            while let Ok(Some(s)) = f.receive() {
                self.frames.push((now, s.seq, s.capture_ns));
            }
        }
        self.states_in.clear_wakeups();
        self.steer_in.clear_wakeups();
        self.brake_in.clear_wakeups();
        if let Some(f) = &self.frames_in {
            f.clear_wakeups();
        }
    }

    pub fn last_state(&self) -> Option<&ActuatorState> {
        self.states.last().map(|s| &s.state)
    }

    /// Polls until the newest state satisfies `cond`; returns the receive time of that state.
    pub fn wait_state(
        &mut self,
        timeout: Duration,
        mut cond: impl FnMut(&ActuatorState) -> bool,
    ) -> Option<u64> {
        let mut found = None;
        let start = self.states.len();
        wait_for(timeout, || {
            self.poll();
            found = self.states[start..]
                .iter()
                .find(|s| cond(&s.state))
                .map(|s| s.rx_ns);
            found.is_some()
        });
        found
    }

    /// Polls for `d`.
    pub fn watch(&mut self, d: Duration) {
        let end = Instant::now() + d;
        while Instant::now() < end {
            self.poll();
            std::thread::sleep(Duration::from_millis(10));
        }
        self.poll();
    }
}

/// Publishes placeholder frames from the test until steer-proc and brake-proc both answer
/// (their models loaded), so the measured part of a test does not include model loading.
/// Returns how long that took.
pub fn warm_up_models(obs: &mut Observer, timeout: Duration) -> Duration {
    let start = Instant::now();
    let node = schemas::create_node("test-warmup").expect("warm-up node");
    let outbox = schemas::frames(&node)
        .and_then(|t| t.publisher())
        .expect("warm-up publisher");
    let header = schemas::FrameHeader {
        source_kind: schemas::SourceKind::Synthetic,
        source_id: 99,
        format: schemas::PixelFormat::Gray8,
        width: 160,
        height: 120,
        seq: 0,
        capture_ns: 0,
        world_ns: 0,
        ego_speed_mps: f32::NAN,
        ego_yaw_rate_rps: f32::NAN,
        camera: schemas::CameraIntrinsics::UNKNOWN,
    };
    let steer0 = obs.steer.len();
    let brake0 = obs.brake.len();
    let mut seq = 1_000_000u64;
    let ok = wait_for(timeout, || {
        let now = schemas::monotonic_ns();
        let h = schemas::FrameHeader {
            seq,
            capture_ns: now,
            world_ns: now,
            ..header
        };
        seq += 1;
        let _ = outbox.publish(&h, |px| {
            for (i, p) in px.iter_mut().enumerate() {
                *p = if (i / 160) > 60 { 60 } else { 180 };
            }
        });
        std::thread::sleep(Duration::from_millis(30));
        obs.poll();
        obs.steer.len() > steer0 && obs.brake.len() > brake0
    });
    assert!(
        ok,
        "steer-proc and brake-proc did not answer within {timeout:?} (steer {} brake {} commands)",
        obs.steer.len() - steer0,
        obs.brake.len() - brake0
    );
    start.elapsed()
}

/// One line of the actuator's JSON key log.
pub fn read_log(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// Replays the key log: the held keys after every transition as (t_ns, held names).
pub fn held_timeline(log: &[serde_json::Value]) -> Vec<(u64, Vec<String>)> {
    let mut held: Vec<String> = Vec::new();
    let mut out = Vec::new();
    for line in log {
        if line["event"] == "key" {
            let key = line["key"].as_str().unwrap_or("").to_string();
            if line["down"] == true {
                if !held.contains(&key) {
                    held.push(key);
                }
            } else {
                held.retain(|k| *k != key);
            }
            out.push((line["t_ns"].as_u64().unwrap_or(0), held.clone()));
        }
    }
    out
}

/// The keys held at `t_ns` according to the timeline.
pub fn held_at(timeline: &[(u64, Vec<String>)], t_ns: u64) -> Vec<String> {
    timeline
        .iter()
        .take_while(|(t, _)| *t <= t_ns)
        .last()
        .map(|(_, h)| h.clone())
        .unwrap_or_default()
}

/// The longest stretch (ns) `key` was held continuously in `[from, to]`.
pub fn longest_hold(timeline: &[(u64, Vec<String>)], key: &str, from: u64, to: u64) -> u64 {
    let mut longest = 0;
    let mut since: Option<u64> = held_at(timeline, from)
        .contains(&key.to_string())
        .then_some(from);
    for (t, held) in timeline.iter().filter(|(t, _)| *t > from && *t <= to) {
        let down = held.iter().any(|k| k == key);
        match (down, since) {
            (true, None) => since = Some(*t),
            (false, Some(s)) => {
                longest = longest.max(t - s);
                since = None;
            }
            _ => {}
        }
    }
    if let Some(s) = since {
        longest = longest.max(to.saturating_sub(s));
    }
    longest
}

/// Appends a line to the test's report file and prints it (numbers the issue asks to see).
pub fn report(scratch: &Scratch, line: &str) {
    println!("{line}");
    if let Ok(mut f) = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(scratch.path("report.txt"))
    {
        let _ = writeln!(f, "{line}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn timeline_and_holds() {
        let log = vec![
            json!({"event": "key", "key": "W", "down": true, "t_ns": 10}),
            json!({"event": "key", "key": "A", "down": true, "t_ns": 20}),
            json!({"event": "mode", "t_ns": 25}),
            json!({"event": "key", "key": "A", "down": false, "t_ns": 30}),
            json!({"event": "key", "key": "W", "down": false, "t_ns": 100}),
        ];
        let tl = held_timeline(&log);
        assert_eq!(held_at(&tl, 25), vec!["W".to_string(), "A".to_string()]);
        assert_eq!(held_at(&tl, 5), Vec::<String>::new());
        assert_eq!(longest_hold(&tl, "W", 0, 200), 90);
        assert_eq!(longest_hold(&tl, "A", 0, 200), 10);
        assert_eq!(longest_hold(&tl, "W", 50, 200), 50);
    }
}
