//! `bench --profile`: where tract spends its time on dualdrive's three models, next to
//! onnxruntime's own per-node profile, and what the options named in the issue (input facts,
//! layout, NNEF, quantisation / f16) change.
//!
//! Per model: the plan is built exactly as the runtime builds it (`inference::ModelFile::into_model`:
//! the ONNX proto, the input pinned to `f32` of the metadata's shape, `into_typed`, then
//! `into_optimized` for the plain plan, or `into_decluttered` + `conv_nhwc` + `declutter` +
//! `into_optimized` for the nhwc plan). Every node of the optimised plan is timed through
//! `SimpleState::run_plan_with_eval` (the hook tract's own `tract --profile` uses); each node's
//! median over the runs is attributed to the ONNX node it was lowered from (longest ONNX node name
//! that prefixes the plan node's name), so a convolution's im2col / pack / matmul pieces are
//! summed under "conv depthwise 3x3 s2" or "conv 1x1". onnxruntime's profiler
//! (`bench/ort_bench.py --profile`) gives its kernel times per node; its convolutions are
//! classified from their input and weight shapes the same way.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::Path;
#[cfg(test)]
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use serde_json::Value;
use tract_onnx::pb;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::plan::eval as tract_eval;

use crate::{Cli, Kind, Spec, Timing};

/// One node of an optimised tract plan with its measured times.
#[derive(Debug, Clone)]
pub struct NodeTime {
    pub id: usize,
    /// The plan node's name (derived from the ONNX node's).
    pub name: String,
    /// tract's operator name in the optimised plan (`OptMatMul`, `DepthWise`, ...).
    pub op: String,
    /// The class of the ONNX node it was lowered from ("conv 1x1", "relu", ...).
    pub source: String,
    /// The ONNX node it was lowered from (empty when none matches).
    pub source_node: String,
    /// Median time of one evaluation, µs.
    pub median_us: f64,
    /// Mean time of one evaluation, µs.
    pub mean_us: f64,
}

/// A group of nodes (by op kind, by source class, ...).
#[derive(Debug, Clone, PartialEq)]
pub struct Group {
    pub key: String,
    pub nodes: usize,
    pub us: f64,
    pub pct: f64,
}

/// Sums `us` over the items by `key`, biggest first, with each group's share of the total.
pub fn aggregate<T>(items: &[T], key: impl Fn(&T) -> String, us: impl Fn(&T) -> f64) -> Vec<Group> {
    let mut groups: HashMap<String, (usize, f64)> = HashMap::new();
    for item in items {
        let e = groups.entry(key(item)).or_default();
        e.0 += 1;
        e.1 += us(item).max(0.0);
    }
    let total: f64 = groups.values().map(|g| g.1).sum();
    let mut out: Vec<Group> = groups
        .into_iter()
        .map(|(key, (nodes, us))| Group {
            key,
            nodes,
            us,
            pct: if total > 0.0 { us / total * 100.0 } else { 0.0 },
        })
        .collect();
    out.sort_by(|a, b| b.us.total_cmp(&a.us).then_with(|| a.key.cmp(&b.key)));
    out
}

/// An ONNX convolution's geometry.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvGeom {
    pub out_ch: usize,
    pub in_ch: usize,
    pub group: usize,
    pub kernel: (usize, usize),
    pub stride: (usize, usize),
}

impl ConvGeom {
    /// "conv depthwise 3x3 s2", "conv 1x1", "conv dense 5x5 s2", "conv grouped 3x3".
    pub fn class(&self) -> String {
        let (kh, kw) = self.kernel;
        let stride = if self.stride == (1, 1) {
            String::new()
        } else {
            format!(" s{}", self.stride.0.max(self.stride.1))
        };
        if self.group > 1 && self.group == self.in_ch {
            format!("conv depthwise {kh}x{kw}{stride}")
        } else if self.group > 1 {
            format!("conv grouped {kh}x{kw}{stride}")
        } else if (kh, kw) == (1, 1) {
            format!("conv 1x1{stride}")
        } else {
            format!("conv dense {kh}x{kw}{stride}")
        }
    }

    /// From an input shape `[N, C, H, W]` and a weight shape `[O, C/g, kh, kw]` (what
    /// onnxruntime's profiler reports); the stride from the output shape when given.
    pub fn from_shapes(
        input: &[usize],
        weight: &[usize],
        output: Option<&[usize]>,
    ) -> Option<Self> {
        let (&[_, c, h, w], &[o, cg, kh, kw]) = (input, weight) else {
            return None;
        };
        let group = c.checked_div(cg).unwrap_or(1).max(1);
        let stride = match output {
            Some(&[_, _, oh, ow]) if oh > 0 && ow > 0 => ((h / oh).max(1), (w / ow).max(1)),
            _ => (1, 1),
        };
        Some(Self {
            out_ch: o,
            in_ch: c,
            group,
            kernel: (kh, kw),
            stride,
        })
    }
}

/// What the ONNX file says about each node: op type, class, convolution geometry.
#[derive(Debug, Clone, Default)]
pub struct OnnxNodes {
    /// node name → (op type, class, conv geometry).
    pub nodes: HashMap<String, (String, String, Option<ConvGeom>)>,
    /// Node names in the file's order.
    pub order: Vec<String>,
    /// node name → the node producing its first input.
    pub producer: HashMap<String, String>,
}

impl OnnxNodes {
    pub fn from_proto(proto: &pb::ModelProto) -> Self {
        let mut out = Self::default();
        let Some(graph) = proto.graph.as_ref() else {
            return out;
        };
        let dims: HashMap<&str, Vec<usize>> = graph
            .initializer
            .iter()
            .map(|t| {
                (
                    t.name.as_str(),
                    t.dims.iter().map(|&d| d.max(0) as usize).collect(),
                )
            })
            .collect();
        let mut made_by: HashMap<&str, String> = HashMap::new();
        for (ix, node) in graph.node.iter().enumerate() {
            let name = if node.name.is_empty() {
                format!("{}_{ix}", node.op_type)
            } else {
                node.name.clone()
            };
            if let Some(p) = node.input.first().and_then(|i| made_by.get(i.as_str())) {
                out.producer.insert(name.clone(), p.clone());
            }
            for o in &node.output {
                made_by.insert(o.as_str(), name.clone());
            }
            let ints = |key: &str| -> Option<Vec<i64>> {
                node.attribute
                    .iter()
                    .find(|a| a.name == key)
                    .map(|a| a.ints.clone())
            };
            let geom = (node.op_type == "Conv")
                .then(|| {
                    let w = node.input.get(1).and_then(|i| dims.get(i.as_str()))?;
                    let [o, cg, kh, kw] = w.as_slice() else {
                        return None;
                    };
                    let group = node
                        .attribute
                        .iter()
                        .find(|a| a.name == "group")
                        .map_or(1, |a| a.i.max(1) as usize);
                    let s = ints("strides").unwrap_or_default();
                    Some(ConvGeom {
                        out_ch: *o,
                        in_ch: cg * group,
                        group,
                        kernel: (*kh, *kw),
                        stride: (
                            s.first().copied().unwrap_or(1) as usize,
                            s.get(1).copied().unwrap_or(1) as usize,
                        ),
                    })
                })
                .flatten();
            let class = geom
                .as_ref()
                .map_or_else(|| node.op_type.to_lowercase(), ConvGeom::class);
            out.order.push(name.clone());
            out.nodes.insert(name, (node.op_type.clone(), class, geom));
        }
        out
    }

    /// The ONNX node a plan node was lowered from: the longest ONNX node name that equals the
    /// plan node's name or prefixes it followed by a separator ('.', '#', '-', '_').
    pub fn source_of(&self, plan_name: &str) -> Option<&str> {
        let mut best: Option<&str> = None;
        for name in self.nodes.keys() {
            let fits = plan_name == name
                || (plan_name.starts_with(name.as_str())
                    && plan_name[name.len()..].starts_with(['.', '#', '-', '_']));
            if fits && best.is_none_or(|b| b.len() < name.len()) {
                best = Some(name);
            }
        }
        best
    }

    /// The ONNX node and class a plan node's time belongs to. tract fuses a convolution's or
    /// Gemm's bias and ReLU into its matmul and names the fused node after the last ONNX node
    /// it absorbed (`.../Relu.low`): a matmul or depthwise plan node whose name comes from a
    /// Relu / Add / ... is walked back through the ONNX producers to the Conv or Gemm it
    /// computes, so its time counts for that convolution.
    pub fn class_of(&self, plan_name: &str, tract_op: &str) -> (String, String) {
        let Some(mut n) = self.source_of(plan_name) else {
            return (String::new(), "(tract-made)".to_string());
        };
        let computes = matches!(tract_op, "OptMatMul" | "DepthWiseConv" | "MatMul" | "Conv");
        let is_compute = |n: &str| matches!(self.nodes[n].0.as_str(), "Conv" | "Gemm" | "MatMul");
        if computes && !is_compute(n) {
            let mut cursor = n;
            for _ in 0..4 {
                let Some(p) = self.producer.get(cursor) else {
                    break;
                };
                cursor = p.as_str();
                if is_compute(cursor) {
                    n = cursor;
                    break;
                }
            }
        }
        (n.to_string(), self.nodes[n].1.clone())
    }
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[(v.len() - 1) / 2]
}

/// Times every node of `state`'s plan over `runs` runs (after `warmup`) with tract's per-node
/// evaluation hook. Each hooked run is followed by a plain `run`, so the hooked and unhooked
/// wall times (µs, returned) see the same machine load.
pub fn profile_state(
    state: &mut TypedSimpleState,
    input: &Tensor,
    onnx: &OnnxNodes,
    warmup: usize,
    runs: usize,
) -> Result<(Vec<NodeTime>, Vec<f64>, Vec<f64>)> {
    let mut samples: HashMap<usize, Vec<f64>> = HashMap::new();
    let mut walls = Vec::with_capacity(runs);
    let mut plain_walls = Vec::with_capacity(runs);
    for i in 0..warmup + runs {
        let record = i >= warmup;
        let t0 = Instant::now();
        state.run_plan_with_eval(
            tvec![input.clone().into_tvalue()],
            |ctx, st, node, inputs| {
                let t = Instant::now();
                let r = tract_eval(ctx, st, node, inputs);
                if record {
                    samples
                        .entry(node.id)
                        .or_default()
                        .push(t.elapsed().as_secs_f64() * 1e6);
                }
                r
            },
        )?;
        if record {
            walls.push(t0.elapsed().as_secs_f64() * 1e6);
        }
        let t1 = Instant::now();
        state.run(tvec![input.clone().into_tvalue()])?;
        if record {
            plain_walls.push(t1.elapsed().as_secs_f64() * 1e6);
        }
    }
    let model = state.model();
    let mut nodes = Vec::new();
    for (id, mut s) in samples {
        let node = model.node(id);
        let op = node.op().name().to_string();
        let (source_node, source) = onnx.class_of(&node.name, &op);
        let mean_us = s.iter().sum::<f64>() / s.len().max(1) as f64;
        nodes.push(NodeTime {
            id,
            name: node.name.clone(),
            op,
            source,
            source_node,
            median_us: median(&mut s),
            mean_us,
        });
    }
    nodes.sort_by_key(|n| n.id);
    Ok((nodes, walls, plain_walls))
}

/// Plain state.run timings (µs) of `runs` runs after `warmup`.
pub fn time_state(
    state: &mut TypedSimpleState,
    input: &Tensor,
    warmup: usize,
    runs: usize,
) -> Result<(Timing, Vec<f32>)> {
    for _ in 0..warmup {
        state.run(tvec![input.clone().into_tvalue()])?;
    }
    let mut us = Vec::with_capacity(runs);
    let mut last = TVec::new();
    for _ in 0..runs {
        let t = Instant::now();
        last = state.run(tvec![input.clone().into_tvalue()])?;
        us.push(t.elapsed().as_secs_f64() * 1e6);
    }
    let mut values = Vec::new();
    for v in &last {
        let t = v.cast_to::<f32>()?;
        values.extend_from_slice(t.try_as_plain_ram()?.as_slice::<f32>()?);
    }
    Ok((crate::timing(us), values))
}

/// The typed model exactly as `inference::ModelFile::into_model` builds it.
fn typed_model(proto: &pb::ModelProto, shape: &[usize]) -> Result<TypedModel> {
    tract_onnx::onnx()
        .model_for_proto_model(proto)?
        .with_input_fact(0, f32::fact(shape).into())?
        .into_typed()
}

fn plain_plan(typed: &TypedModel) -> Result<TypedSimpleState> {
    typed.clone().into_optimized()?.into_runnable()?.spawn()
}

/// The plain plan with our kernels substituted (what `inference::Model` runs on AVX-512, and
/// one of the start-up race's plans with AVX2).
fn kernels_plan(typed: &TypedModel) -> Result<TypedSimpleState> {
    selected_kernels_plan(typed, inference::kernels::Selection::All)
}

/// The plain plan with the kernels `selection` names substituted.
fn selected_kernels_plan(
    typed: &TypedModel,
    selection: inference::kernels::Selection,
) -> Result<TypedSimpleState> {
    let (model, done) = inference::kernels::substitute(typed, selection)?;
    anyhow::ensure!(!done.is_empty(), "no convolution our kernels compute");
    model.into_optimized()?.into_runnable()?.spawn()
}

/// The plain plan of the ONNX graph rewrites ([`inference::rewrite`]) alone.
fn onnx_rewrites_plan(proto: &pb::ModelProto, shape: &[usize]) -> Result<TypedSimpleState> {
    let mut proto = proto.clone();
    let done = inference::rewrite::apply(&mut proto);
    anyhow::ensure!(!done.is_empty(), "no ONNX rewrite applies");
    plain_plan(&typed_model(&proto, shape)?)
}

fn nhwc_decluttered(typed: &TypedModel) -> Result<TypedModel> {
    let mut model = typed.clone().into_decluttered()?;
    let t = tract_onnx::tract_core::transform::get_transform("conv_nhwc")?
        .ok_or_else(|| anyhow!("tract has no conv_nhwc transform"))?;
    t.transform(&mut model)?;
    model.declutter()?;
    Ok(model)
}

fn nhwc_plan(typed: &TypedModel) -> Result<TypedSimpleState> {
    nhwc_decluttered(typed)?
        .into_optimized()?
        .into_runnable()?
        .spawn()
}

/// Writes the decluttered model as NNEF (tar), reloads it and optimises the reloaded model
/// (with `nhwc`: the conv_nhwc transform on the reloaded model first; the transformed model
/// itself cannot be written, tract has no NNEF serializer for its `DepthWiseConv`).
fn nnef_plan(typed: &TypedModel, nhwc: bool, tar: &Path) -> Result<TypedSimpleState> {
    let decluttered = typed.clone().into_decluttered()?;
    let nnef = tract_nnef::nnef().with_onnx();
    let file = std::fs::File::create(tar).with_context(|| format!("create {}", tar.display()))?;
    nnef.write_to_tar(&decluttered, file)?;
    let reloaded = nnef.model_for_path(tar)?;
    let reloaded = if nhwc {
        nhwc_decluttered(&reloaded)?
    } else {
        reloaded
    };
    reloaded.into_optimized()?.into_runnable()?.spawn()
}

/// f32 → f16 for every node (tract's `f32_to_f16` transform), then optimised.
fn f16_plan(typed: &TypedModel) -> Result<TypedSimpleState> {
    let mut model = typed.clone().into_decluttered()?;
    let t = tract_onnx::tract_core::transform::get_transform("f32_to_f16")?
        .ok_or_else(|| anyhow!("tract has no f32_to_f16 transform"))?;
    t.transform(&mut model)?;
    model.into_optimized()?.into_runnable()?.spawn()
}

/// Dimensions of the optimised plan that are not plain numbers.
fn symbolic_facts(state: &TypedSimpleState) -> Vec<String> {
    let model = state.model();
    let mut out = Vec::new();
    for node in model.nodes() {
        for (slot, o) in node.outputs.iter().enumerate() {
            if o.fact.shape.as_concrete().is_none() {
                out.push(format!("{}#{slot} {:?}", node.name, o.fact.shape));
            }
        }
    }
    out
}

/// One onnxruntime node from its profiler.
#[derive(Debug, Clone)]
pub struct OrtNode {
    pub name: String,
    pub op: String,
    pub class: String,
    pub shapes: String,
    /// The first input's shape (onnxruntime pads channels to its NCHWc block, H and W stay).
    pub in_shape: Vec<usize>,
    pub us: f64,
}

fn shape_list(v: &Value) -> Vec<Vec<usize>> {
    v.as_array()
        .into_iter()
        .flatten()
        .filter_map(|m| m.as_object()?.values().next()?.as_array().cloned())
        .map(|a| {
            a.iter()
                .filter_map(Value::as_u64)
                .map(|d| d as usize)
                .collect()
        })
        .collect()
}

/// onnxruntime's per-node kernel times (µs per run) from `ort_bench.py --profile`.
pub fn ort_profile(
    python: &Path,
    model: &Path,
    input_file: &Path,
    shape: &[usize],
    warmup: usize,
    runs: usize,
    prefix: &Path,
) -> Result<(Vec<OrtNode>, f64, f64)> {
    let script = crate::workspace().join("bench").join("ort_bench.py");
    let shape_text = shape
        .iter()
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join(",");
    let out = Command::new(python)
        .arg(&script)
        .arg("--model")
        .arg(model)
        .arg("--input")
        .arg(input_file)
        .args(["--shape", &shape_text])
        .args(["--warmup", &warmup.to_string()])
        .args(["--iterations", &runs.to_string()])
        .arg("--profile")
        .arg(prefix)
        .env("OMP_NUM_THREADS", "1")
        .output()
        .with_context(|| format!("cannot run {}", python.display()))?;
    if !out.status.success() {
        bail!(
            "onnxruntime profile failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .ok_or_else(|| anyhow!("onnxruntime printed no result"))?;
    let v: Value = serde_json::from_str(line)?;
    let p = &v["profile"];
    let n_runs = p["runs"].as_f64().unwrap_or(1.0).max(1.0);
    let model_run = p["model_run_total_us"].as_f64().unwrap_or(f64::NAN) / n_runs;
    let mut nodes = Vec::new();
    for n in p["nodes"].as_array().into_iter().flatten() {
        let op = n["op"].as_str().unwrap_or("?").to_string();
        let ins = shape_list(&n["input_shapes"]);
        let outs = shape_list(&n["output_shapes"]);
        let class = if op.contains("Conv") && ins.len() >= 2 {
            ConvGeom::from_shapes(&ins[0], &ins[1], outs.first().map(Vec::as_slice))
                .map_or_else(|| op.to_lowercase(), |g| g.class())
        } else {
            match op.as_str() {
                "ReorderInput" | "ReorderOutput" => "layout (NCHWc reorder)".to_string(),
                other => other.to_lowercase(),
            }
        };
        let shapes = format!("{ins:?} -> {outs:?}");
        nodes.push(OrtNode {
            name: n["name"].as_str().unwrap_or("?").to_string(),
            op,
            class,
            shapes,
            in_shape: ins.first().cloned().unwrap_or_default(),
            us: n["total_us"].as_f64().unwrap_or(0.0) / n_runs,
        });
    }
    Ok((nodes, model_run, v["p50_us"].as_f64().unwrap_or(f64::NAN)))
}

/// Dynamic int8 quantisation of every Conv, the graph onnxruntime's `quantize_dynamic` makes
/// (no calibration data): `DynamicQuantizeLinear` on the input (u8, scale and zero point per
/// run), the weights per-tensor u8, `ConvInteger`, then `Cast` → `Mul` by the two scales → `Add`
/// of the float bias. Gemm stays f32. Written here with `onnx.helper` because onnxruntime's own
/// tool does not import in training/.venv (it needs `ml_dtypes` and onnx ≥ 1.13's
/// `onnx.reference`; the venv has the system onnx 1.12).
const QUANTIZE_PY: &str = r#"
import sys
import numpy as np
import onnx
from onnx import helper, numpy_helper, TensorProto
m = onnx.load(sys.argv[1])
g = m.graph
inits = {t.name: t for t in g.initializer}
nodes = []
for n in g.node:
    if n.op_type != "Conv" or n.input[1] not in inits:
        nodes.append(n)
        continue
    w = numpy_helper.to_array(inits[n.input[1]]).astype(np.float32)
    lo, hi = min(float(w.min()), 0.0), max(float(w.max()), 0.0)
    ws = (hi - lo) / 255.0 or 1.0
    wz = int(round(-lo / ws))
    wq = np.clip(np.round(w / ws) + wz, 0, 255).astype(np.uint8)
    p = n.name
    g.initializer.extend([
        numpy_helper.from_array(wq, p + "_wq"),
        numpy_helper.from_array(np.array(wz, dtype=np.uint8), p + "_wz"),
        numpy_helper.from_array(np.array(ws, dtype=np.float32), p + "_ws"),
    ])
    x = n.input[0]
    nodes.append(helper.make_node("DynamicQuantizeLinear", [x], [p + "_xq", p + "_xs", p + "_xz"], name=p + "_dq"))
    attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
    nodes.append(helper.make_node("ConvInteger", [p + "_xq", p + "_wq", p + "_xz", p + "_wz"], [p + "_yi"], name=p + "_ci", **attrs))
    nodes.append(helper.make_node("Cast", [p + "_yi"], [p + "_yf"], name=p + "_cast", to=TensorProto.FLOAT))
    nodes.append(helper.make_node("Mul", [p + "_xs", p + "_ws"], [p + "_s"], name=p + "_scale"))
    out = n.output[0]
    if len(n.input) > 2 and n.input[2]:
        b = numpy_helper.to_array(inits[n.input[2]]).astype(np.float32).reshape(1, -1, 1, 1)
        g.initializer.append(numpy_helper.from_array(b, p + "_b4"))
        nodes.append(helper.make_node("Mul", [p + "_yf", p + "_s"], [p + "_ys"], name=p + "_mul"))
        nodes.append(helper.make_node("Add", [p + "_ys", p + "_b4"], [out], name=p + "_bias"))
    else:
        nodes.append(helper.make_node("Mul", [p + "_yf", p + "_s"], [out], name=p + "_mul"))
del g.node[:]
g.node.extend(nodes)
onnx.save(m, sys.argv[2])
"#;

/// Writes the dynamically quantised copy of `model` to `out` (see [`QUANTIZE_PY`]).
fn quantize_dynamic(python: &Path, model: &Path, out: &Path) -> Result<()> {
    let code = QUANTIZE_PY;
    let o = Command::new(python)
        .args(["-c", code])
        .arg(model)
        .arg(out)
        .output()
        .context("cannot run python for quantize_dynamic")?;
    if !o.status.success() {
        bail!(
            "quantize_dynamic failed: {}",
            String::from_utf8_lossy(&o.stderr).trim()
        );
    }
    Ok(())
}

fn pct_table(md: &mut String, title: &str, groups: &[Group], limit: usize) {
    let _ = writeln!(md, "| {title} | nodes | µs/run | % |\n|---|---|---|---|");
    for g in groups.iter().take(limit) {
        let _ = writeln!(
            md,
            "| {} | {} | {:.1} | {:.1} |",
            g.key, g.nodes, g.us, g.pct
        );
    }
    if groups.len() > limit {
        let rest: f64 = groups[limit..].iter().map(|g| g.us).sum();
        let pct: f64 = groups[limit..].iter().map(|g| g.pct).sum();
        let _ = writeln!(
            md,
            "| ({} more) | | {rest:.1} | {pct:.1} |",
            groups.len() - limit
        );
    }
    md.push('\n');
}

fn ms3(t: &Timing) -> String {
    format!("{:.3}", t.p50_us / 1e3)
}

struct Variant {
    name: String,
    state: Option<TypedSimpleState>,
    error: Option<String>,
    best: Option<Timing>,
    diff: Option<f32>,
    /// Over 10x slower than plain in a short first pass: timed over 30 runs only.
    slow: bool,
}

/// `bench --profile`.
pub fn run(cli: &Cli) -> Result<()> {
    let out = crate::resolve_out(&cli.out);
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let scratch = crate::scratch_dir(&out)?;
    let python = if cli.python.exists() || cli.python.is_absolute() {
        cli.python.clone()
    } else {
        crate::workspace().join(&cli.python)
    };
    let runs = cli.profile_runs as usize;
    let iterations = cli.iterations as usize;
    let warmup = cli.warmup.unwrap_or((cli.iterations / 10).max(10)) as usize;
    let load_start = crate::loadavg();
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# tract vs onnxruntime: per-node profile and options\n\nGenerated by `target/release/bench --profile --profile-runs {runs} --iterations {iterations} --rounds {}`. \
         Load average at start: {load_start}. CPU: {}; flags: {}.\n",
        cli.rounds,
        cpu_model(),
        cpu_flags()
    );
    let specs: Vec<Spec> = [
        ("PilotNet", &cli.pilotnet, Kind::Steering),
        ("modified PilotNet", &cli.modified, Kind::Steering),
        ("detector", &cli.detector, Kind::Detector),
    ]
    .into_iter()
    .map(|(label, path, kind)| Spec {
        label,
        path: crate::resolve(path),
        kind,
        process: "",
        paper: None,
    })
    .collect();
    for spec in &specs {
        eprintln!("bench --profile: {}", spec.label);
        profile_model(
            cli, spec, &python, &scratch, warmup, runs, iterations, &mut md,
        )
        .with_context(|| format!("profiling {}", spec.label))?;
    }
    let _ = writeln!(md, "Load average at the end: {}.", crate::loadavg());
    let path = out.join("tract-profile.md");
    std::fs::write(&path, &md).with_context(|| format!("cannot write {}", path.display()))?;
    let _ = std::fs::remove_dir_all(&scratch);
    print!("{md}");
    eprintln!("bench --profile: wrote {}", path.display());
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn profile_model(
    cli: &Cli,
    spec: &Spec,
    python: &Path,
    scratch: &Path,
    warmup: usize,
    runs: usize,
    iterations: usize,
    md: &mut String,
) -> Result<()> {
    // The runtime's own load (steer-proc: plain; brake-proc: auto), for its plan choice, its
    // input (a mid-gray frame through the model's preprocessing) and a reference timing.
    let mut runtime = crate::load(spec)?;
    let runtime_plan = format!(
        "{}, graph rewrites: {}",
        runtime.plan_kind(),
        inference::describe_rewrites(runtime.rewrites())
    );
    let shape = runtime.metadata().input.shape();
    let (_, input_values, _) = crate::time_tract(&mut runtime, warmup as u64, 10)?;
    let input = Tensor::from_shape(&shape, &input_values)?;
    let input_file = scratch.join(format!("{}.f32", spec.label.replace(' ', "_")));
    let bytes: Vec<u8> = input_values.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(&input_file, bytes)?;

    let proto = tract_onnx::onnx().proto_model_for_path(&spec.path)?;
    let onnx = OnnxNodes::from_proto(&proto);
    let typed = typed_model(&proto, &shape)?;

    let _ = writeln!(
        md,
        "## {} (`{}`)\n\nRuntime plan: {runtime_plan}. ONNX nodes: {}.\n",
        spec.label,
        spec.path.display(),
        onnx.order.len()
    );

    // --- per-node profile, plain and nhwc.
    let mut plain = plain_plan(&typed)?;
    let symbolic = symbolic_facts(&plain);
    let _ = writeln!(
        md,
        "Input facts: the input is pinned to f32 {shape:?}; the optimised plan has {} nodes, {} output facts with symbolic dimensions{}.\n",
        plain.model().nodes().len(),
        symbolic.len(),
        if symbolic.is_empty() {
            String::new()
        } else {
            format!(" ({})", symbolic.join(", "))
        }
    );
    let (plain_nodes, plain_walls, plain_unhooked) =
        profile_state(&mut plain, &input, &onnx, warmup, runs)?;
    let mut nhwc = nhwc_plan(&typed)?;
    let (nhwc_nodes, nhwc_walls, nhwc_unhooked) =
        profile_state(&mut nhwc, &input, &onnx, warmup, runs)?;
    // Our kernels run AVX-512 or AVX2: elsewhere this plan is the portable fallback, still
    // profiled.
    let mut kernels = kernels_plan(&typed)?;
    let (kernels_nodes, kernels_walls, kernels_unhooked) =
        profile_state(&mut kernels, &input, &onnx, warmup, runs)?;

    let ort = ort_profile(
        python,
        &spec.path,
        &input_file,
        &shape,
        warmup,
        runs,
        &scratch.join(format!("ort-{}", spec.label.replace(' ', "_"))),
    );

    for (label, nodes, walls, unhooked) in [
        ("plain", &plain_nodes, &plain_walls, &plain_unhooked),
        ("nhwc", &nhwc_nodes, &nhwc_walls, &nhwc_unhooked),
        (
            "plain + dualdrive kernels",
            &kernels_nodes,
            &kernels_walls,
            &kernels_unhooked,
        ),
    ] {
        let sum: f64 = nodes.iter().map(|n| n.median_us).sum();
        let sum_mean: f64 = nodes.iter().map(|n| n.mean_us).sum();
        let hooked = crate::timing(walls.clone());
        let t = crate::timing(unhooked.clone());
        let _ = writeln!(
            md,
            "### tract, {label} plan ({} timed plan nodes, {runs} profiled runs)\n\nSum of per-node medians {sum:.1} µs (of means {sum_mean:.1} µs); hooked run p50 {:.1} µs; unhooked p50 {:.1} µs, run alternately with the hooked ones (sum of medians / unhooked p50 = {:.2}: the rest is the plan's own bookkeeping between nodes and the hook's).\n",
            nodes.len(),
            hooked.p50_us,
            t.p50_us,
            sum / t.p50_us
        );
        let by_source = aggregate(nodes, |n| n.source.clone(), |n| n.median_us);
        pct_table(md, "source op class", &by_source, 14);
        let by_op = aggregate(nodes, |n| n.op.clone(), |n| n.median_us);
        pct_table(md, "tract op", &by_op, 12);
        let by_both = aggregate(
            nodes,
            |n| format!("{} / {}", n.source, n.op),
            |n| n.median_us,
        );
        pct_table(md, "source class / tract op", &by_both, 14);
        let mut top = nodes.clone();
        top.sort_by(|a, b| b.median_us.total_cmp(&a.median_us));
        let _ = writeln!(
            md,
            "| top plan nodes | tract op | source | µs | % |\n|---|---|---|---|---|"
        );
        for n in top.iter().take(12) {
            let _ = writeln!(
                md,
                "| `{}` | {} | {} | {:.1} | {:.1} |",
                n.name,
                n.op,
                n.source,
                n.median_us,
                n.median_us / sum * 100.0
            );
        }
        md.push('\n');
    }

    // Per ONNX conv: geometry and the tract time attributed to it (plain plan).
    let mut per_source: HashMap<&str, f64> = HashMap::new();
    for n in &plain_nodes {
        *per_source.entry(n.source_node.as_str()).or_default() += n.median_us;
    }
    let mut per_source_nhwc: HashMap<&str, f64> = HashMap::new();
    for n in &nhwc_nodes {
        *per_source_nhwc.entry(n.source_node.as_str()).or_default() += n.median_us;
    }
    let mut per_source_kernels: HashMap<&str, f64> = HashMap::new();
    for n in &kernels_nodes {
        *per_source_kernels
            .entry(n.source_node.as_str())
            .or_default() += n.median_us;
    }
    let in_shapes: HashMap<String, Vec<usize>> = typed
        .nodes()
        .iter()
        .filter_map(|n| {
            let f = typed.outlet_fact(*n.inputs.first()?).ok()?;
            Some((n.name.clone(), f.shape.as_concrete()?.to_vec()))
        })
        .collect();
    let ort_nodes = ort.as_ref().ok().map(|o| &o.0);
    // onnxruntime's conv nodes in execution order, matched to the ONNX convs in order by class
    // and input height x width.
    let mut ort_convs: Vec<(Vec<usize>, String, f64, bool)> = ort_nodes
        .into_iter()
        .flatten()
        .filter(|n| n.op.contains("Conv"))
        .map(|n| {
            (
                n.in_shape.get(2..).unwrap_or_default().to_vec(),
                n.class.clone(),
                n.us,
                false,
            )
        })
        .collect();
    let _ = writeln!(
        md,
        "### convolutions (ONNX order)\n\n| ONNX node | class | in → out ch | group | input | tract plain µs | tract nhwc µs | plain + dualdrive kernels µs | onnxruntime µs |\n|---|---|---|---|---|---|---|---|---|"
    );
    for name in &onnx.order {
        let (_, class, geom) = &onnx.nodes[name];
        let Some(g) = geom else { continue };
        let input_shape = in_shapes.get(name).cloned().unwrap_or_default();
        let want = format!("{input_shape:?}");
        let hw = input_shape.get(2..).unwrap_or_default();
        let ort_us = ort_convs
            .iter_mut()
            .find(|c| !c.3 && &c.1 == class && c.0 == hw)
            .map(|c| {
                c.3 = true;
                c.2
            });
        let _ = writeln!(
            md,
            "| `{name}` | {class} | {} → {} | {} | {want} | {:.1} | {:.1} | {:.1} | {} |",
            g.in_ch,
            g.out_ch,
            g.group,
            per_source.get(name.as_str()).copied().unwrap_or(0.0),
            per_source_nhwc.get(name.as_str()).copied().unwrap_or(0.0),
            per_source_kernels
                .get(name.as_str())
                .copied()
                .unwrap_or(0.0),
            ort_us.map_or("?".to_string(), |u| format!("{u:.1}"))
        );
    }
    md.push('\n');

    match &ort {
        Ok((nodes, model_run, p50)) => {
            let sum: f64 = nodes.iter().map(|n| n.us).sum();
            let _ = writeln!(
                md,
                "### onnxruntime profiler ({} nodes after its fusions, {runs} profiled runs)\n\nSum of kernel times {sum:.1} µs/run; its model_run {model_run:.1} µs/run with profiling on; unprofiled p50 {p50:.1} µs (Python timer). Percentages are of the kernel sum.\n",
                nodes.len()
            );
            pct_table(
                md,
                "op class",
                &aggregate(nodes, |n| n.class.clone(), |n| n.us),
                14,
            );
            pct_table(
                md,
                "onnxruntime op",
                &aggregate(nodes, |n| n.op.clone(), |n| n.us),
                10,
            );
            let mut top = nodes.clone();
            top.sort_by(|a, b| b.us.total_cmp(&a.us));
            let _ = writeln!(
                md,
                "| top onnxruntime nodes | op | class | shapes | µs | % |\n|---|---|---|---|---|---|"
            );
            for n in top.iter().take(10) {
                let _ = writeln!(
                    md,
                    "| `{}` | {} | {} | {} | {:.1} | {:.1} |",
                    n.name,
                    n.op,
                    n.class,
                    n.shapes.replace('|', "/"),
                    n.us,
                    n.us / sum * 100.0
                );
            }
            md.push('\n');
        }
        Err(e) => {
            let _ = writeln!(md, "onnxruntime profile: {e:#}\n");
        }
    }

    // --- options, timed alternately with onnxruntime.
    let reference = time_state(&mut plain, &input, warmup, 5)?.1;
    let mut variants: Vec<Variant> = Vec::new();
    let mut add = |name: &str, built: Result<TypedSimpleState>| {
        let (state, error) = match built {
            Ok(s) => (Some(s), None),
            Err(e) => (None, Some(format!("{e:#}"))),
        };
        variants.push(Variant {
            name: name.to_string(),
            state,
            error,
            best: None,
            diff: None,
            slow: false,
        });
    };
    add("plain (into_optimized)", Ok(plain));
    add("nhwc (conv_nhwc)", Ok(nhwc));
    add(
        "plain + dualdrive kernels (inference::kernels)",
        Ok(kernels),
    );
    add(
        "plain + our depthwise kernels only (Selection::DepthwiseOnly)",
        selected_kernels_plan(&typed, inference::kernels::Selection::DepthwiseOnly),
    );
    add(
        "plain + ONNX rewrites (inference::rewrite)",
        onnx_rewrites_plan(&proto, &shape),
    );
    let tar = scratch.join(format!("{}.nnef.tar", spec.label.replace(' ', "_")));
    add("NNEF round trip, plain", nnef_plan(&typed, false, &tar));
    let tar_size = std::fs::metadata(&tar).map(|m| m.len()).unwrap_or(0);
    add(
        "NNEF round trip, then conv_nhwc",
        nnef_plan(&typed, true, &scratch.join("nhwc.nnef.tar")),
    );
    add("f16 (f32_to_f16)", f16_plan(&typed));
    let q_path = scratch.join(format!("{}.int8.onnx", spec.label.replace(' ', "_")));
    let quant = quantize_dynamic(python, &spec.path, &q_path);
    let q_built = quant.as_ref().map_err(|e| anyhow!("{e:#}")).and_then(|()| {
        let p = tract_onnx::onnx().proto_model_for_path(&q_path)?;
        plain_plan(&typed_model(&p, &shape)?)
    });
    add(
        "int8 dynamic (DynamicQuantizeLinear + ConvInteger)",
        q_built,
    );
    let mut runtime_best: Option<Timing> = None;
    let mut ort_best: Option<Timing> = None;
    let mut ort_q_best: Option<Timing> = None;
    let mut ort_note = None;
    let q_spec = Spec {
        label: "int8",
        path: q_path.clone(),
        kind: spec.kind,
        process: "",
        paper: None,
    };
    let keep = |best: &mut Option<Timing>, t: Timing| {
        if best.as_ref().is_none_or(|b| t.p50_us < b.p50_us) {
            *best = Some(t);
        }
    };
    // A first, short pass: which variants are slow (f16 / int8 here run in milliseconds).
    let plain_p50 = crate::timing(plain_unhooked.clone()).p50_us;
    for v in &mut variants {
        if let Some(state) = v.state.as_mut() {
            let x = if v.name.starts_with("f16") {
                input.cast_to::<f16>()?.into_owned()
            } else {
                input.clone()
            };
            if let Ok((t, _)) = time_state(state, &x, 1, 3) {
                v.slow = t.p50_us > 10.0 * plain_p50;
            }
        }
    }
    for _ in 0..cli.rounds {
        let (t, _, _) = crate::time_tract(&mut runtime, warmup as u64, iterations as u64)?;
        keep(&mut runtime_best, t);
        for v in &mut variants {
            let Some(state) = v.state.as_mut() else {
                continue;
            };
            let x = if v.name.starts_with("f16") {
                input.cast_to::<f16>()?.into_owned()
            } else {
                input.clone()
            };
            // Variants already measured over 10x slower than plain get 30 runs, not hundreds.
            let (w, n) = if v.slow {
                (2, iterations.min(30))
            } else {
                (warmup, iterations)
            };
            match time_state(state, &x, w, n) {
                Ok((t, values)) => {
                    v.diff = Some(inference::model::max_abs_diff(&reference, &values));
                    keep(&mut v.best, t);
                }
                Err(e) => {
                    v.error = Some(format!("{e:#}"));
                    v.state = None;
                }
            }
        }
        match crate::time_ort(cli, spec, &input_values, &shape, warmup as u64, scratch) {
            Ok((t, _)) => keep(&mut ort_best, t),
            Err(e) => ort_note = Some(format!("{e:#}")),
        }
        if quant.is_ok() {
            match crate::time_ort(cli, &q_spec, &input_values, &shape, warmup as u64, scratch) {
                Ok((t, _)) => keep(&mut ort_q_best, t),
                Err(e) => ort_note = Some(format!("int8: {e:#}")),
            }
        }
    }
    let op_list = |st: &TypedSimpleState| -> Vec<String> {
        let m = st.model();
        st.plan()
            .order_without_consts()
            .iter()
            .map(|&i| m.node(i).op().name().to_string())
            .collect()
    };
    let same_plan = match (variants[0].state.as_ref(), variants[2].state.as_ref()) {
        (Some(a), Some(b)) => Some(op_list(a) == op_list(b)),
        _ => None,
    };
    let ort_p50 = ort_best.as_ref().map_or(f64::NAN, |t| t.p50_us);
    let _ = writeln!(
        md,
        "### options (p50 over {iterations} runs, best of {} rounds; tract and onnxruntime timed alternately)\n\n| variant | p50 ms | p99 ms | / onnxruntime f32 p50 | runs | max abs diff vs plain |\n|---|---|---|---|---|---|",
        cli.rounds
    );
    if let Some(t) = &runtime_best {
        let _ = writeln!(
            md,
            "| runtime (`inference::Model`, {runtime_plan}) | {} | {:.3} | {:.2}x | {} | – |",
            ms3(t),
            t.p99_us / 1e3,
            t.p50_us / ort_p50,
            t.n
        );
    }
    for v in &variants {
        match (&v.best, &v.error) {
            (Some(t), _) => {
                let _ = writeln!(
                    md,
                    "| {} | {} | {:.3} | {:.2}x | {} | {} |",
                    v.name,
                    ms3(t),
                    t.p99_us / 1e3,
                    t.p50_us / ort_p50,
                    t.n,
                    v.diff.map_or("–".to_string(), |d| format!("{d:.2e}"))
                );
            }
            (None, e) => {
                let e = e
                    .clone()
                    .unwrap_or_default()
                    .replace('|', "/")
                    .replace('\n', " ");
                let _ = writeln!(md, "| {} | failed: {} | | | | |", v.name, truncate(&e, 300));
            }
        }
    }
    match &ort_best {
        Some(t) => {
            let _ = writeln!(
                md,
                "| onnxruntime f32 (reference) | {} | {:.3} | 1.00x | {} | – |",
                ms3(t),
                t.p99_us / 1e3,
                t.n
            );
        }
        None => {
            let _ = writeln!(
                md,
                "| onnxruntime f32 | {} | | | | |",
                ort_note.clone().unwrap_or_default()
            );
        }
    }
    if let Some(t) = &ort_q_best {
        let _ = writeln!(
            md,
            "| onnxruntime int8 dynamic | {} | {:.3} | {:.2}x | {} | – |",
            ms3(t),
            t.p99_us / 1e3,
            t.p50_us / ort_p50,
            t.n
        );
    } else if let Err(e) = &quant {
        let _ = writeln!(
            md,
            "| onnxruntime int8 dynamic | {} | | | | |",
            truncate(&format!("{e:#}"), 200)
        );
    }
    let _ = writeln!(
        md,
        "\nNNEF tar of the decluttered plain model: {tar_size} bytes; the plan optimised from the reloaded NNEF runs {} op sequence as the plain plan.\n",
        match same_plan {
            Some(true) => "the same",
            Some(false) => "a different",
            None => "(not compared)",
        }
    );
    Ok(())
}

fn truncate(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        format!("{}…", s.chars().take(n).collect::<String>())
    }
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .unwrap_or_default()
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split(':').nth(1))
        .map_or("?".to_string(), |s| s.trim().to_string())
}

fn cpu_flags() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let flags: Vec<&str> = info
        .lines()
        .find(|l| l.starts_with("flags"))
        .map(|l| l.split_whitespace().collect())
        .unwrap_or_default();
    [
        "avx2",
        "fma",
        "f16c",
        "avx512f",
        "avx512_vnni",
        "avx512_bf16",
        "avx512_fp16",
        "avx_vnni",
        "amx_tile",
    ]
    .iter()
    .map(|f| format!("{f} {}", if flags.contains(f) { "yes" } else { "no" }))
    .collect::<Vec<_>>()
    .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model_path(name: &str) -> PathBuf {
        crate::workspace().join("models").join(name)
    }

    #[test]
    fn conv_classes() {
        let dw = ConvGeom::from_shapes(&[1, 64, 30, 40], &[64, 1, 3, 3], Some(&[1, 64, 15, 20]));
        assert_eq!(dw.unwrap().class(), "conv depthwise 3x3 s2");
        let pw = ConvGeom::from_shapes(&[1, 64, 30, 40], &[128, 64, 1, 1], Some(&[1, 128, 30, 40]));
        assert_eq!(pw.unwrap().class(), "conv 1x1");
        let dense =
            ConvGeom::from_shapes(&[1, 1, 120, 160], &[24, 1, 5, 5], Some(&[1, 24, 58, 78]));
        assert_eq!(dense.unwrap().class(), "conv dense 5x5 s2");
    }

    #[test]
    fn aggregate_sums_to_100_and_sorts() {
        let items = [("a", 1.0), ("b", 3.0), ("a", 2.0), ("c", -1.0)];
        let g = aggregate(&items, |i| i.0.to_string(), |i| i.1);
        assert_eq!(g[0].key, "a");
        assert_eq!(g[0].nodes, 2);
        assert!((g.iter().map(|g| g.pct).sum::<f64>() - 100.0).abs() < 1e-9);
        assert!(g.iter().all(|g| g.us >= 0.0));
    }

    #[test]
    fn profile_of_modified_pilotnet_covers_the_graph() {
        let path = model_path("pilotnet_modified.onnx");
        let proto = tract_onnx::onnx()
            .proto_model_for_path(&path)
            .expect("read");
        let onnx = OnnxNodes::from_proto(&proto);
        let convs = onnx.nodes.values().filter(|n| n.0 == "Conv").count();
        assert_eq!(convs, 12);
        let typed = typed_model(&proto, &[1, 1, 120, 160]).expect("typed");
        let mut state = plain_plan(&typed).expect("plan");
        assert!(symbolic_facts(&state).is_empty());
        let input = Tensor::zero::<f32>(&[1, 1, 120, 160]).unwrap();
        let (nodes, walls, unhooked) =
            profile_state(&mut state, &input, &onnx, 2, 5).expect("profile");
        assert_eq!((walls.len(), unhooked.len()), (5, 5));
        assert!(!nodes.is_empty());
        assert!(nodes
            .iter()
            .all(|n| n.median_us >= 0.0 && n.mean_us >= 0.0 && !n.op.is_empty()));
        // Every plan node is timed, and every ONNX Conv/Gemm is found behind some plan node.
        let timed = state.plan().order_without_consts().len();
        assert_eq!(nodes.len(), timed);
        for (name, (op, _, _)) in &onnx.nodes {
            if op == "Conv" || op == "Gemm" {
                assert!(
                    nodes.iter().any(|n| &n.source_node == name),
                    "{name} has no plan node"
                );
            }
        }
        let groups = aggregate(&nodes, |n| n.source.clone(), |n| n.median_us);
        let pct: f64 = groups.iter().map(|g| g.pct).sum();
        assert!((pct - 100.0).abs() < 1e-6, "{pct}");
        assert!(groups.iter().any(|g| g.key.starts_with("conv depthwise")));
        assert!(groups.iter().any(|g| g.key == "conv 1x1"));
    }
}
