//! Monocular distance to a vehicle: the box bottom on a flat ground plane, cross-checked with the
//! box width against a nominal car width.
//!
//! Camera frame: x right, y down, z forward along the optical axis; the camera is `height_m`
//! above a flat road and pitched down by `pitch_rad`. A road point at forward distance `Z`
//! (along the ground, from the point below the camera) and lateral offset `X` has camera
//! coordinates `x = X`, `y = h cos θ − Z sin θ`, `z = Z cos θ + h sin θ`, and projects to
//! `u = cx + fx x / z`, `v = cy + fy y / z`. Inverting for a row `v` gives
//! `Z = h / tan(θ + atan((v − cy) / fy))`, defined while that angle is below the horizon.
//!
//! ## Combining the two estimates (the rule)
//! * ground plane (`Z_g`, from the box bottom): valid when the bottom row is below the horizon.
//!   When the box touches the bottom edge of the image the true bottom may be cut off, so `Z_g`
//!   is only an upper bound.
//! * width (`Z_w = (fx W / w_px − h sin θ) / cos θ`, `W` = nominal car width): valid when the box
//!   touches neither the left nor the right image edge (else its width is cut) and is at least
//!   2 px wide.
//! * both valid and within a factor `tolerance` (default 1.5) of each other → their mean;
//! * both valid but further apart (an outlier: a truck, a motorbike, a box bottom hidden by the
//!   hood, a slope) → the smaller, because for braking the near estimate is the safe one;
//! * bottom cut off → the smaller of the two (`Z_g` is an upper bound) or `Z_g` alone;
//! * only one valid → that one; none → no distance.

use crate::detect::BoxF;

/// Pinhole camera and mounting, in pixels of the frame the boxes are scaled to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub width_px: f32,
    pub height_px: f32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub height_m: f32,
    pub pitch_rad: f32,
}

impl Camera {
    /// A centred camera with square pixels from its horizontal field of view.
    pub fn from_hfov(
        width_px: f32,
        height_px: f32,
        hfov_deg: f32,
        height_m: f32,
        pitch_rad: f32,
    ) -> Self {
        let fx = 0.5 * width_px / (0.5 * hfov_deg.to_radians()).tan();
        Self {
            width_px,
            height_px,
            fx,
            fy: fx,
            cx: 0.5 * width_px,
            cy: 0.5 * height_px,
            height_m,
            pitch_rad,
        }
    }

    /// Whether the values can give distances (positive focal lengths and height, finite).
    pub fn is_usable(&self) -> bool {
        [
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            self.height_m,
            self.pitch_rad,
        ]
        .iter()
        .all(|v| v.is_finite())
            && self.fx > 0.0
            && self.fy > 0.0
            && self.height_m > 0.0
            && self.width_px > 0.0
            && self.height_px > 0.0
    }

    /// Image position (pixels) of the road point `forward_m` ahead and `lateral_m` to the right.
    pub fn project_ground(&self, forward_m: f32, lateral_m: f32) -> Option<(f32, f32)> {
        let (s, c) = self.pitch_rad.sin_cos();
        let y = self.height_m * c - forward_m * s;
        let z = forward_m * c + self.height_m * s;
        if z <= 0.0 {
            return None;
        }
        Some((self.cx + self.fx * lateral_m / z, self.cy + self.fy * y / z))
    }

    /// Forward ground distance of image row `v` (pixels); `None` at or above the horizon.
    pub fn ground_distance(&self, v_px: f32) -> Option<f32> {
        let angle = self.pitch_rad + ((v_px - self.cy) / self.fy).atan();
        if angle <= 1e-4 {
            return None;
        }
        Some(self.height_m / angle.tan())
    }

    /// Forward distance of a vehicle `width_m` wide that appears `width_px` wide.
    pub fn width_distance(&self, width_px: f32, width_m: f32) -> Option<f32> {
        if width_px < 2.0 {
            return None;
        }
        let depth = self.fx * width_m / width_px;
        let (s, c) = self.pitch_rad.sin_cos();
        let forward = (depth - self.height_m * s) / c;
        (forward > 0.0).then_some(forward)
    }
}

/// Which rule produced the distance.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EstimateRule {
    Agree,
    OutlierNearer,
    BottomCut,
    GroundOnly,
    WidthOnly,
}

/// A combined distance and its parts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DistanceEstimate {
    pub distance_m: f32,
    pub ground_m: Option<f32>,
    pub width_m: Option<f32>,
    pub rule: EstimateRule,
}

/// Settings of the estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimateConfig {
    /// Nominal car width in metres.
    pub car_width_m: f32,
    /// Largest ratio between the two estimates that still counts as agreement.
    pub tolerance: f32,
}

impl Default for EstimateConfig {
    fn default() -> Self {
        Self {
            car_width_m: 1.8,
            tolerance: 1.5,
        }
    }
}

/// Normalised distance from an image edge under which a box counts as cut by it.
const EDGE: f32 = 0.01;

/// Distance to the vehicle in the normalised box `bbox` (see the module docs for the rule).
pub fn estimate_distance(
    camera: &Camera,
    bbox: &BoxF,
    config: &EstimateConfig,
) -> Option<DistanceEstimate> {
    let bottom_cut = bbox.y2 >= 1.0 - EDGE;
    let side_cut = bbox.x1 <= EDGE || bbox.x2 >= 1.0 - EDGE;
    let ground = camera.ground_distance(bbox.y2 * camera.height_px);
    let width = if side_cut {
        None
    } else {
        camera.width_distance(bbox.width() * camera.width_px, config.car_width_m)
    };
    let (distance_m, rule) = match (ground, width) {
        (Some(g), Some(w)) if bottom_cut => (g.min(w), EstimateRule::BottomCut),
        (Some(g), Some(w)) => {
            if g.max(w) <= config.tolerance * g.min(w) {
                (0.5 * (g + w), EstimateRule::Agree)
            } else {
                (g.min(w), EstimateRule::OutlierNearer)
            }
        }
        (Some(g), None) => (
            g,
            if bottom_cut {
                EstimateRule::BottomCut
            } else {
                EstimateRule::GroundOnly
            },
        ),
        (None, Some(w)) => (w, EstimateRule::WidthOnly),
        (None, None) => return None,
    };
    Some(DistanceEstimate {
        distance_m,
        ground_m: ground,
        width_m: width,
        rule,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera(pitch_deg: f32) -> Camera {
        Camera::from_hfov(640.0, 480.0, 70.0, 1.2, pitch_deg.to_radians())
    }

    #[test]
    fn ground_points_project_and_come_back() {
        for pitch in [0.0, 3.0, -1.0] {
            let cam = camera(pitch);
            for forward in [3.0f32, 8.0, 20.0, 45.0] {
                let (u, v) = cam.project_ground(forward, 0.7).expect("in front");
                let back = cam.ground_distance(v).expect("below horizon");
                assert!(
                    (back - forward).abs() < 1e-3 * forward,
                    "pitch {pitch}: {forward} → {back}"
                );
                assert!(u > cam.cx);
            }
        }
    }

    #[test]
    fn horizon_and_above_give_no_distance() {
        let cam = camera(0.0);
        assert!(cam.ground_distance(cam.cy).is_none());
        assert!(cam.ground_distance(cam.cy - 10.0).is_none());
        // Known value: pitch 0, a row fy px below the centre looks 45° down → distance = height.
        let d = cam.ground_distance(cam.cy + cam.fy).unwrap();
        assert!((d - 1.2).abs() < 1e-4);
    }

    /// The normalised box a 1.8 m wide, 1.5 m tall car at `forward` metres would have.
    fn car_box(cam: &Camera, forward: f32, width_m: f32) -> BoxF {
        let (u1, v) = cam.project_ground(forward, -0.5 * width_m).unwrap();
        let (u2, _) = cam.project_ground(forward, 0.5 * width_m).unwrap();
        BoxF {
            x1: u1 / cam.width_px,
            y1: (v - 60.0) / cam.height_px,
            x2: u2 / cam.width_px,
            y2: v / cam.height_px,
        }
    }

    #[test]
    fn width_estimate_matches_the_true_distance() {
        let cam = camera(2.0);
        for forward in [6.0f32, 15.0, 30.0] {
            let b = car_box(&cam, forward, 1.8);
            let w = cam.width_distance(b.width() * cam.width_px, 1.8).unwrap();
            assert!((w - forward).abs() < 0.02 * forward, "{forward} vs {w}");
        }
    }

    #[test]
    fn estimates_combine_by_the_rule() {
        let cam = camera(2.0);
        let config = EstimateConfig::default();
        // A car: both agree.
        let e = estimate_distance(&cam, &car_box(&cam, 12.0, 1.8), &config).unwrap();
        assert_eq!(e.rule, EstimateRule::Agree);
        assert!((e.distance_m - 12.0).abs() < 0.3);
        // A truck 2.6 m wide at 12 m: width says ~8.3 m, within 1.5x → mean, nearer than 12.
        let e = estimate_distance(&cam, &car_box(&cam, 12.0, 2.6), &config).unwrap();
        assert_eq!(e.rule, EstimateRule::Agree);
        assert!(e.distance_m < 12.0 && e.distance_m > 9.0);
        // A motorbike 0.8 m wide at 12 m: width says 27 m → outlier → the nearer (ground) one.
        let e = estimate_distance(&cam, &car_box(&cam, 12.0, 0.8), &config).unwrap();
        assert_eq!(e.rule, EstimateRule::OutlierNearer);
        assert!((e.distance_m - 12.0).abs() < 0.3);
        // A box cut by the left edge: ground only.
        let mut b = car_box(&cam, 12.0, 1.8);
        b.x1 = 0.0;
        let e = estimate_distance(&cam, &b, &config).unwrap();
        assert_eq!(e.rule, EstimateRule::GroundOnly);
        // A box entirely above the horizon: width only.
        let b = BoxF {
            x1: 0.45,
            y1: 0.2,
            x2: 0.55,
            y2: 0.3,
        };
        let e = estimate_distance(&camera(0.0), &b, &config).unwrap();
        assert_eq!(e.rule, EstimateRule::WidthOnly);
        // Bottom cut by the image edge: the smaller.
        let b = BoxF {
            x1: 0.2,
            y1: 0.5,
            x2: 0.8,
            y2: 1.0,
        };
        let e = estimate_distance(&cam, &b, &config).unwrap();
        assert_eq!(e.rule, EstimateRule::BottomCut);
        assert_eq!(e.distance_m, e.ground_m.unwrap().min(e.width_m.unwrap()));
    }
}
