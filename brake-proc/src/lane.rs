//! The ego lane as a trapezoid in normalised image coordinates (x 0..1 left→right, y 0..1
//! top→bottom): a vehicle is in the ego lane when the bottom-centre of its box, where it touches
//! the road, lies inside.
//!
//! A box cut by the left or right image edge is a vehicle partly outside the view: one right
//! beside the ego (its side fills the edge of the image, and the box bottom is its nearest side,
//! not its rear) or one very close ahead. Its bottom-centre says little about where it is, so it
//! counts only when it also reaches into the ego's own path, the middle `EGO_PATH_SHARE` of the
//! lane at the box's bottom row. Seen in a city drive (seed 3, session 8): a truck queued in the
//! next lane, box x 0.71..1.0, bottom-centre inside the trapezoid, held the ego at a standstill
//! for 52 s until a following car ran into it.
//!
//! Where the frame carries the ego's yaw rate (the simulator; a car's gyro), the region follows
//! the ego's path ([`EgoPath`]): a vehicle at distance `d` is tested with its box shifted by the
//! path's lateral offset there, so in a curve the lane bends with the road. With the region fixed
//! straight ahead, a car parked on the outside of a right-hand curve 20 m ahead sat in the middle
//! of it (city day sunny, seed 1: most of the false brake events in the city were such cars).

use crate::detect::BoxF;
use crate::geometry::Camera;

/// Why a lane region is unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LaneError {
    #[error("lane region: {field} is {found}, expected {expected}")]
    Invalid {
        field: &'static str,
        expected: &'static str,
        found: String,
    },
}

/// The share of the lane's width (centred) that the ego itself covers: a car 1.8 m wide in a
/// 3.5 m lane.
pub const EGO_PATH_SHARE: f32 = 0.5;

/// How close to the image's side (normalised) a box edge must be to count as cut by it; the
/// detector's boxes end a pixel or two short of the edge (0.999 in a 160 px frame).
pub const EDGE_MARGIN: f32 = 0.01;

/// Below this speed (m/s) the yaw rate says little about the path (and is 0 at a standstill).
pub const MIN_PATH_SPEED_MPS: f32 = 2.0;
/// The sharpest path followed (1/m): the city's corners have 13-18 m radii.
pub const MAX_PATH_CURVATURE_1PM: f32 = 1.0 / 12.0;

/// The ego's predicted path: a circle arc of constant curvature from its yaw rate and speed, as
/// a car's adaptive cruise control predicts it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoPath {
    /// 1/m, positive bending right; 0 = straight ahead.
    pub curvature_1pm: f32,
}

impl EgoPath {
    pub const STRAIGHT: EgoPath = EgoPath { curvature_1pm: 0.0 };

    /// The path of a car at `speed_mps` turning at `yaw_rate_rps` (positive right); straight
    /// when either is unknown or the car is slower than [`MIN_PATH_SPEED_MPS`].
    pub fn from_motion(speed_mps: f32, yaw_rate_rps: f32) -> EgoPath {
        if !(speed_mps.is_finite() && yaw_rate_rps.is_finite()) || speed_mps < MIN_PATH_SPEED_MPS {
            return EgoPath::STRAIGHT;
        }
        EgoPath {
            curvature_1pm: (yaw_rate_rps / speed_mps)
                .clamp(-MAX_PATH_CURVATURE_1PM, MAX_PATH_CURVATURE_1PM),
        }
    }

    /// Lateral offset (m, positive right) of the path `distance_m` ahead; `None` where the arc
    /// turns away before reaching that distance (|curvature| x distance >= 1).
    pub fn lateral_at(&self, distance_m: f32) -> Option<f32> {
        let k = self.curvature_1pm;
        let kd = k * distance_m;
        if kd.abs() >= 1.0 {
            return None;
        }
        // R - sqrt(R^2 - d^2), in a form that stays exact for a nearly straight path.
        Some(k * distance_m * distance_m / (1.0 + (1.0 - kd * kd).sqrt()))
    }

    /// The path's centre `distance_m` ahead, as a shift of the image x (normalised) from the
    /// straight-ahead centre; `None` as for [`Self::lateral_at`].
    pub fn image_shift(&self, camera: &Camera, distance_m: f32) -> Option<f32> {
        if self.curvature_1pm == 0.0 {
            return Some(0.0);
        }
        if !(distance_m.is_finite() && distance_m > 0.0 && camera.width_px > 0.0) {
            return Some(0.0);
        }
        let lateral = self.lateral_at(distance_m)?;
        Some(camera.fx * lateral / distance_m / camera.width_px)
    }
}

/// A trapezoid with horizontal top and bottom edges.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LaneRegion {
    pub top_y: f32,
    pub top_left_x: f32,
    pub top_right_x: f32,
    pub bottom_y: f32,
    pub bottom_left_x: f32,
    pub bottom_right_x: f32,
}

impl Default for LaneRegion {
    /// Fits a hood camera looking straight ahead with the horizon near the middle of the image:
    /// the lane narrows from most of the bottom edge to a tenth of the width just above the
    /// horizon.
    fn default() -> Self {
        Self {
            top_y: 0.45,
            top_left_x: 0.45,
            top_right_x: 0.55,
            bottom_y: 1.0,
            bottom_left_x: 0.1,
            bottom_right_x: 0.9,
        }
    }
}

impl LaneRegion {
    /// Checks the corners: inside the image, top above bottom, left of right.
    pub fn validated(self) -> Result<Self, LaneError> {
        let fields = [
            ("top y", self.top_y),
            ("top left x", self.top_left_x),
            ("top right x", self.top_right_x),
            ("bottom y", self.bottom_y),
            ("bottom left x", self.bottom_left_x),
            ("bottom right x", self.bottom_right_x),
        ];
        for (field, v) in fields {
            if !(0.0..=1.0).contains(&v) {
                return Err(LaneError::Invalid {
                    field,
                    expected: "a normalised coordinate in [0, 1]",
                    found: v.to_string(),
                });
            }
        }
        if self.top_y >= self.bottom_y {
            return Err(LaneError::Invalid {
                field: "top y",
                expected: "above (less than) bottom y",
                found: format!("{} (bottom {})", self.top_y, self.bottom_y),
            });
        }
        if self.top_left_x >= self.top_right_x {
            return Err(LaneError::Invalid {
                field: "top x",
                expected: "left < right",
                found: format!("{},{}", self.top_left_x, self.top_right_x),
            });
        }
        if self.bottom_left_x >= self.bottom_right_x {
            return Err(LaneError::Invalid {
                field: "bottom x",
                expected: "left < right",
                found: format!("{},{}", self.bottom_left_x, self.bottom_right_x),
            });
        }
        Ok(self)
    }

    /// Left and right x of the lane at row `y` (extrapolated outside top..bottom).
    pub fn edges_at(&self, y: f32) -> (f32, f32) {
        let t = (y - self.top_y) / (self.bottom_y - self.top_y);
        let left = self.top_left_x + t * (self.bottom_left_x - self.top_left_x);
        let right = self.top_right_x + t * (self.bottom_right_x - self.top_right_x);
        (left, right)
    }

    /// Whether the point (normalised) is inside, edges included.
    pub fn contains(&self, x: f32, y: f32) -> bool {
        if !(self.top_y..=self.bottom_y).contains(&y) {
            return false;
        }
        let (left, right) = self.edges_at(y);
        (left..=right).contains(&x)
    }

    /// Whether the vehicle in `bbox` is in the ego lane: its bottom-centre inside, and, for a box
    /// cut by the left or right image edge, its inner side inside the ego's path (module doc).
    pub fn contains_box(&self, bbox: &BoxF) -> bool {
        self.contains_box_shifted(bbox, 0.0)
    }

    /// Whether the vehicle in `bbox`, `distance_m` ahead (`None` = unknown: tested straight
    /// ahead), is in the ego lane bent along `path`.
    pub fn contains_box_on_path(
        &self,
        bbox: &BoxF,
        path: &EgoPath,
        camera: &Camera,
        distance_m: Option<f32>,
    ) -> bool {
        match distance_m {
            None => self.contains_box(bbox),
            Some(d) => path
                .image_shift(camera, d)
                .is_some_and(|shift| self.contains_box_shifted(bbox, shift)),
        }
    }

    /// [`Self::contains_box`] with the region moved right by `shift` (normalised x); whether the
    /// box is cut by the image's edge is judged on the box itself.
    fn contains_box_shifted(&self, bbox: &BoxF, shift: f32) -> bool {
        let (x, y) = bbox.bottom_centre();
        if !self.contains(x - shift, y) {
            return false;
        }
        let cut_left = bbox.x1 <= EDGE_MARGIN;
        let cut_right = bbox.x2 >= 1.0 - EDGE_MARGIN;
        if cut_left == cut_right {
            // Not cut, or wider than the view (a vehicle right in front fills it).
            return true;
        }
        let (left, right) = self.edges_at(bbox.y2.min(self.bottom_y));
        let centre = 0.5 * (left + right) + shift;
        let half_path = 0.5 * EGO_PATH_SHARE * (right - left);
        if cut_right {
            bbox.x1 <= centre + half_path
        } else {
            bbox.x2 >= centre - half_path
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_path_follows_the_yaw_rate() {
        // 0.05 1/m (a 20 m radius) 10 m ahead: 20 - sqrt(400 - 100) = 2.68 m to the right.
        let right = EgoPath::from_motion(5.0, 0.25);
        assert!((right.curvature_1pm - 0.05).abs() < 1e-6);
        let y = right.lateral_at(10.0).unwrap();
        assert!((y - (20.0 - 300f32.sqrt())).abs() < 1e-4, "{y}");
        let left = EgoPath::from_motion(5.0, -0.25);
        assert!((left.lateral_at(10.0).unwrap() + y).abs() < 1e-6);
        // The arc turns away before 25 m: nothing there is on the path.
        assert_eq!(right.lateral_at(25.0), None);
        // Unknown, slow or standing: straight; the curvature is capped at the city's corners.
        assert_eq!(EgoPath::from_motion(f32::NAN, 0.2), EgoPath::STRAIGHT);
        assert_eq!(EgoPath::from_motion(5.0, f32::NAN), EgoPath::STRAIGHT);
        assert_eq!(EgoPath::from_motion(1.0, 0.2), EgoPath::STRAIGHT);
        assert_eq!(
            EgoPath::from_motion(3.0, 3.0).curvature_1pm,
            MAX_PATH_CURVATURE_1PM
        );
        assert_eq!(EgoPath::STRAIGHT.lateral_at(1000.0), Some(0.0));
        // In the image: fx * lateral / distance, normalised by the width.
        let cam = Camera::from_hfov(160.0, 120.0, 70.0, 1.2, 0.0);
        let shift = right.image_shift(&cam, 10.0).unwrap();
        assert!((shift - cam.fx * y / 10.0 / 160.0).abs() < 1e-6, "{shift}");
        assert_eq!(EgoPath::STRAIGHT.image_shift(&cam, 10.0), Some(0.0));
    }

    /// The simulator's hood camera (brake-proc's defaults) at 160x120.
    fn hood_camera() -> Camera {
        Camera::from_hfov(160.0, 120.0, 60.0, 1.35, 4f32.to_radians())
    }

    /// The box of a car 1.8 m wide and 1.4 m high, `forward` m ahead and `lateral` m right.
    fn car_box(cam: &Camera, forward: f32, lateral: f32) -> BoxF {
        let (u1, v) = cam.project_ground(forward, lateral - 0.9).unwrap();
        let (u2, _) = cam.project_ground(forward, lateral + 0.9).unwrap();
        let h = cam.fy * 1.4 / forward;
        BoxF {
            x1: u1 / cam.width_px,
            y1: (v - h) / cam.height_px,
            x2: u2 / cam.width_px,
            y2: v / cam.height_px,
        }
    }

    #[test]
    fn a_car_straight_ahead_in_a_curve_is_out_of_the_bent_lane() {
        let lane = LaneRegion::default();
        let cam = hood_camera();
        // Seen in the city (seed 1): the ego turns right on a 90 m radius, a car is parked
        // straight ahead 20 m away; the path is 2.2 m to its right there.
        let ahead = car_box(&cam, 20.0, 0.0);
        assert!(lane.contains_box(&ahead));
        let straight = EgoPath::STRAIGHT;
        assert!(lane.contains_box_on_path(&ahead, &straight, &cam, Some(20.0)));
        let curve = EgoPath::from_motion(5.0, 5.0 / 90.0);
        assert!((curve.lateral_at(20.0).unwrap() - 2.25).abs() < 0.01);
        assert!(!lane.contains_box_on_path(&ahead, &curve, &cam, Some(20.0)));
        // The same car 8 m ahead is still in it (the path is 0.36 m right there).
        let near = car_box(&cam, 8.0, 0.0);
        assert!(lane.contains_box_on_path(&near, &curve, &cam, Some(8.0)));
        // A car where the path goes is in the lane, which the straight region missed.
        let on_path = car_box(&cam, 20.0, curve.lateral_at(20.0).unwrap());
        assert!(lane.contains_box_on_path(&on_path, &curve, &cam, Some(20.0)));
        assert!(
            !lane.contains_box(&on_path),
            "the straight region misses it"
        );
        // Without a distance the straight region decides.
        assert!(lane.contains_box_on_path(&ahead, &curve, &cam, None));
        // Beyond where the arc turns away (a 12 m radius, 15 m ahead) nothing is in the lane.
        let corner = EgoPath::from_motion(6.0, 0.5);
        assert!(!lane.contains_box_on_path(&car_box(&cam, 15.0, 0.0), &corner, &cam, Some(15.0)));
    }

    #[test]
    fn bottom_centre_decides() {
        let lane = LaneRegion::default();
        // A car straight ahead near the bottom.
        let ahead = BoxF {
            x1: 0.35,
            y1: 0.6,
            x2: 0.65,
            y2: 0.9,
        };
        assert!(lane.contains_box(&ahead));
        // A car in the next lane: same row, centre far left.
        let left = BoxF {
            x1: 0.0,
            y1: 0.6,
            x2: 0.2,
            y2: 0.9,
        };
        assert!(!lane.contains_box(&left));
        // Overlapping the lane but with its bottom-centre outside.
        let straddling = BoxF {
            x1: 0.0,
            y1: 0.6,
            x2: 0.3,
            y2: 0.7,
        };
        assert!(!lane.contains_box(&straddling));
        // Above the lane's top (in the sky).
        let high = BoxF {
            x1: 0.45,
            y1: 0.1,
            x2: 0.55,
            y2: 0.3,
        };
        assert!(!lane.contains_box(&high));
    }

    #[test]
    fn a_vehicle_alongside_cut_by_the_image_edge_is_not_in_the_lane() {
        let lane = LaneRegion::default();
        // The truck of the seed 3 city drive: cut by the right edge, bottom-centre in the lane.
        let truck = BoxF {
            x1: 0.7125,
            y1: 0.114,
            x2: 0.9987,
            y2: 0.9546,
        };
        assert!(lane.contains(truck.bottom_centre().0, truck.bottom_centre().1));
        assert!(!lane.contains_box(&truck));
        // Its mirror image on the left.
        let mirrored = BoxF {
            x1: 1.0 - truck.x2,
            x2: 1.0 - truck.x1,
            ..truck
        };
        assert!(!lane.contains_box(&mirrored));
        // The same box not cut by the edge is a vehicle whose rear is in the lane.
        let uncut = BoxF {
            x2: 0.95,
            x1: 0.72,
            ..truck
        };
        assert!(lane.contains_box(&uncut));
    }

    #[test]
    fn a_close_vehicle_cut_by_the_image_edge_but_in_the_ego_path_is_in_the_lane() {
        let lane = LaneRegion::default();
        // Cutting in from the right, close: its inner side already past the path's edge.
        let cut_in = BoxF {
            x1: 0.62,
            y1: 0.3,
            x2: 0.999,
            y2: 0.95,
        };
        assert!(lane.contains_box(&cut_in));
        let from_left = BoxF {
            x1: 0.0,
            x2: 0.38,
            ..cut_in
        };
        assert!(lane.contains_box(&from_left));
        // A vehicle filling the whole view (cut on both sides) is right in front.
        let filling = BoxF {
            x1: 0.0,
            y1: 0.2,
            x2: 1.0,
            y2: 1.0,
        };
        assert!(lane.contains_box(&filling));
    }

    #[test]
    fn trapezoid_narrows_towards_the_top() {
        let lane = LaneRegion::default();
        assert!(lane.contains(0.15, 0.99));
        assert!(!lane.contains(0.15, 0.5));
        assert!(lane.contains(0.5, 0.46));
        assert!(lane.contains(0.1, 1.0)); // corner
    }

    #[test]
    fn invalid_regions_are_refused() {
        let bad = LaneRegion {
            top_y: 0.9,
            bottom_y: 0.5,
            ..LaneRegion::default()
        };
        assert!(bad.validated().unwrap_err().to_string().contains("top y"));
        let bad = LaneRegion {
            bottom_left_x: 0.95,
            ..LaneRegion::default()
        };
        assert!(bad.validated().is_err());
        let bad = LaneRegion {
            top_right_x: 1.5,
            ..LaneRegion::default()
        };
        assert!(bad.validated().unwrap_err().to_string().contains("1.5"));
        assert!(LaneRegion::default().validated().is_ok());
    }
}
