//! 1x1 convolutions (stride 1, no padding, one group): `out = W · X + b` with `X` the NCHW
//! input read in place as `[in_channels][pixels]`.
//!
//! The AVX-512 kernel computes 8 output channels x up to 48 pixels (3 vectors) per block in 24
//! accumulators: per input channel it loads the block's pixels once and broadcasts 8 weights,
//! 24 fused multiply-adds per 3 loads + 8 broadcasts. The weights are packed once at
//! construction as `[out_channels / 8][in_channels][8]` (zero-padded), so the broadcasts read
//! consecutive values; the input needs no packing because its pixel rows are already
//! contiguous. Pixel blocks of 1, 2 or 3 vectors are chosen from the map size so a 4x5 map does
//! not pay for 48 lanes.

use crate::{check_len, Activation, Backend, KernelError};

/// Output channels per register block (AVX-512).
const ROWS: usize = 8;
/// Output channels per register block (AVX2: 6 rows x 2 vectors = 12 of its 16 registers).
const ROWS6: usize = 6;
/// Pixels per AVX2 block: two 8-lane vectors.
const STRIP: usize = 16;
/// Vector lanes (f32 in 512 bits).
#[cfg(target_arch = "x86_64")]
const LANES: usize = 16;

#[derive(Debug, Clone, PartialEq)]
pub struct PointwiseConv {
    in_channels: usize,
    out_channels: usize,
    pixels: usize,
    /// `[out_channels][in_channels]`, as given (portable path).
    weights: Vec<f32>,
    /// `[ceil(out_channels / 8)][in_channels][8]`, zero-padded (AVX-512 and AVX2 paths).
    packed: Vec<f32>,
    /// `[ceil(out_channels / 6)][in_channels][6]`, zero-padded (AVX2 path).
    packed6: Vec<f32>,
    /// Bias padded to a multiple of 24 (whole 8- and 6-row blocks).
    bias: Vec<f32>,
    activation: Activation,
    backend: Backend,
}

impl PointwiseConv {
    /// `weights` `[out_channels][in_channels]` (ONNX's `[O, I, 1, 1]` flattened), `pixels` the
    /// map's `H * W`.
    pub fn new(
        in_channels: usize,
        out_channels: usize,
        pixels: usize,
        weights: Vec<f32>,
        bias: Vec<f32>,
        activation: Activation,
    ) -> Result<Self, KernelError> {
        if in_channels == 0 || out_channels == 0 || pixels == 0 {
            return Err(KernelError::Geometry(format!(
                "1x1 conv {in_channels} -> {out_channels} channels on {pixels} pixels"
            )));
        }
        check_len("1x1 weights", out_channels * in_channels, weights.len())?;
        check_len("1x1 bias", out_channels, bias.len())?;
        let blocks = out_channels.div_ceil(ROWS);
        let mut packed = vec![0.0; blocks * in_channels * ROWS];
        for o in 0..out_channels {
            let (block, row) = (o / ROWS, o % ROWS);
            for i in 0..in_channels {
                packed[(block * in_channels + i) * ROWS + row] = weights[o * in_channels + i];
            }
        }
        let blocks6 = out_channels.div_ceil(ROWS6);
        let mut packed6 = vec![0.0; blocks6 * in_channels * ROWS6];
        for o in 0..out_channels {
            let (block, row) = (o / ROWS6, o % ROWS6);
            for i in 0..in_channels {
                packed6[(block * in_channels + i) * ROWS6 + row] = weights[o * in_channels + i];
            }
        }
        let mut padded_bias = bias;
        padded_bias.resize(out_channels.next_multiple_of(24), 0.0);
        Ok(Self {
            in_channels,
            out_channels,
            pixels,
            weights,
            packed,
            packed6,
            bias: padded_bias,
            activation,
            backend: Backend::detect(),
        })
    }

    /// The same layer on `backend` (or the portable one where the CPU lacks it).
    pub fn with_backend(mut self, backend: Backend) -> Self {
        self.backend = Backend::available(backend);
        self
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    pub fn in_channels(&self) -> usize {
        self.in_channels
    }

    pub fn out_channels(&self) -> usize {
        self.out_channels
    }

    pub fn pixels(&self) -> usize {
        self.pixels
    }

    /// Multiply-adds of one run (for reports).
    pub fn macs(&self) -> usize {
        self.in_channels * self.out_channels * self.pixels
    }

    /// Runs the layer: `input` `[in_channels][pixels]`, `output` `[out_channels][pixels]`.
    pub fn run(&self, input: &[f32], output: &mut [f32]) -> Result<(), KernelError> {
        check_len("1x1 input", self.in_channels * self.pixels, input.len())?;
        check_len("1x1 output", self.out_channels * self.pixels, output.len())?;
        match self.backend {
            #[cfg(target_arch = "x86_64")]
            Backend::Avx512 => {
                // SAFETY: Avx512 only when the CPU reports avx512f (`Backend::available`); the
                // lengths were checked above and every block stays inside them (see `avx512`).
                unsafe { self.run_avx512(input, output) }
            }
            #[cfg(target_arch = "x86_64")]
            Backend::Avx2 => STRIP_SCRATCH.with(|strip| {
                let mut strip = strip.borrow_mut();
                strip.resize(self.in_channels * STRIP, 0.0);
                // SAFETY: Avx2 only when the CPU reports avx2 and fma (`Backend::available`);
                // the lengths were checked above and every block stays inside them (see `avx2`).
                unsafe { self.run_avx2(input, output, &mut strip) }
            }),
            _ => self.run_portable(input, output),
        }
        Ok(())
    }

    fn run_portable(&self, input: &[f32], output: &mut [f32]) {
        let n = self.pixels;
        for (o, out) in output.chunks_exact_mut(n).enumerate() {
            out.fill(self.bias[o]);
            let weights = &self.weights[o * self.in_channels..][..self.in_channels];
            for (&w, x) in weights.iter().zip(input.chunks_exact(n)) {
                for (a, &v) in out.iter_mut().zip(x) {
                    *a += w * v;
                }
            }
            if self.activation == Activation::Relu {
                for a in out.iter_mut() {
                    *a = a.max(0.0);
                }
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn run_avx512(&self, input: &[f32], output: &mut [f32]) {
        let n = self.pixels;
        let relu = self.activation == Activation::Relu;
        // Widest block first; the tail takes as many vectors as it needs.
        let mut p = 0;
        while p < n {
            let left = n - p;
            let vectors = left.div_ceil(LANES).min(3);
            let width = left.min(vectors * LANES);
            for block in 0..self.out_channels.div_ceil(ROWS) {
                let rows = (self.out_channels - block * ROWS).min(ROWS);
                let args = avx512::Block {
                    input: input.as_ptr().add(p),
                    stride: n,
                    in_channels: self.in_channels,
                    weights: self.packed.as_ptr().add(block * self.in_channels * ROWS),
                    bias: self.bias.as_ptr().add(block * ROWS),
                    output: output.as_mut_ptr().add(block * ROWS * n + p),
                    rows,
                    width,
                    relu,
                };
                match vectors {
                    1 => avx512::block::<1>(&args),
                    2 => avx512::block::<2>(&args),
                    _ => avx512::block::<3>(&args),
                }
            }
            p += width;
        }
    }
}

thread_local! {
    /// The AVX2 path's packed pixel strip, reused across runs and layers on this thread.
    static STRIP_SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl PointwiseConv {
    /// AVX2: per strip of 16 pixels, blocks of 6 output channels x 16 pixels (12
    /// accumulators; 2 loads + 6 broadcasts per 12 fused multiply-adds). For wide layers the
    /// strip is first copied out of the input's channel rows into one contiguous
    /// `[in_channels][16]` block, which then stays in L1 for every output block (the weights
    /// stream contiguously); session 17 measured 2x on 256 -> 256 channels for it.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run_avx2(&self, input: &[f32], output: &mut [f32], strip: &mut [f32]) {
        let n = self.pixels;
        let relu = self.activation == Activation::Relu;
        // The copy pays where several output blocks read the strip; with one to three the
        // blocks read the input rows in place (masked at the map's end).
        let packed = self.out_channels > 3 * ROWS6;
        let mut p = 0;
        while p < n {
            let width = (n - p).min(STRIP);
            if packed {
                for (i, row) in strip.chunks_exact_mut(STRIP).enumerate() {
                    row[..width].copy_from_slice(&input[i * n + p..][..width]);
                }
            }
            let (source, in_stride) = if packed {
                (strip.as_ptr(), STRIP)
            } else {
                (input.as_ptr().add(p), n)
            };
            for block in 0..self.out_channels.div_ceil(ROWS6) {
                let first = block * ROWS6;
                let args = avx2::Block {
                    input: source,
                    in_stride,
                    padded: packed,
                    in_channels: self.in_channels,
                    weights: self.packed6.as_ptr().add(block * self.in_channels * ROWS6),
                    bias: self.bias.as_ptr().add(first),
                    output: output.as_mut_ptr().add(first * n + p),
                    out_stride: n,
                    rows: (self.out_channels - first).min(ROWS6),
                    width,
                    relu,
                };
                if width > avx2::LANES {
                    avx2::block::<2>(&args)
                } else {
                    avx2::block::<1>(&args)
                }
            }
            p += width;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::ROWS6;
    use std::arch::x86_64::*;

    /// Vector lanes (f32 in 256 bits).
    pub(super) const LANES: usize = 8;

    /// One block of up to 6 output channels x `width` (<= `V * 8`) pixels: `input` points at
    /// the block's first pixel of input channel 0 (channel pitch `in_stride`: the packed
    /// strip's 16, `padded`, so whole vectors may be loaded, or the map's own), `weights`
    /// `[in_channels][6]`, `output` at the block's first channel and pixel (channel pitch
    /// `out_stride`); `rows` channels and `width` pixels are stored.
    pub(super) struct Block {
        pub input: *const f32,
        pub in_stride: usize,
        pub padded: bool,
        pub in_channels: usize,
        pub weights: *const f32,
        pub bias: *const f32,
        pub output: *mut f32,
        pub out_stride: usize,
        pub rows: usize,
        pub width: usize,
        pub relu: bool,
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn lane_mask(width: usize, vector: usize) -> __m256i {
        let left = width.saturating_sub(vector * LANES).min(LANES);
        let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        _mm256_cmpgt_epi32(_mm256_set1_epi32(left as i32), lanes)
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(super) unsafe fn block<const V: usize>(b: &Block) {
        let mut acc = [[_mm256_setzero_ps(); V]; ROWS6];
        for (r, row) in acc.iter_mut().enumerate() {
            *row = [_mm256_set1_ps(*b.bias.add(r)); V];
        }
        // A packed strip holds 16 pixels per channel, so whole vectors stay inside it (values
        // past `width` are stale and never stored); in place, a part-filled block is masked.
        // Unmasked moves where possible: masked ones are slow on AMD's cores.
        let full = b.width == V * LANES;
        let masks: [__m256i; V] = std::array::from_fn(|v| lane_mask(b.width, v));
        for i in 0..b.in_channels {
            let x_row = b.input.add(i * b.in_stride);
            let x: [__m256; V] = std::array::from_fn(|v| {
                if full || b.padded {
                    _mm256_loadu_ps(x_row.add(v * LANES))
                } else {
                    _mm256_maskload_ps(x_row.add(v * LANES), masks[v])
                }
            });
            let w = b.weights.add(i * ROWS6);
            for (r, row) in acc.iter_mut().enumerate() {
                let w = _mm256_broadcast_ss(&*w.add(r));
                for v in 0..V {
                    row[v] = _mm256_fmadd_ps(x[v], w, row[v]);
                }
            }
        }
        let zero = _mm256_setzero_ps();
        for (r, row) in acc.iter().enumerate().take(b.rows) {
            let out = b.output.add(r * b.out_stride);
            for v in 0..V {
                let value = if b.relu {
                    _mm256_max_ps(row[v], zero)
                } else {
                    row[v]
                };
                if full {
                    _mm256_storeu_ps(out.add(v * LANES), value);
                } else {
                    _mm256_maskstore_ps(out.add(v * LANES), masks[v], value);
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{LANES, ROWS};
    use std::arch::x86_64::*;

    /// One 8-row x `width`-pixel block. `input` points at pixel `p` of input channel 0
    /// (channel `i` at `input + i * stride`), `output` at pixel `p` of the block's first output
    /// channel; `rows <= 8` of the 8 computed rows and `width <= V * 16` pixels are stored.
    pub(super) struct Block {
        pub input: *const f32,
        pub stride: usize,
        pub in_channels: usize,
        pub weights: *const f32,
        pub bias: *const f32,
        pub output: *mut f32,
        pub rows: usize,
        pub width: usize,
        pub relu: bool,
    }

    fn lane_mask(width: usize, vector: usize) -> __mmask16 {
        let left = width.saturating_sub(vector * LANES);
        if left >= LANES {
            0xFFFF
        } else {
            (1u16 << left) - 1
        }
    }

    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(super) unsafe fn block<const V: usize>(b: &Block) {
        let masks: [__mmask16; V] = std::array::from_fn(|v| lane_mask(b.width, v));
        let mut acc = [[_mm512_setzero_ps(); V]; ROWS];
        for (r, row) in acc.iter_mut().enumerate() {
            *row = [_mm512_set1_ps(*b.bias.add(r)); V];
        }
        for i in 0..b.in_channels {
            let x_row = b.input.add(i * b.stride);
            let x: [__m512; V] =
                std::array::from_fn(|v| _mm512_maskz_loadu_ps(masks[v], x_row.add(v * LANES)));
            let w = b.weights.add(i * ROWS);
            for (r, row) in acc.iter_mut().enumerate() {
                let w = _mm512_set1_ps(*w.add(r));
                for v in 0..V {
                    row[v] = _mm512_fmadd_ps(x[v], w, row[v]);
                }
            }
        }
        let zero = _mm512_setzero_ps();
        for (r, row) in acc.iter().enumerate().take(b.rows) {
            let out = b.output.add(r * b.stride);
            for v in 0..V {
                let value = if b.relu {
                    _mm512_max_ps(row[v], zero)
                } else {
                    row[v]
                };
                _mm512_mask_storeu_ps(out.add(v * LANES), masks[v], value);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference;
    use crate::test_util::{assert_close, values};

    fn check(in_c: usize, out_c: usize, pixels: usize, activation: Activation) {
        let seed = (in_c * 131 + out_c * 17 + pixels) as u64;
        let weights = values(seed, out_c * in_c);
        let bias = values(seed + 1, out_c);
        let input = values(seed + 2, in_c * pixels);
        let expected =
            reference::pointwise(in_c, out_c, pixels, &weights, &bias, activation, &input);
        for backend in [Backend::Portable, Backend::Avx512, Backend::Avx2] {
            let conv = PointwiseConv::new(
                in_c,
                out_c,
                pixels,
                weights.clone(),
                bias.clone(),
                activation,
            )
            .unwrap()
            .with_backend(backend);
            let mut out = vec![f32::NAN; out_c * pixels];
            conv.run(&input, &mut out).unwrap();
            assert_close(
                &out,
                &expected,
                &format!("{in_c} -> {out_c} on {pixels} px, {:?}", conv.backend()),
            );
        }
    }

    #[test]
    fn matches_the_reference_on_the_shipped_models_layers() {
        use Activation::*;
        // Modified PilotNet (60x80 24 -> 12, 30x40 12 -> 48, ...) and the detector's stages
        // and heads (down to 2x3 maps, 6/8/12/16-channel heads without ReLU).
        check(24, 12, 4800, Relu);
        check(12, 48, 1200, Relu);
        check(36, 18, 300, Relu);
        check(64, 36, 80, Relu);
        check(32, 64, 1200, Relu);
        check(256, 256, 80, Relu);
        check(256, 256, 20, Relu);
        check(256, 128, 6, Relu);
        check(64, 6, 1200, Identity);
        check(128, 16, 300, Identity);
        check(128, 12, 6, Identity);
    }

    #[test]
    fn matches_the_reference_on_every_block_tail() {
        // Pixel counts around the 8 / 16 / 32 / 48 block edges, channel counts around 6 and 8,
        // and layers wide enough for the AVX2 path's packed strip (more than 18 outputs).
        for pixels in [1, 7, 8, 9, 15, 16, 17, 31, 32, 33, 47, 48, 49, 95, 97] {
            for (in_c, out_c) in [(1, 1), (3, 7), (5, 8), (9, 9), (2, 17), (3, 19), (4, 25)] {
                check(in_c, out_c, pixels, Activation::Relu);
            }
        }
        check(7, 3, 50, Activation::Identity);
    }

    #[test]
    fn wrong_buffer_sizes_are_named_not_panics() {
        assert_eq!(
            PointwiseConv::new(4, 2, 10, vec![0.0; 8], vec![0.0; 3], Activation::Relu),
            Err(KernelError::Length {
                what: "1x1 bias",
                expected: 2,
                found: 3
            })
        );
        let conv =
            PointwiseConv::new(4, 2, 10, vec![0.0; 8], vec![0.0; 2], Activation::Relu).unwrap();
        let mut out = vec![0.0; 19];
        assert_eq!(
            conv.run(&[0.0; 40], &mut out),
            Err(KernelError::Length {
                what: "1x1 output",
                expected: 20,
                found: 19
            })
        );
        assert!(matches!(
            PointwiseConv::new(0, 2, 10, vec![], vec![0.0; 2], Activation::Relu),
            Err(KernelError::Geometry(_))
        ));
    }
}
