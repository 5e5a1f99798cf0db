//! The ego lane as a trapezoid in normalised image coordinates (x 0..1 left→right, y 0..1
//! top→bottom): a vehicle is in the ego lane when the bottom-centre of its box, where it touches
//! the road, lies inside.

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

    /// Whether the point (normalised) is inside, edges included.
    pub fn contains(&self, x: f32, y: f32) -> bool {
        if !(self.top_y..=self.bottom_y).contains(&y) {
            return false;
        }
        let t = (y - self.top_y) / (self.bottom_y - self.top_y);
        let left = self.top_left_x + t * (self.bottom_left_x - self.top_left_x);
        let right = self.top_right_x + t * (self.bottom_right_x - self.top_right_x);
        (left..=right).contains(&x)
    }

    /// Whether the box's bottom-centre is inside.
    pub fn contains_box(&self, bbox: &BoxF) -> bool {
        let (x, y) = bbox.bottom_centre();
        self.contains(x, y)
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
