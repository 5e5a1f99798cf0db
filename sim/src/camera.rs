//! The hood camera: configuration, pinhole intrinsics and the world-to-camera transform.

use crate::error::SimError;
use crate::math::{v3, V3};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PixelLayout {
    Gray8,
    Rgb8,
}

impl PixelLayout {
    pub const fn bytes_per_pixel(self) -> usize {
        match self {
            PixelLayout::Gray8 => 1,
            PixelLayout::Rgb8 => 3,
        }
    }
    /// The dataset's `pixel_format` name.
    pub fn dataset_name(self) -> &'static str {
        match self {
            PixelLayout::Gray8 => "gray8",
            PixelLayout::Rgb8 => "rgb8",
        }
    }
}

impl std::str::FromStr for PixelLayout {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, SimError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "gray" | "gray8" | "grey" => Ok(PixelLayout::Gray8),
            "rgb" | "rgb8" => Ok(PixelLayout::Rgb8),
            _ => Err(SimError::Parse {
                what: "pixel format",
                expected: "gray|rgb",
                found: s.to_string(),
            }),
        }
    }
}

/// Where the camera sits and what it sees. Defaults follow the paper: 160x120 grayscale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraConfig {
    pub width: u32,
    pub height: u32,
    pub layout: PixelLayout,
    /// Horizontal field of view in degrees.
    pub hfov_deg: f32,
    /// Height of the camera above the road in metres.
    pub height_m: f32,
    /// Downward pitch in degrees (positive looks down).
    pub pitch_deg: f32,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            width: 160,
            height: 120,
            layout: PixelLayout::Gray8,
            hfov_deg: 60.0,
            height_m: 1.35,
            pitch_deg: 4.0,
        }
    }
}

pub const MAX_WIDTH: u32 = 640;
pub const MAX_HEIGHT: u32 = 480;

impl CameraConfig {
    pub fn validate(&self) -> Result<(), SimError> {
        if self.width < 16 || self.width > MAX_WIDTH {
            return Err(SimError::Config {
                field: "camera.width",
                value: self.width.to_string(),
                reason: "must be 16..=640",
            });
        }
        if self.height < 12 || self.height > MAX_HEIGHT {
            return Err(SimError::Config {
                field: "camera.height",
                value: self.height.to_string(),
                reason: "must be 12..=480",
            });
        }
        if !(20.0..=150.0).contains(&self.hfov_deg) {
            return Err(SimError::Config {
                field: "camera.hfov_deg",
                value: self.hfov_deg.to_string(),
                reason: "must be 20..=150 degrees",
            });
        }
        if !(0.3..=5.0).contains(&self.height_m) {
            return Err(SimError::Config {
                field: "camera.height_m",
                value: self.height_m.to_string(),
                reason: "must be 0.3..=5 m",
            });
        }
        if !(-20.0..=45.0).contains(&self.pitch_deg) {
            return Err(SimError::Config {
                field: "camera.pitch_deg",
                value: self.pitch_deg.to_string(),
                reason: "must be -20..=45 degrees",
            });
        }
        Ok(())
    }

    pub fn frame_bytes(&self) -> usize {
        self.width as usize * self.height as usize * self.layout.bytes_per_pixel()
    }

    /// Square pixels, principal point at the image centre. Pixel (u, v) covers [u, u+1) x [v, v+1),
    /// so a point projects to `u = cx + fx * x / z` with `x` right and `z` forward.
    pub fn intrinsics(&self) -> Intrinsics {
        let fx = self.width as f32 * 0.5 / (self.hfov_deg.to_radians() * 0.5).tan();
        Intrinsics {
            fx,
            fy: fx,
            cx: self.width as f32 * 0.5,
            cy: self.height as f32 * 0.5,
            height_m: self.height_m,
            pitch_rad: self.pitch_deg.to_radians(),
        }
    }
}

/// Pinhole model in pixels of the frame plus the mounting, as brake-proc needs for geometry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub height_m: f32,
    /// Downward pitch in radians.
    pub pitch_rad: f32,
}

/// World-to-camera rigid transform. World: x, y on the ground, z up.
/// Camera: x right, y down, z forward.
#[derive(Debug, Clone, Copy)]
pub struct Pose {
    pub origin: V3,
    pub right: V3,
    pub down: V3,
    pub fwd: V3,
}

impl Pose {
    /// Camera at `origin` looking along `heading` (radians from world +x), pitched down by `pitch`.
    pub fn new(origin: V3, heading: f32, pitch: f32) -> Pose {
        let (sh, ch) = heading.sin_cos();
        let (sp, cp) = pitch.sin_cos();
        let right = v3(sh, -ch, 0.0);
        let fwd = v3(ch * cp, sh * cp, -sp);
        // Minus the camera's "up", which is tilted forward by the pitch.
        let down = v3(-ch * sp, -sh * sp, -cp);
        Pose {
            origin,
            right,
            down,
            fwd,
        }
    }

    #[inline]
    pub fn to_cam(&self, p: V3) -> V3 {
        let d = p - self.origin;
        v3(d.dot(self.right), d.dot(self.down), d.dot(self.fwd))
    }

    /// Camera-space point back to the world.
    #[inline]
    pub fn to_world(&self, c: V3) -> V3 {
        self.origin + self.right * c.x + self.down * c.y + self.fwd * c.z
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn basis_is_orthonormal_and_projects_ahead() {
        let p = Pose::new(v3(1.0, 2.0, 1.5), 0.7, 0.02);
        for (a, b) in [(p.right, p.down), (p.right, p.fwd), (p.down, p.fwd)] {
            assert!(a.dot(b).abs() < 1e-6);
        }
        for a in [p.right, p.down, p.fwd] {
            assert!((a.len() - 1.0).abs() < 1e-6);
        }
        // A point on the ground straight ahead is below the centre and ahead.
        let ahead = v3(1.0 + 20.0 * 0.7f32.cos(), 2.0 + 20.0 * 0.7f32.sin(), 0.0);
        let c = p.to_cam(ahead);
        assert!(c.z > 19.0 && c.y > 0.0 && c.x.abs() < 1e-4);
        let w = p.to_world(c);
        assert!((w - ahead).len() < 1e-4);
        assert!(CameraConfig::default().validate().is_ok());
        let bad = CameraConfig {
            width: 2000,
            ..CameraConfig::default()
        };
        assert!(bad.validate().is_err());
    }
}
