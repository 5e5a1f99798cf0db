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

/// Output channels per register block.
const ROWS: usize = 8;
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
    /// `[ceil(out_channels / 8)][in_channels][8]`, zero-padded (AVX-512 path).
    packed: Vec<f32>,
    /// Bias padded to a multiple of 8.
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
        let mut padded_bias = bias;
        padded_bias.resize(blocks * ROWS, 0.0);
        Ok(Self {
            in_channels,
            out_channels,
            pixels,
            weights,
            packed,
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
        for backend in [Backend::Portable, Backend::Avx512] {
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
        // Pixel counts around the 16 / 32 / 48 block edges and channel counts around 8.
        for pixels in [1, 15, 16, 17, 31, 32, 33, 47, 48, 49, 95, 97] {
            for (in_c, out_c) in [(1, 1), (3, 7), (5, 8), (9, 9), (2, 17)] {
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
