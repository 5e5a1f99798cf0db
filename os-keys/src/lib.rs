//! Real OS key events for dualdrive's W/A/S/D/space, released on every exit path.
//!
//! * X11: enigo's XTest backend on one persistent connection; every event is followed by a
//!   round trip, so when [`KeyboardOutput::set_held`] returns the X server has the events.
//! * Windows: enigo's `raw`, which sends **hardware scancodes** (`SendInput` with
//!   `KEYEVENTF_SCANCODE`): games such as GTA V read DirectInput/raw input and ignore
//!   virtual-key-only events. Not built or tested by this project's CI (see the README).
//!
//! A key never stays stuck: [`KeyboardOutput`] releases what it holds on [`release_all`]
//! (`KeyboardOutput::release_all`) and on `Drop`, and every output is listed in a process-wide
//! registry that [`release_all_registered`] empties — from a panic hook
//! ([`install_panic_hook`]) or a SIGINT/SIGTERM/SIGHUP handler ([`install_signal_handler`], or
//! call [`release_all_registered`] from your own handler). Only SIGKILL cannot be caught: a
//! supervisor that sees the process die can call [`emergency_release`].
//!
//! [`release_all`]: KeyboardOutput::release_all

use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Once, Weak};
use std::time::{Duration, Instant};

use enigo::{Direction, Enigo, Keyboard, Settings};
use tracing::{debug, error, info, warn};

pub mod keymap;

pub use keymap::{KeyMap, OsKey};

/// dualdrive's keys, in the bit order of [`schemas::keys`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Key {
    W,
    A,
    S,
    D,
    Space,
}

impl Key {
    pub const ALL: [Key; 5] = [Key::W, Key::A, Key::S, Key::D, Key::Space];

    /// The key's bit in [`schemas::keys`].
    pub fn bit(self) -> u32 {
        match self {
            Key::W => schemas::keys::W,
            Key::A => schemas::keys::A,
            Key::S => schemas::keys::S,
            Key::D => schemas::keys::D,
            Key::Space => schemas::keys::SPACE,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Key::W => "w",
            Key::A => "a",
            Key::S => "s",
            Key::D => "d",
            Key::Space => "space",
        }
    }

    fn index(self) -> usize {
        self as usize
    }

    /// `w`, `a`, `s`, `d` or `space` (any case).
    pub fn from_name(name: &str) -> Result<Self, KeyError> {
        let n = name.trim().to_ascii_lowercase();
        Key::ALL
            .into_iter()
            .find(|k| k.name() == n)
            .ok_or_else(|| KeyError::BadKeyMap {
                source_name: "key map".into(),
                reason: format!("{name:?} is not one of our keys (w, a, s, d, space)"),
            })
    }
}

/// Why sending keys failed.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    #[error("cannot open the keyboard output{}: {detail} (on X11: is an X server running, DISPLAY set and XTest available?)", display.as_ref().map(|d| format!(" on display {d:?}")).unwrap_or_default())]
    Connect {
        display: Option<String>,
        detail: String,
    },
    #[error("cannot {action} key {key} ({os}): {detail}")]
    Send {
        action: &'static str,
        key: &'static str,
        os: OsKey,
        detail: String,
    },
    #[error("key name {name:?}: {reason}")]
    BadKeyName { name: String, reason: String },
    #[error("{source_name}: {reason}")]
    BadKeyMap { source_name: String, reason: String },
    #[error("held-keys bits {0:#x} include bits outside W|A|S|D|SPACE (0x1f)")]
    BadBits(u32),
    #[error("the keyboard output was closed by a process-wide release (panic or signal): no more key presses")]
    Closed,
    #[error("cannot install the signal handler: {0} (a handler is already set: call os_keys::release_all_registered() from it)")]
    SignalHandler(String),
}

/// Where and how to send keys.
#[derive(Debug, Clone, Default)]
pub struct KeyboardOptions {
    /// X11 display (`None` = `$DISPLAY`); ignored on Windows.
    pub display: Option<String>,
    pub map: KeyMap,
}

/// The OS side of one output: an enigo connection.
struct Backend {
    enigo: Enigo,
}

impl Backend {
    fn open(display: Option<&str>) -> Result<Self, KeyError> {
        let settings = Settings {
            x11_display: display.map(str::to_string),
            linux_delay: 0,
            release_keys_when_dropped: true,
            ..Settings::default()
        };
        let enigo = Enigo::new(&settings).map_err(|e| KeyError::Connect {
            display: display.map(str::to_string),
            detail: e.to_string(),
        })?;
        Ok(Self { enigo })
    }

    fn send(&mut self, key: Key, os: OsKey, press: bool) -> Result<(), KeyError> {
        let direction = if press {
            Direction::Press
        } else {
            Direction::Release
        };
        let action = if press { "press" } else { "release" };
        let fail = |detail: String| KeyError::Send {
            action,
            key: key.name(),
            os,
            detail,
        };
        #[cfg(windows)]
        {
            if os.scancode == 0 {
                return Err(fail("the key map gives no scancode for this key".into()));
            }
            // Hardware scancode (KEYEVENTF_SCANCODE): what DirectInput games such as GTA V read.
            self.enigo
                .raw(os.scancode, direction)
                .map_err(|e| fail(e.to_string()))
        }
        #[cfg(not(windows))]
        {
            if os.keysym == 0 {
                return Err(fail("the key map gives no keysym for this key".into()));
            }
            self.enigo
                .key(enigo::Key::Other(os.keysym), direction)
                .map_err(|e| fail(e.to_string()))
        }
    }
}

/// State shared between an output and the process-wide registry.
struct Shared {
    id: u64,
    display: Option<String>,
    map: KeyMap,
    /// Bits held right now (a press counts from just before it is sent, a release from just
    /// after it went out): what an emergency release must undo, even while the backend is
    /// locked by a panicking thread.
    held: AtomicU32,
    /// Set by the process-wide release: no more presses.
    closed: AtomicBool,
    backend: Mutex<Backend>,
}

impl Shared {
    /// Sends the events from `held` to `want`, releases first (so A→D never holds both).
    fn apply(&self, backend: &mut Backend, want: u32) -> Result<(), KeyError> {
        let held = self.held.load(Ordering::SeqCst);
        let mut first_error = None;
        for press in [false, true] {
            for key in Key::ALL {
                let bit = key.bit();
                let changes = if press {
                    want & bit != 0 && held & bit == 0
                } else {
                    want & bit == 0 && held & bit != 0
                };
                if !changes {
                    continue;
                }
                if press && self.closed.load(Ordering::SeqCst) {
                    first_error.get_or_insert(KeyError::Closed);
                    continue;
                }
                // A press counts as held *before* it is sent, a release as released only after
                // it went out: a signal or panic arriving mid-send then releases it anyway
                // (releasing a key that is not down is harmless).
                if press {
                    self.held.fetch_or(bit, Ordering::SeqCst);
                }
                match backend.send(key, self.map.get(key), press) {
                    Ok(()) => {
                        if !press {
                            self.held.fetch_and(!bit, Ordering::SeqCst);
                        }
                    }
                    Err(e) => {
                        if press {
                            self.held.fetch_and(!bit, Ordering::SeqCst);
                        }
                        first_error.get_or_insert(e);
                    }
                }
            }
        }
        first_error.map_or(Ok(()), Err)
    }

    /// Releases everything, from any thread, even while another holds or poisoned the lock.
    /// With `close`, later presses are refused ([`KeyError::Closed`]): the process is exiting.
    fn release_everything(&self, close: bool) -> Result<u32, KeyError> {
        if close {
            self.closed.store(true, Ordering::SeqCst);
        }
        let deadline = Instant::now() + Duration::from_millis(50);
        loop {
            match self.backend.try_lock() {
                Ok(mut backend) => {
                    let held = self.held.load(Ordering::SeqCst);
                    self.apply(&mut backend, 0)?;
                    return Ok(held);
                }
                Err(std::sync::TryLockError::Poisoned(p)) => {
                    let mut backend = p.into_inner();
                    let held = self.held.load(Ordering::SeqCst);
                    self.apply(&mut backend, 0)?;
                    return Ok(held);
                }
                Err(std::sync::TryLockError::WouldBlock) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(std::sync::TryLockError::WouldBlock) => break,
            }
        }
        // The lock is held by a thread that cannot let go (this very thread panicking inside a
        // send): release through a fresh connection.
        warn!("keyboard output is busy: releasing its keys through a new connection");
        let held = self.held.load(Ordering::SeqCst);
        if held == 0 {
            return Ok(0);
        }
        let mut fresh = Backend::open(self.display.as_deref())?;
        self.apply(&mut fresh, 0)?;
        Ok(held)
    }
}

static NEXT_ID: AtomicU64 = AtomicU64::new(1);
static REGISTRY: Mutex<Vec<Weak<Shared>>> = Mutex::new(Vec::new());

fn registry() -> std::sync::MutexGuard<'static, Vec<Weak<Shared>>> {
    REGISTRY.lock().unwrap_or_else(|p| p.into_inner())
}

/// Real OS key presses for W/A/S/D/space that tracks what it holds and sends only transitions.
pub struct KeyboardOutput {
    shared: Arc<Shared>,
}

impl KeyboardOutput {
    /// Connects (X11: to `options.display` or `$DISPLAY`) and registers the output so that
    /// [`release_all_registered`] can reach it.
    pub fn new(options: KeyboardOptions) -> Result<Self, KeyError> {
        let backend = Backend::open(options.display.as_deref())?;
        let shared = Arc::new(Shared {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            display: options.display,
            map: options.map,
            held: AtomicU32::new(0),
            closed: AtomicBool::new(false),
            backend: Mutex::new(backend),
        });
        let mut reg = registry();
        reg.retain(|w| w.strong_count() > 0);
        reg.push(Arc::downgrade(&shared));
        drop(reg);
        info!(map = %shared.map, "keyboard output ready");
        Ok(Self { shared })
    }

    /// Holds exactly the keys in `bits` ([`schemas::keys`] bits): releases the ones no longer
    /// wanted, then presses the new ones; keys already in the wanted state get no event. When
    /// it returns `Ok` the OS has the events (X11: after a round trip to the server).
    pub fn set_held(&mut self, bits: u32) -> Result<(), KeyError> {
        if bits & !0x1f != 0 {
            return Err(KeyError::BadBits(bits));
        }
        let shared = &self.shared;
        if shared.held.load(Ordering::SeqCst) == bits {
            return Ok(());
        }
        let mut backend = shared.backend.lock().unwrap_or_else(|p| p.into_inner());
        shared.apply(&mut backend, bits)
    }

    /// Bits of the keys held now.
    pub fn held(&self) -> u32 {
        self.shared.held.load(Ordering::SeqCst)
    }

    pub fn map(&self) -> &KeyMap {
        &self.shared.map
    }

    /// Releases every key this output holds.
    pub fn release_all(&mut self) -> Result<(), KeyError> {
        self.set_held(0)
    }
}

impl Drop for KeyboardOutput {
    fn drop(&mut self) {
        match self.shared.release_everything(true) {
            Ok(0) => {}
            Ok(bits) => debug!(keys = %schemas::keys::names(bits), "released on drop"),
            Err(e) => error!(error = %e, "could not release keys on drop"),
        }
        let id = self.shared.id;
        registry().retain(|w| w.upgrade().is_some_and(|s| s.id != id));
    }
}

/// Releases every key held by every live [`KeyboardOutput`] of this process and closes them
/// (later presses fail with [`KeyError::Closed`]; releases still work): for a process that is
/// exiting. Safe to call from a panic hook or from a signal-handling thread (ctrlc), also while
/// another thread is in the middle of a send; returns how many keys were released.
pub fn release_all_registered() -> u32 {
    // try_lock only: the caller may be a panic hook on a thread that holds the registry lock.
    let mut outputs: Option<Vec<Arc<Shared>>> = None;
    for _ in 0..20 {
        match REGISTRY.try_lock() {
            Ok(reg) => outputs = Some(reg.iter().filter_map(Weak::upgrade).collect()),
            Err(std::sync::TryLockError::Poisoned(p)) => {
                outputs = Some(p.into_inner().iter().filter_map(Weak::upgrade).collect())
            }
            // Held only for a moment by new/drop on another thread.
            Err(std::sync::TryLockError::WouldBlock) => {
                std::thread::sleep(Duration::from_millis(1));
                continue;
            }
        }
        break;
    }
    let Some(outputs) = outputs else {
        error!("keyboard output registry stays locked: cannot release keys");
        return 0;
    };
    let mut released = 0;
    for shared in outputs {
        match shared.release_everything(true) {
            Ok(bits) => released += bits.count_ones(),
            Err(e) => error!(error = %e, "could not release keys"),
        }
    }
    released
}

/// Installs (once) a panic hook that releases all registered keys, then runs the previous hook.
pub fn install_panic_hook() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let n = release_all_registered();
            if n > 0 {
                eprintln!("os-keys: released {n} held key(s) on panic");
            }
            previous(info);
        }));
    });
}

/// Installs a SIGINT/SIGTERM/SIGHUP handler (ctrlc, on its own thread) that releases all
/// registered keys and exits with status 130. Fails when the process already has a ctrlc
/// handler: then call [`release_all_registered`] from that one. A disposition inherited from
/// the parent (SIG_IGN for a background job or under nohup) is replaced: `try_set_handler`
/// refused it, so `os-keys hold` failed when started from a non-interactive script.
pub fn install_signal_handler() -> Result<(), KeyError> {
    ctrlc::set_handler(|| {
        let n = release_all_registered();
        eprintln!("os-keys: signal received, released {n} held key(s)");
        std::process::exit(130);
    })
    .map_err(|e| KeyError::SignalHandler(e.to_string()))
}

/// Releases every key of `map` through a new connection without knowing what was held: for a
/// supervisor after the process that held them was killed (SIGKILL cannot be caught).
/// Releasing a key that is not down is harmless.
pub fn emergency_release(display: Option<&str>, map: &KeyMap) -> Result<(), KeyError> {
    let mut backend = Backend::open(display)?;
    let mut first_error = None;
    for key in Key::ALL {
        if let Err(e) = backend.send(key, map.get(key), false) {
            first_error.get_or_insert(e);
        }
    }
    first_error.map_or(Ok(()), Err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_bits_match_schemas() {
        let all: u32 = Key::ALL.iter().map(|k| k.bit()).sum();
        assert_eq!(all, 0x1f);
        assert_eq!(Key::Space.bit(), schemas::keys::SPACE);
        assert_eq!(Key::from_name("SPACE").ok(), Some(Key::Space));
        assert!(Key::from_name("q").is_err());
    }

    #[test]
    fn a_missing_display_is_a_clear_error() {
        let e = KeyboardOutput::new(KeyboardOptions {
            display: Some(":4093".into()),
            map: KeyMap::default(),
        })
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
        assert!(e.contains(":4093"), "{e}");
    }
}
