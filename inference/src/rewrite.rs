//! Load-time rewrites of the ONNX graph that compute the same function but reach faster tract
//! kernels. The model files stay canonical (the paper's layers, the parameter count the tests
//! assert); only the graph tract optimises is changed, and [`crate::ModelFile::into_model`]
//! checks the rewritten plan against the unrewritten one before using it.
//!
//! Two rewrites, both for convolutions that read a single input channel (modified PilotNet's
//! first two layers read the gray frame this way):
//!
//! * **single-channel convolution as a 2-group depthwise one.** A `Conv` with one input and one
//!   output channel (`group` 1, weights `[1, 1, kh, kw]`: modified PilotNet's first, depthwise
//!   layer on the gray frame) is a depthwise convolution, but tract 0.23 only takes its
//!   `DepthWise` kernel when `group > 1`; with `group = 1` it runs im2col and a matrix product
//!   with M = 1 (measured 107 µs for the 5x5 stride-2 layer on 120x160, against 29 µs for the
//!   form below). The rewrite duplicates the input along channels (`Concat`), convolves with
//!   `group = 2` and a zero second kernel, and keeps channel 0 (`Slice`). Exact: channel 0 sees
//!   the same taps, bias and padding as before.
//! * **1x1 expansion from one channel as a broadcast and a 1x1 depthwise conv.** A 1x1 `Conv`
//!   from one input channel to C (`group` 1, weights `[C, 1, 1, 1]`) is a per-channel scale and
//!   bias of one map; tract runs it as a matrix product with K = 1 (74 µs for 1 → 24 channels
//!   on 60x80). `Expand` to C channels followed by the same weights as a `group = C` 1x1
//!   convolution takes the `DepthWise` kernel instead (29 µs + 13 µs for the broadcast). The
//!   weight and bias tensors are reused unchanged (`[C, 1, 1, 1]` is also the depthwise shape).
//!
//! [`apply`] runs both.

use tract_onnx::pb;

/// Suffixes of the names the rewrite adds (prefixed with the original node's output name).
const DUP_SUFFIX: &str = ".dualdrive_dup";
const DW2_SUFFIX: &str = ".dualdrive_dw2";

/// One rewritten node.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rewritten {
    /// The original node's name (its first output's name when it had none).
    pub node: String,
    pub kind: &'static str,
}

pub const SINGLE_CHANNEL_CONV_AS_DEPTHWISE: &str = "single-channel conv as 2-group depthwise";
pub const ONE_CHANNEL_EXPANSION_AS_DEPTHWISE: &str =
    "1x1 expansion from one channel as broadcast + depthwise";

fn attr<'a>(node: &'a pb::NodeProto, name: &str) -> Option<&'a pb::AttributeProto> {
    node.attribute.iter().find(|a| a.name == name)
}

fn f32_values(tensor: &pb::TensorProto) -> Option<Vec<f32>> {
    if tensor.data_type != pb::tensor_proto::DataType::Float as i32 {
        return None;
    }
    let len = tensor
        .dims
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(usize::try_from(d).ok()?))?;
    if !tensor.float_data.is_empty() {
        return (tensor.float_data.len() == len).then(|| tensor.float_data.clone());
    }
    // External data is resolved by tract's loader, not here: leave such nodes alone.
    if tensor.raw_data.len() != len * 4 || !tensor.external_data.is_empty() {
        return None;
    }
    Some(
        tensor
            .raw_data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
    )
}

fn f32_tensor(name: String, dims: Vec<i64>, values: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        name,
        dims,
        data_type: pb::tensor_proto::DataType::Float as i32,
        raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ..Default::default()
    }
}

fn i64_tensor(name: String, values: &[i64]) -> pb::TensorProto {
    pb::TensorProto {
        name,
        dims: vec![values.len() as i64],
        data_type: pb::tensor_proto::DataType::Int64 as i32,
        int64_data: values.to_vec(),
        ..Default::default()
    }
}

fn default_opset(model: &pb::ModelProto) -> i64 {
    model
        .opset_import
        .iter()
        .find(|o| o.domain.is_empty() || o.domain == "ai.onnx")
        .map_or(0, |o| o.version)
}

/// What [`single_channel_conv_as_depthwise`] replaces one node with.
struct Replacement {
    nodes: Vec<pb::NodeProto>,
    initializers: Vec<pb::TensorProto>,
}

fn replace_single_channel_conv(
    node: &pb::NodeProto,
    graph: &pb::GraphProto,
) -> Option<Replacement> {
    if node.op_type != "Conv" || !(node.domain.is_empty() || node.domain == "ai.onnx") {
        return None;
    }
    if node.output.len() != 1 || node.input.len() < 2 {
        return None;
    }
    if attr(node, "group").is_some_and(|a| a.i != 1) {
        return None;
    }
    let initializer = |name: &str| graph.initializer.iter().find(|t| t.name == name);
    let weight = initializer(&node.input[1])?;
    // [C_out, C_in / group, kh, kw] = [1, 1, kh, kw]: one channel in, one out.
    let [1, 1, kh, kw] = weight.dims[..] else {
        return None;
    };
    if kh * kw <= 1 {
        return None; // a 1x1 single-channel conv is a scale; nothing to gain
    }
    let taps = f32_values(weight)?;
    let bias = match node.input.get(2).filter(|b| !b.is_empty()) {
        Some(name) => {
            let b = f32_values(initializer(name)?)?;
            (b.len() == 1).then_some(b[0])?
        }
        None => 0.0,
    };
    let out = &node.output[0];
    let base = if node.name.is_empty() {
        out.clone()
    } else {
        node.name.clone()
    };
    let dup = format!("{out}{DUP_SUFFIX}");
    let dw2 = format!("{out}{DW2_SUFFIX}");
    let (w2, b2) = (format!("{dw2}.weight"), format!("{dw2}.bias"));
    let (starts, ends, axes) = (
        format!("{out}.dualdrive_starts"),
        format!("{out}.dualdrive_ends"),
        format!("{out}.dualdrive_axes"),
    );
    let names_taken = graph.initializer.iter().any(|t| {
        [&w2, &b2, &starts, &ends, &axes]
            .iter()
            .any(|n| t.name == **n)
    }) || graph
        .node
        .iter()
        .any(|n| n.output.iter().any(|o| *o == dup || *o == dw2));
    if names_taken {
        return None;
    }
    let mut kernel = taps;
    kernel.extend(std::iter::repeat_n(0.0, kernel.len()));
    let mut conv_attrs: Vec<pb::AttributeProto> = node
        .attribute
        .iter()
        .filter(|a| a.name != "group")
        .cloned()
        .collect();
    conv_attrs.push(pb::AttributeProto {
        name: "group".to_string(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i: 2,
        ..Default::default()
    });
    let concat = pb::NodeProto {
        op_type: "Concat".to_string(),
        name: format!("{base}{DUP_SUFFIX}"),
        input: vec![node.input[0].clone(), node.input[0].clone()],
        output: vec![dup.clone()],
        attribute: vec![pb::AttributeProto {
            name: "axis".to_string(),
            r#type: pb::attribute_proto::AttributeType::Int as i32,
            i: 1,
            ..Default::default()
        }],
        ..Default::default()
    };
    let conv = pb::NodeProto {
        op_type: "Conv".to_string(),
        name: format!("{base}{DW2_SUFFIX}"),
        input: vec![dup, w2.clone(), b2.clone()],
        output: vec![dw2.clone()],
        attribute: conv_attrs,
        ..Default::default()
    };
    let slice = pb::NodeProto {
        op_type: "Slice".to_string(),
        name: format!("{base}.dualdrive_channel0"),
        input: vec![dw2, starts.clone(), ends.clone(), axes.clone()],
        output: vec![out.clone()],
        ..Default::default()
    };
    Some(Replacement {
        nodes: vec![concat, conv, slice],
        initializers: vec![
            f32_tensor(w2, vec![2, 1, kh, kw], &kernel),
            f32_tensor(b2, vec![2], &[bias, 0.0]),
            i64_tensor(starts, &[0]),
            i64_tensor(ends, &[1]),
            i64_tensor(axes, &[1]),
        ],
    })
}

fn replace_one_channel_expansion(
    node: &pb::NodeProto,
    graph: &pb::GraphProto,
) -> Option<Replacement> {
    if node.op_type != "Conv" || !(node.domain.is_empty() || node.domain == "ai.onnx") {
        return None;
    }
    if node.output.len() != 1 || node.input.len() < 2 {
        return None;
    }
    if attr(node, "group").is_some_and(|a| a.i != 1) {
        return None;
    }
    let weight = graph.initializer.iter().find(|t| t.name == node.input[1])?;
    // [C, 1, 1, 1] with C > 1: one channel in, C out, 1x1.
    let [c, 1, 1, 1] = weight.dims[..] else {
        return None;
    };
    if c <= 1 || weight.data_type != pb::tensor_proto::DataType::Float as i32 {
        return None;
    }
    let out = &node.output[0];
    let base = if node.name.is_empty() {
        out.clone()
    } else {
        node.name.clone()
    };
    let expanded = format!("{out}.dualdrive_expand");
    let shape = format!("{out}.dualdrive_expand_shape");
    let names_taken = graph.initializer.iter().any(|t| t.name == shape)
        || graph.node.iter().any(|n| n.output.contains(&expanded));
    if names_taken {
        return None;
    }
    let expand = pb::NodeProto {
        op_type: "Expand".to_string(),
        name: format!("{base}.dualdrive_expand"),
        input: vec![node.input[0].clone(), shape.clone()],
        output: vec![expanded.clone()],
        ..Default::default()
    };
    let mut conv = node.clone();
    conv.name = format!("{base}.dualdrive_depthwise");
    conv.input[0] = expanded;
    conv.attribute.retain(|a| a.name != "group");
    conv.attribute.push(pb::AttributeProto {
        name: "group".to_string(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i: c,
        ..Default::default()
    });
    Some(Replacement {
        nodes: vec![expand, conv],
        initializers: vec![i64_tensor(shape, &[1, c, 1, 1])],
    })
}

/// Runs one rewrite over the main graph's nodes.
fn rewrite_nodes(
    model: &mut pb::ModelProto,
    kind: &'static str,
    replace: fn(&pb::NodeProto, &pb::GraphProto) -> Option<Replacement>,
) -> Vec<Rewritten> {
    let Some(graph) = model.graph.as_mut() else {
        return Vec::new();
    };
    let mut done = Vec::new();
    let mut nodes = Vec::with_capacity(graph.node.len());
    let mut added = Vec::new();
    for node in &graph.node {
        match replace(node, graph) {
            Some(replacement) => {
                done.push(Rewritten {
                    node: if node.name.is_empty() {
                        node.output[0].clone()
                    } else {
                        node.name.clone()
                    },
                    kind,
                });
                nodes.extend(replacement.nodes);
                added.extend(replacement.initializers);
            }
            None => nodes.push(node.clone()),
        }
    }
    if !done.is_empty() {
        graph.node = nodes;
        graph.initializer.extend(added);
    }
    done
}

/// Rewrites every single-channel `Conv` (one channel in, one out, kernel larger than 1x1) of the
/// main graph (see the module docs); returns what it rewrote. Leaves the model untouched when
/// the opset is under 10 (`Slice` with tensor inputs) or a node does not match exactly (weights
/// or bias not initializers, other shapes).
pub fn single_channel_conv_as_depthwise(model: &mut pb::ModelProto) -> Vec<Rewritten> {
    if default_opset(model) < 10 {
        return Vec::new();
    }
    rewrite_nodes(
        model,
        SINGLE_CHANNEL_CONV_AS_DEPTHWISE,
        replace_single_channel_conv,
    )
}

/// Rewrites every 1x1 `Conv` from one input channel to several (see the module docs). Needs
/// opset 8 (`Expand`).
pub fn one_channel_expansion_as_depthwise(model: &mut pb::ModelProto) -> Vec<Rewritten> {
    if default_opset(model) < 8 {
        return Vec::new();
    }
    rewrite_nodes(
        model,
        ONE_CHANNEL_EXPANSION_AS_DEPTHWISE,
        replace_one_channel_expansion,
    )
}

/// All the rewrites, in order; returns what they rewrote.
pub fn apply(model: &mut pb::ModelProto) -> Vec<Rewritten> {
    let mut done = single_channel_conv_as_depthwise(model);
    done.extend(one_channel_expansion_as_depthwise(model));
    done
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic;
    use prost::Message;
    use tract_onnx::prelude::*;

    fn run(model: &pb::ModelProto, input: &Tensor) -> Vec<f32> {
        let shape = input.shape().to_vec();
        let typed = tract_onnx::onnx()
            .model_for_proto_model(model)
            .and_then(|m| m.with_input_fact(0, f32::fact(&shape).into()))
            .and_then(|m| m.into_typed())
            .expect("typed");
        crate::test_support::run_typed(&typed, input)
    }

    fn decode(bytes: &[u8]) -> pb::ModelProto {
        pb::ModelProto::decode(bytes).expect("decode")
    }

    use crate::test_support::ramp_input;

    #[test]
    fn single_channel_conv_is_rewritten_and_computes_the_same() {
        // 5x5 stride 2 with padding 2 and a bias, as modified PilotNet's first layer, then a
        // ReLU so the rewritten output feeds a consumer.
        for (k, stride, pad, bias) in [(5, 2, 2, 0.25f32), (3, 1, 1, -0.5), (5, 2, 0, 0.0)] {
            let bytes = synthetic::single_channel_conv_model(24, 32, k, stride, pad, Some(bias));
            let original = decode(&bytes);
            let mut rewritten = original.clone();
            let done = single_channel_conv_as_depthwise(&mut rewritten);
            assert_eq!(done.len(), 1, "k {k} s {stride} p {pad}: {done:?}");
            assert_eq!(done[0].kind, SINGLE_CHANNEL_CONV_AS_DEPTHWISE);
            let ops: Vec<&str> = rewritten
                .graph
                .as_ref()
                .expect("graph")
                .node
                .iter()
                .map(|n| n.op_type.as_str())
                .collect();
            assert_eq!(ops, ["Concat", "Conv", "Slice", "Relu"]);
            let input = ramp_input(&[1, 1, 24, 32]);
            let (a, b) = (run(&original, &input), run(&rewritten, &input));
            assert_eq!(a.len(), b.len());
            let diff = crate::max_abs_diff(&a, &b);
            assert!(diff <= 1e-6, "k {k} s {stride} p {pad}: max |diff| {diff}");
            assert!(
                a.iter().any(|v| *v > 0.0),
                "the test conv must not be all zero"
            );
        }
    }

    #[test]
    fn conv_without_bias_is_rewritten_too() {
        let bytes = synthetic::single_channel_conv_model(12, 16, 3, 1, 1, None);
        let original = decode(&bytes);
        let mut rewritten = original.clone();
        assert_eq!(single_channel_conv_as_depthwise(&mut rewritten).len(), 1);
        let input = ramp_input(&[1, 1, 12, 16]);
        assert!(crate::max_abs_diff(&run(&original, &input), &run(&rewritten, &input)) <= 1e-6);
    }

    #[test]
    fn other_convs_and_unreadable_weights_are_left_alone() {
        let bytes = synthetic::single_channel_conv_model(12, 16, 3, 1, 1, Some(0.1));
        let pristine = decode(&bytes);
        let weight_name = pristine.graph.as_ref().expect("graph").node[0].input[1].clone();
        let edit = |f: &dyn Fn(&mut pb::GraphProto)| {
            let mut m = pristine.clone();
            f(m.graph.as_mut().expect("graph"));
            m
        };
        let weight = |g: &mut pb::GraphProto| -> usize {
            g.initializer
                .iter()
                .position(|t| t.name == weight_name)
                .expect("weight")
        };
        let cases: Vec<(&str, pb::ModelProto)> = vec![
            (
                "two output channels",
                edit(&|g| {
                    let w = weight(g);
                    g.initializer[w].dims[0] = 2;
                    let doubled = [
                        g.initializer[w].float_data.clone(),
                        g.initializer[w].float_data.clone(),
                    ]
                    .concat();
                    g.initializer[w].float_data = doubled;
                }),
            ),
            (
                "group 2",
                edit(&|g| {
                    let group = g.node[0]
                        .attribute
                        .iter_mut()
                        .find(|a| a.name == "group")
                        .expect("group attribute");
                    group.i = 2;
                }),
            ),
            (
                "weights of the wrong length",
                edit(&|g| {
                    let w = weight(g);
                    g.initializer[w].float_data.pop();
                }),
            ),
            (
                "weights that are not an initializer",
                edit(&|g| {
                    let w = weight(g);
                    g.initializer[w].name = "elsewhere".to_string();
                }),
            ),
            (
                "int64 weights",
                edit(&|g| {
                    let w = weight(g);
                    g.initializer[w].data_type = pb::tensor_proto::DataType::Int64 as i32;
                }),
            ),
            ("opset 9", {
                let mut m = pristine.clone();
                m.opset_import[0].version = 9;
                m
            }),
        ];
        for (what, mut model) in cases {
            let before = model.clone();
            assert!(
                single_channel_conv_as_depthwise(&mut model).is_empty(),
                "{what}: must not be rewritten"
            );
            assert_eq!(model, before, "{what}: the model must be unchanged");
        }
    }

    #[test]
    fn one_channel_expansion_is_rewritten_and_computes_the_same() {
        for bias in [Some(0.2f32), None] {
            let bytes = synthetic::one_channel_expansion_model(10, 14, 6, bias);
            let original = decode(&bytes);
            let mut rewritten = original.clone();
            let done = apply(&mut rewritten);
            assert_eq!(
                done,
                vec![Rewritten {
                    node: "expand".to_string(),
                    kind: ONE_CHANNEL_EXPANSION_AS_DEPTHWISE
                }]
            );
            let ops: Vec<&str> = rewritten
                .graph
                .as_ref()
                .expect("graph")
                .node
                .iter()
                .map(|n| n.op_type.as_str())
                .collect();
            assert_eq!(ops, ["Expand", "Conv", "Relu"]);
            let input = ramp_input(&[1, 1, 10, 14]);
            let (a, b) = (run(&original, &input), run(&rewritten, &input));
            assert_eq!(a.len(), 6 * 10 * 14);
            let diff = crate::max_abs_diff(&a, &b);
            assert!(diff <= 1e-6, "bias {bias:?}: max |diff| {diff}");
            assert!(a.iter().any(|v| *v > 0.0) && a.contains(&0.0));
        }
    }

    #[test]
    fn both_rewrites_chain_on_a_stem_like_modified_pilotnets() {
        // The single-channel 5x5 conv feeds the 1x1 expansion, as in modified PilotNet.
        let bytes = synthetic::single_channel_stem_model(24, 32, 4);
        let original = decode(&bytes);
        let mut rewritten = original.clone();
        let kinds: Vec<&str> = apply(&mut rewritten).iter().map(|r| r.kind).collect();
        assert_eq!(
            kinds,
            [
                SINGLE_CHANNEL_CONV_AS_DEPTHWISE,
                ONE_CHANNEL_EXPANSION_AS_DEPTHWISE
            ]
        );
        let input = ramp_input(&[1, 1, 24, 32]);
        let diff = crate::max_abs_diff(&run(&original, &input), &run(&rewritten, &input));
        assert!(diff <= 1e-6, "max |diff| {diff}");
    }

    #[test]
    fn raw_data_weights_are_read_little_endian() {
        let t = f32_tensor("w".to_string(), vec![1, 1, 1, 3], &[1.5, -2.0, 0.25]);
        assert!(t.float_data.is_empty());
        assert_eq!(f32_values(&t), Some(vec![1.5, -2.0, 0.25]));
        let mut short = t.clone();
        short.raw_data.pop();
        assert_eq!(f32_values(&short), None);
    }
}
