//! brake-proc's detections of one frame, for the viewer (and anyone else who wants to see what
//! the detector saw). Published next to each [`crate::BrakeCommand`]; the actuator does not read
//! it, so the braking data path stays one message per frame.

use iceoryx2::prelude::ZeroCopySend;

use crate::SCHEMA_VERSION;

/// At most this many boxes per frame (after NMS); more are dropped, lowest score first.
pub const MAX_DETECTIONS: usize = 32;

/// One detected vehicle, in normalised image coordinates (0..1, origin top left).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
pub struct DetectedBox {
    pub x0: f32,
    pub y0: f32,
    pub x1: f32,
    pub y1: f32,
    pub score: f32,
    /// Detector class index (1 = car, 2 = truck for the shipped detector).
    pub class: u32,
    /// 1 when the box is in the ego-lane region.
    pub in_lane: u32,
    /// Estimated distance in metres (geometric mode), NaN when not estimated.
    pub distance_m: f32,
}

/// The boxes of one frame plus the ego-lane region they were tested against.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
pub struct DetectionList {
    pub version: u32,
    pub count: u32,
    pub frame_seq: u64,
    pub frame_capture_ns: u64,
    pub publish_ns: u64,
    /// Ego-lane region as a polygon in normalised image coordinates (bottom left, top left,
    /// top right, bottom right), so a viewer can draw exactly what brake-proc used.
    pub lane_polygon: [[f32; 2]; 4],
    pub boxes: [DetectedBox; MAX_DETECTIONS],
}

impl Default for DetectionList {
    fn default() -> Self {
        Self {
            version: SCHEMA_VERSION,
            count: 0,
            frame_seq: 0,
            frame_capture_ns: 0,
            publish_ns: 0,
            lane_polygon: [[0.0; 2]; 4],
            boxes: [DetectedBox::default(); MAX_DETECTIONS],
        }
    }
}

impl DetectionList {
    /// The valid boxes (`count` clamped to the capacity).
    pub fn boxes(&self) -> &[DetectedBox] {
        &self.boxes[..(self.count as usize).min(MAX_DETECTIONS)]
    }
}
