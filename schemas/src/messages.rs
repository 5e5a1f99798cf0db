//! Message payloads. All are `#[repr(C)]`, fixed size and plain data, so they live in iceoryx2
//! shared memory as they are.

use iceoryx2::prelude::ZeroCopySend;

use crate::text::FixedText;
use crate::SCHEMA_VERSION;

/// Largest frame any source may publish: 640x480 RGB.
pub const MAX_FRAME_WIDTH: u32 = 640;
pub const MAX_FRAME_HEIGHT: u32 = 480;
pub const MAX_FRAME_BYTES: usize = (MAX_FRAME_WIDTH * MAX_FRAME_HEIGHT * 3) as usize;

/// Pixel layout of [`Frame::pixels`]; rows are tightly packed, top row first.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
pub enum PixelFormat {
    Gray8 = 0,
    Rgb8 = 1,
}

impl PixelFormat {
    pub const fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Gray8 => 1,
            PixelFormat::Rgb8 => 3,
        }
    }

    pub fn from_u32(value: u32) -> Option<Self> {
        match value {
            0 => Some(PixelFormat::Gray8),
            1 => Some(PixelFormat::Rgb8),
            _ => None,
        }
    }
}

/// Where frames come from; carried in every frame so consumers can log and adapt.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
pub enum SourceKind {
    Synthetic = 0,
    Images = 1,
    Sim = 2,
    Screen = 3,
}

/// Pinhole camera model of the frame, in pixels of this frame's resolution, plus the mounting.
/// `known == 0` when the source cannot tell (a screen grab of an unknown game); brake-proc then
/// falls back to its configured camera.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
pub struct CameraIntrinsics {
    pub known: u32,
    /// Focal lengths and principal point in pixels.
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// Camera height above the road in metres.
    pub height_m: f32,
    /// Downward pitch in radians (positive looks down).
    pub pitch_rad: f32,
}

impl CameraIntrinsics {
    pub const UNKNOWN: Self = Self {
        known: 0,
        fx: 0.0,
        fy: 0.0,
        cx: 0.0,
        cy: 0.0,
        height_m: 0.0,
        pitch_rad: 0.0,
    };
}

/// One camera frame. Published by frame-server with loan → fill in place → send.
#[repr(C)]
#[derive(Debug, ZeroCopySend)]
pub struct Frame {
    pub version: u32,
    /// A [`SourceKind`] value.
    pub source_kind: u32,
    /// Distinguishes several sources of one kind (camera index, sim instance); free for the source.
    pub source_id: u32,
    /// A [`PixelFormat`] value.
    pub format: u32,
    pub width: u32,
    pub height: u32,
    /// Strictly increasing per frame-server run, starting at 0.
    pub seq: u64,
    /// When capture of the frame began (before it was rendered, grabbed or read), in
    /// [`crate::monotonic_ns`]: latencies measured from here include the capture itself, as a
    /// camera's exposure-to-decision latency would.
    pub capture_ns: u64,
    /// World time of the frame for the simulator (lockstep clock), else equal to capture time.
    pub world_ns: u64,
    /// Ego speed in m/s where the source knows it (the simulator), NaN otherwise.
    pub ego_speed_mps: f32,
    /// Ego yaw rate in rad/s, positive turning right (clockwise seen from above), where the
    /// source knows it (the simulator; a car's gyro), NaN otherwise. brake-proc bends the ego
    /// lane along the path it implies (curvature = yaw rate / speed).
    pub ego_yaw_rate_rps: f32,
    pub camera: CameraIntrinsics,
    /// `width * height * bytes_per_pixel` bytes are valid; the rest is unspecified.
    pub pixels: [u8; MAX_FRAME_BYTES],
}

/// Why a frame header does not describe a usable image.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("frame schema version {found}, expected {expected}")]
    Version { found: u32, expected: u32 },
    #[error("frame pixel format {0} is not gray8 (0) or rgb8 (1)")]
    Format(u32),
    #[error("frame size {width}x{height} is empty or larger than {max_w}x{max_h}")]
    Size {
        width: u32,
        height: u32,
        max_w: u32,
        max_h: u32,
    },
}

impl Frame {
    /// Checks the header and returns the format and the valid pixel bytes.
    pub fn image(&self) -> Result<(PixelFormat, &[u8]), FrameError> {
        if self.version != SCHEMA_VERSION {
            return Err(FrameError::Version {
                found: self.version,
                expected: SCHEMA_VERSION,
            });
        }
        let format = PixelFormat::from_u32(self.format).ok_or(FrameError::Format(self.format))?;
        let len = frame_len(self.width, self.height, format)?;
        Ok((format, &self.pixels[..len]))
    }
}

/// Byte length of a `width` x `height` image in `format`, refused when it would not fit a frame.
pub fn frame_len(width: u32, height: u32, format: PixelFormat) -> Result<usize, FrameError> {
    let len = width as usize * height as usize * format.bytes_per_pixel();
    if width == 0 || height == 0 || width > MAX_FRAME_WIDTH || height > MAX_FRAME_HEIGHT {
        return Err(FrameError::Size {
            width,
            height,
            max_w: MAX_FRAME_WIDTH,
            max_h: MAX_FRAME_HEIGHT,
        });
    }
    Ok(len)
}

/// Header fields of a frame, written by [`crate::services::FramePublisher::publish`] before the
/// pixels are filled in place.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameHeader {
    pub source_kind: SourceKind,
    pub source_id: u32,
    pub format: PixelFormat,
    pub width: u32,
    pub height: u32,
    pub seq: u64,
    pub capture_ns: u64,
    pub world_ns: u64,
    pub ego_speed_mps: f32,
    pub ego_yaw_rate_rps: f32,
    pub camera: CameraIntrinsics,
}

/// Validity of a command. A NaN/inf model output is published as `Invalid` (never as a value), so
/// the actuator sees the process is alive but must not act on it.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
pub enum CommandStatus {
    Valid = 0,
    Invalid = 1,
}

/// steer-proc's output: one per processed frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
pub struct SteerCommand {
    pub version: u32,
    pub status: CommandStatus,
    pub frame_seq: u64,
    /// Copied from the frame, so every hop's latency can be measured from capture.
    pub frame_capture_ns: u64,
    pub publish_ns: u64,
    /// Steering in [-1, 1]: -1 full left, +1 full right (the paper's joystick axis).
    pub angle: f32,
    pub inference_us: u32,
    /// Frames that arrived while the previous one was processed and were never looked at.
    pub frames_skipped: u64,
    pub model_name: FixedText<32>,
}

/// How brake-proc decided.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
pub enum BrakeMode {
    /// The paper's rule: a confident in-lane vehicle detection is "too close".
    Paper = 0,
    /// Ground-plane distance and time-to-collision against speed-dependent thresholds.
    Geometric = 1,
}

/// brake-proc's output: one per processed frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
pub struct BrakeCommand {
    pub version: u32,
    pub status: CommandStatus,
    pub frame_seq: u64,
    pub frame_capture_ns: u64,
    pub publish_ns: u64,
    /// 0 = no braking, 1 = full braking.
    pub brake: f32,
    /// Distance to the nearest in-lane vehicle in metres, NaN when there is none (or, in paper
    /// mode, when no distance is estimated).
    pub nearest_distance_m: f32,
    /// Time to collision with that vehicle in seconds, +inf when not closing or none.
    pub ttc_s: f32,
    /// Confidence of the in-lane vehicle that decided, 0 when none.
    pub confidence: f32,
    /// Vehicle detections after NMS, and how many of them are in the ego lane.
    pub detections: u32,
    pub in_lane: u32,
    pub inference_us: u32,
    pub mode: BrakeMode,
    pub frames_skipped: u64,
    pub model_name: FixedText<32>,
}

/// Keys the actuator can hold, as bits (GTA V semantics: W throttle, S brake/reverse, A/D steer,
/// space handbrake/brake).
pub mod keys {
    pub const W: u32 = 1 << 0;
    pub const A: u32 = 1 << 1;
    pub const S: u32 = 1 << 2;
    pub const D: u32 = 1 << 3;
    pub const SPACE: u32 = 1 << 4;
    pub const ALL: [(u32, &str); 5] = [(W, "W"), (A, "A"), (S, "S"), (D, "D"), (SPACE, "space")];

    /// "W+A" style names of the held keys, "" when none.
    pub fn names(held: u32) -> String {
        ALL.iter()
            .filter(|(bit, _)| held & bit != 0)
            .map(|(_, name)| *name)
            .collect::<Vec<_>>()
            .join("+")
    }
}

/// The actuator's arbitration mode.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
pub enum ActuatorMode {
    /// Steering and braking are both fresh.
    Normal = 0,
    /// Braking is silent: keep steering, hold the speed low.
    Degraded = 1,
    /// Steering or frames are silent: release A/D/W and brake until stopped.
    Failsafe = 2,
}

impl ActuatorMode {
    pub fn name(self) -> &'static str {
        match self {
            ActuatorMode::Normal => "normal",
            ActuatorMode::Degraded => "degraded",
            ActuatorMode::Failsafe => "failsafe",
        }
    }
}

/// The actuator's published state: what it holds and why.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
pub struct ActuatorState {
    pub version: u32,
    pub mode: ActuatorMode,
    pub time_ns: u64,
    /// Bits of [`keys`] held right now.
    pub keys_held: u32,
    /// Latest steering angle acted on, and the throttle/brake targets in [0, 1].
    pub steer_target: f32,
    pub throttle_target: f32,
    pub brake_target: f32,
    /// Latest frame seen, and the frames each command stream answered (for accounting).
    pub last_frame_seq: u64,
    pub last_steer_seq: u64,
    pub last_brake_seq: u64,
    pub frames_seen: u64,
    pub steer_commands: u64,
    pub brake_commands: u64,
    /// Why the mode is what it is ("steer-proc silent for 212 ms", ...).
    pub reason: FixedText<96>,
}

/// Key state for the simulator (the actuator's `sim` output), published once per control decision.
/// Besides the keys held now it carries each key's duty over the last control period, so a
/// lockstep world that steps once per frame can integrate a duty-cycled A/D exactly.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
pub struct KeyState {
    pub version: u32,
    pub mode: ActuatorMode,
    /// The newest frame whose commands this decision used (the lockstep handshake).
    pub frame_seq: u64,
    pub time_ns: u64,
    pub keys_held: u32,
    /// Fraction of the control period each key is down: W, A, S, D, space.
    pub duty: [f32; 5],
    /// The analog intent behind the keys, for targets that take analog input: steering in
    /// [-1, 1], throttle and brake in [0, 1].
    pub steer: f32,
    pub throttle: f32,
    pub brake: f32,
}

macro_rules! versioned_default {
    ($($ty:ty),*) => {$(
        impl $ty {
            /// Current version, everything else zero/none.
            pub fn new() -> Self {
                // SAFETY: all fields are plain numbers, arrays of them or `#[repr(C)]` fieldless enums whose
                // zero value is a valid variant.
                let mut value: Self = unsafe { std::mem::zeroed() };
                value.version = SCHEMA_VERSION;
                value
            }
        }
        impl Default for $ty {
            fn default() -> Self {
                Self::new()
            }
        }
    )*};
}
versioned_default!(SteerCommand, BrakeCommand, ActuatorState, KeyState);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_carry_the_version_and_zero_enums() {
        let s = SteerCommand::new();
        assert_eq!(s.version, SCHEMA_VERSION);
        assert_eq!(s.status, CommandStatus::Valid);
        let a = ActuatorState::new();
        assert_eq!(a.mode, ActuatorMode::Normal);
        assert_eq!(a.reason.as_str(), "");
        assert_eq!(BrakeCommand::new().mode, BrakeMode::Paper);
        assert_eq!(KeyState::new().keys_held, 0);
    }

    #[test]
    fn frame_len_checks_bounds() {
        assert_eq!(frame_len(160, 120, PixelFormat::Gray8), Ok(19_200));
        assert_eq!(frame_len(640, 480, PixelFormat::Rgb8), Ok(MAX_FRAME_BYTES));
        assert!(frame_len(641, 480, PixelFormat::Gray8).is_err());
        assert!(frame_len(0, 10, PixelFormat::Gray8).is_err());
    }

    #[test]
    fn key_names() {
        assert_eq!(keys::names(keys::W | keys::A), "W+A");
        assert_eq!(keys::names(0), "");
        assert_eq!(keys::names(keys::SPACE), "space");
    }
}
