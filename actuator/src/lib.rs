//! dualdrive's actuator: arbitrates steering and braking commands into key presses.
//!
//! [`arbiter`] holds the decision logic (watchdog modes, duty cycles), [`output`] the backends
//! the keys go to and the guard that releases every key on every exit path.
//!
//! Outputs (`actuator --output ...`):
//! * `log` (default): JSON lines of every key transition (`--log-file`, else stdout).
//! * `sim`: the key state over iceoryx2 for dualdrive's simulator.
//! * `keyboard`: real OS key events through `os_keys` (XTest on X11, hardware scancodes on
//!   Windows) to the focused window, e.g. a game's. `--key-map MAP` picks the OS key for each of
//!   w, a, s, d, space (inline `w=up,a=left,s=down,d=right,space=space`, keys not named keep
//!   their default, or a file); `--display` the X11 display (default `$DISPLAY`). Keys are
//!   released on every exit path: normal end, error, SIGINT/SIGTERM (also when the main loop is
//!   stuck: the signal handler then releases them itself after 3 s and exits), and panic (os-keys'
//!   panic hook). Only SIGKILL cannot be caught: the supervisor then releases every mapped key
//!   through a connection of its own before restarting the actuator.

pub mod arbiter;
pub mod output;
