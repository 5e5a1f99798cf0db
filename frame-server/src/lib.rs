//! dualdrive's frame-server: captures frames from a [`source::Source`] and publishes them over
//! iceoryx2 with loan → fill in place → send.
//!
//! Sources (`frame-server --source ...`): `synthetic` (a moving road pattern), `images` (a
//! dataset of `sim collect`, `--dir`), `sim` (dualdrive's simulator) and `screen`
//! ([`screen::Screen`]): a game window by title (`--window TITLE`, exact match first, else the
//! one window whose title contains it) or a screen region (`--region X,Y,W,H`), the whole
//! screen with neither; grabbed over X11 MIT-SHM on one persistent connection, optionally
//! cropped (`--crop X,Y,W,H` of the captured area), scaled (`--scale-filter area|bilinear`) to
//! `--width` x `--height` (default 160x120) and converted to `--format` (gray8 default, rgb8)
//! straight into the shared-memory sample, at `--fps`. `--display` picks the X display (default
//! `$DISPLAY`). A missing display or window is an error at start that lists the windows that
//! exist. Screen frames carry an unknown camera and a NaN ego speed.

pub mod screen;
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
