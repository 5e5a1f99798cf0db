//! Loading an ONNX model with tract, checking it against what the caller expects, and running it
//! with a reused state.
//!
//! Loading is two steps so a caller can derive its expectations from the metadata (brake-proc
//! computes the anchor count from `dualdrive.anchors`): [`ModelFile::read`] decodes the protobuf
//! and parses the metadata; [`ModelFile::into_model`] checks the shapes, pins the input to batch 1,
//! optimises the plan once and returns a [`Model`] ready to run.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use tract_onnx::pb;
use tract_onnx::prelude::*;

use crate::kernels;
use crate::metadata::{MetadataError, ModelMetadata, Task};
use crate::rewrite::{self, Rewritten};

/// Why a model file cannot be used; always names the file.
#[derive(Debug, thiserror::Error)]
#[error("model {}: {kind}", path.display())]
pub struct LoadError {
    pub path: PathBuf,
    pub kind: LoadErrorKind,
}

/// What is wrong with the model file.
#[derive(Debug, thiserror::Error)]
pub enum LoadErrorKind {
    #[error("file not found")]
    NotFound,
    #[error("cannot read the file: {0}")]
    Read(std::io::Error),
    #[error("file is empty (0 bytes), expected an ONNX protobuf")]
    Empty,
    #[error("not a valid ONNX protobuf (truncated or corrupt file?): {0}")]
    Decode(String),
    #[error("the protobuf holds no ONNX graph (not an ONNX model, or corrupt bytes)")]
    NoGraph,
    #[error("{0}")]
    Metadata(#[from] MetadataError),
    #[error("model has {found} inputs, expected exactly 1")]
    InputCount { found: usize },
    #[error("input {name:?} has element type {found}, expected float32")]
    InputType { name: String, found: String },
    #[error(
        "input {name:?} has shape {found}, but metadata dualdrive.input_shape declares {expected}"
    )]
    InputShape {
        name: String,
        expected: String,
        found: String,
    },
    #[error("tract cannot build the graph (corrupt or unsupported model): {0}")]
    Graph(String),
    #[error("tract cannot type the graph with input {input}: {detail}")]
    Typing { input: String, detail: String },
    #[error("model has {found_count} output(s) {found}, expected {expected_count}: {expected}")]
    OutputCount {
        expected_count: usize,
        expected: String,
        found_count: usize,
        found: String,
    },
    #[error("model has no output named {name:?} (outputs: {found})")]
    MissingOutput { name: String, found: String },
    #[error("output {name:?} has shape {found}, expected {expected}")]
    OutputShape {
        name: String,
        expected: String,
        found: String,
    },
    #[error("metadata dualdrive.task is {found:?}, expected {expected:?}")]
    Task { expected: Task, found: Task },
    #[error("cannot optimise the plan: {0}")]
    Optimise(String),
}

/// Why a run failed.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("model {model}: tract run failed: {detail}")]
    Tract { model: String, detail: String },
    #[error(
        "model {model}: output {index} is not a plain f32 tensor of {expected} values: {detail}"
    )]
    Output {
        model: String,
        index: usize,
        expected: usize,
        detail: String,
    },
}

/// One output the caller needs.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpectedOutput {
    /// Matched by name when given, else by position.
    pub name: Option<String>,
    pub shape: Vec<usize>,
}

/// What the caller needs the model to be.
#[derive(Debug, Clone, PartialEq)]
pub struct Expect {
    pub task: Task,
    /// In the order [`Model::output`] indexes them.
    pub outputs: Vec<ExpectedOutput>,
}

impl Expect {
    /// A steering model: one `[1, 1]` output.
    pub fn steering() -> Self {
        Self {
            task: Task::Steering,
            outputs: vec![ExpectedOutput {
                name: None,
                shape: vec![1, 1],
            }],
        }
    }
}

/// How the plan is optimised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Optimisation {
    /// tract's default `into_optimized`.
    Plain,
    /// The `conv_nhwc` transform on the decluttered model, then `into_optimized`; checked against
    /// the plain plan on a test input, falling back to plain when they disagree.
    ConvNhwc,
    /// Build several plans, check they agree, keep the fastest (measured at start): plain and
    /// `conv_nhwc`, and - where our kernels run with AVX2 but are not always substituted
    /// ([`crate::kernels::available`], not [`crate::kernels::always_substituted`]) and the
    /// rewrites are on - plain with all our kernels and plain with our depthwise kernels only.
    Auto,
}

impl Optimisation {
    /// The default of both model processes: [`Optimisation::Plain`] where our AVX-512 kernels
    /// run ([`crate::kernels::always_substituted`]; measured there plain + kernels is the
    /// fastest plan for all three shipped models, and a start-up race on a busy machine can
    /// pick wrong), [`Optimisation::Auto`] elsewhere: there the fastest plan depends on the
    /// model and the load (on an AVX2-only CPU, sessions 17-18: our kernels for modified
    /// PilotNet and the detector, our kernels or plain for PilotNet - within noise; without
    /// our kernels channels-last for PilotNet and the detector, docs/bench/s15-avx2-machine).
    pub fn for_this_cpu() -> Self {
        if kernels::always_substituted() {
            Optimisation::Plain
        } else {
            Optimisation::Auto
        }
    }
}

/// Which load-time graph changes [`ModelFile::into_model_with`] makes (each is checked
/// against the unchanged plan before it is used).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rewrites {
    /// Our kernels ([`crate::kernels`]) where the CPU has AVX-512, else the ONNX rewrites of
    /// [`crate::rewrite`] (and with [`Optimisation::Auto`] on an AVX2 CPU our kernels as
    /// contenders in the race). The default.
    Apply,
    /// Only the ONNX rewrites of [`crate::rewrite`] (tract's kernels throughout).
    OnnxOnly,
    /// The graph as the file has it.
    Skip,
}

/// A decoded model file with its metadata, not yet checked against shapes.
pub struct ModelFile {
    path: PathBuf,
    proto: pb::ModelProto,
    metadata: ModelMetadata,
}

fn shape_text(dims: &[impl std::fmt::Display]) -> String {
    let items: Vec<String> = dims.iter().map(|d| d.to_string()).collect();
    format!("[{}]", items.join(","))
}

/// The dimensions of a value's declared tensor type: a number, a symbol name, or "?".
fn proto_dims(info: &pb::ValueInfoProto) -> Option<(i32, Vec<String>)> {
    use pb::tensor_shape_proto::dimension::Value;
    let pb::type_proto::Value::TensorType(tensor) = info.r#type.as_ref()?.value.as_ref()?;
    let dims = tensor
        .shape
        .as_ref()?
        .dim
        .iter()
        .map(|d| match &d.value {
            Some(Value::DimValue(v)) => v.to_string(),
            Some(Value::DimParam(p)) if !p.is_empty() => p.clone(),
            _ => "?".to_string(),
        })
        .collect();
    Some((tensor.elem_type, dims))
}

impl ModelFile {
    /// Reads and decodes the file and parses its metadata.
    pub fn read(path: impl AsRef<Path>) -> Result<Self, LoadError> {
        let path = path.as_ref().to_path_buf();
        let fail = |kind| LoadError {
            path: path.clone(),
            kind,
        };
        let bytes = std::fs::read(&path).map_err(|e| {
            fail(match e.kind() {
                std::io::ErrorKind::NotFound => LoadErrorKind::NotFound,
                _ => LoadErrorKind::Read(e),
            })
        })?;
        if bytes.is_empty() {
            return Err(fail(LoadErrorKind::Empty));
        }
        let proto = onnx()
            .proto_model_for_read(&mut bytes.as_slice())
            .map_err(|e| fail(LoadErrorKind::Decode(format!("{e:#}"))))?;
        let graph = proto
            .graph
            .as_ref()
            .ok_or_else(|| fail(LoadErrorKind::NoGraph))?;
        if graph.node.is_empty() || graph.output.is_empty() {
            return Err(fail(LoadErrorKind::NoGraph));
        }
        let raw: BTreeMap<String, String> = proto
            .metadata_props
            .iter()
            .map(|e| (e.key.clone(), e.value.clone()))
            .collect();
        let metadata = ModelMetadata::parse(raw).map_err(|e| fail(e.into()))?;
        Ok(Self {
            path,
            proto,
            metadata,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn metadata(&self) -> &ModelMetadata {
        &self.metadata
    }

    fn fail(&self, kind: LoadErrorKind) -> LoadError {
        LoadError {
            path: self.path.clone(),
            kind,
        }
    }

    /// Checks the input against the metadata: one float input whose declared shape matches
    /// `dualdrive.input_shape` (symbolic dimensions, e.g. a dynamic batch, are allowed: the
    /// input is pinned to the metadata's shape).
    fn check_input(&self) -> Result<(), LoadError> {
        let Some(graph) = self.proto.graph.as_ref() else {
            return Err(self.fail(LoadErrorKind::NoGraph));
        };
        let initializers: HashSet<&str> =
            graph.initializer.iter().map(|t| t.name.as_str()).collect();
        let inputs: Vec<&pb::ValueInfoProto> = graph
            .input
            .iter()
            .filter(|i| !initializers.contains(i.name.as_str()))
            .collect();
        let [input] = inputs.as_slice() else {
            return Err(self.fail(LoadErrorKind::InputCount {
                found: inputs.len(),
            }));
        };
        let expected = self.metadata.input.shape();
        let Some((elem_type, dims)) = proto_dims(input) else {
            // No declared type: tract's typing with the pinned fact decides.
            return Ok(());
        };
        if elem_type != pb::tensor_proto::DataType::Float as i32 {
            let found = pb::tensor_proto::DataType::try_from(elem_type)
                .map(|t| format!("{t:?}"))
                .unwrap_or_else(|_| format!("code {elem_type}"));
            return Err(self.fail(LoadErrorKind::InputType {
                name: input.name.clone(),
                found,
            }));
        }
        let fits = dims.len() == expected.len()
            && dims
                .iter()
                .zip(expected)
                .all(|(d, e)| d.parse::<usize>().map_or(true, |d| d == e));
        if !fits {
            return Err(self.fail(LoadErrorKind::InputShape {
                name: input.name.clone(),
                expected: shape_text(&expected),
                found: shape_text(&dims),
            }));
        }
        Ok(())
    }

    /// The outputs as the file declares them: `"name [d0,d1,...]"` (`?` for unknown dimensions).
    pub fn declared_outputs(&self) -> Vec<String> {
        self.proto
            .graph
            .as_ref()
            .map(|g| {
                g.output
                    .iter()
                    .map(|o| match proto_dims(o) {
                        Some((_, dims)) => format!("{} {}", o.name, shape_text(&dims)),
                        None => format!("{} [?]", o.name),
                    })
                    .collect()
            })
            .unwrap_or_default()
    }

    fn output_names(&self) -> Vec<String> {
        self.proto
            .graph
            .as_ref()
            .map(|g| g.output.iter().map(|o| o.name.clone()).collect())
            .unwrap_or_default()
    }

    /// Checks shapes, pins the input to batch 1, applies the graph rewrites, optimises and
    /// prepares a reusable state.
    pub fn into_model(
        self,
        expect: &Expect,
        optimisation: Optimisation,
    ) -> Result<Model, LoadError> {
        self.into_model_with(expect, optimisation, Rewrites::Apply)
    }

    /// The input pinned to the metadata's shape, typed.
    fn typed(&self, proto: &pb::ModelProto) -> Result<TypedModel, LoadError> {
        let input_shape = self.metadata.input.shape();
        let inference = onnx()
            .model_for_proto_model(proto)
            .map_err(|e| self.fail(LoadErrorKind::Graph(format!("{e:#}"))))?;
        inference
            .with_input_fact(0, f32::fact(input_shape).into())
            .and_then(|m| m.into_typed())
            .map_err(|e| {
                self.fail(LoadErrorKind::Typing {
                    input: shape_text(&input_shape),
                    detail: format!("{e:#}"),
                })
            })
    }

    /// The rewritten model when a rewrite applies and its plain plan agrees with the original's
    /// on a probe input; otherwise the original (a warning says why). With
    /// [`Rewrites::Apply`] on a CPU with AVX-512 that is our kernels substituted into the typed
    /// graph ([`crate::kernels`]); elsewhere, or with [`Rewrites::OnnxOnly`], the ONNX graph
    /// rewrites of [`crate::rewrite`].
    fn rewritten(&self, original: TypedModel, rewrites: Rewrites) -> (TypedModel, Vec<Rewritten>) {
        let use_kernels = match rewrites {
            Rewrites::Skip => return (original, Vec::new()),
            Rewrites::Apply => kernels::always_substituted(),
            Rewrites::OnnxOnly => false,
        };
        if use_kernels {
            match kernels::substitute(&original, kernels::Selection::All) {
                Ok((_, done)) if done.is_empty() => {}
                Ok((candidate, done)) => return self.verified(original, candidate, done),
                Err(e) => {
                    tracing::warn!(model = %self.path.display(), error = %format!("{e:#}"), "cannot substitute our kernels, trying the ONNX rewrites");
                }
            }
        }
        let mut proto = self.proto.clone();
        let done = rewrite::apply(&mut proto);
        if done.is_empty() {
            return (original, done);
        }
        match self.typed(&proto) {
            Ok(candidate) => self.verified(original, candidate, done),
            Err(e) => {
                tracing::warn!(model = %self.path.display(), error = %e, "rewritten graph does not type, using the original");
                (original, Vec::new())
            }
        }
    }

    /// `candidate` when its plain plan's outputs match `original`'s on a probe input within
    /// 1e-5 of the output scale, else `original`.
    fn verified(
        &self,
        original: TypedModel,
        candidate: TypedModel,
        done: Vec<Rewritten>,
    ) -> (TypedModel, Vec<Rewritten>) {
        let input = probe_input(&self.metadata.input.shape());
        let outputs = |m: &TypedModel| -> TractResult<Vec<f32>> {
            let mut state = m.clone().into_optimized()?.into_runnable()?.spawn()?;
            Ok(time_runs(&mut state, &input, 1)?.0)
        };
        match (outputs(&original), outputs(&candidate)) {
            (Ok(reference), Ok(found)) => {
                let diff = max_abs_diff(&reference, &found);
                let scale = reference.iter().fold(1.0f32, |m, v| m.max(v.abs()));
                if diff <= 1e-5 * scale {
                    tracing::debug!(
                        max_abs_diff = diff,
                        "rewritten graph agrees with the original"
                    );
                    (candidate, done)
                } else {
                    tracing::warn!(model = %self.path.display(), max_abs_diff = diff, "rewritten graph disagrees with the original, using the original");
                    (original, Vec::new())
                }
            }
            (Err(e), _) | (_, Err(e)) => {
                tracing::warn!(model = %self.path.display(), error = %format!("{e:#}"), "cannot check the rewritten graph, using the original");
                (original, Vec::new())
            }
        }
    }

    /// [`ModelFile::into_model`] with the graph rewrites on or off (bench times both).
    pub fn into_model_with(
        self,
        expect: &Expect,
        optimisation: Optimisation,
        rewrites: Rewrites,
    ) -> Result<Model, LoadError> {
        self.check_input()?;
        let input_shape = self.metadata.input.shape();
        let names = self.output_names();
        let typed = self.typed(&self.proto)?;
        let found: Vec<(String, String, Option<Vec<usize>>)> = (0..typed.outputs.len())
            .map(|i| {
                let name = names.get(i).cloned().unwrap_or_else(|| format!("#{i}"));
                let fact = typed.output_fact(i).ok();
                let text = fact.map_or("?".to_string(), |f| shape_text(&f.shape.to_tvec()));
                let concrete = fact.and_then(|f| f.shape.as_concrete().map(<[usize]>::to_vec));
                (name, text, concrete)
            })
            .collect();
        let describe_found = || {
            found
                .iter()
                .map(|(n, s, _)| format!("{n} {s}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        if found.len() != expect.outputs.len() {
            let expected = expect
                .outputs
                .iter()
                .map(|o| {
                    format!(
                        "{} {}",
                        o.name.as_deref().unwrap_or("output"),
                        shape_text(&o.shape)
                    )
                })
                .collect::<Vec<_>>()
                .join(", ");
            return Err(self.fail(LoadErrorKind::OutputCount {
                expected_count: expect.outputs.len(),
                expected,
                found_count: found.len(),
                found: describe_found(),
            }));
        }
        let mut output_index = Vec::with_capacity(expect.outputs.len());
        for (position, wanted) in expect.outputs.iter().enumerate() {
            let index = match &wanted.name {
                Some(name) => found
                    .iter()
                    .position(|(n, _, _)| n == name)
                    .ok_or_else(|| {
                        self.fail(LoadErrorKind::MissingOutput {
                            name: name.clone(),
                            found: describe_found(),
                        })
                    })?,
                None => position,
            };
            let (name, text, concrete) = &found[index];
            if concrete.as_deref() != Some(wanted.shape.as_slice()) {
                return Err(self.fail(LoadErrorKind::OutputShape {
                    name: name.clone(),
                    expected: shape_text(&wanted.shape),
                    found: text.clone(),
                }));
            }
            output_index.push(index);
        }
        if self.metadata.task != expect.task {
            return Err(self.fail(LoadErrorKind::Task {
                expected: expect.task,
                found: self.metadata.task,
            }));
        }
        let started = Instant::now();
        let race_kernels = optimisation == Optimisation::Auto
            && rewrites == Rewrites::Apply
            && kernels::available()
            && !kernels::always_substituted();
        let (state, plan_kind, rewrites) = if race_kernels {
            self.race_with_kernels(typed)?
        } else {
            let (typed, rewrites) = self.rewritten(typed, rewrites);
            let (state, plan_kind) = self.optimise(typed, optimisation)?;
            // AVX-512: our kernels are in every plan (no race), so the name says so too.
            let plan_kind = if rewrites.iter().any(|r| r.kind.contains("kernel")) {
                named_with_kernels(plan_kind)
            } else {
                plan_kind
            };
            (state, plan_kind, rewrites)
        };
        tracing::info!(
            model = %self.path.display(),
            name = %self.metadata.model_name,
            plan = plan_kind,
            rewrites = %describe_rewrites(&rewrites),
            input = %shape_text(&input_shape),
            outputs = %describe_found(),
            optimise_ms = started.elapsed().as_millis() as u64,
            "model loaded"
        );
        let input = Tensor::zero::<f32>(&input_shape)
            .map_err(|e| self.fail(LoadErrorKind::Optimise(format!("{e:#}"))))?;
        let outputs = expect
            .outputs
            .iter()
            .map(|o| vec![0.0f32; o.shape.iter().product()])
            .collect();
        Ok(Model {
            path: self.path,
            metadata: self.metadata,
            state,
            plan_kind,
            rewrites,
            input: Arc::new(input),
            outputs,
            output_index,
        })
    }

    /// [`Optimisation::Auto`] with our kernels in the race (an AVX2 CPU): tract's plain plan
    /// of the ONNX-rewritten graph is the reference and the first champion; `conv_nhwc`, plain
    /// with all our kernels and plain with our depthwise kernels only challenge it in turn. A
    /// challenger must agree with the reference on a probe input (1e-4 of the output scale,
    /// as the `conv_nhwc` check) and win an interleaved best-of-7; the loser is dropped at
    /// once, so no more than two plans (plus the reference's outputs) are alive at a time.
    fn race_with_kernels(
        &self,
        original: TypedModel,
    ) -> Result<(TypedSimpleState, &'static str, Vec<Rewritten>), LoadError> {
        let err = |e: TractError| self.fail(LoadErrorKind::Optimise(format!("{e:#}")));
        let (tract_graph, onnx_rewrites) = self.rewritten(original.clone(), Rewrites::OnnxOnly);
        let input = probe_input(&self.metadata.input.shape());
        let mut champion = plain_plan(&tract_graph).map_err(err)?;
        let (reference, mut champion_us) = time_runs(&mut champion, &input, 1).map_err(err)?;
        let scale = reference.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        let mut champion_kind = "plain (raced)";
        let mut champion_rewrites = onnx_rewrites.clone();
        type Build<'a> = Box<dyn Fn() -> TractResult<(TypedSimpleState, Vec<Rewritten>)> + 'a>;
        let with_kernels = |selection| -> Build<'_> {
            let original = &original;
            Box::new(move || {
                let (graph, done) = kernels::substitute(original, selection)?;
                if done.is_empty() {
                    return Err(TractError::msg("no convolution our kernels compute"));
                }
                Ok((plain_plan(&graph)?, done))
            })
        };
        let challengers: [(&'static str, Build<'_>); 3] = [
            (
                "conv_nhwc (raced, verified)",
                Box::new(|| Ok((nhwc_plan(&tract_graph)?, onnx_rewrites.clone()))),
            ),
            (
                "plain + our kernels (raced, verified)",
                with_kernels(kernels::Selection::All),
            ),
            (
                "plain + our depthwise kernels (raced, verified)",
                with_kernels(kernels::Selection::DepthwiseOnly),
            ),
        ];
        for (kind, build) in challengers {
            let (mut challenger, rewrites) = match build() {
                Ok(built) => built,
                Err(e) => {
                    tracing::debug!(model = %self.path.display(), plan = kind, error = %format!("{e:#}"), "plan left out of the race");
                    continue;
                }
            };
            let (mut best_champion, mut best_challenger) = (u64::MAX, u64::MAX);
            let mut outputs = Vec::new();
            for _ in 0..7 {
                let (_, us) = time_runs(&mut champion, &input, 1).map_err(err)?;
                best_champion = best_champion.min(us);
                let (out, us) = time_runs(&mut challenger, &input, 1).map_err(err)?;
                (outputs, best_challenger) = (out, best_challenger.min(us));
            }
            champion_us = champion_us.min(best_champion);
            let diff = max_abs_diff(&reference, &outputs);
            if diff.is_nan() || diff > 1e-4 * scale {
                tracing::warn!(model = %self.path.display(), plan = kind, max_abs_diff = diff, "plan disagrees with the plain plan, left out of the race");
                continue;
            }
            tracing::debug!(
                champion = champion_kind,
                champion_us,
                challenger = kind,
                challenger_us = best_challenger,
                max_abs_diff = diff,
                "start-up race"
            );
            if best_challenger < champion_us {
                (champion, champion_kind, champion_rewrites) = (challenger, kind, rewrites);
                champion_us = best_challenger;
            }
        }
        Ok((champion, champion_kind, champion_rewrites))
    }

    fn optimise(
        &self,
        typed: TypedModel,
        optimisation: Optimisation,
    ) -> Result<(TypedSimpleState, &'static str), LoadError> {
        let err = |e: TractError| self.fail(LoadErrorKind::Optimise(format!("{e:#}")));
        let plain = || plain_plan(&typed);
        if optimisation == Optimisation::Plain {
            return Ok((plain().map_err(err)?, "plain"));
        }
        let nhwc = || nhwc_plan(&typed);
        let mut reference = plain().map_err(err)?;
        let mut candidate = match nhwc() {
            Ok(state) => state,
            Err(e) => {
                tracing::warn!(model = %self.path.display(), error = %format!("{e:#}"), "conv_nhwc transform failed, using the plain plan");
                return Ok((reference, "plain"));
            }
        };
        let input = probe_input(&self.metadata.input.shape());
        // Interleaved best-of-7: the minimum is robust to other processes' interference.
        let (mut ref_out, mut ref_us) = (Vec::new(), u64::MAX);
        let (mut cand_out, mut cand_us) = (Vec::new(), u64::MAX);
        for _ in 0..7 {
            let (out, us) = time_runs(&mut reference, &input, 1).map_err(err)?;
            (ref_out, ref_us) = (out, ref_us.min(us));
            let (out, us) = time_runs(&mut candidate, &input, 1).map_err(err)?;
            (cand_out, cand_us) = (out, cand_us.min(us));
        }
        let diff = max_abs_diff(&ref_out, &cand_out);
        let scale = ref_out.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        if diff.is_nan() || diff > 1e-4 * scale {
            tracing::warn!(model = %self.path.display(), max_abs_diff = diff, "conv_nhwc plan disagrees with the plain plan, using the plain plan");
            return Ok((reference, "plain"));
        }
        tracing::debug!(
            plain_us = ref_us,
            nhwc_us = cand_us,
            max_abs_diff = diff,
            "conv_nhwc check"
        );
        if optimisation == Optimisation::Auto && ref_us <= cand_us {
            Ok((reference, "plain (faster than conv_nhwc)"))
        } else {
            Ok((candidate, "conv_nhwc (verified)"))
        }
    }
}

/// tract's default plan of `typed`.
/// A plan's name ([`ModelFile::optimise`]'s) when our kernels were substituted into its graph.
fn named_with_kernels(kind: &'static str) -> &'static str {
    match kind {
        "plain" => "plain + our kernels",
        "plain (faster than conv_nhwc)" => "plain + our kernels (faster than conv_nhwc)",
        "conv_nhwc (verified)" => "conv_nhwc + our kernels (verified)",
        other => other,
    }
}

fn plain_plan(typed: &TypedModel) -> TractResult<TypedSimpleState> {
    typed.clone().into_optimized()?.into_runnable()?.spawn()
}

/// tract's plan of `typed` after its channels-last (`conv_nhwc`) transform.
fn nhwc_plan(typed: &TypedModel) -> TractResult<TypedSimpleState> {
    let mut model = typed.clone().into_decluttered()?;
    let transform = tract_onnx::tract_core::transform::get_transform("conv_nhwc")?
        .ok_or_else(|| TractError::msg("tract has no conv_nhwc transform"))?;
    transform.transform(&mut model)?;
    model.declutter()?;
    model.into_optimized()?.into_runnable()?.spawn()
}

/// "none", or "KIND: node, node; KIND: node" for the log.
pub fn describe_rewrites(rewrites: &[Rewritten]) -> String {
    if rewrites.is_empty() {
        return "none".to_string();
    }
    let mut kinds: Vec<&str> = Vec::new();
    for r in rewrites {
        if !kinds.contains(&r.kind) {
            kinds.push(r.kind);
        }
    }
    kinds
        .iter()
        .map(|k| {
            let nodes: Vec<&str> = rewrites
                .iter()
                .filter(|r| r.kind == *k)
                .map(|r| r.node.as_str())
                .collect();
            // A whole network's worth of names says nothing more than the count.
            if nodes.len() > 3 {
                format!("{k}: {} nodes", nodes.len())
            } else {
                format!("{k}: {}", nodes.join(", "))
            }
        })
        .collect::<Vec<_>>()
        .join("; ")
}

#[cfg(test)]
mod describe_tests {
    use super::*;

    #[test]
    fn rewrites_are_grouped_by_kind_once_and_counted_when_many() {
        let r = |node: &str, kind| Rewritten {
            node: node.to_string(),
            kind,
        };
        let list = [
            r("a", "x"),
            r("b", "y"),
            r("c", "x"),
            r("d", "y"),
            r("e", "y"),
            r("f", "y"),
        ];
        assert_eq!(describe_rewrites(&list), "x: a, c; y: 4 nodes");
        assert_eq!(describe_rewrites(&[]), "none");
    }
}

/// A deterministic input in the range of normalised pixels, for checking plans against each
/// other.
fn probe_input(shape: &[usize]) -> Tensor {
    let len: usize = shape.iter().product();
    let mut x = 0x2545_f491_u32;
    let data: Vec<f32> = (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            (x as f32 / u32::MAX as f32) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_shape(shape, &data).unwrap_or_else(|_| Tensor::from(0.0f32))
}

/// Runs `runs` times; returns all outputs flattened and the best time in µs.
fn time_runs(
    state: &mut TypedSimpleState,
    input: &Tensor,
    runs: usize,
) -> TractResult<(Vec<f32>, u64)> {
    let mut best = u64::MAX;
    let mut values = Vec::new();
    for _ in 0..runs {
        let started = Instant::now();
        let outputs = state.run(tvec![input.clone().into_tvalue()])?;
        best = best.min(started.elapsed().as_micros() as u64);
        values.clear();
        for out in &outputs {
            values.extend_from_slice(out.try_as_plain_ram()?.as_slice::<f32>()?);
        }
    }
    Ok((values, best))
}

/// Largest absolute difference; NaN or a length mismatch counts as infinite.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    if a.len() != b.len() {
        return f32::INFINITY;
    }
    a.iter().zip(b).fold(0.0f32, |m, (x, y)| {
        let d = (x - y).abs();
        if d.is_nan() {
            f32::INFINITY
        } else {
            m.max(d)
        }
    })
}

/// A checked, optimised model with its reused state and buffers.
pub struct Model {
    path: PathBuf,
    metadata: ModelMetadata,
    state: TypedSimpleState,
    plan_kind: &'static str,
    rewrites: Vec<Rewritten>,
    /// Reused between runs: tract drops its reference after each run, so the next frame is
    /// written in place.
    input: Arc<Tensor>,
    outputs: Vec<Vec<f32>>,
    output_index: Vec<usize>,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("path", &self.path)
            .field("name", &self.metadata.model_name)
            .field("plan", &self.plan_kind)
            .field("input", &self.metadata.input.shape())
            .finish_non_exhaustive()
    }
}

impl Model {
    /// Reads, checks and optimises in one go.
    pub fn load(
        path: impl AsRef<Path>,
        expect: &Expect,
        optimisation: Optimisation,
    ) -> Result<Self, LoadError> {
        ModelFile::read(path)?.into_model(expect, optimisation)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn metadata(&self) -> &ModelMetadata {
        &self.metadata
    }

    pub fn name(&self) -> &str {
        &self.metadata.model_name
    }

    /// Which plan was chosen ("plain", "conv_nhwc (verified)", ...).
    pub fn plan_kind(&self) -> &'static str {
        self.plan_kind
    }

    /// The load-time graph rewrites in use (empty when none applied).
    pub fn rewrites(&self) -> &[Rewritten] {
        &self.rewrites
    }

    fn tract_error(&self, e: TractError) -> RunError {
        RunError::Tract {
            model: self.path.display().to_string(),
            detail: format!("{e:#}"),
        }
    }

    /// Lets `fill` write the input tensor (NCHW f32, `InputSpec::len()` values) in place.
    pub fn fill_input<R>(&mut self, fill: impl FnOnce(&mut [f32]) -> R) -> Result<R, RunError> {
        if Arc::get_mut(&mut self.input).is_none() {
            // tract kept a reference (never seen): start from a fresh tensor.
            let fresh = Tensor::zero::<f32>(&self.metadata.input.shape())
                .map_err(|e| self.tract_error(e))?;
            self.input = Arc::new(fresh);
        }
        let path = self.path.display().to_string();
        let Some(tensor) = Arc::get_mut(&mut self.input) else {
            return Err(RunError::Tract {
                model: path,
                detail: "input tensor is shared".to_string(),
            });
        };
        let mut view = tensor.try_as_plain_ram_mut().map_err(|e| RunError::Tract {
            model: path.clone(),
            detail: format!("{e:#}"),
        })?;
        let slice = view.as_slice_mut::<f32>().map_err(|e| RunError::Tract {
            model: path,
            detail: format!("{e:#}"),
        })?;
        Ok(fill(slice))
    }

    /// Runs the plan on the current input; the outputs are then readable with [`Model::output`].
    pub fn run(&mut self) -> Result<(), RunError> {
        let outputs = self
            .state
            .run(tvec![self.input.clone().into_tvalue()])
            .map_err(|e| self.tract_error(e))?;
        for (slot, &index) in self.output_index.iter().enumerate() {
            let expected = self.outputs[slot].len();
            let output_error = |detail: String| RunError::Output {
                model: self.path.display().to_string(),
                index,
                expected,
                detail,
            };
            let value = outputs
                .get(index)
                .ok_or_else(|| output_error("missing".to_string()))?;
            let values = value
                .try_as_plain_ram()
                .and_then(|v| v.as_slice::<f32>())
                .map_err(|e| output_error(format!("{e:#}")))?;
            if values.len() != expected {
                return Err(output_error(format!("found {} values", values.len())));
            }
            self.outputs[slot].copy_from_slice(values);
        }
        Ok(())
    }

    /// Output `slot` (in the caller's [`Expect`] order) of the last run, flattened.
    pub fn output(&self, slot: usize) -> &[f32] {
        self.outputs.get(slot).map_or(&[], Vec::as_slice)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metadata::{KEY_INPUT_SHAPE, KEY_TASK};
    use crate::synthetic;

    fn temp_file(name: &str, bytes: &[u8]) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("inference-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join(name);
        std::fs::write(&path, bytes).expect("write temp model");
        path
    }

    fn tiny(gain: f32, bias: f32) -> Vec<u8> {
        let meta = synthetic::steering_metadata("tiny", 12, 16);
        synthetic::steering_model(&meta, [1, 1, 12, 16], 1, gain, bias)
    }

    fn kind(result: Result<Model, LoadError>) -> LoadErrorKind {
        match result {
            Ok(_) => panic!("expected an error"),
            Err(e) => e.kind,
        }
    }

    #[test]
    fn runs_a_tiny_steering_model_with_reused_buffers() {
        let path = temp_file("tiny.onnx", &tiny(2.0, 0.25));
        let mut model = Model::load(&path, &Expect::steering(), Optimisation::Plain).expect("load");
        assert_eq!(model.name(), "tiny");
        for value in [0.0f32, 0.5, 1.0] {
            model
                .fill_input(|x| {
                    assert_eq!(x.len(), 12 * 16);
                    x.fill(value)
                })
                .expect("fill");
            model.run().expect("run");
            assert!((model.output(0)[0] - (2.0 * value + 0.25)).abs() < 1e-6);
        }
    }

    #[test]
    fn conv_nhwc_and_auto_plans_agree() {
        let path = temp_file("tiny-auto.onnx", &tiny(1.0, 0.0));
        for opt in [Optimisation::ConvNhwc, Optimisation::Auto] {
            let mut model = Model::load(&path, &Expect::steering(), opt).expect("load");
            model.fill_input(|x| x.fill(0.75)).unwrap();
            model.run().unwrap();
            assert!((model.output(0)[0] - 0.75).abs() < 1e-6);
        }
    }

    #[test]
    fn shipped_modified_pilotnet_gets_its_stem_rewritten_with_the_same_output() {
        let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
        let input = probe_input(&[1, 1, 120, 160]);
        let values = input
            .try_as_plain_ram()
            .and_then(|v| v.as_slice::<f32>().map(<[f32]>::to_vec))
            .expect("probe");
        let run = |file: &str, rewrites: Rewrites| {
            let mut model = ModelFile::read(models.join(file))
                .and_then(|f| f.into_model_with(&Expect::steering(), Optimisation::Plain, rewrites))
                .expect("load");
            model.fill_input(|x| x.copy_from_slice(&values)).unwrap();
            model.run().unwrap();
            (model.output(0)[0], model.rewrites().to_vec())
        };
        let (with, rewrites) = run("pilotnet_modified.onnx", Rewrites::OnnxOnly);
        let (without, none) = run("pilotnet_modified.onnx", Rewrites::Skip);
        assert!(none.is_empty());
        assert_eq!(
            rewrites,
            vec![
                Rewritten {
                    node: "/features/features.0/features.0.0/Conv".to_string(),
                    kind: rewrite::SINGLE_CHANNEL_CONV_AS_DEPTHWISE,
                },
                Rewritten {
                    node: "/features/features.0/features.0.1/Conv".to_string(),
                    kind: rewrite::ONE_CHANNEL_EXPANSION_AS_DEPTHWISE,
                }
            ]
        );
        assert!((with - without).abs() <= 1e-6, "{with} vs {without}");
        // The original PilotNet's first conv has 24 output channels: nothing to rewrite.
        let (_, rewrites) = run("pilotnet.onnx", Rewrites::OnnxOnly);
        assert!(rewrites.is_empty(), "{rewrites:?}");
    }

    /// All outputs of a shipped model on the probe input, and what was substituted.
    fn shipped_outputs(
        file: &str,
        expect: &Expect,
        rewrites: Rewrites,
    ) -> (Vec<Vec<f32>>, Vec<Rewritten>) {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../models")
            .join(file);
        let file = ModelFile::read(path).expect("read");
        // the detector's input is its own (a scaled frame, 192x256), the steering models' 120x160
        let input = probe_input(&file.metadata().input.shape());
        let values = input
            .try_as_plain_ram()
            .and_then(|v| v.as_slice::<f32>().map(<[f32]>::to_vec))
            .expect("probe");
        let mut model = file
            .into_model_with(expect, Optimisation::Plain, rewrites)
            .expect("load");
        model.fill_input(|x| x.copy_from_slice(&values)).unwrap();
        model.run().unwrap();
        let outputs = (0..expect.outputs.len())
            .map(|i| model.output(i).to_vec())
            .collect();
        (outputs, model.rewrites().to_vec())
    }

    /// The shipped detector's outputs (192x256 input, 10,224 anchors).
    fn detector_expectation() -> Expect {
        Expect {
            task: Task::Detection,
            outputs: vec![
                ExpectedOutput {
                    name: Some("cls_logits".into()),
                    shape: vec![1, 10224, 3],
                },
                ExpectedOutput {
                    name: Some("bbox_regression".into()),
                    shape: vec![1, 10224, 4],
                },
            ],
        }
    }

    #[test]
    fn shipped_models_run_our_kernels_with_tracts_outputs() {
        if !kernels::always_substituted() {
            eprintln!("no AVX-512 on this CPU: the kernels are not substituted (checked below)");
        }
        let detector = detector_expectation();
        // (file, expectation, convolutions substituted with AVX-512; none without)
        for (file, expect, all) in [
            ("pilotnet.onnx", Expect::steering(), 1),
            ("pilotnet_modified.onnx", Expect::steering(), 12),
            ("detector.onnx", detector, 39),
        ] {
            let (ours, done) = shipped_outputs(file, &expect, Rewrites::Apply);
            let (tracts, none) = shipped_outputs(file, &expect, Rewrites::Skip);
            assert!(none.is_empty());
            eprintln!("{file}: {done:?}");
            let convs = if kernels::always_substituted() {
                all
            } else {
                0
            };
            let kernels_used = done.iter().filter(|r| r.kind.contains("kernel")).count();
            assert_eq!(kernels_used, convs, "{file}: {done:?}");
            for (a, b) in ours.iter().zip(&tracts) {
                let scale = b.iter().fold(1.0f32, |m, v| m.max(v.abs()));
                assert!(
                    max_abs_diff(a, b) <= 1e-5 * scale,
                    "{file}: {}",
                    max_abs_diff(a, b)
                );
            }
        }
    }

    #[test]
    fn every_plan_name_says_when_our_kernels_are_in_it() {
        for kind in [
            "plain",
            "plain (faster than conv_nhwc)",
            "conv_nhwc (verified)",
        ] {
            let named = named_with_kernels(kind);
            assert!(named.contains("kernels"), "{kind} -> {named}");
            assert!(
                named.starts_with(kind.split(' ').next().unwrap()),
                "{kind} -> {named}"
            );
        }
    }

    #[test]
    fn the_start_up_race_keeps_a_plan_with_tracts_outputs_for_every_shipped_model() {
        // Auto with the rewrites on: where our kernels run with AVX2 (not AVX-512), they race
        // tract's plans; the winner, whichever it is, computes tract's outputs.
        let raced = kernels::available() && !kernels::always_substituted();
        for (file, expect) in [
            ("pilotnet.onnx", Expect::steering()),
            ("pilotnet_modified.onnx", Expect::steering()),
            ("detector.onnx", detector_expectation()),
        ] {
            let path = Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../models")
                .join(file);
            let file_input = ModelFile::read(&path).expect("read");
            let input = probe_input(&file_input.metadata().input.shape());
            let values = input
                .try_as_plain_ram()
                .and_then(|v| v.as_slice::<f32>().map(<[f32]>::to_vec))
                .expect("probe");
            let mut outputs = Vec::new();
            for (optimisation, rewrites) in [
                (Optimisation::Auto, Rewrites::Apply),
                (Optimisation::Plain, Rewrites::Skip),
            ] {
                let mut model = ModelFile::read(&path)
                    .and_then(|f| f.into_model_with(&expect, optimisation, rewrites))
                    .expect("load");
                if optimisation == Optimisation::Auto {
                    let kind = model.plan_kind();
                    assert_eq!(kind.contains("raced"), raced, "{file}: {kind}");
                    let kernel_nodes = model
                        .rewrites()
                        .iter()
                        .filter(|r| r.kind.contains("kernel"))
                        .count();
                    assert_eq!(kind.contains("kernels"), kernel_nodes > 0, "{file}: {kind}");
                }
                model.fill_input(|x| x.copy_from_slice(&values)).unwrap();
                model.run().unwrap();
                outputs.push(
                    (0..expect.outputs.len())
                        .flat_map(|i| model.output(i).to_vec())
                        .collect::<Vec<f32>>(),
                );
            }
            let scale = outputs[1].iter().fold(1.0f32, |m, v| m.max(v.abs()));
            let diff = max_abs_diff(&outputs[0], &outputs[1]);
            assert!(
                diff <= 1e-4 * scale,
                "{file}: max |diff| {diff}, scale {scale}"
            );
        }
    }

    #[test]
    fn missing_empty_truncated_and_random_files_are_named() {
        let missing = std::env::temp_dir().join("surely-not-here-7c1d.onnx");
        let err = Model::load(&missing, &Expect::steering(), Optimisation::Plain).unwrap_err();
        assert!(matches!(err.kind, LoadErrorKind::NotFound));
        assert!(
            err.to_string().contains("surely-not-here-7c1d.onnx"),
            "{err}"
        );

        let empty = temp_file("empty.onnx", b"");
        assert!(matches!(
            kind(Model::load(
                &empty,
                &Expect::steering(),
                Optimisation::Plain
            )),
            LoadErrorKind::Empty
        ));

        let bytes = tiny(1.0, 0.0);
        for cut in [bytes.len() / 3, bytes.len() / 2, bytes.len() - 7] {
            let truncated = temp_file(&format!("truncated-{cut}.onnx"), &bytes[..cut]);
            let err = Model::load(&truncated, &Expect::steering(), Optimisation::Plain)
                .expect_err("a truncated model must be refused");
            assert!(err.to_string().contains("truncated-"), "{err}");
        }

        let mut x = 0x1234_5678u32;
        let random: Vec<u8> = (0..4096)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                x as u8
            })
            .collect();
        let path = temp_file("random.onnx", &random);
        let err = Model::load(&path, &Expect::steering(), Optimisation::Plain).unwrap_err();
        assert!(
            matches!(err.kind, LoadErrorKind::Decode(_) | LoadErrorKind::NoGraph),
            "{err}"
        );
    }

    #[test]
    fn wrong_shapes_and_task_are_refused_with_expected_and_found() {
        // Graph input disagrees with the metadata.
        let meta = synthetic::steering_metadata("tiny", 12, 16);
        let path = temp_file(
            "bad-input.onnx",
            &synthetic::steering_model(&meta, [1, 1, 10, 16], 1, 1.0, 0.0),
        );
        let err = Model::load(&path, &Expect::steering(), Optimisation::Plain).unwrap_err();
        assert!(
            matches!(err.kind, LoadErrorKind::InputShape { .. }),
            "{err}"
        );
        let text = err.to_string();
        assert!(
            text.contains("[1,1,10,16]") && text.contains("[1,1,12,16]"),
            "{text}"
        );

        // Output [1, 3] where [1, 1] is needed.
        let path = temp_file(
            "bad-output.onnx",
            &synthetic::steering_model(&meta, [1, 1, 12, 16], 3, 1.0, 0.0),
        );
        let err = Model::load(&path, &Expect::steering(), Optimisation::Plain).unwrap_err();
        assert!(
            matches!(err.kind, LoadErrorKind::OutputShape { .. }),
            "{err}"
        );
        assert!(err.to_string().contains("[1,3]") && err.to_string().contains("[1,1]"));

        // A detection model where steering is expected.
        let mut meta = synthetic::steering_metadata("tiny", 12, 16);
        meta.insert(KEY_TASK.to_string(), "detection".to_string());
        let path = temp_file(
            "bad-task.onnx",
            &synthetic::steering_model(&meta, [1, 1, 12, 16], 1, 1.0, 0.0),
        );
        let err = Model::load(&path, &Expect::steering(), Optimisation::Plain).unwrap_err();
        assert!(matches!(err.kind, LoadErrorKind::Task { .. }), "{err}");

        // Metadata missing a key.
        let mut meta = synthetic::steering_metadata("tiny", 12, 16);
        meta.remove(KEY_INPUT_SHAPE);
        let path = temp_file(
            "no-shape.onnx",
            &synthetic::steering_model(&meta, [1, 1, 12, 16], 1, 1.0, 0.0),
        );
        let err = Model::load(&path, &Expect::steering(), Optimisation::Plain).unwrap_err();
        assert!(err.to_string().contains("dualdrive.input_shape"), "{err}");
    }

    #[test]
    fn detector_outputs_are_matched_by_name() {
        let anchors = r#"{"feature_maps": [[1, 1]], "scales": [0.5, 1.0], "aspect_ratios": [[]], "clip": true}"#;
        let meta = synthetic::detector_metadata(8, 8, "background,car", anchors);
        let cls = [0.0, 1.0, 2.0, 3.0];
        let boxes = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8];
        let path = temp_file(
            "det.onnx",
            &synthetic::detector_model(&meta, 8, 8, &cls, 2, &boxes),
        );
        let expect = Expect {
            task: Task::Detection,
            outputs: vec![
                ExpectedOutput {
                    name: Some("bbox_regression".into()),
                    shape: vec![1, 2, 4],
                },
                ExpectedOutput {
                    name: Some("cls_logits".into()),
                    shape: vec![1, 2, 2],
                },
            ],
        };
        let mut model = Model::load(&path, &expect, Optimisation::Auto).expect("load");
        model.fill_input(|x| x.fill(0.3)).unwrap();
        model.run().unwrap();
        assert_eq!(model.output(0), &boxes);
        assert_eq!(model.output(1), &cls);

        // The same detector offered as a steering model: refused on its outputs.
        let err = Model::load(&path, &Expect::steering(), Optimisation::Plain).unwrap_err();
        assert!(
            matches!(err.kind, LoadErrorKind::OutputCount { .. }),
            "{err}"
        );
        assert!(err.to_string().contains("cls_logits"), "{err}");
    }
}
