//! dualdrive's frame-server: captures frames from a [`source::Source`] and publishes them over
//! iceoryx2 with loan → fill in place → send.

#[cfg(feature = "sim")]
pub mod simsource;
pub mod source;
pub mod strip;

use std::sync::atomic::{AtomicBool, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);

/// Set by the SIGINT/SIGTERM handler; long waits inside sources poll it.
pub fn stop_requested() -> bool {
    STOP.load(Ordering::Relaxed)
}

pub fn request_stop() {
    STOP.store(true, Ordering::Relaxed);
}
