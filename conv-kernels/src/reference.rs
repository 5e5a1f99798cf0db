//! The naive definitions the kernels are tested against (and that `bench` can time): a direct
//! loop over every output value and every tap, reading zero outside the input.

use crate::{Activation, Geometry};

fn activate(value: f32, activation: Activation) -> f32 {
    match activation {
        Activation::Identity => value,
        Activation::Relu => value.max(0.0),
    }
}

/// Output channel `c` reads input channel `c / multiplier` through its own `kh x kw` kernel
/// (`weights` `[in_channels * multiplier][kh][kw]`).
pub fn depthwise(
    g: &Geometry,
    in_channels: usize,
    multiplier: usize,
    weights: &[f32],
    bias: &[f32],
    activation: Activation,
    input: &[f32],
) -> Vec<f32> {
    let taps = g.kernel_h * g.kernel_w;
    let mut out = vec![0.0; in_channels * multiplier * g.out_len()];
    for c in 0..in_channels * multiplier {
        let plane = &input[(c / multiplier) * g.in_len()..][..g.in_len()];
        for y in 0..g.out_h {
            for x in 0..g.out_w {
                let mut sum = bias[c];
                for dy in 0..g.kernel_h {
                    for dx in 0..g.kernel_w {
                        let iy = (y * g.stride_h + dy) as isize - g.pad_top as isize;
                        let ix = (x * g.stride_w + dx) as isize - g.pad_left as isize;
                        if iy >= 0 && ix >= 0 && (iy as usize) < g.in_h && (ix as usize) < g.in_w {
                            sum += weights[c * taps + dy * g.kernel_w + dx]
                                * plane[iy as usize * g.in_w + ix as usize];
                        }
                    }
                }
                out[c * g.out_len() + y * g.out_w + x] = activate(sum, activation);
            }
        }
    }
    out
}

/// `out[o][p] = bias[o] + sum_i weights[o][i] * input[i][p]` (`weights` `[out][in]`).
pub fn pointwise(
    in_channels: usize,
    out_channels: usize,
    pixels: usize,
    weights: &[f32],
    bias: &[f32],
    activation: Activation,
    input: &[f32],
) -> Vec<f32> {
    let mut out = vec![0.0; out_channels * pixels];
    for o in 0..out_channels {
        for p in 0..pixels {
            let mut sum = bias[o];
            for i in 0..in_channels {
                sum += weights[o * in_channels + i] * input[i * pixels + p];
            }
            out[o * pixels + p] = activate(sum, activation);
        }
    }
    out
}
