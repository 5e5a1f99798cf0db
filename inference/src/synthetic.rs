//! Tiny synthetic ONNX models built in Rust, for tests (never for driving, never written to
//! `models/`): a "steering" model whose output is `gain * mean(input) + bias`, and a "detector"
//! whose outputs are fixed tensors the test chooses. Both carry the `dualdrive.*` metadata, so the
//! real loading path (decode, metadata, shape checks, tract) is exercised.

use std::collections::BTreeMap;

use prost::Message;
use tract_onnx::pb;

use crate::metadata::*;

fn attr_ints(name: &str, ints: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.to_string(),
        r#type: pb::attribute_proto::AttributeType::Ints as i32,
        ints: ints.to_vec(),
        ..Default::default()
    }
}

fn attr_int(name: &str, i: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.to_string(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i,
        ..Default::default()
    }
}

fn node(
    op: &str,
    inputs: &[&str],
    output: &str,
    attribute: Vec<pb::AttributeProto>,
) -> pb::NodeProto {
    pb::NodeProto {
        op_type: op.to_string(),
        name: output.to_string(),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.to_string()],
        attribute,
        ..Default::default()
    }
}

fn f32_tensor(name: &str, dims: &[i64], values: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        name: name.to_string(),
        dims: dims.to_vec(),
        data_type: pb::tensor_proto::DataType::Float as i32,
        float_data: values.to_vec(),
        ..Default::default()
    }
}

fn i64_tensor(name: &str, values: &[i64]) -> pb::TensorProto {
    pb::TensorProto {
        name: name.to_string(),
        dims: vec![values.len() as i64],
        data_type: pb::tensor_proto::DataType::Int64 as i32,
        int64_data: values.to_vec(),
        ..Default::default()
    }
}

fn value_info(name: &str, dims: &[i64]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{dimension::Value, Dimension};
    pb::ValueInfoProto {
        name: name.to_string(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: pb::tensor_proto::DataType::Float as i32,
                shape: Some(pb::TensorShapeProto {
                    dim: dims
                        .iter()
                        .map(|d| Dimension {
                            value: Some(Value::DimValue(*d)),
                            ..Default::default()
                        })
                        .collect(),
                }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn model(graph: pb::GraphProto, metadata: &BTreeMap<String, String>) -> Vec<u8> {
    let proto = pb::ModelProto {
        ir_version: 7,
        producer_name: "dualdrive-synthetic".to_string(),
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: 13,
        }],
        graph: Some(graph),
        metadata_props: metadata
            .iter()
            .map(|(k, v)| pb::StringStringEntryProto {
                key: k.clone(),
                value: v.clone(),
            })
            .collect(),
        ..Default::default()
    };
    proto.encode_to_vec()
}

/// Metadata of a steering model with a `1,1,h,w` gray input, mean 0, std 1.
pub fn steering_metadata(name: &str, h: usize, w: usize) -> BTreeMap<String, String> {
    [
        (KEY_TASK, "steering".to_string()),
        (KEY_MODEL_NAME, name.to_string()),
        (KEY_INPUT_LAYOUT, "NCHW".to_string()),
        (KEY_INPUT_SHAPE, format!("1,1,{h},{w}")),
        (KEY_INPUT_COLOR, "gray".to_string()),
        (KEY_INPUT_RESIZE, "stretch".to_string()),
        (KEY_INPUT_MEAN, "0".to_string()),
        (KEY_INPUT_STD, "1".to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

/// A steering model: input `[1, 1, h, w]` (as declared in the graph, which may differ from the
/// metadata for wrong-shape tests), output `[1, out]` = `gain * mean(input) + bias`.
pub fn steering_model(
    metadata: &BTreeMap<String, String>,
    graph_input: [i64; 4],
    out: i64,
    gain: f32,
    bias: f32,
) -> Vec<u8> {
    let graph = pb::GraphProto {
        name: "synthetic_steering".to_string(),
        node: vec![
            node("Flatten", &["x"], "flat", vec![attr_int("axis", 1)]),
            node(
                "ReduceMean",
                &["flat"],
                "mean",
                vec![attr_ints("axes", &[1]), attr_int("keepdims", 1)],
            ),
            node("Mul", &["mean", "gain"], "scaled", vec![]),
            node("Add", &["scaled", "bias"], "angle", vec![]),
        ],
        initializer: vec![
            f32_tensor("gain", &[1, 1], &[gain]),
            f32_tensor("bias", &[1, out], &vec![bias; out as usize]),
        ],
        input: vec![value_info("x", &graph_input)],
        output: vec![value_info("angle", &[1, out])],
        ..Default::default()
    };
    model(graph, metadata)
}

/// A detector: input `[1, 3, h, w]`, outputs `cls_logits` `[1, A, C]` and `bbox_regression`
/// `[1, A, 4]` equal to the given values (plus 0 × the input's mean, so they depend on it).
pub fn detector_model(
    metadata: &BTreeMap<String, String>,
    h: i64,
    w: i64,
    cls_logits: &[f32],
    classes: i64,
    bbox_regression: &[f32],
) -> Vec<u8> {
    let anchors = (bbox_regression.len() / 4) as i64;
    let graph = pb::GraphProto {
        name: "synthetic_detector".to_string(),
        node: vec![
            node(
                "ReduceMean",
                &["x"],
                "mean4",
                vec![attr_ints("axes", &[1, 2, 3]), attr_int("keepdims", 1)],
            ),
            node("Reshape", &["mean4", "shape3"], "mean", vec![]),
            node("Mul", &["mean", "zero"], "nothing", vec![]),
            node("Add", &["nothing", "cls_const"], "cls_logits", vec![]),
            node("Add", &["nothing", "box_const"], "bbox_regression", vec![]),
        ],
        initializer: vec![
            i64_tensor("shape3", &[1, 1, 1]),
            f32_tensor("zero", &[1], &[0.0]),
            f32_tensor("cls_const", &[1, anchors, classes], cls_logits),
            f32_tensor("box_const", &[1, anchors, 4], bbox_regression),
        ],
        input: vec![value_info("x", &[1, 3, h, w])],
        output: vec![
            value_info("cls_logits", &[1, anchors, classes]),
            value_info("bbox_regression", &[1, anchors, 4]),
        ],
        ..Default::default()
    };
    model(graph, metadata)
}

/// Metadata of a detector with an RGB `1,3,h,w` input (mean 0.5, std 0.5).
pub fn detector_metadata(
    h: usize,
    w: usize,
    classes: &str,
    anchors_json: &str,
) -> BTreeMap<String, String> {
    [
        (KEY_TASK, "detection".to_string()),
        (KEY_MODEL_NAME, "synthetic_detector".to_string()),
        (KEY_INPUT_LAYOUT, "NCHW".to_string()),
        (KEY_INPUT_SHAPE, format!("1,3,{h},{w}")),
        (KEY_INPUT_COLOR, "rgb".to_string()),
        (KEY_INPUT_RESIZE, "stretch".to_string()),
        (KEY_INPUT_MEAN, "0.5,0.5,0.5".to_string()),
        (KEY_INPUT_STD, "0.5,0.5,0.5".to_string()),
        (KEY_CLASSES, classes.to_string()),
        (KEY_ANCHORS, anchors_json.to_string()),
        (KEY_BOX_CODER_WEIGHTS, "10,10,5,5".to_string()),
        (KEY_SCORE_ACTIVATION, "softmax".to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

/// A one-channel convolution and a ReLU: input `[1, 1, h, w]`, a `k`x`k` kernel with `stride` and
/// `pad` on every side, an optional bias; output `features`. For the graph-rewrite tests.
pub fn single_channel_conv_model(
    h: i64,
    w: i64,
    k: i64,
    stride: i64,
    pad: i64,
    bias: Option<f32>,
) -> Vec<u8> {
    let taps: Vec<f32> = (0..k * k).map(|i| 0.3 - 0.07 * i as f32).collect();
    let out_h = (h + 2 * pad - k) / stride + 1;
    let out_w = (w + 2 * pad - k) / stride + 1;
    let mut inputs = vec!["x", "conv.weight"];
    let mut initializer = vec![f32_tensor("conv.weight", &[1, 1, k, k], &taps)];
    if let Some(b) = bias {
        inputs.push("conv.bias");
        initializer.push(f32_tensor("conv.bias", &[1], &[b]));
    }
    let graph = pb::GraphProto {
        name: "synthetic_single_channel_conv".to_string(),
        node: vec![
            node(
                "Conv",
                &inputs,
                "conv",
                vec![
                    attr_ints("kernel_shape", &[k, k]),
                    attr_ints("strides", &[stride, stride]),
                    attr_ints("pads", &[pad, pad, pad, pad]),
                    attr_ints("dilations", &[1, 1]),
                    attr_int("group", 1),
                ],
            ),
            node("Relu", &["conv"], "features", vec![]),
        ],
        initializer,
        input: vec![value_info("x", &[1, 1, h, w])],
        output: vec![value_info("features", &[1, 1, out_h, out_w])],
        ..Default::default()
    };
    model(
        graph,
        &steering_metadata("single_channel_conv", h as usize, w as usize),
    )
}

/// A 1x1 convolution from one channel to `c` channels (weights `0.5 - 0.3 i`), optional bias,
/// then a ReLU: input `[1, 1, h, w]`, output `features`. For the graph-rewrite tests.
pub fn one_channel_expansion_model(h: i64, w: i64, c: i64, bias: Option<f32>) -> Vec<u8> {
    let weights: Vec<f32> = (0..c).map(|i| 0.5 - 0.3 * i as f32).collect();
    let mut inputs = vec!["x", "expand.weight"];
    let mut initializer = vec![f32_tensor("expand.weight", &[c, 1, 1, 1], &weights)];
    if let Some(b) = bias {
        inputs.push("expand.bias");
        initializer.push(f32_tensor("expand.bias", &[c], &vec![b; c as usize]));
    }
    let graph = pb::GraphProto {
        name: "synthetic_one_channel_expansion".to_string(),
        node: vec![
            node(
                "Conv",
                &inputs,
                "expand",
                vec![attr_ints("kernel_shape", &[1, 1]), attr_int("group", 1)],
            ),
            node("Relu", &["expand"], "features", vec![]),
        ],
        initializer,
        input: vec![value_info("x", &[1, 1, h, w])],
        output: vec![value_info("features", &[1, c, h, w])],
        ..Default::default()
    };
    model(
        graph,
        &steering_metadata("one_channel_expansion", h as usize, w as usize),
    )
}

/// Modified PilotNet's stem in small: a single-channel 5x5 stride-2 conv (padding 2), a 1x1
/// expansion to `c` channels with bias, a ReLU. Input `[1, 1, h, w]`, output `features`.
pub fn single_channel_stem_model(h: i64, w: i64, c: i64) -> Vec<u8> {
    let taps: Vec<f32> = (0..25).map(|i| 0.2 - 0.015 * i as f32).collect();
    let weights: Vec<f32> = (0..c).map(|i| 0.4 - 0.25 * i as f32).collect();
    let biases: Vec<f32> = (0..c).map(|i| 0.05 * i as f32).collect();
    let graph = pb::GraphProto {
        name: "synthetic_single_channel_stem".to_string(),
        node: vec![
            node(
                "Conv",
                &["x", "stem.weight"],
                "stem",
                vec![
                    attr_ints("kernel_shape", &[5, 5]),
                    attr_ints("strides", &[2, 2]),
                    attr_ints("pads", &[2, 2, 2, 2]),
                ],
            ),
            node(
                "Conv",
                &["stem", "expand.weight", "expand.bias"],
                "expand",
                vec![attr_ints("kernel_shape", &[1, 1])],
            ),
            node("Relu", &["expand"], "features", vec![]),
        ],
        initializer: vec![
            f32_tensor("stem.weight", &[1, 1, 5, 5], &taps),
            f32_tensor("expand.weight", &[c, 1, 1, 1], &weights),
            f32_tensor("expand.bias", &[c], &biases),
        ],
        input: vec![value_info("x", &[1, 1, h, w])],
        output: vec![value_info("features", &[1, c, h / 2, w / 2])],
        ..Default::default()
    };
    model(
        graph,
        &steering_metadata("single_channel_stem", h as usize, w as usize),
    )
}
