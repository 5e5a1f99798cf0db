//! What brake-proc saw in one frame, as a [`schemas::DetectionList`] for the viewer: the
//! vehicle boxes after NMS (normalised 0..1, highest score first, at most
//! [`schemas::MAX_DETECTIONS`]) with score, class, whether each is in the ego lane and its
//! estimated distance, plus the ego-lane polygon they were tested against.

use schemas::{DetectedBox, DetectionList, MAX_DETECTIONS, SCHEMA_VERSION};

use crate::detect::Detection;
use crate::geometry::{estimate_distance, Camera, EstimateConfig};
use crate::lane::{EgoPath, LaneRegion};

/// The lane region as the list's polygon: bottom left, top left, top right, bottom right.
pub fn lane_polygon(lane: &LaneRegion) -> [[f32; 2]; 4] {
    [
        [lane.bottom_left_x, lane.bottom_y],
        [lane.top_left_x, lane.top_y],
        [lane.top_right_x, lane.top_y],
        [lane.bottom_right_x, lane.bottom_y],
    ]
}

/// Builds the list of one frame from the vehicle detections after NMS. `camera` gives the
/// distances (NaN where it is unusable or the box allows no estimate); a box is in the lane as
/// the decision tests it, along `path` (the polygon is the region straight ahead). The frame fields
/// (`frame_seq`, `frame_capture_ns`, `publish_ns`) are left 0 for the caller.
pub fn detection_list(
    vehicles: &[Detection],
    lane: &LaneRegion,
    path: &EgoPath,
    camera: &Camera,
    estimate: &EstimateConfig,
) -> DetectionList {
    let mut list = DetectionList {
        version: SCHEMA_VERSION,
        lane_polygon: lane_polygon(lane),
        ..DetectionList::default()
    };
    let mut order: Vec<&Detection> = vehicles.iter().collect();
    order.sort_by(|a, b| b.score.total_cmp(&a.score));
    let usable = camera.is_usable();
    for (slot, det) in list.boxes.iter_mut().zip(order.iter().take(MAX_DETECTIONS)) {
        let b = &det.bbox;
        let distance = if usable {
            estimate_distance(camera, b, estimate).map(|e| e.distance_m)
        } else {
            None
        };
        let distance_m = distance.unwrap_or(f32::NAN);
        *slot = DetectedBox {
            x0: b.x1.clamp(0.0, 1.0),
            y0: b.y1.clamp(0.0, 1.0),
            x1: b.x2.clamp(0.0, 1.0),
            y1: b.y2.clamp(0.0, 1.0),
            score: det.score,
            class: det.class as u32,
            in_lane: u32::from(lane.contains_box_on_path(b, path, camera, distance)),
            distance_m,
        };
    }
    list.count = order.len().min(MAX_DETECTIONS) as u32;
    list
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detect::BoxF;

    fn det(score: f32, x1: f32, y1: f32, x2: f32, y2: f32) -> Detection {
        Detection {
            class: 1,
            score,
            bbox: BoxF { x1, y1, x2, y2 },
        }
    }

    #[test]
    fn boxes_are_sorted_flagged_and_capped() {
        let cam = Camera::from_hfov(160.0, 120.0, 60.0, 1.35, 4f32.to_radians());
        let lane = LaneRegion::default();
        let mut v = vec![
            det(0.6, 0.0, 0.6, 0.2, 0.8),  // next lane
            det(0.9, 0.4, 0.55, 0.6, 0.7), // ahead, in lane
        ];
        let list = detection_list(
            &v,
            &lane,
            &EgoPath::STRAIGHT,
            &cam,
            &EstimateConfig::default(),
        );
        assert_eq!(list.count, 2);
        let b = list.boxes();
        assert_eq!((b[0].score, b[0].in_lane), (0.9, 1));
        assert_eq!((b[1].score, b[1].in_lane), (0.6, 0));
        assert!(
            b[0].distance_m.is_finite() && b[0].distance_m > 3.0,
            "{b:?}"
        );
        // Along a path bending right, the car ahead is no longer in the lane (the flag is the
        // decision's test).
        let right = EgoPath::from_motion(5.0, 5.0 / 12.0);
        let bent = detection_list(&v, &lane, &right, &cam, &EstimateConfig::default());
        assert_eq!(bent.boxes()[0].in_lane, 0, "{:?}", bent.boxes());
        assert_eq!(list.lane_polygon[1], [lane.top_left_x, lane.top_y]);
        assert_eq!(list.lane_polygon[3], [lane.bottom_right_x, lane.bottom_y]);
        v = (0..40)
            .map(|i| det(i as f32 / 40.0, 0.1, 0.5, 0.2, 0.6))
            .collect();
        let list = detection_list(
            &v,
            &lane,
            &EgoPath::STRAIGHT,
            &cam,
            &EstimateConfig::default(),
        );
        assert_eq!(list.count as usize, MAX_DETECTIONS);
        assert_eq!(list.boxes()[0].score, 39.0 / 40.0);
    }
}
