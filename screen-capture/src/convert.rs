//! Pixel conversion: a 32-bit source image (BGRX, RGBX, ... at any byte offsets) cropped, scaled
//! (area average or bilinear) and converted to gray8 or rgb8 into a caller-provided buffer.
//!
//! Platform independent, so it is tested without a display.

use crate::{CaptureError, OutputSpec, PixelFormat, Rect, ScaleFilter};

/// Where the colour bytes sit in one source pixel of `bytes_per_pixel` bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixelLayout {
    pub bytes_per_pixel: usize,
    pub r: usize,
    pub g: usize,
    pub b: usize,
}

impl PixelLayout {
    /// Little-endian 32-bit XRGB, i.e. bytes B, G, R, X: X11 on x86 (depth 24/32) and Windows GDI.
    pub const BGRX: Self = Self {
        bytes_per_pixel: 4,
        r: 2,
        g: 1,
        b: 0,
    };
}

/// A borrowed source image: `height` rows of `stride` bytes, top row first.
#[derive(Debug, Clone, Copy)]
pub struct SourceImage<'a> {
    pub data: &'a [u8],
    pub width: u32,
    pub height: u32,
    pub stride: usize,
    pub layout: PixelLayout,
}

/// ITU-R BT.601 luma with 8-bit fixed-point weights (77 + 150 + 29 = 256).
#[inline]
fn luma(r: u32, g: u32, b: u32) -> u8 {
    ((77 * r + 150 * g + 29 * b + 128) >> 8) as u8
}

#[derive(Debug, Clone, PartialEq)]
struct TableKey {
    crop: Rect,
    out_w: u32,
    out_h: u32,
    filter: ScaleFilter,
}

/// Reusable converter: keeps the per-size sampling tables and scratch so a steady stream of
/// frames of one size allocates nothing.
#[derive(Debug, Default)]
pub struct Converter {
    key: Option<TableKey>,
    /// Area: source [start, end) per output column/row. Bilinear: (i0, i1, weight of i1 in 0..=256).
    xs: Vec<(u32, u32, u32)>,
    ys: Vec<(u32, u32, u32)>,
    acc: Vec<u32>,
    /// Area downscaling: the output column of every source column, and the source columns per
    /// output column.
    col_of: Vec<u32>,
    col_count: Vec<u32>,
}

/// Checks an output spec against a source size and returns the effective crop rectangle.
pub fn effective_crop(spec: &OutputSpec, src_w: u32, src_h: u32) -> Result<Rect, CaptureError> {
    if spec.width == 0 || spec.height == 0 {
        return Err(CaptureError::InvalidSpec(format!(
            "output size {}x{} is empty",
            spec.width, spec.height
        )));
    }
    let crop = spec.crop.unwrap_or(Rect {
        x: 0,
        y: 0,
        width: src_w,
        height: src_h,
    });
    if crop.width == 0
        || crop.height == 0
        || crop.x as u64 + crop.width as u64 > src_w as u64
        || crop.y as u64 + crop.height as u64 > src_h as u64
    {
        return Err(CaptureError::CropOutside {
            crop,
            width: src_w,
            height: src_h,
        });
    }
    Ok(crop)
}

impl Converter {
    pub fn new() -> Self {
        Self::default()
    }

    fn tables(&mut self, crop: Rect, spec: &OutputSpec) {
        let key = TableKey {
            crop,
            out_w: spec.width,
            out_h: spec.height,
            filter: spec.filter,
        };
        if self.key.as_ref() == Some(&key) {
            return;
        }
        self.xs = axis_table(crop.width, spec.width, spec.filter);
        self.ys = axis_table(crop.height, spec.height, spec.filter);
        self.acc = vec![0; spec.width as usize * 3];
        self.col_of = (0..crop.width)
            .map(|sx| (sx as u64 * spec.width as u64 / crop.width as u64) as u32)
            .collect();
        self.col_count = vec![0; spec.width as usize];
        for &o in &self.col_of {
            self.col_count[o as usize] += 1;
        }
        self.key = Some(key);
    }

    /// Crops, scales and converts `src` into `out` (exactly `spec.len()` bytes are written; `out`
    /// may be longer).
    pub fn convert(
        &mut self,
        src: &SourceImage<'_>,
        out: &mut [u8],
        spec: &OutputSpec,
    ) -> Result<(), CaptureError> {
        let crop = effective_crop(spec, src.width, src.height)?;
        let needed = spec.len();
        if out.len() < needed {
            return Err(CaptureError::BufferTooSmall {
                needed,
                got: out.len(),
            });
        }
        let l = src.layout;
        if l.bytes_per_pixel == 0 || l.r.max(l.g).max(l.b) >= l.bytes_per_pixel {
            return Err(CaptureError::UnsupportedFormat(format!(
                "pixel layout {l:?}"
            )));
        }
        let min_stride = src.width as usize * l.bytes_per_pixel;
        if src.stride < min_stride
            || src.data.len() < src.stride * (src.height as usize - 1) + min_stride
        {
            return Err(CaptureError::UnsupportedFormat(format!(
                "source buffer of {} bytes is too small for {}x{} with stride {}",
                src.data.len(),
                src.width,
                src.height,
                src.stride
            )));
        }
        self.tables(crop, spec);
        let out = &mut out[..needed];
        let same_size = crop.width == spec.width && crop.height == spec.height;
        let shrinks = crop.width >= spec.width && crop.height >= spec.height;
        match spec.filter {
            _ if same_size => identity(src, crop, out, spec.format),
            ScaleFilter::Area if shrinks => self.area_shrink(src, crop, out, spec),
            ScaleFilter::Area => self.area(src, crop, out, spec.format),
            ScaleFilter::Bilinear => self.bilinear(src, crop, out, spec.format),
        }
        Ok(())
    }

    /// Area average when shrinking on both axes: every source pixel is added once to the output
    /// pixel it falls in (exact box filter for integer factors).
    fn area_shrink(
        &mut self,
        src: &SourceImage<'_>,
        crop: Rect,
        out: &mut [u8],
        spec: &OutputSpec,
    ) {
        let l = src.layout;
        let bpp = l.bytes_per_pixel;
        let out_w = spec.width as usize;
        let opx = spec.format.bytes_per_pixel();
        let (crop_h, out_h) = (crop.height as u64, spec.height as u64);
        let factor = if crop.width / spec.width * spec.width == crop.width {
            (crop.width / spec.width) as usize
        } else {
            0
        };
        let mut sy = 0u32;
        for oy in 0..spec.height {
            // Source rows whose row index maps to this output row.
            let end = (((oy as u64 + 1) * crop_h).div_ceil(out_h)) as u32;
            let rows_start = sy;
            self.acc.fill(0);
            while sy < end.min(crop.height) && (sy as u64 * out_h / crop_h) as u32 == oy {
                let start = (crop.y + sy) as usize * src.stride + crop.x as usize * bpp;
                let row = &src.data[start..start + crop.width as usize * bpp];
                if factor > 0 {
                    // Integer factor: sum each block of `factor` pixels in registers.
                    for (block, a) in row
                        .chunks_exact(bpp * factor)
                        .zip(self.acc.chunks_exact_mut(3))
                    {
                        let (mut r, mut g, mut b) = (0u32, 0u32, 0u32);
                        for p in block.chunks_exact(bpp) {
                            r += p[l.r] as u32;
                            g += p[l.g] as u32;
                            b += p[l.b] as u32;
                        }
                        a[0] += r;
                        a[1] += g;
                        a[2] += b;
                    }
                } else {
                    for (p, &o) in row.chunks_exact(bpp).zip(self.col_of.iter()) {
                        let a = o as usize * 3;
                        self.acc[a] += p[l.r] as u32;
                        self.acc[a + 1] += p[l.g] as u32;
                        self.acc[a + 2] += p[l.b] as u32;
                    }
                }
                sy += 1;
            }
            let rows = (sy - rows_start).max(1);
            let line = &mut out[oy as usize * out_w * opx..(oy as usize + 1) * out_w * opx];
            for (ox, &cols) in self.col_count.iter().enumerate() {
                let n = rows * cols.max(1);
                let half = n / 2;
                let a = &self.acc[ox * 3..ox * 3 + 3];
                write_px(
                    line,
                    ox,
                    spec.format,
                    (a[0] + half) / n,
                    (a[1] + half) / n,
                    (a[2] + half) / n,
                );
            }
        }
    }

    fn area(&mut self, src: &SourceImage<'_>, crop: Rect, out: &mut [u8], format: PixelFormat) {
        let l = src.layout;
        let bpp = l.bytes_per_pixel;
        let out_w = self.xs.len();
        let opx = format.bytes_per_pixel();
        for (oy, &(y0, y1, _)) in self.ys.iter().enumerate() {
            self.acc.fill(0);
            for sy in y0..y1 {
                let start = (crop.y + sy) as usize * src.stride + crop.x as usize * bpp;
                let row = &src.data[start..start + crop.width as usize * bpp];
                for (ox, &(x0, x1, _)) in self.xs.iter().enumerate() {
                    let (mut r, mut g, mut b) = (0u32, 0u32, 0u32);
                    for p in row[x0 as usize * bpp..x1 as usize * bpp].chunks_exact(bpp) {
                        r += p[l.r] as u32;
                        g += p[l.g] as u32;
                        b += p[l.b] as u32;
                    }
                    let a = &mut self.acc[ox * 3..ox * 3 + 3];
                    a[0] += r;
                    a[1] += g;
                    a[2] += b;
                }
            }
            let rows = y1 - y0;
            let line = &mut out[oy * out_w * opx..(oy + 1) * out_w * opx];
            for (ox, &(x0, x1, _)) in self.xs.iter().enumerate() {
                let n = rows * (x1 - x0);
                let half = n / 2;
                let a = &self.acc[ox * 3..ox * 3 + 3];
                let (r, g, b) = ((a[0] + half) / n, (a[1] + half) / n, (a[2] + half) / n);
                write_px(line, ox, format, r, g, b);
            }
        }
    }

    fn bilinear(&mut self, src: &SourceImage<'_>, crop: Rect, out: &mut [u8], format: PixelFormat) {
        let l = src.layout;
        let bpp = l.bytes_per_pixel;
        let out_w = self.xs.len();
        let opx = format.bytes_per_pixel();
        let px = |x: u32, y: u32| -> [u32; 3] {
            let i = (crop.y + y) as usize * src.stride + (crop.x + x) as usize * bpp;
            let p = &src.data[i..i + bpp];
            [p[l.r] as u32, p[l.g] as u32, p[l.b] as u32]
        };
        for (oy, &(y0, y1, wy)) in self.ys.iter().enumerate() {
            let line = &mut out[oy * out_w * opx..(oy + 1) * out_w * opx];
            for (ox, &(x0, x1, wx)) in self.xs.iter().enumerate() {
                let (p00, p10, p01, p11) = (px(x0, y0), px(x1, y0), px(x0, y1), px(x1, y1));
                let mut c = [0u32; 3];
                for k in 0..3 {
                    let top = p00[k] * (256 - wx) + p10[k] * wx;
                    let bottom = p01[k] * (256 - wx) + p11[k] * wx;
                    c[k] = (top * (256 - wy) + bottom * wy + (1 << 15)) >> 16;
                }
                write_px(line, ox, format, c[0], c[1], c[2]);
            }
        }
    }
}

/// Same size: convert pixel by pixel.
fn identity(src: &SourceImage<'_>, crop: Rect, out: &mut [u8], format: PixelFormat) {
    let l = src.layout;
    let bpp = l.bytes_per_pixel;
    let w = crop.width as usize;
    let opx = format.bytes_per_pixel();
    for y in 0..crop.height as usize {
        let start = (crop.y as usize + y) * src.stride + crop.x as usize * bpp;
        let row = &src.data[start..start + w * bpp];
        let line = &mut out[y * w * opx..(y + 1) * w * opx];
        match format {
            PixelFormat::Gray8 => {
                for (o, p) in line.iter_mut().zip(row.chunks_exact(bpp)) {
                    *o = luma(p[l.r] as u32, p[l.g] as u32, p[l.b] as u32);
                }
            }
            PixelFormat::Rgb8 => {
                for (o, p) in line.chunks_exact_mut(3).zip(row.chunks_exact(bpp)) {
                    o[0] = p[l.r];
                    o[1] = p[l.g];
                    o[2] = p[l.b];
                }
            }
        }
    }
}

#[inline]
fn write_px(line: &mut [u8], ox: usize, format: PixelFormat, r: u32, g: u32, b: u32) {
    match format {
        PixelFormat::Gray8 => line[ox] = luma(r, g, b),
        PixelFormat::Rgb8 => {
            line[ox * 3] = r as u8;
            line[ox * 3 + 1] = g as u8;
            line[ox * 3 + 2] = b as u8;
        }
    }
}

/// Sampling table for one axis from `src` source pixels to `dst` output pixels.
fn axis_table(src: u32, dst: u32, filter: ScaleFilter) -> Vec<(u32, u32, u32)> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|o| match filter {
            ScaleFilter::Area => {
                let start = ((o as f64 * scale).floor() as u32).min(src - 1);
                let end = (((o + 1) as f64 * scale).ceil() as u32).clamp(start + 1, src);
                (start, end, 0)
            }
            ScaleFilter::Bilinear => {
                let f = ((o as f64 + 0.5) * scale - 0.5).clamp(0.0, (src - 1) as f64);
                let i0 = f.floor() as u32;
                let i1 = (i0 + 1).min(src - 1);
                let w = ((f - i0 as f64) * 256.0).round() as u32;
                (i0, i1, w.min(256))
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bgrx(w: u32, h: u32, f: impl Fn(u32, u32) -> [u8; 3]) -> Vec<u8> {
        let mut v = Vec::with_capacity((w * h * 4) as usize);
        for y in 0..h {
            for x in 0..w {
                let [r, g, b] = f(x, y);
                v.extend_from_slice(&[b, g, r, 0]);
            }
        }
        v
    }

    fn spec(w: u32, h: u32, format: PixelFormat, filter: ScaleFilter) -> OutputSpec {
        OutputSpec {
            width: w,
            height: h,
            format,
            crop: None,
            filter,
        }
    }

    #[test]
    fn identity_rgb_keeps_pixels_and_swaps_bgr() {
        let data = bgrx(4, 2, |x, y| [x as u8 * 10, y as u8 * 20, 7]);
        let src = SourceImage {
            data: &data,
            width: 4,
            height: 2,
            stride: 16,
            layout: PixelLayout::BGRX,
        };
        for filter in [ScaleFilter::Area, ScaleFilter::Bilinear] {
            let mut out = vec![0u8; 24];
            Converter::new()
                .convert(&src, &mut out, &spec(4, 2, PixelFormat::Rgb8, filter))
                .expect("convert");
            assert_eq!(&out[..6], &[0, 0, 7, 10, 0, 7]);
            assert_eq!(&out[21..24], &[30, 20, 7]);
        }
    }

    #[test]
    fn area_average_of_2x2_blocks() {
        // 4x2 → 2x1: left block values 0,100 / 0,100 → 50, right block 200s → 200.
        let data = bgrx(4, 2, |x, _| {
            let v = [0u8, 100, 200, 200][x as usize];
            [v, v, v]
        });
        let src = SourceImage {
            data: &data,
            width: 4,
            height: 2,
            stride: 16,
            layout: PixelLayout::BGRX,
        };
        let mut out = [0u8; 2];
        Converter::new()
            .convert(
                &src,
                &mut out,
                &spec(2, 1, PixelFormat::Gray8, ScaleFilter::Area),
            )
            .expect("convert");
        assert_eq!(out, [50, 200]);
    }

    #[test]
    fn fractional_shrink_and_area_upscale() {
        // 5 columns → 2: columns 0,1,2 → output 0 and 3,4 → output 1.
        let data = bgrx(5, 1, |x, _| {
            let v = [10u8, 20, 30, 100, 200][x as usize];
            [v, v, v]
        });
        let src = SourceImage {
            data: &data,
            width: 5,
            height: 1,
            stride: 20,
            layout: PixelLayout::BGRX,
        };
        let mut out = [0u8; 2];
        Converter::new()
            .convert(
                &src,
                &mut out,
                &spec(2, 1, PixelFormat::Gray8, ScaleFilter::Area),
            )
            .expect("convert");
        assert_eq!(out, [20, 150]);
        // Upscaling with Area repeats pixels.
        let mut up = [0u8; 10];
        Converter::new()
            .convert(
                &src,
                &mut up,
                &spec(10, 1, PixelFormat::Gray8, ScaleFilter::Area),
            )
            .expect("convert");
        assert_eq!(up, [10, 10, 20, 20, 30, 30, 100, 100, 200, 200]);
    }

    #[test]
    fn gray_uses_bt601_weights() {
        let data = bgrx(3, 1, |x, _| match x {
            0 => [255, 0, 0],
            1 => [0, 255, 0],
            _ => [0, 0, 255],
        });
        let src = SourceImage {
            data: &data,
            width: 3,
            height: 1,
            stride: 12,
            layout: PixelLayout::BGRX,
        };
        let mut out = [0u8; 3];
        Converter::new()
            .convert(
                &src,
                &mut out,
                &spec(3, 1, PixelFormat::Gray8, ScaleFilter::Area),
            )
            .expect("convert");
        assert_eq!(out, [77, 149, 29]);
    }

    #[test]
    fn crop_selects_the_rectangle_and_stride_is_honoured() {
        // Stride larger than the row (padding bytes set to 255 must never be read).
        let w = 6;
        let mut data = Vec::new();
        for y in 0..4u32 {
            for x in 0..w {
                let v = (y * 10 + x) as u8;
                data.extend_from_slice(&[v, v, v, 0]);
            }
            data.extend_from_slice(&[255; 8]);
        }
        let src = SourceImage {
            data: &data,
            width: w,
            height: 4,
            stride: (w * 4 + 8) as usize,
            layout: PixelLayout::BGRX,
        };
        let mut s = spec(2, 2, PixelFormat::Gray8, ScaleFilter::Area);
        s.crop = Some(Rect {
            x: 4,
            y: 2,
            width: 2,
            height: 2,
        });
        let mut out = [0u8; 4];
        Converter::new()
            .convert(&src, &mut out, &s)
            .expect("convert");
        assert_eq!(out, [24, 25, 34, 35]);
        s.crop = Some(Rect {
            x: 5,
            y: 2,
            width: 2,
            height: 2,
        });
        assert!(matches!(
            Converter::new().convert(&src, &mut out, &s),
            Err(CaptureError::CropOutside { .. })
        ));
    }

    #[test]
    fn bilinear_interpolates_between_columns() {
        let data = bgrx(
            2,
            1,
            |x, _| if x == 0 { [0, 0, 0] } else { [200, 200, 200] },
        );
        let src = SourceImage {
            data: &data,
            width: 2,
            height: 1,
            stride: 8,
            layout: PixelLayout::BGRX,
        };
        let mut out = [0u8; 12];
        Converter::new()
            .convert(
                &src,
                &mut out,
                &spec(4, 1, PixelFormat::Rgb8, ScaleFilter::Bilinear),
            )
            .expect("convert");
        // Output centres at source 0 (clamped), 0.25, 0.75, 1 (clamped).
        assert_eq!([out[0], out[3], out[6], out[9]], [0, 50, 150, 200]);
    }

    #[test]
    fn small_buffer_and_empty_size_are_errors() {
        let data = bgrx(2, 2, |_, _| [1, 2, 3]);
        let src = SourceImage {
            data: &data,
            width: 2,
            height: 2,
            stride: 8,
            layout: PixelLayout::BGRX,
        };
        let mut out = [0u8; 3];
        assert!(matches!(
            Converter::new().convert(
                &src,
                &mut out,
                &spec(2, 2, PixelFormat::Rgb8, ScaleFilter::Area)
            ),
            Err(CaptureError::BufferTooSmall { needed: 12, got: 3 })
        ));
        assert!(matches!(
            Converter::new().convert(
                &src,
                &mut out,
                &spec(0, 2, PixelFormat::Gray8, ScaleFilter::Area)
            ),
            Err(CaptureError::InvalidSpec(_))
        ));
    }
}
