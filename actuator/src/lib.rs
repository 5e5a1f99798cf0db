//! dualdrive's actuator: arbitrates steering and braking commands into key presses.
//!
//! [`arbiter`] holds the decision logic (watchdog modes, duty cycles), [`output`] the backends
//! the keys go to and the guard that releases every key on every exit path.

pub mod arbiter;
pub mod output;
