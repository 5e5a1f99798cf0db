//! The only home of dualdrive's message types and iceoryx2 service names.
//!
//! Every process opens every service through the functions in [`services`], so all openers agree
//! on the payload type and the QoS (a mismatch makes iceoryx2 refuse the open with
//! `IncompatibleTypes`/`IncompatibleQos`). Every message is `#[repr(C)]`, fixed size,
//! `ZeroCopySend`, and starts with a `version` field equal to [`SCHEMA_VERSION`].
//!
//! Data path (one way): `frames` → steer-proc → `steering`, `frames` → brake-proc → `braking`;
//! the actuator reads all three and publishes `actuator/state` and `keys` (the latter is what the
//! simulator reads back, exactly where a real game would receive key presses).

pub mod detections;
pub mod messages;
pub mod services;
pub mod text;

pub use detections::*;
pub use messages::*;
pub use services::*;

/// Bumped whenever the layout of any message changes; receivers drop messages of another version.
pub const SCHEMA_VERSION: u32 = 2;

/// Monotonic clock (CLOCK_MONOTONIC) in nanoseconds: the one clock every process stamps with, so
/// latencies across processes are differences of the same clock.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime only writes into the timespec we pass.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    if rc != 0 {
        return 0;
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}
