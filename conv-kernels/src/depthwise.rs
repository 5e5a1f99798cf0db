//! Convolutions whose groups read one input channel each.
//!
//! For each input channel the kernel first writes its `stride_h x stride_w` *phase planes*:
//! phase `(p, q)` holds input rows `i * stride_h + p - pad_top` and columns
//! `j * stride_w + q - pad_left` (zero outside the input), `plane_h x plane_w` values with
//! `plane_w = out_w + (kernel_w - 1) / stride_w`. Tap `(dy, dx)` of output `(y, x)` is then
//! phase `(dy % stride_h, dx % stride_w)` at `(y + dy / stride_h, x + dx / stride_w)`, i.e. the
//! flattened index `y * plane_w + x` shifted by a constant. So every output channel is one loop
//! over `(out_h - 1) * plane_w + out_w` flattened positions with `kh * kw` shifted, contiguous
//! reads each — no border cases, no strided loads, and small maps fill vectors as well as large
//! ones (the `plane_w - out_w` extra columns per row are computed and dropped). The phases are
//! built once per input channel and shared by its `multiplier` output channels.

use crate::{check_len, Activation, Backend, Geometry, KernelError};

#[derive(Debug, Clone, PartialEq)]
pub struct DepthwiseConv {
    geometry: Geometry,
    in_channels: usize,
    multiplier: usize,
    /// `[in_channels * multiplier][kernel_h * kernel_w]`.
    weights: Vec<f32>,
    bias: Vec<f32>,
    activation: Activation,
    backend: Backend,
    plane_h: usize,
    plane_w: usize,
    /// Per tap `dy * kernel_w + dx`: its offset into the phase planes (phase base + shift).
    tap_offsets: Vec<usize>,
    /// Per phase column offset `q`: the columns `[first, end)` that read inside the input.
    phase_columns: Vec<(usize, usize)>,
    /// The taps grouped by the phase column they read (same phase, same column shift), for the
    /// row-blocked AVX-512 path.
    columns: Vec<Column>,
    /// How the AVX-512 backend walks the layer.
    path: Path,
    /// Channel-blocked path: weights `[ceil(C / 16)][taps][16]` and bias `[ceil(C / 16)][16]`,
    /// zero-padded.
    block_weights: Vec<f32>,
    block_bias: Vec<f32>,
    /// Flattened path, per 16 positions: which lanes are output columns (bit i: position
    /// `16 * block + i`), and the output index of the first of them.
    flat_blocks: Vec<(u16, u32)>,
}

/// Taps that read one phase at one column shift: `taps[a]` reads `a` rows below the output
/// row (`a = dy / stride_h`), at `base + (y + a) * plane_w + x`. One row of input vectors then
/// serves up to `taps.len()` output rows.
#[derive(Debug, Clone, PartialEq)]
struct Column {
    base: usize,
    taps: Vec<usize>,
}

/// Row-blocked needs every column to have at most this many row taps (kernels up to 3x3 at
/// stride 1 and 5x5 at stride 2).
const MAX_COLUMN_TAPS: usize = 3;
/// Unstrided layers run channel-blocked up to this many outputs per channel (15x20); strided
/// ones at any size (their planar paths build four phase planes per channel).
const CHANNEL_BLOCKED_MAX_OUTPUTS: usize = 300;

/// How the AVX-512 backend walks a layer (the portable backend always runs flattened).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Path {
    /// Per channel: phase planes, then one vector loop over the flattened output (the extra
    /// columns computed and dropped). Any geometry.
    Flattened,
    /// Per channel: phase planes, then 4 output rows x 32 columns per register block, each
    /// phase row loaded once for all the output rows it feeds. Wide maps.
    RowBlocked,
    /// 16 channels in the vector lanes: the block's padded input transposed channel-last, 16
    /// channels per multiply-add, the result transposed back per channel. Small maps with
    /// many channels; multiplier 1 only.
    ChannelBlocked,
}

impl DepthwiseConv {
    /// `weights` are `[in_channels * multiplier][kernel_h][kernel_w]` (ONNX's `[O, 1, kh, kw]`
    /// flattened), `bias` one value per output channel.
    pub fn new(
        geometry: Geometry,
        in_channels: usize,
        multiplier: usize,
        weights: Vec<f32>,
        bias: Vec<f32>,
        activation: Activation,
    ) -> Result<Self, KernelError> {
        geometry.check()?;
        if in_channels == 0 || multiplier == 0 {
            return Err(KernelError::Geometry(format!(
                "{in_channels} input channels x multiplier {multiplier}"
            )));
        }
        let out_channels = in_channels * multiplier;
        let taps = geometry.kernel_h * geometry.kernel_w;
        check_len("depthwise weights", out_channels * taps, weights.len())?;
        check_len("depthwise bias", out_channels, bias.len())?;
        let g = &geometry;
        let plane_h = g.out_h + (g.kernel_h - 1) / g.stride_h;
        let plane_w = g.out_w + (g.kernel_w - 1) / g.stride_w;
        let plane_len = plane_h * plane_w;
        let tap_offsets = (0..g.kernel_h)
            .flat_map(|dy| (0..g.kernel_w).map(move |dx| (dy, dx)))
            .map(|(dy, dx)| {
                let phase = (dy % g.stride_h) * g.stride_w + dx % g.stride_w;
                phase * plane_len + (dy / g.stride_h) * plane_w + dx / g.stride_w
            })
            .collect();
        let mut conv = Self {
            geometry,
            in_channels,
            multiplier,
            weights,
            bias,
            activation,
            backend: Backend::detect(),
            plane_h,
            plane_w,
            tap_offsets,
            phase_columns: Vec::new(),
            columns: Vec::new(),
            path: Path::Flattened,
            block_weights: Vec::new(),
            block_bias: Vec::new(),
            flat_blocks: Vec::new(),
        };
        conv.phase_columns = (0..g.stride_w).map(|q| conv.columns_of_phase(q)).collect();
        for p in 0..g.stride_h {
            for dx in 0..g.kernel_w {
                let phase = p * g.stride_w + dx % g.stride_w;
                conv.columns.push(Column {
                    base: phase * plane_len + dx / g.stride_w,
                    taps: (p..g.kernel_h)
                        .step_by(g.stride_h)
                        .map(|dy| dy * g.kernel_w + dx)
                        .collect(),
                });
            }
        }
        conv.columns.retain(|c| !c.taps.is_empty());
        let span = conv.span();
        conv.flat_blocks = (0..span.div_ceil(16))
            .map(|block| {
                let mut valid = 0u16;
                let mut start = None;
                for lane in 0..16 {
                    let f = block * 16 + lane;
                    let (y, x) = (f / plane_w, f % plane_w);
                    if f < span && x < g.out_w {
                        valid |= 1 << lane;
                        start.get_or_insert(y * g.out_w + x);
                    }
                }
                (valid, start.unwrap_or(0) as u32)
            })
            .collect();
        if multiplier == 1 {
            let blocks = in_channels.div_ceil(16);
            conv.block_weights = vec![0.0; blocks * taps * 16];
            conv.block_bias = vec![0.0; blocks * 16];
            for c in 0..in_channels {
                let (block, lane) = (c / 16, c % 16);
                conv.block_bias[block * 16 + lane] = conv.bias[c];
                for t in 0..taps {
                    conv.block_weights[(block * taps + t) * 16 + lane] = conv.weights[c * taps + t];
                }
            }
        }
        conv.path = [Path::ChannelBlocked, Path::RowBlocked, Path::Flattened]
            .into_iter()
            .find(|&p| conv.suits(p))
            .unwrap_or(Path::Flattened);
        Ok(conv)
    }

    /// The same layer on `backend` (or the portable one where the CPU lacks it).
    pub fn with_backend(mut self, backend: Backend) -> Self {
        self.backend = Backend::available(backend);
        self
    }

    /// The same layer walked along `path` by the AVX-512 backend, where the layer allows it
    /// (tests and `examples/layer_times` compare the paths; `new` picks one).
    pub fn with_path(mut self, path: Path) -> Result<Self, KernelError> {
        if !self.can_take(path) {
            return Err(KernelError::Geometry(format!(
                "{path:?} does not apply to {:?} x{}",
                self.geometry, self.multiplier
            )));
        }
        self.path = path;
        Ok(self)
    }

    pub fn path(&self) -> Path {
        self.path
    }

    fn can_take(&self, path: Path) -> bool {
        match path {
            Path::Flattened => true,
            Path::RowBlocked => self.columns.iter().all(|c| c.taps.len() <= MAX_COLUMN_TAPS),
            Path::ChannelBlocked => self.multiplier == 1,
        }
    }

    /// Which path `new` picks, from `examples/layer_times` on the shipped models' layers:
    /// channel-blocked with 16 or more channels on small maps or at a stride (its transposes
    /// cost less there than the planar paths' per-row work and phase planes), else
    /// row-blocked wherever the kernel allows (3x3, 5x5 at stride 2), else flattened.
    fn suits(&self, path: Path) -> bool {
        let g = &self.geometry;
        let strided = g.stride_h * g.stride_w > 1;
        self.can_take(path)
            && match path {
                Path::ChannelBlocked => {
                    self.in_channels >= 16
                        && (strided || g.out_len() <= CHANNEL_BLOCKED_MAX_OUTPUTS)
                }
                Path::RowBlocked | Path::Flattened => true,
            }
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    pub fn geometry(&self) -> &Geometry {
        &self.geometry
    }

    pub fn in_channels(&self) -> usize {
        self.in_channels
    }

    pub fn out_channels(&self) -> usize {
        self.in_channels * self.multiplier
    }

    /// Multiply-adds of one run (for reports).
    pub fn macs(&self) -> usize {
        self.out_channels()
            * self.geometry.out_len()
            * self.geometry.kernel_h
            * self.geometry.kernel_w
    }

    fn phases_len(&self) -> usize {
        self.geometry.stride_h * self.geometry.stride_w * self.plane_h * self.plane_w
    }

    /// Flattened positions computed per output channel.
    fn span(&self) -> usize {
        (self.geometry.out_h - 1) * self.plane_w + self.geometry.out_w
    }

    /// Runs the layer: `input` `[in_channels][in_h][in_w]`, `output`
    /// `[out_channels][out_h][out_w]`. `scratch` is grown as needed and can be reused across
    /// calls and layers.
    pub fn run(
        &self,
        input: &[f32],
        output: &mut [f32],
        scratch: &mut Vec<f32>,
    ) -> Result<(), KernelError> {
        let g = &self.geometry;
        check_len(
            "depthwise input",
            self.in_channels * g.in_len(),
            input.len(),
        )?;
        check_len(
            "depthwise output",
            self.out_channels() * g.out_len(),
            output.len(),
        )?;
        let phases_len = self.phases_len();
        match self.backend {
            #[cfg(target_arch = "x86_64")]
            Backend::Avx512 if self.path == Path::ChannelBlocked => {
                let needed = avx512::channel_blocked_scratch(self);
                if scratch.len() < needed {
                    scratch.resize(needed, 0.0);
                }
                // SAFETY: as below; the scratch holds the padded tile and the result tile.
                unsafe { avx512::run_channel_blocked(self, input, output, scratch) }
            }
            #[cfg(target_arch = "x86_64")]
            Backend::Avx512 => {
                // Phase planes of up to 16 KB of channels at a time: built together, then
                // read, so no load waits on the stores that wrote it.
                let batch = (4096 / phases_len).clamp(1, self.in_channels);
                if scratch.len() < batch * phases_len {
                    scratch.resize(batch * phases_len, 0.0);
                }
                // SAFETY: Avx512 only when the CPU reports avx512f (`Backend::available`);
                // the buffer lengths were checked or sized above (see `avx512::run`).
                unsafe { avx512::run(self, input, output, scratch, batch) }
            }
            #[cfg(target_arch = "x86_64")]
            Backend::Avx2 if self.path == Path::ChannelBlocked => {
                let needed = avx2::channel_blocked_scratch(self);
                if scratch.len() < needed {
                    scratch.resize(needed, 0.0);
                }
                // SAFETY: as below; the scratch holds the padded tile and the result tile.
                unsafe { avx2::run_channel_blocked(self, input, output, scratch) }
            }
            #[cfg(target_arch = "x86_64")]
            Backend::Avx2 => {
                let needed = phases_len + self.span().next_multiple_of(8);
                if scratch.len() < needed {
                    scratch.resize(needed, 0.0);
                }
                let (phases, acc) = scratch.split_at_mut(phases_len);
                // SAFETY: Avx2 only when the CPU reports avx2 and fma (`Backend::available`);
                // the buffer lengths were checked or sized above (see `avx2::run`).
                unsafe { avx2::run(self, input, output, phases, acc) }
            }
            _ => {
                let needed = phases_len + g.out_h * self.plane_w;
                if scratch.len() < needed {
                    scratch.resize(needed, 0.0);
                }
                let (phases, acc) = scratch.split_at_mut(phases_len);
                self.run_portable(input, output, phases, &mut acc[..self.span()]);
            }
        }
        Ok(())
    }

    fn run_portable(&self, input: &[f32], output: &mut [f32], phases: &mut [f32], acc: &mut [f32]) {
        let g = &self.geometry;
        let taps = self.tap_offsets.len();
        let relu = self.activation == Activation::Relu;
        for ci in 0..self.in_channels {
            self.write_phases(&input[ci * g.in_len()..][..g.in_len()], phases);
            for m in 0..self.multiplier {
                let c = ci * self.multiplier + m;
                let weights = &self.weights[c * taps..][..taps];
                portable_accumulate(phases, &self.tap_offsets, weights, self.bias[c], relu, acc);
                let out = &mut output[c * g.out_len()..][..g.out_len()];
                for (y, row) in out.chunks_exact_mut(g.out_w).enumerate() {
                    row.copy_from_slice(&acc[y * self.plane_w..][..g.out_w]);
                }
            }
        }
    }

    /// Columns `[first, end)` of phase column offset `q` read input columns
    /// `j * stride_w + q - pad_left` inside the input.
    fn columns_of_phase(&self, q: usize) -> (usize, usize) {
        let g = &self.geometry;
        let first = g.pad_left.saturating_sub(q).div_ceil(g.stride_w);
        let end = (g.in_w + g.pad_left)
            .saturating_sub(q)
            .div_ceil(g.stride_w)
            .min(self.plane_w)
            .max(first);
        (first, end)
    }

    /// The phase planes of one input plane (zero where they fall outside it).
    fn write_phases(&self, plane: &[f32], phases: &mut [f32]) {
        let g = &self.geometry;
        let plane_len = self.plane_h * self.plane_w;
        for p in 0..g.stride_h {
            for q in 0..g.stride_w {
                let phase = &mut phases[(p * g.stride_w + q) * plane_len..][..plane_len];
                let (first, end) = self.phase_columns[q];
                for (i, row) in phase.chunks_exact_mut(self.plane_w).enumerate() {
                    let iy = (i * g.stride_h + p) as isize - g.pad_top as isize;
                    if iy < 0 || iy as usize >= g.in_h || first >= end {
                        row.fill(0.0);
                        continue;
                    }
                    let src = &plane[iy as usize * g.in_w..][..g.in_w];
                    row[..first].fill(0.0);
                    row[end..].fill(0.0);
                    let x0 = first * g.stride_w + q - g.pad_left;
                    if g.stride_w == 1 {
                        row[first..end].copy_from_slice(&src[x0..x0 + (end - first)]);
                    } else {
                        for (k, value) in row[first..end].iter_mut().enumerate() {
                            *value = src[x0 + k * g.stride_w];
                        }
                    }
                }
            }
        }
    }
}

fn portable_accumulate(
    phases: &[f32],
    offsets: &[usize],
    weights: &[f32],
    bias: f32,
    relu: bool,
    acc: &mut [f32],
) {
    acc.fill(bias);
    let n = acc.len();
    for (&offset, &w) in offsets.iter().zip(weights) {
        for (a, x) in acc.iter_mut().zip(&phases[offset..offset + n]) {
            *a += w * x;
        }
    }
    if relu {
        for a in acc.iter_mut() {
            *a = a.max(0.0);
        }
    }
}

/// AVX2 + FMA: the AVX-512 module's flattened and row-blocked walks with 8-lane vectors
/// (masked loads and stores for the tails; no compress, so the flattened walk accumulates
/// into a scratch row and copies the output columns out) and its channel-blocked walk with 8
/// channels per vector.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{DepthwiseConv, Path};
    use crate::Activation;
    use std::arch::x86_64::*;

    /// Lanes `0..left` set (all 8 from 8 on).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn mask(left: usize) -> __m256i {
        let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        _mm256_cmpgt_epi32(_mm256_set1_epi32(left.min(8) as i32), lanes)
    }

    /// One stride-2 phase row: zeros outside `[first, end)`, and inside
    /// `src[2 * (k0 + j - first) + parity]` (every other input value: two loads, two lane
    /// permutes and a half swap per 8 outputs; `src` holds `in_w` values).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn phase_row_stride2(
        row: &mut [f32],
        (first, end): (usize, usize),
        src: *const f32,
        in_w: usize,
        (k0, parity): (usize, usize),
    ) {
        let even = _mm256_setr_epi32(0, 2, 4, 6, 1, 3, 5, 7);
        row[..first].fill(0.0);
        row[end..].fill(0.0);
        let out = row.as_mut_ptr().add(first);
        let n = end - first;
        // Unmasked while 16 inputs and 8 outputs fit (masked moves are slow on AMD's cores);
        // the rest one value at a time.
        let mut t = 0;
        while t + 8 <= n && 2 * (k0 + t) + parity + 16 <= in_w {
            let x = 2 * (k0 + t) + parity;
            let a = _mm256_permutevar8x32_ps(_mm256_loadu_ps(src.add(x)), even);
            let b = _mm256_permutevar8x32_ps(_mm256_loadu_ps(src.add(x + 8)), even);
            _mm256_storeu_ps(out.add(t), _mm256_permute2f128_ps(a, b, 0x20));
            t += 8;
        }
        while t < n {
            *out.add(t) = *src.add(2 * (k0 + t) + parity);
            t += 1;
        }
    }

    /// The portable `write_phases` with the stride-2 rows vectorised (the stride-1 rows are
    /// plain copies already).
    #[target_feature(enable = "avx2,fma")]
    unsafe fn write_phases(conv: &DepthwiseConv, plane: &[f32], phases: &mut [f32]) {
        let g = &conv.geometry;
        if g.stride_w != 2 {
            conv.write_phases(plane, phases);
            return;
        }
        let (pw, plane_len) = (conv.plane_w, conv.plane_h * conv.plane_w);
        for p in 0..g.stride_h {
            for i in 0..conv.plane_h {
                let iy = (i * g.stride_h + p) as isize - g.pad_top as isize;
                for (q, &(first, end)) in conv.phase_columns.iter().enumerate() {
                    let row = &mut phases[(p * 2 + q) * plane_len + i * pw..][..pw];
                    if iy < 0 || iy as usize >= g.in_h || first >= end {
                        row.fill(0.0);
                        continue;
                    }
                    let src = plane[iy as usize * g.in_w..][..g.in_w].as_ptr();
                    // Column j reads input column x = 2j + q - pad_left = 2k + parity.
                    let parity = (q + g.pad_left) % 2;
                    let k0 = (2 * first + q - g.pad_left - parity) / 2;
                    phase_row_stride2(row, (first, end), src, g.in_w, (k0, parity));
                }
            }
        }
    }

    /// The flattened walk of one output channel into `acc` (`n` positions, bias and ReLU
    /// applied): four vectors per pass over the taps, then single masked vectors.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn accumulate(
        phases: *const f32,
        offsets: &[usize],
        weights: &[f32],
        (bias, relu): (f32, bool),
        acc: *mut f32,
        n: usize,
    ) {
        let b = _mm256_set1_ps(bias);
        let zero = _mm256_setzero_ps();
        let mut f = 0;
        while f + 32 <= n {
            let mut a = [b; 4];
            for (&offset, &w) in offsets.iter().zip(weights) {
                let w = _mm256_set1_ps(w);
                let p = phases.add(offset + f);
                for (k, sum) in a.iter_mut().enumerate() {
                    *sum = _mm256_fmadd_ps(_mm256_loadu_ps(p.add(8 * k)), w, *sum);
                }
            }
            for (k, sum) in a.into_iter().enumerate() {
                let v = if relu { _mm256_max_ps(sum, zero) } else { sum };
                _mm256_storeu_ps(acc.add(f + 8 * k), v);
            }
            f += 32;
        }
        while f < n {
            let m = mask(n - f);
            let mut a = b;
            for (&offset, &w) in offsets.iter().zip(weights) {
                let x = _mm256_maskload_ps(phases.add(offset + f), m);
                a = _mm256_fmadd_ps(x, _mm256_set1_ps(w), a);
            }
            if relu {
                a = _mm256_max_ps(a, zero);
            }
            _mm256_maskstore_ps(acc.add(f), m, a);
            f += 8;
        }
    }

    /// Output rows `y..y + R` of one channel, `X` vectors wide from column `x` (`width`
    /// valid columns), column by column: each phase row is loaded once for every output row
    /// it is a tap of.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize, const X: usize>(
        conv: &DepthwiseConv,
        phases: *const f32,
        weights: &[f32],
        (bias, relu): (f32, bool),
        out: *mut f32,
        (y, x, width): (usize, usize, usize),
    ) {
        let pw = conv.plane_w;
        let masks: [__m256i; X] = std::array::from_fn(|k| mask(width.saturating_sub(8 * k)));
        let full = width == 8 * X;
        let mut acc = [[_mm256_set1_ps(bias); X]; R];
        for column in &conv.columns {
            let at = phases.add(column.base + y * pw + x);
            match column.taps.as_slice() {
                [t0] => column_taps::<R, X, 1>(&mut acc, at, pw, [weights[*t0]], &masks, full),
                [t0, t1] => column_taps::<R, X, 2>(
                    &mut acc,
                    at,
                    pw,
                    [weights[*t0], weights[*t1]],
                    &masks,
                    full,
                ),
                [t0, t1, t2] => column_taps::<R, X, 3>(
                    &mut acc,
                    at,
                    pw,
                    [weights[*t0], weights[*t1], weights[*t2]],
                    &masks,
                    full,
                ),
                // Row-blocked is only taken when every column has at most three taps.
                _ => unreachable!("row-blocked column with more than 3 taps"),
            }
        }
        let zero = _mm256_setzero_ps();
        let out_w = conv.geometry.out_w;
        for (j, row) in acc.iter().enumerate() {
            let o = out.add((y + j) * out_w + x);
            for k in 0..X {
                let v = if relu {
                    _mm256_max_ps(row[k], zero)
                } else {
                    row[k]
                };
                if full {
                    _mm256_storeu_ps(o.add(8 * k), v);
                } else {
                    _mm256_maskstore_ps(o.add(8 * k), masks[k], v);
                }
            }
        }
    }

    /// Rows `0..R + A - 1` of one column at `at` (row pitch `pw`); row `r` is tap `a` of
    /// output row `r - a`. `full`: all `8 * X` columns are valid (unmasked loads; masked
    /// moves are slow on AMD's cores).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn column_taps<const R: usize, const X: usize, const A: usize>(
        acc: &mut [[__m256; X]; R],
        at: *const f32,
        pw: usize,
        weights: [f32; A],
        masks: &[__m256i; X],
        full: bool,
    ) {
        let w: [__m256; A] = std::array::from_fn(|a| _mm256_set1_ps(weights[a]));
        for r in 0..R + A - 1 {
            let p = at.add(r * pw);
            let v: [__m256; X] = std::array::from_fn(|k| {
                if full {
                    _mm256_loadu_ps(p.add(8 * k))
                } else {
                    _mm256_maskload_ps(p.add(8 * k), masks[k])
                }
            });
            for a in 0..A {
                if r >= a && r - a < R {
                    for k in 0..X {
                        acc[r - a][k] = _mm256_fmadd_ps(v[k], w[a], acc[r - a][k]);
                    }
                }
            }
        }
    }

    /// One output channel written straight into `out` in blocks of 4 rows x 16 columns.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn row_blocked(
        conv: &DepthwiseConv,
        phases: *const f32,
        weights: &[f32],
        bias_relu: (f32, bool),
        out: *mut f32,
    ) {
        let (out_h, out_w) = (conv.geometry.out_h, conv.geometry.out_w);
        let mut x = 0;
        while x < out_w {
            let width = (out_w - x).min(16);
            let mut y = 0;
            if width > 8 {
                while y + 4 <= out_h {
                    tile::<4, 2>(conv, phases, weights, bias_relu, out, (y, x, width));
                    y += 4;
                }
                while y < out_h {
                    tile::<1, 2>(conv, phases, weights, bias_relu, out, (y, x, width));
                    y += 1;
                }
            } else {
                while y + 4 <= out_h {
                    tile::<4, 1>(conv, phases, weights, bias_relu, out, (y, x, width));
                    y += 4;
                }
                while y < out_h {
                    tile::<1, 1>(conv, phases, weights, bias_relu, out, (y, x, width));
                    y += 1;
                }
            }
            x += width;
        }
    }

    pub(super) fn channel_blocked_scratch(conv: &DepthwiseConv) -> usize {
        let (ph, pw) = super::avx512::padded(conv);
        (ph * pw + conv.geometry.out_len()) * 8
    }

    /// Transposes 8 vectors in place: afterwards `r[j]` lane `i` is the old `r[i]` lane `j`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn transpose8(r: &mut [__m256; 8]) {
        let t: [__m256; 8] = std::array::from_fn(|k| {
            let (a, b) = (r[k / 2 * 2], r[k / 2 * 2 + 1]);
            if k % 2 == 0 {
                _mm256_unpacklo_ps(a, b)
            } else {
                _mm256_unpackhi_ps(a, b)
            }
        });
        // u[4h + k]: rows 4h..4h+3 of columns k and k + 4 (one per 128-bit half).
        let mut u = [_mm256_setzero_ps(); 8];
        for h in 0..2 {
            let (t0, t1, t2, t3) = (t[4 * h], t[4 * h + 1], t[4 * h + 2], t[4 * h + 3]);
            u[4 * h] = _mm256_shuffle_ps::<0x44>(t0, t2);
            u[4 * h + 1] = _mm256_shuffle_ps::<0xEE>(t0, t2);
            u[4 * h + 2] = _mm256_shuffle_ps::<0x44>(t1, t3);
            u[4 * h + 3] = _mm256_shuffle_ps::<0xEE>(t1, t3);
        }
        for k in 0..4 {
            r[k] = _mm256_permute2f128_ps::<0x20>(u[k], u[4 + k]);
            r[k + 4] = _mm256_permute2f128_ps::<0x31>(u[k], u[4 + k]);
        }
    }

    /// The AVX-512 module's channel-blocked walk with 8 channels per vector: per block of 8
    /// channels, the block's input rows transposed into a zero-padded channel-last tile
    /// (`[ph][pw][8]`), 8 channels per multiply-add into `[out_len][8]`, transposed back into
    /// the channels' planes. Full vectors move unmasked; row tails and the last block's
    /// missing channels are masked or skipped, so nothing outside `input`/`output` is touched.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn run_channel_blocked(
        conv: &DepthwiseConv,
        input: &[f32],
        output: &mut [f32],
        scratch: &mut [f32],
    ) {
        let g = &conv.geometry;
        let (ph, pw) = super::avx512::padded(conv);
        let taps = conv.tap_offsets.len();
        let out_len = g.out_len();
        let (tile, result) = scratch.split_at_mut(ph * pw * 8);
        let (tile, result) = (tile.as_mut_ptr(), result.as_mut_ptr());
        let relu = conv.activation == Activation::Relu;
        let zero = _mm256_setzero_ps();
        for block in 0..conv.in_channels.div_ceil(8) {
            let c0 = block * 8;
            let channels = (conv.in_channels - c0).min(8);
            let base = input.as_ptr().add(c0 * g.in_len());
            // Only the padding: the input's part is overwritten below.
            let (rows_from, rows_to) = (g.pad_top.min(ph), (g.pad_top + g.in_h).min(ph));
            let (cols_from, cols_to) = (g.pad_left.min(pw), (g.pad_left + g.in_w).min(pw));
            for py in 0..ph {
                let border_row = py < rows_from || py >= rows_to;
                for px in 0..pw {
                    if border_row || px < cols_from || px >= cols_to {
                        _mm256_storeu_ps(tile.add((py * pw + px) * 8), zero);
                    }
                }
            }
            for iy in 0..g.in_h.min(ph.saturating_sub(g.pad_top)) {
                let py = iy + g.pad_top;
                let mut x0 = 0;
                while x0 < g.in_w {
                    let left = g.in_w - x0;
                    let m = mask(left);
                    let mut r = [zero; 8];
                    for (i, v) in r.iter_mut().enumerate().take(channels) {
                        let at = base.add(i * g.in_len() + iy * g.in_w + x0);
                        *v = if left >= 8 {
                            _mm256_loadu_ps(at)
                        } else {
                            _mm256_maskload_ps(at, m)
                        };
                    }
                    transpose8(&mut r);
                    let columns = left.min(8).min(pw.saturating_sub(x0 + g.pad_left));
                    let row = tile.wrapping_add((py * pw + x0 + g.pad_left) * 8);
                    for (j, v) in r.iter().enumerate().take(columns) {
                        _mm256_storeu_ps(row.add(j * 8), *v);
                    }
                    x0 += 8;
                }
            }
            // The 16-channel packing of the weights and bias; this block is one half of one.
            let (block16, half) = (c0 / 16, c0 % 16);
            let w = conv.block_weights.as_ptr().add(block16 * taps * 16 + half);
            let b = _mm256_loadu_ps(conv.block_bias.as_ptr().add(block16 * 16 + half));
            let block_args = (tile as *const f32, pw, w, b, relu, result);
            match (g.kernel_h, g.kernel_w) {
                (3, 3) => block_compute::<3, 3>(conv, block_args),
                (5, 5) => block_compute::<5, 5>(conv, block_args),
                (kh, kw) => block_compute_any(conv, (kh, kw), block_args),
            }
            let mut p0 = 0;
            while p0 < out_len {
                let n = (out_len - p0).min(8);
                let mut r = [zero; 8];
                for (j, v) in r.iter_mut().enumerate().take(n) {
                    *v = _mm256_loadu_ps(result.add((p0 + j) * 8));
                }
                transpose8(&mut r);
                let m = mask(n);
                for (i, v) in r.iter().enumerate().take(channels) {
                    let at = output.as_mut_ptr().add((c0 + i) * out_len + p0);
                    if n == 8 {
                        _mm256_storeu_ps(at, *v);
                    } else {
                        _mm256_maskstore_ps(at, m, *v);
                    }
                }
                p0 += 8;
            }
        }
    }

    /// Tile, its row pitch, the block's weights (16-channel pitch per tap) and bias, ReLU,
    /// and the result tile.
    type BlockArgs = (*const f32, usize, *const f32, __m256, bool, *mut f32);

    /// The channel-blocked multiply-adds for a `KH x KW` kernel: the weights in registers
    /// for the whole block (up to 25 of 16 registers spill for 5x5; they stay in L1), four
    /// output pixels in flight.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn block_compute<const KH: usize, const KW: usize>(
        conv: &DepthwiseConv,
        (tile, pw, w, b, relu, result): BlockArgs,
    ) {
        let g = &conv.geometry;
        let (sh, sw) = (g.stride_h, g.stride_w);
        let wv: [[__m256; KW]; KH] = std::array::from_fn(|dy| {
            std::array::from_fn(|dx| _mm256_loadu_ps(w.add((dy * KW + dx) * 16)))
        });
        let zero = _mm256_setzero_ps();
        for y in 0..g.out_h {
            let mut x = 0;
            while x + 4 <= g.out_w {
                let mut acc = [b; 4];
                for (dy, wrow) in wv.iter().enumerate() {
                    let row = tile.add(((y * sh + dy) * pw + x * sw) * 8);
                    for (dx, wt) in wrow.iter().enumerate() {
                        for (k, a) in acc.iter_mut().enumerate() {
                            let v = _mm256_loadu_ps(row.add((k * sw + dx) * 8));
                            *a = _mm256_fmadd_ps(v, *wt, *a);
                        }
                    }
                }
                for (k, a) in acc.into_iter().enumerate() {
                    let v = if relu { _mm256_max_ps(a, zero) } else { a };
                    _mm256_storeu_ps(result.add((y * g.out_w + x + k) * 8), v);
                }
                x += 4;
            }
            while x < g.out_w {
                let mut a = b;
                for (dy, wrow) in wv.iter().enumerate() {
                    let row = tile.add(((y * sh + dy) * pw + x * sw) * 8);
                    for (dx, wt) in wrow.iter().enumerate() {
                        a = _mm256_fmadd_ps(_mm256_loadu_ps(row.add(dx * 8)), *wt, a);
                    }
                }
                let v = if relu { _mm256_max_ps(a, zero) } else { a };
                _mm256_storeu_ps(result.add((y * g.out_w + x) * 8), v);
                x += 1;
            }
        }
    }

    /// [`block_compute`] for any kernel size (weights read per tap).
    #[target_feature(enable = "avx2,fma")]
    unsafe fn block_compute_any(
        conv: &DepthwiseConv,
        (kh, kw): (usize, usize),
        (tile, pw, w, b, relu, result): BlockArgs,
    ) {
        let g = &conv.geometry;
        let zero = _mm256_setzero_ps();
        for y in 0..g.out_h {
            for x in 0..g.out_w {
                let mut acc = b;
                for dy in 0..kh {
                    let row = tile.add(((y * g.stride_h + dy) * pw + x * g.stride_w) * 8);
                    for dx in 0..kw {
                        let wv = _mm256_loadu_ps(w.add((dy * kw + dx) * 16));
                        acc = _mm256_fmadd_ps(_mm256_loadu_ps(row.add(dx * 8)), wv, acc);
                    }
                }
                if relu {
                    acc = _mm256_max_ps(acc, zero);
                }
                _mm256_storeu_ps(result.add((y * g.out_w + x) * 8), acc);
            }
        }
    }

    /// The whole layer, one input channel at a time: its phase planes, then its outputs.
    /// Reads stay inside the buffers: `input`/`output` lengths were checked by `run`,
    /// `phases` holds one channel's planes, `acc` at least `span` values, and every tap's read
    /// `offset + f` (f < span) lies in the planes (module docs).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn run(
        conv: &DepthwiseConv,
        input: &[f32],
        output: &mut [f32],
        phases: &mut [f32],
        acc: &mut [f32],
    ) {
        let g = &conv.geometry;
        let taps = conv.tap_offsets.len();
        let relu = conv.activation == Activation::Relu;
        let span = conv.span();
        let row_blocked_walk = conv.path == Path::RowBlocked;
        for ci in 0..conv.in_channels {
            write_phases(conv, &input[ci * g.in_len()..][..g.in_len()], phases);
            for m in 0..conv.multiplier {
                let c = ci * conv.multiplier + m;
                let weights = &conv.weights[c * taps..][..taps];
                let out = &mut output[c * g.out_len()..][..g.out_len()];
                if row_blocked_walk {
                    row_blocked(
                        conv,
                        phases.as_ptr(),
                        weights,
                        (conv.bias[c], relu),
                        out.as_mut_ptr(),
                    );
                    continue;
                }
                let offsets = &conv.tap_offsets;
                let bias_relu = (conv.bias[c], relu);
                accumulate(
                    phases.as_ptr(),
                    offsets,
                    weights,
                    bias_relu,
                    acc.as_mut_ptr(),
                    span,
                );
                for (y, row) in out.chunks_exact_mut(g.out_w).enumerate() {
                    row.copy_from_slice(&acc[y * conv.plane_w..][..g.out_w]);
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{DepthwiseConv, Path};
    use crate::Activation;
    use std::arch::x86_64::*;

    fn mask(left: usize) -> __mmask16 {
        if left >= 16 {
            0xFFFF
        } else {
            (1u16 << left) - 1
        }
    }

    /// `n` values from `src` to `dst` (masked tail: no call, no read past `src + n`).
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn copy(dst: *mut f32, src: *const f32, n: usize) {
        let mut i = 0;
        while i + 16 <= n {
            _mm512_storeu_ps(dst.add(i), _mm512_loadu_ps(src.add(i)));
            i += 16;
        }
        if i < n {
            let m = mask(n - i);
            _mm512_mask_storeu_ps(dst.add(i), m, _mm512_maskz_loadu_ps(m, src.add(i)));
        }
    }

    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn zero(dst: *mut f32, n: usize) {
        let z = _mm512_setzero_ps();
        let mut i = 0;
        while i + 16 <= n {
            _mm512_storeu_ps(dst.add(i), z);
            i += 16;
        }
        if i < n {
            _mm512_mask_storeu_ps(dst.add(i), mask(n - i), z);
        }
    }

    /// One phase row: zeros outside `[first, end)`, `src[first..end]` inside.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn phase_row(
        row: *mut f32,
        width: usize,
        (first, end): (usize, usize),
        src: *const f32,
    ) {
        zero(row, first);
        copy(row.add(first), src, end - first);
        zero(row.add(end), width - end);
    }

    /// One stride-2 phase row: zeros outside `[first, end)`, and inside
    /// `src[2 * (k0 + j - first) + parity]` (every other input value, taken with a two-vector
    /// permute per 16 outputs; `src` holds `in_w` values).
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn phase_row_stride2(
        row: *mut f32,
        width: usize,
        (first, end): (usize, usize),
        src: *const f32,
        in_w: usize,
        (k0, parity): (usize, usize),
    ) {
        let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
        zero(row, first);
        let n = end - first;
        let mut t = 0;
        while t < n {
            let x = 2 * (k0 + t) + parity;
            let left = in_w - x;
            let a = _mm512_maskz_loadu_ps(mask(left), src.add(x));
            let b = _mm512_maskz_loadu_ps(mask(left.saturating_sub(16)), src.wrapping_add(x + 16));
            let v = _mm512_permutex2var_ps(a, even, b);
            _mm512_mask_storeu_ps(row.add(first + t), mask(n - t), v);
            t += 16;
        }
        zero(row.add(end), width - end);
    }

    /// The portable `write_phases` with vector rows: stride 1 copies, stride 2 picks every
    /// other value with permutes, straight from the input (stores only: nothing written here
    /// is read back before the whole batch of channels is built).
    #[target_feature(enable = "avx512f")]
    unsafe fn write_phases(conv: &DepthwiseConv, plane: *const f32, phases: *mut f32) {
        let g = &conv.geometry;
        let (pw, plane_len) = (conv.plane_w, conv.plane_h * conv.plane_w);
        let columns = &conv.phase_columns;
        for p in 0..g.stride_h {
            for i in 0..conv.plane_h {
                let iy = (i * g.stride_h + p) as isize - g.pad_top as isize;
                let row_of = |q: usize| phases.add((p * g.stride_w + q) * plane_len + i * pw);
                if iy < 0 || iy as usize >= g.in_h {
                    for q in 0..g.stride_w {
                        zero(row_of(q), pw);
                    }
                    continue;
                }
                let src = plane.add(iy as usize * g.in_w);
                match g.stride_w {
                    1 => {
                        let (first, end) = columns[0];
                        // Column j reads input column j - pad_left (>= 0 from `first` on).
                        let from = src.add(first).sub(g.pad_left);
                        phase_row(row_of(0), pw, (first, end), from);
                    }
                    2 => {
                        for (q, &(first, end)) in columns.iter().enumerate() {
                            // Column j reads input column x = 2j + q - pad_left = 2k + parity.
                            let parity = (q + g.pad_left) % 2;
                            let k0 = (2 * first + q - g.pad_left - parity) / 2;
                            let r = row_of(q);
                            phase_row_stride2(r, pw, (first, end), src, g.in_w, (k0, parity));
                        }
                    }
                    s => {
                        for (q, &(first, end)) in columns.iter().enumerate() {
                            let r = row_of(q);
                            zero(r, pw);
                            for j in first..end {
                                *r.add(j) = *src.add(j * s + q - g.pad_left);
                            }
                        }
                    }
                }
            }
        }
    }

    /// Writes the valid lanes of the flattened block `v` (those in output columns) to their
    /// consecutive output positions: compress in a register, then one masked store (a
    /// compressing store to memory is slow on Zen 4).
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn emit(out: *mut f32, (valid, start): (u16, u32), v: __m512) {
        let packed = _mm512_maskz_compress_ps(valid, v);
        _mm512_mask_storeu_ps(
            out.add(start as usize),
            mask(valid.count_ones() as usize),
            packed,
        );
    }

    /// Four vectors (64 positions) per pass over the taps, then single masked vectors; the
    /// results go straight to the output channel `out` (`blocks`: per 16 positions, the lanes
    /// that are output columns and the output index of the first).
    #[target_feature(enable = "avx512f")]
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn accumulate(
        phases: *const f32,
        offsets: &[usize],
        weights: &[f32],
        bias: f32,
        relu: bool,
        out: *mut f32,
        blocks: &[(u16, u32)],
        n: usize,
    ) {
        let b = _mm512_set1_ps(bias);
        let zero = _mm512_setzero_ps();
        let mut f = 0;
        while f + 64 <= n {
            let mut a = [b; 4];
            for (&offset, &w) in offsets.iter().zip(weights) {
                let w = _mm512_set1_ps(w);
                let p = phases.add(offset + f);
                for (k, acc) in a.iter_mut().enumerate() {
                    *acc = _mm512_fmadd_ps(_mm512_loadu_ps(p.add(16 * k)), w, *acc);
                }
            }
            for (k, acc) in a.into_iter().enumerate() {
                let v = if relu { _mm512_max_ps(acc, zero) } else { acc };
                emit(out, blocks[f / 16 + k], v);
            }
            f += 64;
        }
        while f < n {
            let m = mask(n - f);
            let mut a = b;
            for (&offset, &w) in offsets.iter().zip(weights) {
                let x = _mm512_maskz_loadu_ps(m, phases.add(offset + f));
                a = _mm512_fmadd_ps(x, _mm512_set1_ps(w), a);
            }
            if relu {
                a = _mm512_max_ps(a, zero);
            }
            emit(out, blocks[f / 16], a);
            f += 16;
        }
    }

    /// Output rows `y..y + R` of one channel, `X` vectors wide from column `x` (`width`
    /// valid columns), accumulated column by column: each phase row is loaded once and feeds
    /// every output row it is a tap of.
    #[target_feature(enable = "avx512f")]
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize, const X: usize>(
        conv: &DepthwiseConv,
        phases: *const f32,
        weights: &[f32],
        bias: f32,
        relu: bool,
        out: *mut f32,
        (y, x, width): (usize, usize, usize),
    ) {
        let pw = conv.plane_w;
        let masks: [__mmask16; X] = std::array::from_fn(|k| mask(width.saturating_sub(16 * k)));
        let mut acc = [[_mm512_set1_ps(bias); X]; R];
        for column in &conv.columns {
            let at = phases.add(column.base + y * pw + x);
            match column.taps.as_slice() {
                [t0] => column_taps::<R, X, 1>(&mut acc, at, pw, [weights[*t0]], &masks),
                [t0, t1] => {
                    column_taps::<R, X, 2>(&mut acc, at, pw, [weights[*t0], weights[*t1]], &masks)
                }
                [t0, t1, t2] => column_taps::<R, X, 3>(
                    &mut acc,
                    at,
                    pw,
                    [weights[*t0], weights[*t1], weights[*t2]],
                    &masks,
                ),
                // `Path::RowBlocked` is only taken when every column has at most three taps.
                _ => unreachable!("row-blocked column with more than 3 taps"),
            }
        }
        let zero = _mm512_setzero_ps();
        let out_w = conv.geometry.out_w;
        for (j, row) in acc.iter().enumerate() {
            let o = out.add((y + j) * out_w + x);
            for k in 0..X {
                let v = if relu {
                    _mm512_max_ps(row[k], zero)
                } else {
                    row[k]
                };
                _mm512_mask_storeu_ps(o.add(16 * k), masks[k], v);
            }
        }
    }

    /// Rows `0..R + A - 1` of one column at `at` (row pitch `pw`); row `r` is tap `a` of
    /// output row `r - a`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn column_taps<const R: usize, const X: usize, const A: usize>(
        acc: &mut [[__m512; X]; R],
        at: *const f32,
        pw: usize,
        weights: [f32; A],
        masks: &[__mmask16; X],
    ) {
        let w: [__m512; A] = std::array::from_fn(|a| _mm512_set1_ps(weights[a]));
        for r in 0..R + A - 1 {
            let p = at.add(r * pw);
            let v: [__m512; X] =
                std::array::from_fn(|k| _mm512_maskz_loadu_ps(masks[k], p.add(16 * k)));
            for a in 0..A {
                if r >= a && r - a < R {
                    for k in 0..X {
                        acc[r - a][k] = _mm512_fmadd_ps(v[k], w[a], acc[r - a][k]);
                    }
                }
            }
        }
    }

    /// One output channel written straight into `out` in blocks of 4 rows x 32 columns.
    #[target_feature(enable = "avx512f")]
    unsafe fn row_blocked(
        conv: &DepthwiseConv,
        phases: *const f32,
        weights: &[f32],
        bias: f32,
        relu: bool,
        out: *mut f32,
    ) {
        let (out_h, out_w) = (conv.geometry.out_h, conv.geometry.out_w);
        let mut x = 0;
        while x < out_w {
            let width = (out_w - x).min(32);
            let mut y = 0;
            if width > 16 {
                while y + 4 <= out_h {
                    tile::<4, 2>(conv, phases, weights, bias, relu, out, (y, x, width));
                    y += 4;
                }
                while y < out_h {
                    tile::<1, 2>(conv, phases, weights, bias, relu, out, (y, x, width));
                    y += 1;
                }
            } else {
                while y + 4 <= out_h {
                    tile::<4, 1>(conv, phases, weights, bias, relu, out, (y, x, width));
                    y += 4;
                }
                while y < out_h {
                    tile::<1, 1>(conv, phases, weights, bias, relu, out, (y, x, width));
                    y += 1;
                }
            }
            x += width;
        }
    }

    /// The whole layer: phase planes for a batch of channels (up to 16 KB), then their
    /// outputs. Reads stay inside the buffers: `input`/`output` lengths were checked by `run`,
    /// `phases` holds `batch` channels' phase planes, and every tap's read `offset + f`
    /// (f < span) lies in its channel's planes (module docs).
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn run(
        conv: &DepthwiseConv,
        input: &[f32],
        output: &mut [f32],
        phases: &mut [f32],
        batch: usize,
    ) {
        let g = &conv.geometry;
        let taps = conv.tap_offsets.len();
        let relu = conv.activation == Activation::Relu;
        let phases_len = conv.phases_len();
        let span = conv.span();
        let mut c0 = 0;
        while c0 < conv.in_channels {
            let count = batch.min(conv.in_channels - c0);
            for b in 0..count {
                let plane = input.as_ptr().add((c0 + b) * g.in_len());
                write_phases(conv, plane, phases.as_mut_ptr().add(b * phases_len));
            }
            for b in 0..count {
                let planes = phases.as_ptr().add(b * phases_len);
                for m in 0..conv.multiplier {
                    let c = (c0 + b) * conv.multiplier + m;
                    let weights = &conv.weights[c * taps..][..taps];
                    let out = output.as_mut_ptr().add(c * g.out_len());
                    if conv.path == Path::RowBlocked {
                        row_blocked(conv, planes, weights, conv.bias[c], relu, out);
                    } else {
                        let offsets = &conv.tap_offsets;
                        let blocks = &conv.flat_blocks;
                        accumulate(
                            planes,
                            offsets,
                            weights,
                            conv.bias[c],
                            relu,
                            out,
                            blocks,
                            span,
                        );
                    }
                }
            }
            c0 += count;
        }
    }

    /// The padded input region a channel-blocked layer reads: rows and columns.
    pub(super) fn padded(conv: &DepthwiseConv) -> (usize, usize) {
        let g = &conv.geometry;
        (
            (g.out_h - 1) * g.stride_h + g.kernel_h,
            (g.out_w - 1) * g.stride_w + g.kernel_w,
        )
    }

    pub(super) fn channel_blocked_scratch(conv: &DepthwiseConv) -> usize {
        let (ph, pw) = padded(conv);
        (ph * pw + conv.geometry.out_len()) * 16
    }

    /// Transposes 16 vectors in place: afterwards `r[j]` lane `i` is the old `r[i]` lane `j`
    /// (32-bit, 64-bit and 128-bit interleaves; 64 shuffles).
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn transpose16(r: &mut [__m512; 16]) {
        let mut t = [_mm512_setzero_ps(); 16];
        for i in 0..8 {
            t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
            t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
        }
        let mut u = [_mm512_setzero_ps(); 16];
        for i in 0..4 {
            let (a, b) = (_mm512_castps_pd(t[4 * i]), _mm512_castps_pd(t[4 * i + 2]));
            let (c, d) = (
                _mm512_castps_pd(t[4 * i + 1]),
                _mm512_castps_pd(t[4 * i + 3]),
            );
            u[4 * i] = _mm512_castpd_ps(_mm512_unpacklo_pd(a, b));
            u[4 * i + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(a, b));
            u[4 * i + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(c, d));
            u[4 * i + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(c, d));
        }
        // u[4i + k], 128-bit lane L: rows 4i..4i+3 of column k + 4L.
        for k in 0..4 {
            let v = _mm512_shuffle_f32x4::<0x88>(u[k], u[4 + k]);
            let w = _mm512_shuffle_f32x4::<0xdd>(u[k], u[4 + k]);
            let v2 = _mm512_shuffle_f32x4::<0x88>(u[8 + k], u[12 + k]);
            let w2 = _mm512_shuffle_f32x4::<0xdd>(u[8 + k], u[12 + k]);
            r[k] = _mm512_shuffle_f32x4::<0x88>(v, v2);
            r[k + 8] = _mm512_shuffle_f32x4::<0xdd>(v, v2);
            r[k + 4] = _mm512_shuffle_f32x4::<0x88>(w, w2);
            r[k + 12] = _mm512_shuffle_f32x4::<0xdd>(w, w2);
        }
    }

    /// `Path::ChannelBlocked`: per block of 16 channels, transpose the block's input rows
    /// into a zero-padded channel-last tile (`[ph][pw][16]`), multiply-add 16 channels per
    /// instruction into `[out_len][16]`, and transpose that back into the channels' NCHW
    /// planes. Loads stay in `input` (masked to the row's columns, lanes past the last channel
    /// not loaded) and stores in `output` (masked to the plane's length).
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn run_channel_blocked(
        conv: &DepthwiseConv,
        input: &[f32],
        output: &mut [f32],
        scratch: &mut [f32],
    ) {
        let g = &conv.geometry;
        let (ph, pw) = padded(conv);
        let taps = conv.tap_offsets.len();
        let out_len = g.out_len();
        let (tile, result) = scratch.split_at_mut(ph * pw * 16);
        let (tile, result) = (tile.as_mut_ptr(), result.as_mut_ptr());
        let relu = conv.activation == Activation::Relu;
        let zero = _mm512_setzero_ps();
        for block in 0..conv.in_channels.div_ceil(16) {
            let c0 = block * 16;
            let channels = (conv.in_channels - c0).min(16);
            let base = input.as_ptr().add(c0 * g.in_len());
            // Zero the tile's padding, then fill the input's part row by row, 16 columns at a time. All
            // 16 lanes are always loaded and stored, masked (a zero mask neither reads nor
            // writes), so the transpose stays in registers.
            // Only the padding: the input's part is overwritten below.
            let (rows_from, rows_to) = (g.pad_top.min(ph), (g.pad_top + g.in_h).min(ph));
            let (cols_from, cols_to) = (g.pad_left.min(pw), (g.pad_left + g.in_w).min(pw));
            for py in 0..ph {
                let border_row = py < rows_from || py >= rows_to;
                for px in 0..pw {
                    if border_row || px < cols_from || px >= cols_to {
                        _mm512_storeu_ps(tile.add((py * pw + px) * 16), zero);
                    }
                }
            }
            for iy in 0..g.in_h.min(ph.saturating_sub(g.pad_top)) {
                let py = iy + g.pad_top;
                let mut x0 = 0;
                while x0 < g.in_w {
                    let m = mask(g.in_w - x0);
                    let mut r = [zero; 16];
                    for (i, v) in r.iter_mut().enumerate() {
                        // Lanes past the last channel load nothing: their address may lie past the input.
                        let at = base.wrapping_add(i * g.in_len() + iy * g.in_w + x0);
                        *v = _mm512_maskz_loadu_ps(if i < channels { m } else { 0 }, at);
                    }
                    transpose16(&mut r);
                    let columns = (g.in_w - x0)
                        .min(16)
                        .min(pw.saturating_sub(x0 + g.pad_left));
                    let row = tile.wrapping_add((py * pw + x0 + g.pad_left) * 16);
                    for (j, v) in r.iter().enumerate() {
                        let keep: __mmask16 = if j < columns { 0xFFFF } else { 0 };
                        _mm512_mask_storeu_ps(row.wrapping_add(j * 16), keep, *v);
                    }
                    x0 += 16;
                }
            }
            let w = conv.block_weights.as_ptr().add(block * taps * 16);
            let b = _mm512_loadu_ps(conv.block_bias.as_ptr().add(block * 16));
            let block_args = (tile as *const f32, pw, w, b, relu, result);
            match (g.kernel_h, g.kernel_w) {
                (3, 3) => block_compute::<3, 3>(conv, block_args),
                (5, 5) => block_compute::<5, 5>(conv, block_args),
                (1, 1) => block_compute::<1, 1>(conv, block_args),
                _ => block_compute_any(conv, block_args),
            }
            let mut p0 = 0;
            while p0 < out_len {
                let n = (out_len - p0).min(16);
                let mut r = [zero; 16];
                for (j, v) in r.iter_mut().enumerate() {
                    *v = _mm512_maskz_loadu_ps(
                        if j < n { 0xFFFF } else { 0 },
                        result.wrapping_add((p0 + j) * 16),
                    );
                }
                transpose16(&mut r);
                for (i, v) in r.iter().enumerate() {
                    let keep = if i < channels { mask(n) } else { 0 };
                    let at = output
                        .as_mut_ptr()
                        .add((c0 + i).min(conv.in_channels - 1) * out_len + p0);
                    _mm512_mask_storeu_ps(at, keep, *v);
                }
                p0 += 16;
            }
        }
    }

    /// Tile, its row pitch, the block's weights and bias, ReLU, and the result tile.
    type BlockArgs = (*const f32, usize, *const f32, __m512, bool, *mut f32);

    /// The channel-blocked multiply-adds for a `KH x KW` kernel: the weights held in registers
    /// for the whole block, four output pixels in flight (four independent FMA chains).
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn block_compute<const KH: usize, const KW: usize>(
        conv: &DepthwiseConv,
        (tile, pw, w, b, relu, result): BlockArgs,
    ) {
        let g = &conv.geometry;
        let (sh, sw) = (g.stride_h, g.stride_w);
        let wv: [[__m512; KW]; KH] = std::array::from_fn(|dy| {
            std::array::from_fn(|dx| _mm512_loadu_ps(w.add((dy * KW + dx) * 16)))
        });
        let zero = _mm512_setzero_ps();
        for y in 0..g.out_h {
            let mut x = 0;
            while x + 4 <= g.out_w {
                let mut acc = [b; 4];
                for (dy, wrow) in wv.iter().enumerate() {
                    let row = tile.add(((y * sh + dy) * pw + x * sw) * 16);
                    for (dx, wt) in wrow.iter().enumerate() {
                        for (k, a) in acc.iter_mut().enumerate() {
                            let v = _mm512_loadu_ps(row.add((k * sw + dx) * 16));
                            *a = _mm512_fmadd_ps(v, *wt, *a);
                        }
                    }
                }
                for (k, a) in acc.into_iter().enumerate() {
                    let v = if relu { _mm512_max_ps(a, zero) } else { a };
                    _mm512_storeu_ps(result.add((y * g.out_w + x + k) * 16), v);
                }
                x += 4;
            }
            while x < g.out_w {
                let mut a = b;
                for (dy, wrow) in wv.iter().enumerate() {
                    let row = tile.add(((y * sh + dy) * pw + x * sw) * 16);
                    for (dx, wt) in wrow.iter().enumerate() {
                        a = _mm512_fmadd_ps(_mm512_loadu_ps(row.add(dx * 16)), *wt, a);
                    }
                }
                let v = if relu { _mm512_max_ps(a, zero) } else { a };
                _mm512_storeu_ps(result.add((y * g.out_w + x) * 16), v);
                x += 1;
            }
        }
    }

    /// [`block_compute`] for any kernel size (weights read per tap).
    #[target_feature(enable = "avx512f")]
    unsafe fn block_compute_any(conv: &DepthwiseConv, (tile, pw, w, b, relu, result): BlockArgs) {
        let g = &conv.geometry;
        let zero = _mm512_setzero_ps();
        for y in 0..g.out_h {
            for x in 0..g.out_w {
                let mut acc = b;
                for dy in 0..g.kernel_h {
                    let row = tile.add(((y * g.stride_h + dy) * pw + x * g.stride_w) * 16);
                    for dx in 0..g.kernel_w {
                        let wv = _mm512_loadu_ps(w.add((dy * g.kernel_w + dx) * 16));
                        acc = _mm512_fmadd_ps(_mm512_loadu_ps(row.add(dx * 16)), wv, acc);
                    }
                }
                if relu {
                    acc = _mm512_max_ps(acc, zero);
                }
                _mm512_storeu_ps(result.add((y * g.out_w + x) * 16), acc);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference;
    use crate::test_util::{assert_close, values};

    #[allow(clippy::too_many_arguments)]
    fn check(
        in_c: usize,
        mult: usize,
        (in_h, in_w): (usize, usize),
        (kh, kw): (usize, usize),
        (sh, sw): (usize, usize),
        (pt, pl): (usize, usize),
        (out_h, out_w): (usize, usize),
        activation: Activation,
    ) {
        let g = Geometry {
            in_h,
            in_w,
            out_h,
            out_w,
            kernel_h: kh,
            kernel_w: kw,
            stride_h: sh,
            stride_w: sw,
            pad_top: pt,
            pad_left: pl,
        };
        let out_c = in_c * mult;
        let seed = (in_c * 31 + mult * 7 + in_h * 5 + kh * 3 + sh) as u64;
        let weights = values(seed, out_c * kh * kw);
        let bias = values(seed + 1, out_c);
        let input = values(seed + 2, in_c * in_h * in_w);
        let expected = reference::depthwise(&g, in_c, mult, &weights, &bias, activation, &input);
        // The portable backend, and every AVX-512 and AVX2 path the layer allows (where the
        // CPU has them; elsewhere `with_backend` falls back to portable and the rows repeat).
        let paths = [Path::Flattened, Path::RowBlocked, Path::ChannelBlocked];
        let variants = std::iter::once((Backend::Portable, None))
            .chain(paths.map(|p| (Backend::Avx512, Some(p))))
            .chain(paths.map(|p| (Backend::Avx2, Some(p))));
        let mut ran = Vec::new();
        for (backend, path) in variants {
            let conv = DepthwiseConv::new(g, in_c, mult, weights.clone(), bias.clone(), activation)
                .unwrap()
                .with_backend(backend);
            let conv = match path {
                Some(path) => match conv.with_path(path) {
                    Ok(conv) => conv,
                    Err(_) => continue,
                },
                None => conv,
            };
            // A dirty, reused scratch must not leak into the result.
            let mut scratch = vec![f32::NAN; 7];
            let mut out = vec![f32::NAN; out_c * out_h * out_w];
            conv.run(&input, &mut out, &mut scratch).unwrap();
            conv.run(&input, &mut out, &mut scratch).unwrap();
            let what = format!("{g:?} x{mult} {:?} {:?}", conv.backend(), conv.path());
            assert_close(&out, &expected, &what);
            ran.push(path);
        }
        // Flattened applies to every layer; row-blocked to kernels of <= 3 rows per phase;
        // channel-blocked to multiplier 1.
        assert!(ran.contains(&Some(Path::Flattened)));
        assert_eq!(ran.contains(&Some(Path::ChannelBlocked)), mult == 1);
    }

    #[test]
    fn matches_the_reference_on_the_shipped_models_layers() {
        use Activation::*;
        // Modified PilotNet: 5x5/2 on the gray frame, 1 -> 24 expansion, 5x5/2 depthwise,
        // 3x3/1 on 8x10.
        check(1, 1, (120, 160), (5, 5), (2, 2), (2, 2), (60, 80), Identity);
        check(1, 24, (60, 80), (1, 1), (1, 1), (0, 0), (60, 80), Relu);
        check(12, 1, (60, 80), (5, 5), (2, 2), (2, 2), (30, 40), Identity);
        check(64, 1, (8, 10), (3, 3), (1, 1), (1, 1), (8, 10), Identity);
        // Detector: stem 1 -> 16 3x3/2, depthwise 3x3 /1 and /2 down to 2x3.
        check(1, 16, (120, 160), (3, 3), (2, 2), (1, 1), (60, 80), Relu);
        check(16, 1, (60, 80), (3, 3), (2, 2), (1, 1), (30, 40), Relu);
        check(64, 1, (30, 40), (3, 3), (1, 1), (1, 1), (30, 40), Relu);
        check(256, 1, (8, 10), (3, 3), (2, 2), (1, 1), (4, 5), Relu);
        check(256, 1, (4, 5), (3, 3), (2, 2), (1, 1), (2, 3), Relu);
        check(128, 1, (2, 3), (3, 3), (1, 1), (1, 1), (2, 3), Relu);
        // PilotNet's first layer: dense 5x5/2 from the one gray channel to 24, unpadded.
        check(1, 24, (120, 160), (5, 5), (2, 2), (0, 0), (58, 78), Relu);
    }

    #[test]
    fn matches_the_reference_on_odd_geometries() {
        use Activation::*;
        // 1x1 maps, asymmetric kernels and strides, padding beyond the kernel's reach, outputs
        // that leave input rows unread, stride 3, multiplier 3.
        check(3, 1, (1, 1), (3, 3), (1, 1), (1, 1), (1, 1), Relu);
        check(2, 3, (7, 9), (3, 5), (2, 1), (1, 2), (4, 9), Identity);
        check(5, 1, (13, 11), (4, 2), (3, 2), (0, 0), (4, 5), Relu);
        check(2, 2, (6, 6), (3, 3), (1, 1), (3, 3), (10, 10), Identity);
        check(1, 1, (17, 33), (7, 7), (2, 3), (3, 3), (9, 11), Relu);
        check(4, 1, (9, 9), (2, 2), (2, 2), (0, 0), (3, 3), Identity);
    }

    #[test]
    fn wrong_buffer_sizes_are_named_not_panics() {
        let g = Geometry {
            in_h: 4,
            in_w: 4,
            out_h: 4,
            out_w: 4,
            kernel_h: 3,
            kernel_w: 3,
            stride_h: 1,
            stride_w: 1,
            pad_top: 1,
            pad_left: 1,
        };
        let err = DepthwiseConv::new(g, 2, 1, vec![0.0; 17], vec![0.0; 2], Activation::Relu);
        assert_eq!(
            err,
            Err(KernelError::Length {
                what: "depthwise weights",
                expected: 18,
                found: 17
            })
        );
        let conv =
            DepthwiseConv::new(g, 2, 1, vec![0.0; 18], vec![0.0; 2], Activation::Relu).unwrap();
        let mut out = vec![0.0; 32];
        let err = conv.run(&[0.0; 31], &mut out, &mut Vec::new());
        assert_eq!(
            err,
            Err(KernelError::Length {
                what: "depthwise input",
                expected: 32,
                found: 31
            })
        );
        let zero_stride = Geometry { stride_w: 0, ..g };
        assert!(matches!(
            DepthwiseConv::new(zero_stride, 2, 1, vec![0.0; 18], vec![0.0; 2], Activation::Relu),
            Err(KernelError::Geometry(text)) if text.contains("stride width")
        ));
    }
}
