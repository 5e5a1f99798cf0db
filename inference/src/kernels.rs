//! Our convolution kernels (`conv-kernels`) as tract ops, substituted into the typed graph at
//! load time for the layers where tract 0.23's own kernels are slowest on our models
//! (`docs/bench/tract-profile.md`): convolutions whose groups read one input channel each
//! (depthwise; a one-channel image's dense convolution) and 1x1 convolutions, each with the
//! bias and a following ReLU fused. Everything else — PilotNet's dense 5x5/3x3 convolutions,
//! the dense layers, the detector's output reshapes — stays tract's.
//!
//! The model file is untouched; [`substitute`] returns a new typed model, and
//! [`crate::ModelFile::into_model`] runs it against the unsubstituted plan on a probe input and
//! keeps it only when they agree. Where the CPU has AVX-512 ([`always_substituted`]) the
//! kernels replace tract's in every plan: measured there they are the fastest for all three
//! shipped models. With AVX2 + FMA only ([`available`]) the start-up race
//! ([`crate::Optimisation::Auto`], the default there) puts them up against tract's own plans,
//! all of them and the depthwise ones alone ([`Selection`]), because there tract's 1x1
//! convolutions are as fast as ours on the detector's wide layers. The portable fallback
//! (neither) is slower than tract and is not used.

use std::cell::RefCell;
use std::sync::Arc;

use conv_kernels::{Activation, Backend, DepthwiseConv, Geometry, PointwiseConv};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::cast::Cast;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat};
use tract_onnx::tract_core::ops::math::Max;
use tract_onnx::tract_core::ops::nn::DataFormat;

use crate::rewrite::Rewritten;

pub const DEPTHWISE: &str = "depthwise kernel";
pub const DEPTHWISE_RELU: &str = "depthwise kernel + ReLU";
pub const POINTWISE: &str = "1x1 kernel";
pub const POINTWISE_RELU: &str = "1x1 kernel + ReLU";

/// Whether this CPU runs the kernels vectorised (AVX-512F, or AVX2 + FMA).
pub fn available() -> bool {
    Backend::detect() != Backend::Portable
}

/// Whether the kernels replace tract's in every plan without a race (AVX-512F: measured the
/// fastest there for all three shipped models).
pub fn always_substituted() -> bool {
    Backend::detect() == Backend::Avx512
}

/// The kernels' instruction set on this CPU, for logs and reports.
pub fn backend() -> Backend {
    Backend::detect()
}

thread_local! {
    /// Phase planes of the depthwise kernel, shared by all layers run on this thread.
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

#[derive(Debug, Clone, PartialEq)]
enum Kernel {
    Depthwise(Arc<DepthwiseConv>),
    Pointwise(Arc<PointwiseConv>),
}

/// One substituted convolution: `[1, C, H, W]` f32 in, `[1, O, OH, OW]` out.
#[derive(Debug, Clone, PartialEq)]
pub struct KernelConv {
    kernel: Kernel,
    input_shape: [usize; 4],
    output_shape: [usize; 4],
}

// tract's ops compare with `DynEq`; the weights are finite (checked by the plan's probe run).
impl Eq for KernelConv {}

impl Op for KernelConv {
    fn name(&self) -> StaticName {
        match self.kernel {
            Kernel::Depthwise(_) => "DualdriveDepthwiseConv".into(),
            Kernel::Pointwise(_) => "DualdrivePointwiseConv".into(),
        }
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{:?} -> {:?}",
            self.input_shape, self.output_shape
        )])
    }

    fn validation(&self) -> Validation {
        Validation::Rounding
    }

    op_as_typed_op!();
}

impl EvalOp for KernelConv {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        ensure!(
            input.shape() == self.input_shape,
            "{}: input shape {:?}, expected {:?}",
            self.name(),
            input.shape(),
            self.input_shape
        );
        let mut output = Tensor::zero::<f32>(&self.output_shape)?;
        let x = input.try_as_plain_ram()?;
        let x = x.as_slice::<f32>()?;
        let mut y = output.try_as_plain_ram_mut()?;
        let y = y.as_slice_mut::<f32>()?;
        match &self.kernel {
            Kernel::Depthwise(conv) => {
                SCRATCH.with(|scratch| conv.run(x, y, &mut scratch.borrow_mut()))?
            }
            Kernel::Pointwise(conv) => conv.run(x, y)?,
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl TypedOp for KernelConv {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1 && inputs[0].datum_type == f32::datum_type());
        Ok(tvec!(f32::fact(self.output_shape)))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let macs = match &self.kernel {
            Kernel::Depthwise(conv) => conv.macs(),
            Kernel::Pointwise(conv) => conv.macs(),
        };
        Ok(tvec!((Cost::FMA(f32::datum_type()), macs.to_dim())))
    }
}

/// A constant f32 input, also when it reaches the node through an f32 -> f32 `Cast` (the typed
/// graph casts ONNX's conv biases; declutter would fold that, but would also turn the 1x1
/// convolutions into matrix products this pass no longer sees).
fn konst_f32(model: &TypedModel, outlet: OutletId) -> Option<(Vec<usize>, Vec<f32>)> {
    let mut fact = model.outlet_fact(outlet).ok()?;
    if fact.konst.is_none() {
        let producer = model.node(outlet.node);
        let cast = producer.op_as::<Cast>()?;
        if cast.to != f32::datum_type() || producer.inputs.len() != 1 {
            return None;
        }
        fact = model.outlet_fact(producer.inputs[0]).ok()?;
    }
    let tensor = fact.konst.as_ref()?;
    let values = tensor.as_plain_ram()?.as_slice::<f32>().ok()?.to_vec();
    Some((tensor.shape().to_vec(), values))
}

/// The node's single successor when it is a ReLU (`max(x, 0)` with a constant zero), so the
/// kernel can take it over.
fn fused_relu(model: &TypedModel, node: &TypedNode) -> Option<usize> {
    let outlet = OutletId::new(node.id, 0);
    if model.outputs.contains(&outlet) {
        return None;
    }
    let [next] = model.outlet_successors(outlet) else {
        return None;
    };
    let relu = model.node(next.node);
    let op = relu.op_as::<TypedBinOp>()?;
    if !op.0.is::<Max>() || relu.inputs.len() != 2 {
        return None;
    }
    let other = relu.inputs[1 - next.slot];
    let (_, zeros) = konst_f32(model, other)?;
    let out_fact = model.outlet_fact(OutletId::new(relu.id, 0)).ok()?;
    let in_fact = model.outlet_fact(outlet).ok()?;
    (zeros.iter().all(|&v| v == 0.0) && out_fact.shape == in_fact.shape).then_some(relu.id)
}

/// Which convolutions [`substitute`] replaces.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Selection {
    /// Every convolution the kernels compute.
    All,
    /// Only the depthwise kernel's layers with one filter per input channel (depthwise
    /// proper, or a 1x1 kernel from one input channel); tract keeps the 1x1 convolutions over
    /// many channels and the dense ones. On an AVX2-only CPU tract's matrix products are as
    /// fast as our 1x1 kernel on the detector's wide layers while our depthwise kernel is
    /// several times faster than tract's (session 17, `bench --profile`), so the start-up race
    /// runs this set as well as [`Selection::All`].
    DepthwiseOnly,
}

/// What replaces one tract `Conv` node, if our kernels compute it.
fn plan_for(
    model: &TypedModel,
    node: &TypedNode,
    selection: Selection,
) -> TractResult<Option<(KernelConv, &'static str, usize)>> {
    let Some(conv) = node.op_as::<Conv>() else {
        return Ok(None);
    };
    let spec = &conv.pool_spec;
    if conv.q_params.is_some()
        || spec.data_format != DataFormat::NCHW
        || conv.kernel_fmt != KernelFormat::OIHW
        || spec.kernel_shape.len() != 2
        || spec.dilations().iter().any(|&d| d != 1)
        || node.inputs.len() != 3
    {
        return Ok(None);
    }
    let fact = model.outlet_fact(node.inputs[0])?;
    let Some(&[1, channels, in_h, in_w]) = fact.shape.as_concrete() else {
        return Ok(None);
    };
    if fact.datum_type != f32::datum_type() || channels != conv.input_channels() {
        return Ok(None);
    }
    let (Some((w_shape, weights)), Some((_, bias))) = (
        konst_f32(model, node.inputs[1]),
        konst_f32(model, node.inputs[2]),
    ) else {
        return Ok(None);
    };
    let out_channels = conv.output_channels();
    let bias = match bias.len() {
        1 => vec![bias[0]; out_channels],
        n if n == out_channels => bias,
        _ => return Ok(None),
    };
    let padding = spec.computed_padding(&[in_h, in_w]);
    let (kh, kw) = (spec.kernel_shape[0], spec.kernel_shape[1]);
    let geometry = Geometry {
        in_h,
        in_w,
        out_h: padding[0].convoluted,
        out_w: padding[1].convoluted,
        kernel_h: kh,
        kernel_w: kw,
        stride_h: spec.stride(0),
        stride_w: spec.stride(1),
        pad_top: padding[0].pad_before,
        pad_left: padding[1].pad_before,
    };
    let relu = fused_relu(model, node);
    let activation = if relu.is_some() {
        Activation::Relu
    } else {
        Activation::Identity
    };
    let last = relu.unwrap_or(node.id);
    let output_shape = [1, out_channels, geometry.out_h, geometry.out_w];
    let input_shape = [1, channels, in_h, in_w];
    let one_channel_groups = conv.group == channels && out_channels % channels == 0;
    let pointwise = conv.group == 1
        && (kh, kw) == (1, 1)
        && (geometry.stride_h, geometry.stride_w) == (1, 1)
        && padding
            .iter()
            .all(|p| p.pad_before == 0 && p.pad_after == 0);
    let multiplier = out_channels / channels.max(1);
    let degenerate = multiplier == 1 || (kh, kw) == (1, 1);
    let (kernel, kind) = if one_channel_groups
        && w_shape == [out_channels, 1, kh, kw]
        && (selection == Selection::All || degenerate)
    {
        let conv = DepthwiseConv::new(
            geometry,
            channels,
            out_channels / channels,
            weights,
            bias,
            activation,
        )?;
        let kind = if relu.is_some() {
            DEPTHWISE_RELU
        } else {
            DEPTHWISE
        };
        (Kernel::Depthwise(Arc::new(conv)), kind)
    } else if pointwise && w_shape == [out_channels, channels, 1, 1] && selection == Selection::All
    {
        let conv = PointwiseConv::new(
            channels,
            out_channels,
            in_h * in_w,
            weights,
            bias,
            activation,
        )?;
        let kind = if relu.is_some() {
            POINTWISE_RELU
        } else {
            POINTWISE
        };
        (Kernel::Pointwise(Arc::new(conv)), kind)
    } else {
        return Ok(None);
    };
    let op = KernelConv {
        kernel,
        input_shape,
        output_shape,
    };
    Ok(Some((op, kind, last)))
}

/// `model` with every convolution our kernels compute replaced by a [`KernelConv`] (its ReLU
/// folded in), and the list of replaced nodes. The model is unchanged when the list is empty.
pub fn substitute(
    model: &TypedModel,
    selection: Selection,
) -> TractResult<(TypedModel, Vec<Rewritten>)> {
    let mut plans = Vec::new();
    for id in model.eval_order()? {
        let node = model.node(id);
        if let Some((op, kind, last)) = plan_for(model, node, selection)? {
            plans.push((id, node.name.clone(), op, kind, last));
        }
    }
    let mut patched = model.clone();
    let mut done = Vec::with_capacity(plans.len());
    for (id, name, op, kind, last) in plans {
        let mut patch = TypedModelPatch::new(format!("dualdrive {kind} for {name}"));
        let input = patch.tap_model(&patched, patched.node(id).inputs[0])?;
        let wire = patch.wire_node(format!("{name}.dualdrive"), op, &[input])?[0];
        patch.shunt_outside(&patched, OutletId::new(last, 0), wire)?;
        patch.apply(&mut patched)?;
        done.push(Rewritten { node: name, kind });
    }
    if done.is_empty() {
        return Ok((patched, done));
    }
    Ok((patched.into_decluttered()?, done))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic;
    use tract_onnx::pb;

    fn typed(bytes: &[u8], shape: &[usize]) -> TypedModel {
        use prost::Message;
        let proto = pb::ModelProto::decode(bytes).expect("decode");
        tract_onnx::onnx()
            .model_for_proto_model(&proto)
            .and_then(|m| m.with_input_fact(0, f32::fact(shape).into()))
            .and_then(|m| m.into_typed())
            .expect("typed")
    }

    use crate::test_support::{ramp_input as ramp, run_typed as run};

    fn kinds(done: &[Rewritten]) -> Vec<&'static str> {
        done.iter().map(|r| r.kind).collect()
    }

    #[test]
    fn convolutions_are_substituted_with_their_relu_and_compute_the_same() {
        let cases: [(Vec<u8>, [usize; 4], Vec<&str>); 4] = [
            // conv + ReLU, with and without a bias, strided and padded or not
            (
                synthetic::single_channel_conv_model(24, 32, 5, 2, 2, Some(0.25)),
                [1, 1, 24, 32],
                vec![DEPTHWISE_RELU],
            ),
            (
                synthetic::single_channel_conv_model(12, 16, 3, 1, 1, None),
                [1, 1, 12, 16],
                vec![DEPTHWISE_RELU],
            ),
            // 1x1 from one channel to 6: a depthwise conv with multiplier 6
            (
                synthetic::one_channel_expansion_model(10, 14, 6, Some(-0.1)),
                [1, 1, 10, 14],
                vec![DEPTHWISE_RELU],
            ),
            // two convs in a row: the first has no ReLU of its own
            (
                synthetic::single_channel_stem_model(24, 32, 4),
                [1, 1, 24, 32],
                vec![DEPTHWISE, DEPTHWISE_RELU],
            ),
        ];
        for (bytes, shape, expected) in cases {
            let original = typed(&bytes, &shape);
            let (substituted, done) = substitute(&original, Selection::All).expect("substitute");
            assert_eq!(kinds(&done), expected, "{shape:?}");
            let ours: Vec<String> = substituted
                .nodes()
                .iter()
                .filter(|n| n.op_is::<KernelConv>())
                .map(|n| n.name.clone())
                .collect();
            assert_eq!(ours.len(), expected.len(), "{ours:?}");
            let input = ramp(&shape);
            let (a, b) = (run(&original, &input), run(&substituted, &input));
            assert_eq!(a.len(), b.len());
            assert!(
                a.iter().any(|v| *v > 0.0) && a.contains(&0.0),
                "ReLU must bite"
            );
            let diff = crate::max_abs_diff(&a, &b);
            assert!(diff <= 1e-5, "{shape:?}: max |diff| {diff}");
        }
    }

    #[test]
    fn a_conv_that_is_the_graph_output_is_substituted_without_a_relu() {
        use prost::Message;
        // The conv + ReLU model with the ReLU cut off: the conv itself is the output.
        let bytes = synthetic::single_channel_conv_model(12, 16, 3, 1, 1, Some(0.2));
        let mut proto = pb::ModelProto::decode(bytes.as_slice()).expect("decode");
        let graph = proto.graph.as_mut().expect("graph");
        graph.node.retain(|n| n.op_type != "Relu");
        graph.output[0].name = "conv".to_string();
        let original = typed(&proto.encode_to_vec(), &[1, 1, 12, 16]);
        let (substituted, done) = substitute(&original, Selection::All).expect("substitute");
        assert_eq!(kinds(&done), [DEPTHWISE]);
        let input = ramp(&[1, 1, 12, 16]);
        let (a, b) = (run(&original, &input), run(&substituted, &input));
        assert!(a.iter().any(|v| *v < 0.0), "no ReLU: negative outputs stay");
        assert!(crate::max_abs_diff(&a, &b) <= 1e-5);
    }

    #[test]
    fn the_depthwise_only_set_takes_only_the_one_filter_per_channel_convolutions_of_the_shipped_models(
    ) {
        let models = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
        // (file, input, depthwise kernels expected, a convolution that must stay tract's)
        let cases = [
            // the one-channel 5x5 stem, its 1x1 expansion to 24 channels and the four
            // depthwise convolutions; every 1x1 over many channels stays tract's
            (
                "pilotnet_modified.onnx",
                [1, 1, 120, 160],
                6,
                "/features/features.2/Conv",
            ),
            // dense convolutions only; the first reads one channel but has 24 5x5 filters
            (
                "pilotnet.onnx",
                [1, 1, 120, 160],
                0,
                "/features/features.0/Conv",
            ),
            // the 19 depthwise convolutions (backbone and heads), not the one-channel 3x3 stem
            // with 16 filters
            (
                "detector.onnx",
                [1, 1, 192, 256],
                19,
                "/stem/stem.0/stem.0.0/Conv",
            ),
        ];
        for (file, shape, expected, kept) in cases {
            let bytes = std::fs::read(models.join(file)).expect("shipped model");
            let original = typed(&bytes, &shape);
            let (substituted, done) = substitute(&original, Selection::DepthwiseOnly).expect(file);
            assert!(
                done.iter()
                    .all(|r| r.kind == DEPTHWISE || r.kind == DEPTHWISE_RELU),
                "{file}: {done:?}"
            );
            assert!(done.iter().all(|r| r.node != kept), "{file}: {done:?}");
            assert_eq!(done.len(), expected, "{file}: {done:?}");
            let (_, all) = substitute(&original, Selection::All).expect(file);
            assert!(all.len() > done.len(), "{file}: the full set is larger");
            if expected > 0 {
                let input = ramp(&shape);
                let (a, b) = (run(&original, &input), run(&substituted, &input));
                let scale = a.iter().fold(1.0f32, |m, v| m.max(v.abs()));
                let diff = crate::max_abs_diff(&a, &b);
                assert!(diff <= 1e-5 * scale, "{file}: max |diff| {diff}");
            }
        }
    }

    #[test]
    fn a_graph_without_convolutions_is_left_alone() {
        let meta = synthetic::steering_metadata("tiny", 4, 4);
        let bytes = synthetic::steering_model(&meta, [1, 1, 4, 4], 1, 0.5, 0.1);
        let original = typed(&bytes, &[1, 1, 4, 4]);
        let (_, done) = substitute(&original, Selection::All).expect("substitute");
        assert!(done.is_empty(), "{done:?}");
    }
}
