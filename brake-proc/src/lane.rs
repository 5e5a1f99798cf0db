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

use crate::detect::BoxF;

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
    fn edges_at(&self, y: f32) -> (f32, f32) {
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
        let (x, y) = bbox.bottom_centre();
        if !self.contains(x, y) {
            return false;
        }
        let cut_left = bbox.x1 <= EDGE_MARGIN;
        let cut_right = bbox.x2 >= 1.0 - EDGE_MARGIN;
        if cut_left == cut_right {
            // Not cut, or wider than the view (a vehicle right in front fills it).
            return true;
        }
        let (left, right) = self.edges_at(bbox.y2.min(self.bottom_y));
        let centre = 0.5 * (left + right);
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
