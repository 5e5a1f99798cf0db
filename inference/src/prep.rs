//! Input preparation: a gray8/rgb8 frame of any size up to 640x480 → the model's NCHW f32 input,
//! as the metadata declares (docs/interfaces.md): gray/rgb conversion, bilinear "stretch" resize
//! of the whole frame, `(p / 255 - mean) / std`.
//!
//! The resize samples at pixel centres (half-pixel convention, as OpenCV `INTER_LINEAR`, PIL
//! without antialiasing and PyTorch `interpolate(align_corners=False)`): a frame already at the
//! model's size passes through unchanged. Gray from RGB is `0.299 R + 0.587 G + 0.114 B`, computed
//! in f32 before the resize. A gray frame for an RGB model is replicated to three channels.
//!
//! A preprocessor can also take a window of the frame ([`Region`]) instead of the whole: the
//! window's pixels are resized to the model input as if they were the frame (brake-proc's
//! second look at the road ahead, magnified).
//!
//! [`Preprocessor::prepare`] writes into a caller-provided buffer (the model's input tensor) and
//! keeps its resize tables between frames: nothing is allocated per frame unless the frame size
//! changes.

use schemas::{Frame, FrameError, PixelFormat};

use crate::metadata::{InputColor, InputSpec};

/// Why a frame cannot be prepared.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PrepError {
    #[error("frame header: {0}")]
    Frame(#[from] FrameError),
    #[error("image {width}x{height} {format:?} needs {expected} bytes, found {found}")]
    Pixels {
        width: usize,
        height: usize,
        format: PixelFormat,
        expected: usize,
        found: usize,
    },
    #[error("input buffer holds {found} values, the model input needs {expected}")]
    Buffer { expected: usize, found: usize },
}

/// Why a [`Region`] is not usable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "region x1,y1,x2,y2 = {x1},{y1},{x2},{y2}: expected 0 <= x1 < x2 <= 1 and 0 <= y1 < y2 <= 1"
)]
pub struct RegionError {
    pub x1: f32,
    pub y1: f32,
    pub x2: f32,
    pub y2: f32,
}

/// A window of the frame in normalised coordinates (0..1, left→right, top→bottom).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Region {
    pub x1: f32,
    pub y1: f32,
    pub x2: f32,
    pub y2: f32,
}

impl Region {
    /// The whole frame.
    pub const FULL: Region = Region {
        x1: 0.0,
        y1: 0.0,
        x2: 1.0,
        y2: 1.0,
    };

    /// The region if it is a non-empty window inside the frame.
    pub fn validated(self) -> Result<Self, RegionError> {
        let ok = |a: f32, b: f32| (0.0..=1.0).contains(&a) && (0.0..=1.0).contains(&b) && a < b;
        if ok(self.x1, self.x2) && ok(self.y1, self.y2) {
            Ok(self)
        } else {
            Err(RegionError {
                x1: self.x1,
                y1: self.y1,
                x2: self.x2,
                y2: self.y2,
            })
        }
    }

    /// The pixel window `[x0, x1) x [y0, y1)` of a `width` x `height` image: edges truncated
    /// to whole pixels (as Python's `int(x * W)`), at least one pixel each way.
    pub fn pixels(&self, width: usize, height: usize) -> [usize; 4] {
        let span = |a: f32, b: f32, n: usize| {
            let start = ((a * n as f32) as usize).min(n - 1);
            let end = ((b * n as f32) as usize).clamp(start + 1, n);
            (start, end)
        };
        let (x0, x1) = span(self.x1, self.x2, width);
        let (y0, y1) = span(self.y1, self.y2, height);
        [x0, y0, x1, y1]
    }

    /// The window that [`Region::pixels`] takes, normalised again: where a box found in the
    /// window's input lies in the frame.
    pub fn snapped(&self, width: usize, height: usize) -> Region {
        let [x0, y0, x1, y1] = self.pixels(width, height);
        let (w, h) = (width as f32, height as f32);
        Region {
            x1: x0 as f32 / w,
            y1: y0 as f32 / h,
            x2: x1 as f32 / w,
            y2: y1 as f32 / h,
        }
    }
}

/// A borrowed image: tightly packed rows, top row first.
#[derive(Debug, Clone, Copy)]
pub struct ImageView<'a> {
    pub format: PixelFormat,
    pub width: usize,
    pub height: usize,
    pub pixels: &'a [u8],
}

impl<'a> ImageView<'a> {
    pub fn new(
        format: PixelFormat,
        width: usize,
        height: usize,
        pixels: &'a [u8],
    ) -> Result<Self, PrepError> {
        let expected = width * height * format.bytes_per_pixel();
        if width == 0 || height == 0 || pixels.len() != expected {
            return Err(PrepError::Pixels {
                width,
                height,
                format,
                expected,
                found: pixels.len(),
            });
        }
        Ok(Self {
            format,
            width,
            height,
            pixels,
        })
    }

    /// The valid pixels of a frame, after checking its header.
    pub fn from_frame(frame: &'a Frame) -> Result<Self, PrepError> {
        let (format, pixels) = frame.image()?;
        Self::new(format, frame.width as usize, frame.height as usize, pixels)
    }
}

/// One output coordinate's two source taps and the weight of the second.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Tap {
    i0: usize,
    i1: usize,
    w1: f32,
}

/// Half-pixel bilinear taps from the `src` samples starting at `start` to `dst` samples (edges
/// clamped inside the window, as resizing a crop).
fn taps(start: usize, src: usize, dst: usize, out: &mut Vec<Tap>) {
    out.clear();
    let scale = src as f32 / dst as f32;
    for d in 0..dst {
        let s = ((d as f32 + 0.5) * scale - 0.5).max(0.0);
        let i0 = (s.floor() as usize).min(src - 1);
        let i1 = (i0 + 1).min(src - 1);
        let w1 = if i1 == i0 { 0.0 } else { s - i0 as f32 };
        out.push(Tap {
            i0: start + i0,
            i1: start + i1,
            w1,
        });
    }
}

/// Turns frames into a model's input; keep one per model and reuse it.
#[derive(Debug, Clone)]
pub struct Preprocessor {
    spec: InputSpec,
    /// input = pixel * scale + bias, per channel (pixel in 0..=255).
    scale: [f32; 3],
    bias: [f32; 3],
    xs: Vec<Tap>,
    ys: Vec<Tap>,
    source: (usize, usize),
    region: Region,
}

impl Preprocessor {
    /// A preprocessor for the whole frame.
    pub fn new(spec: &InputSpec) -> Self {
        Self::with_region(spec, Region::FULL)
    }

    /// A preprocessor for a window of the frame (checked with [`Region::validated`] by the
    /// caller; an invalid one is clamped to at least one pixel).
    pub fn with_region(spec: &InputSpec, region: Region) -> Self {
        let mut scale = [0.0; 3];
        let mut bias = [0.0; 3];
        for c in 0..spec.channels.min(3) {
            scale[c] = 1.0 / (255.0 * spec.std[c]);
            bias[c] = -spec.mean[c] / spec.std[c];
        }
        Self {
            spec: spec.clone(),
            scale,
            bias,
            xs: Vec::with_capacity(spec.width),
            ys: Vec::with_capacity(spec.height),
            source: (0, 0),
            region,
        }
    }

    pub fn spec(&self) -> &InputSpec {
        &self.spec
    }

    /// The window of the frame this preprocessor takes.
    pub fn region(&self) -> Region {
        self.region
    }

    /// Writes `image` as the model input into `out` (`C * H * W` values, NCHW).
    pub fn prepare(&mut self, image: &ImageView<'_>, out: &mut [f32]) -> Result<(), PrepError> {
        if out.len() != self.spec.len() {
            return Err(PrepError::Buffer {
                expected: self.spec.len(),
                found: out.len(),
            });
        }
        if self.source != (image.width, image.height) {
            let [x0, y0, x1, y1] = self.region.pixels(image.width, image.height);
            taps(x0, x1 - x0, self.spec.width, &mut self.xs);
            taps(y0, y1 - y0, self.spec.height, &mut self.ys);
            self.source = (image.width, image.height);
        }
        let px = image.pixels;
        match (image.format, self.spec.color) {
            (PixelFormat::Gray8, InputColor::Gray) => {
                self.resample::<1>(image, out, |i| [px[i] as f32])
            }
            (PixelFormat::Rgb8, InputColor::Gray) => self.resample::<1>(image, out, |i| {
                [0.299 * px[3 * i] as f32
                    + 0.587 * px[3 * i + 1] as f32
                    + 0.114 * px[3 * i + 2] as f32]
            }),
            (PixelFormat::Gray8, InputColor::Rgb) => self.resample::<3>(image, out, |i| {
                let g = px[i] as f32;
                [g, g, g]
            }),
            (PixelFormat::Rgb8, InputColor::Rgb) => self.resample::<3>(image, out, |i| {
                [px[3 * i] as f32, px[3 * i + 1] as f32, px[3 * i + 2] as f32]
            }),
        }
        Ok(())
    }

    /// Prepares a frame received over iceoryx2.
    pub fn prepare_frame(&mut self, frame: &Frame, out: &mut [f32]) -> Result<(), PrepError> {
        let image = ImageView::from_frame(frame)?;
        self.prepare(&image, out)
    }

    fn resample<const C: usize>(
        &self,
        image: &ImageView<'_>,
        out: &mut [f32],
        pixel: impl Fn(usize) -> [f32; C],
    ) {
        let (w, h) = (self.spec.width, self.spec.height);
        let plane = w * h;
        let stride = image.width;
        for (oy, ty) in self.ys.iter().enumerate() {
            let row0 = ty.i0 * stride;
            let row1 = ty.i1 * stride;
            let wy1 = ty.w1;
            let wy0 = 1.0 - wy1;
            for (ox, tx) in self.xs.iter().enumerate() {
                let wx1 = tx.w1;
                let wx0 = 1.0 - wx1;
                let p00 = pixel(row0 + tx.i0);
                let p01 = pixel(row0 + tx.i1);
                let p10 = pixel(row1 + tx.i0);
                let p11 = pixel(row1 + tx.i1);
                let at = oy * w + ox;
                for c in 0..C {
                    let top = wx0 * p00[c] + wx1 * p01[c];
                    let bottom = wx0 * p10[c] + wx1 * p11[c];
                    let v = wy0 * top + wy1 * bottom;
                    out[c * plane + at] = v * self.scale[c] + self.bias[c];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(color: InputColor, h: usize, w: usize, mean: f32, std: f32) -> InputSpec {
        let c = color.channels();
        InputSpec {
            channels: c,
            height: h,
            width: w,
            color,
            mean: vec![mean; c],
            std: vec![std; c],
        }
    }

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5)
    }

    #[test]
    fn same_size_gray_is_only_normalised() {
        let pixels = [0u8, 51, 102, 153, 204, 255];
        let image = ImageView::new(PixelFormat::Gray8, 3, 2, &pixels).unwrap();
        let mut prep = Preprocessor::new(&spec(InputColor::Gray, 2, 3, 0.5, 0.5));
        let mut out = vec![0.0; 6];
        prep.prepare(&image, &mut out).unwrap();
        // (p/255 - 0.5) / 0.5
        assert!(close(&out, &[-1.0, -0.6, -0.2, 0.2, 0.6, 1.0]), "{out:?}");
    }

    #[test]
    fn rgb_to_gray_uses_bt601_weights() {
        let pixels = [255u8, 0, 0, 0, 255, 0, 0, 0, 255, 255, 255, 255];
        let image = ImageView::new(PixelFormat::Rgb8, 4, 1, &pixels).unwrap();
        let mut prep = Preprocessor::new(&spec(InputColor::Gray, 1, 4, 0.0, 1.0));
        let mut out = vec![0.0; 4];
        prep.prepare(&image, &mut out).unwrap();
        assert!(close(&out, &[0.299, 0.587, 0.114, 1.0]), "{out:?}");
    }

    #[test]
    fn rgb_is_planar_nchw_with_per_channel_normalisation() {
        // 2x1 image: red then blue.
        let pixels = [255u8, 0, 0, 0, 0, 255];
        let image = ImageView::new(PixelFormat::Rgb8, 2, 1, &pixels).unwrap();
        let mut s = spec(InputColor::Rgb, 1, 2, 0.0, 1.0);
        s.mean = vec![0.0, 0.5, 1.0];
        s.std = vec![1.0, 0.5, 2.0];
        let mut prep = Preprocessor::new(&s);
        let mut out = vec![0.0; 6];
        prep.prepare(&image, &mut out).unwrap();
        // R plane: 1, 0; G plane: (0-0.5)/0.5 = -1, -1; B plane: (0-1)/2 = -0.5, (1-1)/2 = 0.
        assert!(close(&out, &[1.0, 0.0, -1.0, -1.0, -0.5, 0.0]), "{out:?}");
    }

    #[test]
    fn gray_frame_for_rgb_model_is_replicated() {
        let pixels = [255u8];
        let image = ImageView::new(PixelFormat::Gray8, 1, 1, &pixels).unwrap();
        let mut prep = Preprocessor::new(&spec(InputColor::Rgb, 1, 1, 0.0, 1.0));
        let mut out = vec![0.0; 3];
        prep.prepare(&image, &mut out).unwrap();
        assert!(close(&out, &[1.0, 1.0, 1.0]));
    }

    #[test]
    fn halving_averages_two_by_two_blocks() {
        // 4x2 → 2x1: each output is the mean of a 2x2 block (half-pixel bilinear at scale 2).
        let pixels = [0u8, 100, 200, 40, 20, 80, 0, 0];
        let image = ImageView::new(PixelFormat::Gray8, 4, 2, &pixels).unwrap();
        let mut prep = Preprocessor::new(&spec(InputColor::Gray, 1, 2, 0.0, 1.0 / 255.0));
        let mut out = vec![0.0; 2];
        prep.prepare(&image, &mut out).unwrap();
        assert!(close(&out, &[50.0, 60.0]), "{out:?}");
    }

    #[test]
    fn upscaling_interpolates_and_clamps_at_edges() {
        // 2x1 → 4x1: sample positions -0.25 (clamped to 0), 0.25, 0.75, 1.25 (clamped to 1).
        let pixels = [0u8, 100];
        let image = ImageView::new(PixelFormat::Gray8, 2, 1, &pixels).unwrap();
        let mut prep = Preprocessor::new(&spec(InputColor::Gray, 1, 4, 0.0, 1.0 / 255.0));
        let mut out = vec![0.0; 4];
        prep.prepare(&image, &mut out).unwrap();
        assert!(close(&out, &[0.0, 25.0, 75.0, 100.0]), "{out:?}");
    }

    #[test]
    fn size_changes_between_frames_are_followed() {
        let mut prep = Preprocessor::new(&spec(InputColor::Gray, 1, 1, 0.0, 1.0 / 255.0));
        let mut out = vec![0.0; 1];
        let a = [10u8, 30];
        prep.prepare(
            &ImageView::new(PixelFormat::Gray8, 2, 1, &a).unwrap(),
            &mut out,
        )
        .unwrap();
        assert!(close(&out, &[20.0]));
        let b = [7u8];
        prep.prepare(
            &ImageView::new(PixelFormat::Gray8, 1, 1, &b).unwrap(),
            &mut out,
        )
        .unwrap();
        assert!(close(&out, &[7.0]));
    }

    #[test]
    fn refuses_wrong_buffers() {
        let pixels = [0u8; 5];
        assert!(matches!(
            ImageView::new(PixelFormat::Gray8, 3, 2, &pixels),
            Err(PrepError::Pixels {
                expected: 6,
                found: 5,
                ..
            })
        ));
        let pixels = [0u8; 6];
        let image = ImageView::new(PixelFormat::Gray8, 3, 2, &pixels).unwrap();
        let mut prep = Preprocessor::new(&spec(InputColor::Gray, 2, 3, 0.0, 1.0));
        let mut out = vec![0.0; 5];
        assert!(matches!(
            prep.prepare(&image, &mut out),
            Err(PrepError::Buffer {
                expected: 6,
                found: 5
            })
        ));
    }

    #[test]
    fn full_size_rgb_frame_to_pilotnet_input() {
        let pixels = vec![128u8; 640 * 480 * 3];
        let image = ImageView::new(PixelFormat::Rgb8, 640, 480, &pixels).unwrap();
        let mut prep = Preprocessor::new(&spec(InputColor::Gray, 120, 160, 0.0, 1.0 / 255.0));
        let mut out = vec![0.0; 120 * 160];
        prep.prepare(&image, &mut out).unwrap();
        assert!(out.iter().all(|v| (v - 128.0).abs() < 1e-3));
    }

    #[test]
    fn a_region_is_resized_as_a_crop_of_the_frame() {
        // 4x2 frame; the window x 0.5..1, y 0..1 is columns 2-3: [200, 40 / 0, 0].
        let pixels = [0u8, 100, 200, 40, 20, 80, 0, 0];
        let image = ImageView::new(PixelFormat::Gray8, 4, 2, &pixels).unwrap();
        let region = Region {
            x1: 0.5,
            y1: 0.0,
            x2: 1.0,
            y2: 1.0,
        };
        let mut prep =
            Preprocessor::with_region(&spec(InputColor::Gray, 2, 2, 0.0, 1.0 / 255.0), region);
        let mut out = vec![0.0; 4];
        prep.prepare(&image, &mut out).unwrap();
        assert!(close(&out, &[200.0, 40.0, 0.0, 0.0]), "{out:?}");
        // Upscaled 2x (1 → 2 rows, 2 → 4 columns): edges clamp inside the window, not to the
        // frame's column 1.
        let mut prep =
            Preprocessor::with_region(&spec(InputColor::Gray, 2, 4, 0.0, 1.0 / 255.0), region);
        let mut out = vec![0.0; 8];
        let top = [0u8, 100, 200, 40];
        let image = ImageView::new(PixelFormat::Gray8, 4, 1, &top).unwrap();
        prep.prepare(&image, &mut out).unwrap();
        assert!(
            close(&out[..4], &[200.0, 160.0, 80.0, 40.0]),
            "{:?}",
            &out[..4]
        );
        assert_eq!(out[..4], out[4..]);
    }

    #[test]
    fn region_pixels_truncate_like_python_and_snap_back() {
        let r = Region {
            x1: 0.1875,
            y1: 0.2,
            x2: 0.8125,
            y2: 0.825,
        };
        assert_eq!(r.pixels(160, 120), [30, 24, 130, 99]);
        let s = r.snapped(160, 120);
        assert!(
            (s.x1 - 0.1875).abs() < 1e-6 && (s.y2 - 0.825).abs() < 1e-6,
            "{s:?}"
        );
        // A sliver still takes one pixel; the full region is the whole image.
        let sliver = Region {
            x1: 0.5,
            y1: 0.5,
            x2: 0.501,
            y2: 0.501,
        };
        assert_eq!(sliver.pixels(10, 10), [5, 5, 6, 6]);
        assert_eq!(Region::FULL.pixels(7, 3), [0, 0, 7, 3]);
        assert!(r.validated().is_ok());
        let bad = Region { x2: 0.1, ..r };
        let err = bad.validated().unwrap_err().to_string();
        assert!(
            err.contains("0.1875,0.2,0.1,0.825") && err.contains("x1 < x2"),
            "{err}"
        );
        assert!(Region { y2: 1.5, ..r }.validated().is_err());
    }
}
