//! Direct f32 convolution kernels for the layers where tract 0.23 is slowest on our models.
//!
//! `docs/bench/tract-profile.md` measured tract's depthwise convolutions at 2.3–5.3x and its
//! 1x1 convolutions at 1.8–2.0x onnxruntime's time on the same layers, and its ReLU after a
//! depthwise layer as an extra pass. These kernels compute exactly those layers on batch-1 NCHW
//! `f32` tensors, with bias and ReLU fused:
//!
//! * [`DepthwiseConv`]: any convolution whose groups read one input channel each (depthwise,
//!   with a channel multiplier; a dense convolution of a one-channel image is the case
//!   `in_channels = 1`). Each input channel is split once into its stride phases (zero-padded),
//!   which turns every tap into a contiguous shifted read, so one vector loop over the flattened
//!   output serves all sizes — 4x5 maps as well as 60x80 ones.
//! * [`PointwiseConv`]: 1x1, stride 1, unpadded, one group: a register-blocked outer product
//!   over the input channels, 8 output channels x 48 pixels with AVX-512 (reading the NCHW
//!   input in place, no packing per run) and 6 x 16 with AVX2 (its 16 registers hold less; a
//!   16-pixel strip of the input is copied once into a contiguous block when more than 18 output
//!   channels read it, so the inner loop streams from L1 instead of striding over the map).
//!
//! Both pick AVX-512 at construction when the CPU has it, else AVX2 + FMA (the same blocking
//! with 8-lane vectors; most x86-64 CPUs of the last decade, among them our CI machines), and
//! otherwise run a portable loop (auto-vectorised for the baseline target, SSE2 without fused
//! multiply-adds); [`Backend`] lets tests and benchmarks force any of them. [`reference`] holds
//! the naive definitions the tests compare against.

mod depthwise;
mod pointwise;
pub mod reference;

pub use depthwise::{DepthwiseConv, Path as DepthwisePath};
pub use pointwise::PointwiseConv;

/// Why a kernel cannot be built or run with the given shapes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KernelError {
    /// A buffer (weights, bias, input, output) does not hold the number of values the layer's
    /// shape implies.
    #[error("{what}: expected {expected} values, found {found}")]
    Length {
        what: &'static str,
        expected: usize,
        found: usize,
    },
    /// The geometry itself is unusable (a zero size or stride).
    #[error("invalid convolution geometry: {0}")]
    Geometry(String),
}

/// The activation fused after the bias.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Identity,
    Relu,
}

/// Which implementation runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// `std::arch` AVX-512F intrinsics (x86_64 only; chosen by [`Backend::detect`] when the
    /// CPU reports `avx512f`).
    Avx512,
    /// `std::arch` AVX2 + FMA intrinsics (x86_64 only; chosen by [`Backend::detect`] when the
    /// CPU reports both and no `avx512f`).
    Avx2,
    /// Plain Rust loops shaped for the compiler's auto-vectoriser; runs everywhere.
    Portable,
}

impl Backend {
    /// The fastest backend this CPU runs.
    pub fn detect() -> Self {
        if Backend::runs(Backend::Avx512) {
            Backend::Avx512
        } else if Backend::runs(Backend::Avx2) {
            Backend::Avx2
        } else {
            Backend::Portable
        }
    }

    /// Whether this CPU runs `backend` (an AVX-512 CPU runs the AVX2 kernels too, so tests
    /// there cover both).
    pub fn runs(backend: Backend) -> bool {
        match backend {
            #[cfg(target_arch = "x86_64")]
            Backend::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Backend::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            Backend::Portable => true,
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// `requested` when this CPU can run it, else [`Backend::Portable`].
    pub fn available(requested: Backend) -> Self {
        if Backend::runs(requested) {
            requested
        } else {
            Backend::Portable
        }
    }
}

/// Spatial geometry of one convolution on a `[1, C, in_h, in_w]` input. Padding below and to
/// the right is implied by the output size (positions outside the input read zero), so ONNX's
/// explicit, `SAME_*` and `VALID` paddings all map onto it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geometry {
    pub in_h: usize,
    pub in_w: usize,
    pub out_h: usize,
    pub out_w: usize,
    pub kernel_h: usize,
    pub kernel_w: usize,
    pub stride_h: usize,
    pub stride_w: usize,
    pub pad_top: usize,
    pub pad_left: usize,
}

impl Geometry {
    fn check(&self) -> Result<(), KernelError> {
        let sizes = [
            ("input height", self.in_h),
            ("input width", self.in_w),
            ("output height", self.out_h),
            ("output width", self.out_w),
            ("kernel height", self.kernel_h),
            ("kernel width", self.kernel_w),
            ("stride height", self.stride_h),
            ("stride width", self.stride_w),
        ];
        for (what, value) in sizes {
            if value == 0 {
                return Err(KernelError::Geometry(format!("{what} is 0 in {self:?}")));
            }
        }
        Ok(())
    }

    pub fn in_len(&self) -> usize {
        self.in_h * self.in_w
    }

    pub fn out_len(&self) -> usize {
        self.out_h * self.out_w
    }
}

fn check_len(what: &'static str, expected: usize, found: usize) -> Result<(), KernelError> {
    if expected == found {
        Ok(())
    } else {
        Err(KernelError::Length {
            what,
            expected,
            found,
        })
    }
}

#[cfg(test)]
pub(crate) mod test_util {
    /// Deterministic values in [-1, 1) (a 64-bit LCG): no dependency, same on every run.
    pub fn values(seed: u64, n: usize) -> Vec<f32> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// Largest |a - b| relative to the reference's scale (sums of many products).
    pub fn assert_close(found: &[f32], expected: &[f32], context: &str) {
        assert_eq!(found.len(), expected.len(), "{context}: lengths");
        let scale = expected.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        for (i, (f, e)) in found.iter().zip(expected).enumerate() {
            assert!(
                (f - e).abs() <= 1e-5 * scale,
                "{context}: value {i}: found {f}, expected {e}"
            );
        }
    }
}
