//! Shared model code for steer-proc and brake-proc: loading an ONNX model with tract-onnx and
//! checking it against the `dualdrive.*` metadata contract (docs/interfaces.md), preparing the
//! model input from a frame without per-frame allocation, and timing helpers.
//!
//! ```no_run
//! use inference::{Expect, Model, Optimisation, Preprocessor};
//! # fn frame() -> &'static schemas::Frame { unimplemented!() }
//! let mut model = Model::load("models/pilotnet_modified.onnx", &Expect::steering(), Optimisation::Plain)?;
//! let mut prep = Preprocessor::new(&model.metadata().input);
//! model.fill_input(|input| prep.prepare_frame(frame(), input))??;
//! model.run()?;
//! let angle = model.output(0)[0];
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod frames;
pub mod kernels;
pub mod metadata;
pub mod model;
pub mod prep;
pub mod process;
pub mod rewrite;
pub mod synthetic;
#[cfg(feature = "testing")]
pub mod testing;
pub mod timing;

pub use frames::{
    run_frame_loop, serve, FrameLoopError, FrameStats, ProcessStats, Published, Service,
    SkipCounter, Wake, WindowSummary,
};
pub use metadata::{
    AnchorSpec, DetectionMetadata, InputColor, InputSpec, MetadataError, ModelMetadata, Task,
};
pub use model::{
    describe_rewrites, max_abs_diff, Expect, ExpectedOutput, LoadError, LoadErrorKind, Model,
    ModelFile, Optimisation, Rewrites, RunError,
};
pub use prep::{ImageView, PrepError, Preprocessor, Region, RegionError};
pub use timing::{duration_us, elapsed_us, percentile, Every, LatencyWindow, Summary};

/// Reads a raw little-endian f32 file (the `models/fixtures/*.f32` format).
pub fn read_f32_file(path: impl AsRef<std::path::Path>) -> std::io::Result<Vec<f32>> {
    let bytes = std::fs::read(path.as_ref())?;
    if bytes.len() % 4 != 0 {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!(
                "{}: {} bytes is not a whole number of f32 values",
                path.as_ref().display(),
                bytes.len()
            ),
        ));
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

/// Helpers shared by the graph-rewrite and kernel-substitution tests.
#[cfg(test)]
pub(crate) mod test_support {
    use tract_onnx::prelude::*;

    /// A deterministic input in [-1, 1).
    pub fn ramp_input(shape: &[usize]) -> Tensor {
        let len: usize = shape.iter().product();
        let data: Vec<f32> = (0..len)
            .map(|i| ((i * 7919) % 251) as f32 / 125.0 - 1.0)
            .collect();
        Tensor::from_shape(shape, &data).expect("input")
    }

    /// The first output of `model`'s optimised plan on `input`.
    pub fn run_typed(model: &TypedModel, input: &Tensor) -> Vec<f32> {
        let plan = model
            .clone()
            .into_optimized()
            .and_then(|m| m.into_runnable())
            .expect("plan");
        let out = plan.run(tvec![input.clone().into_tvalue()]).expect("run");
        out[0]
            .try_as_plain_ram()
            .and_then(|v| v.as_slice::<f32>().map(<[f32]>::to_vec))
            .expect("f32 output")
    }
}
