//! brake-proc's detections of one frame, for the viewer (and anyone else who wants to see what
//! the detector saw). Published next to each [`crate::BrakeCommand`]; the actuator does not read
//! it, so the braking data path stays one message per frame.

use iceoryx2::prelude::ZeroCopySend;

use crate::SCHEMA_VERSION;

/// At most this many boxes per frame (after NMS); more are dropped, lowest score first.
pub const MAX_DETECTIONS: usize = 32;

/// Points of the ego-lane outline: [`LANE_EDGE_POINTS`] down each edge.
pub const LANE_OUTLINE_POINTS: usize = 2 * LANE_EDGE_POINTS;
/// Rows sampled along each edge of the ego-lane outline (enough to draw a bent lane smoothly).
pub const LANE_EDGE_POINTS: usize = 8;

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
    /// Ego-lane region as a closed polygon in normalised image coordinates: the left edge from
    /// the bottom row up, then the right edge from the top row down, so a viewer can draw exactly
    /// what brake-proc tested (bent along the ego's path in a curve; straight ahead, the points
    /// of each edge lie on one line). All zero = not set.
    pub lane_polygon: [[f32; 2]; LANE_OUTLINE_POINTS],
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
            lane_polygon: [[0.0; 2]; LANE_OUTLINE_POINTS],
            boxes: [DetectedBox::default(); MAX_DETECTIONS],
        }
    }
}

/// A straight trapezoid in the layout of [`DetectionList::lane_polygon`], from its corners: each
/// edge sampled at [`LANE_EDGE_POINTS`] evenly spaced points (for sources and tests that have no
/// ego path to bend it along).
pub fn trapezoid_outline(
    bottom_left: [f32; 2],
    top_left: [f32; 2],
    top_right: [f32; 2],
    bottom_right: [f32; 2],
) -> [[f32; 2]; LANE_OUTLINE_POINTS] {
    let lerp =
        |a: [f32; 2], b: [f32; 2], t: f32| [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t];
    let mut outline = [[0.0; 2]; LANE_OUTLINE_POINTS];
    for i in 0..LANE_EDGE_POINTS {
        let t = i as f32 / (LANE_EDGE_POINTS - 1) as f32;
        outline[i] = lerp(bottom_left, top_left, t);
        outline[LANE_OUTLINE_POINTS - 1 - i] = lerp(bottom_right, top_right, t);
    }
    outline
}

impl DetectionList {
    /// The valid boxes (`count` clamped to the capacity).
    pub fn boxes(&self) -> &[DetectedBox] {
        &self.boxes[..(self.count as usize).min(MAX_DETECTIONS)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trapezoid_outline_runs_up_the_left_edge_and_down_the_right() {
        let o = trapezoid_outline([0.1, 1.0], [0.45, 0.45], [0.55, 0.45], [0.9, 1.0]);
        assert_eq!(o[0], [0.1, 1.0]);
        assert_eq!(o[LANE_EDGE_POINTS - 1], [0.45, 0.45]);
        assert_eq!(o[LANE_EDGE_POINTS], [0.55, 0.45]);
        assert_eq!(o[LANE_OUTLINE_POINTS - 1], [0.9, 1.0]);
        // The rows in between lie on the edges, climbing.
        for w in o[..LANE_EDGE_POINTS].windows(2) {
            assert!(w[1][1] < w[0][1] && w[1][0] > w[0][0], "{o:?}");
        }
        let mid = o[3];
        let t = (1.0 - mid[1]) / 0.55;
        assert!((mid[0] - (0.1 + 0.35 * t)).abs() < 1e-6, "{o:?}");
    }
}
