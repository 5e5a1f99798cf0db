//! What brake-proc saw in one frame, as a [`schemas::DetectionList`] for the viewer: the
//! vehicle boxes after NMS (normalised 0..1, highest score first, at most
//! [`schemas::MAX_DETECTIONS`]) with score, class, whether each is in the ego lane and its
//! estimated distance, plus the ego-lane polygon they were tested against.

use schemas::{
    DetectedBox, DetectionList, LANE_EDGE_POINTS, LANE_OUTLINE_POINTS, MAX_DETECTIONS,
    SCHEMA_VERSION,
};

use crate::detect::Detection;
use crate::geometry::{estimate_distance, Camera, EstimateConfig};
use crate::lane::{EgoPath, LaneRegion};

/// The lane region as the list's outline (left edge bottom-up, right edge top-down), each row
/// moved along `path` by the shift at that row's ground distance, as the in-lane test moves it
/// for a vehicle standing on that row. Where the path turns away before a row's distance (the
/// test finds nothing in the lane there), the outline ends at the last row it reaches. Straight
/// ahead (or with an unusable camera, where the test is straight too) it is the trapezoid.
pub fn lane_polygon(
    lane: &LaneRegion,
    path: &EgoPath,
    camera: &Camera,
) -> [[f32; 2]; LANE_OUTLINE_POINTS] {
    let bent = path.curvature_1pm != 0.0 && camera.is_usable();
    // (y, shift) per row, bottom first.
    let mut rows = [(lane.bottom_y, 0.0f32); LANE_EDGE_POINTS];
    let mut last = (lane.bottom_y, 0.0f32);
    for (i, row) in rows.iter_mut().enumerate() {
        let t = i as f32 / (LANE_EDGE_POINTS - 1) as f32;
        let y = lane.bottom_y + (lane.top_y - lane.bottom_y) * t;
        let shift = if bent {
            // At or above the horizon no vehicle stands on the road: the test is straight there.
            camera
                .ground_distance(y * camera.height_px)
                .map_or(Some(0.0), |d| path.image_shift(camera, d))
        } else {
            Some(0.0)
        };
        if let Some(shift) = shift {
            last = (y, shift);
        }
        // Past the path's reach, every farther row repeats the last row reached.
        *row = last;
    }
    let mut outline = [[0.0f32; 2]; LANE_OUTLINE_POINTS];
    for (i, &(y, shift)) in rows.iter().enumerate() {
        let (left, right) = lane.edges_at(y);
        outline[i] = [left + shift, y];
        outline[LANE_OUTLINE_POINTS - 1 - i] = [right + shift, y];
    }
    outline
}

/// Builds the list of one frame from the vehicle detections after NMS. `camera` gives the
/// distances (NaN where it is unusable or the box allows no estimate); a box is in the lane as
/// the decision tests it, along `path` (and the outline is that region). The frame fields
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
        lane_polygon: lane_polygon(lane, path, camera),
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

    fn close(a: [f32; 2], b: [f32; 2]) -> bool {
        (a[0] - b[0]).abs() < 1e-5 && (a[1] - b[1]).abs() < 1e-5
    }

    #[test]
    fn the_outline_is_the_region_the_in_lane_test_uses() {
        let cam = Camera::from_hfov(160.0, 120.0, 60.0, 1.35, 4f32.to_radians());
        let lane = LaneRegion::default();
        // Straight ahead: the trapezoid's corners, every other point on its edges.
        let straight = lane_polygon(&lane, &EgoPath::STRAIGHT, &cam);
        let corners = [
            [lane.bottom_left_x, lane.bottom_y],
            [lane.top_left_x, lane.top_y],
            [lane.top_right_x, lane.top_y],
            [lane.bottom_right_x, lane.bottom_y],
        ];
        let want = schemas::trapezoid_outline(corners[0], corners[1], corners[2], corners[3]);
        assert!(
            straight.iter().zip(want).all(|(a, b)| close(*a, b)),
            "{straight:?}"
        );
        // Bending right (a 20 m radius): every row lies farther right, the farther ahead the
        // more (the bottom row, 2.6 m ahead, least), and the rows past the path's reach (20 m)
        // repeat the last one reached.
        let right = EgoPath::from_motion(5.0, 0.25);
        let bent = lane_polygon(&lane, &right, &cam);
        let bottom_shift = bent[0][0] - straight[0][0];
        assert!(bottom_shift > 0.0 && bottom_shift < 0.1, "{bent:?}");
        assert_eq!(bent[0][1], straight[0][1]);
        let left_edge = &bent[..LANE_EDGE_POINTS];
        let reached = (0..LANE_EDGE_POINTS)
            .take_while(|&i| left_edge[i][1] == straight[i][1])
            .count();
        assert!((3..LANE_EDGE_POINTS).contains(&reached), "{bent:?}");
        for i in 1..reached {
            let moved = left_edge[i][0] - straight[i][0];
            let moved_before = left_edge[i - 1][0] - straight[i - 1][0];
            assert!(moved > moved_before, "row {i}: {bent:?}");
        }
        for point in &left_edge[reached..] {
            assert_eq!(*point, left_edge[reached - 1]);
        }
        assert!(left_edge[2][0] > straight[2][0] + 0.01, "{bent:?}");
        let top = left_edge[LANE_EDGE_POINTS - 1];
        assert!(
            top[1] > lane.top_y,
            "the outline ends before the top row: {bent:?}"
        );
        let d = cam.ground_distance(top[1] * cam.height_px).unwrap();
        assert!(d < 20.0, "{d}");
        // A point just inside the outline's left edge, a row below its end, is in the lane as
        // the decision tests a box standing there; one just outside is not.
        let row = bent[2];
        let d = cam.ground_distance(row[1] * cam.height_px).unwrap();
        let inside = BoxF {
            x1: row[0] - 0.01,
            y1: row[1] - 0.05,
            x2: row[0] + 0.03,
            y2: row[1],
        };
        let outside = BoxF {
            x1: row[0] - 0.05,
            y1: row[1] - 0.05,
            x2: row[0] - 0.01,
            y2: row[1],
        };
        assert!(lane.contains_box_on_path(&inside, &right, &cam, Some(d)));
        assert!(!lane.contains_box_on_path(&outside, &right, &cam, Some(d)));
        // With an unusable camera the test is straight, and so is the outline.
        let blind = Camera {
            fx: f32::NAN,
            ..cam
        };
        assert!(!blind.is_usable());
        assert_eq!(lane_polygon(&lane, &right, &blind), straight);
    }

    #[test]
    fn boxes_are_sorted_flagged_and_capped() {
        let cam = Camera::from_hfov(160.0, 120.0, 60.0, 1.35, 4f32.to_radians());
        let lane = LaneRegion::default();
        let mut v = vec![
            det(0.6, 0.0, 0.6, 0.2, 0.8),  // next lane
            det(0.9, 0.4, 0.55, 0.6, 0.7), // ahead, in lane
        ];
        let straight = |v: &[Detection]| {
            detection_list(
                v,
                &lane,
                &EgoPath::STRAIGHT,
                &cam,
                &EstimateConfig::default(),
            )
        };
        let list = straight(&v);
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
        assert_eq!(
            list.lane_polygon,
            lane_polygon(&lane, &EgoPath::STRAIGHT, &cam)
        );
        assert_eq!(bent.lane_polygon, lane_polygon(&lane, &right, &cam));
        v = (0..40)
            .map(|i| det(i as f32 / 40.0, 0.1, 0.5, 0.2, 0.6))
            .collect();
        let list = straight(&v);
        assert_eq!(list.count as usize, MAX_DETECTIONS);
        assert_eq!(list.boxes()[0].score, 39.0 / 40.0);
    }
}
