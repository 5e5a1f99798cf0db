//! bench: dualdrive's Table III — per model: single-thread tract latency (the plan steer-proc /
//! brake-proc run), ONNX size, parameter count, peak RSS of the real process; onnxruntime
//! single-thread on the same file as the reference peer; plus the IPC hop and frame → key figures
//! from `ipc-bench`. Writes Markdown and CSV.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use clap::Parser;
use inference::{
    Expect, ExpectedOutput, ImageView, Model, ModelFile, Optimisation, Preprocessor, Rewrites,
};
use serde_json::Value;
use tract_onnx::prelude::Framework;

mod profile;

/// Reproduces the paper's Table III for dualdrive's three models and puts the paper's numbers
/// next to ours.
///
/// For each model it measures: inference latency p50/p99 with tract on one thread after warm-up
/// (loaded exactly as steer-proc / brake-proc load it, same plan), the ONNX file size, the
/// parameter count (elements of all initializers in the file), and the peak RSS (VmHWM) of the
/// real release process (steer-proc or brake-proc) running against a synthetic 30 fps frame
/// stream. As the reference peer it times the same file with onnxruntime (Python, one thread,
/// sequential, same input, same warm-up and iterations) and reports tract / onnxruntime. It then
/// runs `ipc-bench` for the IPC hop and end-to-end frame → key figures. Output: table3.md and
/// table3.csv in --out (plus ipc-bench.md / ipc-bench.json).
///
/// Build first: `cargo build --release -p bench -p steer-proc -p brake-proc -p frame-server
/// -p actuator -p system-tests`. Where tract's time goes per operator:
/// `target/release/examples/profile MODEL.onnx [runs] [plain|nhwc]` (`cargo build --release -p
/// bench --examples`), or `target/release/bench --profile` for the per-node tract vs onnxruntime
/// profile and the layout / NNEF / f16 / int8 options (writes tract-profile.md in --out).
#[derive(Debug, Parser)]
#[command(version, about, long_about)]
struct Cli {
    /// Timed runs per model (after the warm-up), for tract and onnxruntime alike.
    #[arg(long, default_value_t = 300, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    iterations: u64,
    /// Rounds per model: tract and onnxruntime are timed alternately this many times and each
    /// engine's best round (lowest p50) is kept, so a burst of load from other jobs hits both
    /// alike instead of deciding the ratio.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..=20))]
    rounds: u64,
    /// Untimed warm-up runs per model (default: a tenth of --iterations, at least 10).
    #[arg(long)]
    warmup: Option<u64>,
    /// Original PilotNet ONNX file.
    #[arg(long, default_value = "models/pilotnet.onnx")]
    pilotnet: PathBuf,
    /// Modified PilotNet ONNX file.
    #[arg(long, default_value = "models/pilotnet_modified.onnx")]
    modified: PathBuf,
    /// Detector ONNX file.
    #[arg(long, default_value = "models/detector.onnx")]
    detector: PathBuf,
    /// Output directory for table3.md, table3.csv and the ipc-bench report.
    #[arg(long, default_value = "target/bench")]
    out: PathBuf,
    /// Python with onnxruntime for the reference timings.
    #[arg(long, default_value = "training/.venv/bin/python")]
    python: PathBuf,
    /// Skip the onnxruntime reference.
    #[arg(long)]
    skip_ort: bool,
    /// Skip the peak-RSS runs of steer-proc / brake-proc.
    #[arg(long)]
    skip_rss: bool,
    /// Skip ipc-bench (IPC hop and frame → key latency).
    #[arg(long)]
    skip_ipc: bool,
    /// Seconds each model process runs on the synthetic stream for the RSS measurement.
    #[arg(long, default_value_t = 6.0)]
    rss_seconds: f64,
    /// Frames per hop configuration in ipc-bench.
    #[arg(long, default_value_t = 600)]
    ipc_samples: u64,
    /// Seconds of ipc-bench's end-to-end measurement.
    #[arg(long, default_value_t = 20.0)]
    e2e_seconds: f64,
    /// Instead of Table III: per-node profile of tract's plans next to onnxruntime's profiler,
    /// and the options (layout, NNEF, f16, int8) timed against onnxruntime; writes
    /// tract-profile.md in --out (see bench/src/profile.rs).
    #[arg(long)]
    profile: bool,
    /// Profiled runs per plan for --profile (after the warm-up).
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    profile_runs: u64,
}

/// The paper's Table III row for a model (Keras on an i7-12700H).
struct Paper {
    latency_ms: f64,
    size_mb: f64,
    ram_mb: f64,
    params: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Steering,
    Detector,
}

struct Spec {
    label: &'static str,
    path: PathBuf,
    kind: Kind,
    process: &'static str,
    paper: Option<Paper>,
}

#[derive(Debug, Clone, Default)]
struct Timing {
    p50_us: f64,
    p99_us: f64,
    mean_us: f64,
    n: usize,
}

#[derive(Debug, Default)]
struct Row {
    label: String,
    file: String,
    plan: String,
    size_bytes: u64,
    params: u64,
    tract: Timing,
    /// The same file without the load-time graph rewrites, timed in the same rounds (only when
    /// a rewrite applies).
    tract_unrewritten: Option<Timing>,
    ort: Option<Timing>,
    ort_note: Option<String>,
    /// Largest |tract − onnxruntime| over the first outputs.
    ort_diff: Option<f64>,
    rss: Option<Rss>,
    rss_note: Option<String>,
    process: &'static str,
}

#[derive(Debug, Clone)]
struct Rss {
    peak_mb: f64,
    cpu_pct: f64,
    spin_line: Option<String>,
}

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

/// A path as given when it exists, else relative to the workspace root.
fn resolve(path: &Path) -> PathBuf {
    let found = if path.exists() || path.is_absolute() {
        path.to_path_buf()
    } else {
        workspace().join(path)
    };
    // Absolute: the model processes run in a scratch directory.
    std::fs::canonicalize(&found).unwrap_or(found)
}

/// The directory of this binary (target/release), where the other release binaries live.
fn release_dir() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot find the bench binary's path")?;
    exe.parent()
        .map(Path::to_path_buf)
        .ok_or_else(|| anyhow!("the bench binary has no parent directory"))
}

fn release_bin(name: &str) -> Result<PathBuf> {
    let path = release_dir()?.join(name);
    if !path.exists() {
        bail!(
            "{} is missing: build it with `cargo build --release -p {}`",
            path.display(),
            if name == "ipc-bench" {
                "system-tests"
            } else {
                name
            }
        );
    }
    Ok(path)
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn timing(mut us: Vec<f64>) -> Timing {
    us.sort_by(f64::total_cmp);
    Timing {
        p50_us: percentile(&us, 0.5),
        p99_us: percentile(&us, 0.99),
        mean_us: us.iter().sum::<f64>() / us.len().max(1) as f64,
        n: us.len(),
    }
}

/// Sum of the element counts of every initializer in the ONNX file (what Keras calls the
/// parameters), and how many Constant nodes the graph has besides (not counted).
fn parameter_count(path: &Path) -> Result<(u64, usize)> {
    let mut bytes = Vec::new();
    std::fs::File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .with_context(|| format!("cannot read {}", path.display()))?;
    let proto = tract_onnx::onnx()
        .proto_model_for_read(&mut bytes.as_slice())
        .map_err(|e| anyhow!("cannot decode {}: {e:#}", path.display()))?;
    let graph = proto
        .graph
        .as_ref()
        .ok_or_else(|| anyhow!("{} holds no graph", path.display()))?;
    let params = graph
        .initializer
        .iter()
        .map(|t| t.dims.iter().map(|&d| d.max(0) as u64).product::<u64>())
        .sum();
    let constants = graph
        .node
        .iter()
        .filter(|n| n.op_type == "Constant")
        .count();
    Ok((params, constants))
}

/// Loads the model as its process does: with steer-proc's and brake-proc's default plan
/// (`--plan by-cpu`: plain with our kernels on AVX-512, else the start-up race of tract's plain
/// and nhwc plans and, with AVX2, plain with our kernels), the
/// detector with brake-proc's
/// output expectations (anchor count from the metadata).
fn load(spec: &Spec) -> Result<Model> {
    load_with(spec, Rewrites::Apply)
}

/// Loads as steer-proc / brake-proc do, with the load-time graph rewrites on or off.
fn load_with(spec: &Spec, rewrites: Rewrites) -> Result<Model> {
    match spec.kind {
        Kind::Steering => ModelFile::read(&spec.path)
            .and_then(|f| {
                f.into_model_with(&Expect::steering(), Optimisation::for_this_cpu(), rewrites)
            })
            .with_context(|| format!("cannot load {}", spec.path.display())),
        Kind::Detector => {
            let file = ModelFile::read(&spec.path)
                .with_context(|| format!("cannot read {}", spec.path.display()))?;
            let detection = file
                .metadata()
                .detection()
                .map_err(|e| anyhow!("model {}: {e}", spec.path.display()))?;
            let anchors = brake_proc::detect::generate_anchors(&detection.anchors).len();
            let classes = detection.classes.len();
            let expect = Expect {
                task: inference::Task::Detection,
                outputs: vec![
                    ExpectedOutput {
                        name: Some("cls_logits".into()),
                        shape: vec![1, anchors, classes],
                    },
                    ExpectedOutput {
                        name: Some("bbox_regression".into()),
                        shape: vec![1, anchors, 4],
                    },
                ],
            };
            file.into_model_with(&expect, Optimisation::for_this_cpu(), rewrites)
                .with_context(|| format!("cannot load {}", spec.path.display()))
        }
    }
}

/// tract latency on one thread: fills the input from a mid-gray frame through the model's own
/// preprocessing, runs `warmup` untimed and `iterations` timed runs. Returns the timing, the
/// input values (for onnxruntime) and the first outputs.
fn time_tract(
    model: &mut Model,
    warmup: u64,
    iterations: u64,
) -> Result<(Timing, Vec<f32>, Vec<f32>)> {
    let input_spec = model.metadata().input.clone();
    let mut prep = Preprocessor::new(&input_spec);
    let pixels = vec![128u8; input_spec.width * input_spec.height];
    let image = ImageView {
        format: schemas::PixelFormat::Gray8,
        width: input_spec.width,
        height: input_spec.height,
        pixels: &pixels,
    };
    let input = model
        .fill_input(|x| prep.prepare(&image, x).map(|()| x.to_vec()))?
        .map_err(|e| anyhow!("cannot prepare the input: {e}"))?;
    for _ in 0..warmup {
        model.run()?;
    }
    let mut us = Vec::with_capacity(iterations as usize);
    for _ in 0..iterations {
        let t = Instant::now();
        model.run()?;
        us.push(t.elapsed().as_secs_f64() * 1e6);
    }
    let first = model.output(0).iter().take(8).copied().collect();
    Ok((timing(us), input, first))
}

/// onnxruntime single-thread on the same file and input (bench/ort_bench.py).
fn time_ort(
    cli: &Cli,
    spec: &Spec,
    input: &[f32],
    shape: &[usize],
    warmup: u64,
    scratch: &Path,
) -> Result<(Timing, Vec<f64>)> {
    // Not canonicalised: a venv's python is a symlink, and resolving it leaves the venv.
    let python = if cli.python.exists() || cli.python.is_absolute() {
        cli.python.clone()
    } else {
        workspace().join(&cli.python)
    };
    if !python.exists() {
        bail!(
            "{} not found (pass --python, or --skip-ort)",
            python.display()
        );
    }
    let input_path = scratch.join(format!("{}-input.f32", spec.label.replace(' ', "_")));
    let bytes: Vec<u8> = input.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(&input_path, bytes)
        .with_context(|| format!("cannot write {}", input_path.display()))?;
    let script = workspace().join("bench").join("ort_bench.py");
    let shape_text = shape
        .iter()
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join(",");
    let out = Command::new(&python)
        .arg(&script)
        .arg("--model")
        .arg(&spec.path)
        .arg("--input")
        .arg(&input_path)
        .args(["--shape", &shape_text])
        .args(["--warmup", &warmup.to_string()])
        .args(["--iterations", &cli.iterations.to_string()])
        .env("OMP_NUM_THREADS", "1")
        .output()
        .with_context(|| format!("cannot run {} {}", python.display(), script.display()))?;
    if !out.status.success() {
        bail!(
            "onnxruntime run failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .ok_or_else(|| anyhow!("onnxruntime printed no result: {text}"))?;
    let v: Value = serde_json::from_str(line).context("onnxruntime result")?;
    let get = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    let first = v["first_outputs"]
        .as_array()
        .map(|a| a.iter().filter_map(Value::as_f64).collect())
        .unwrap_or_default();
    Ok((
        Timing {
            p50_us: get("p50_us"),
            p99_us: get("p99_us"),
            mean_us: get("mean_us"),
            n: v["n"].as_u64().unwrap_or(0) as usize,
        },
        first,
    ))
}

/// utime + stime (clock ticks) and VmHWM (kB) of a process.
fn proc_usage(pid: u32) -> Option<(u64, u64)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks = fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?;
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let hwm = status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()?;
    Some((ticks, hwm))
}

/// A scratch directory with its own iceoryx2 namespace (a config file with a unique prefix,
/// read by every process started in it), so a running dualdrive is not disturbed.
fn scratch_dir(out: &Path) -> Result<PathBuf> {
    let dir = out.join(format!("scratch-{}", std::process::id()));
    let cfg = dir.join("config");
    std::fs::create_dir_all(&cfg).with_context(|| format!("cannot create {}", cfg.display()))?;
    std::fs::write(
        cfg.join("iceoryx2.toml"),
        format!("[global]\nprefix = \"ddb{}_\"\n", std::process::id()),
    )
    .context("cannot write the scratch iceoryx2 config")?;
    Ok(dir)
}

struct Running(Vec<Child>);

impl Drop for Running {
    fn drop(&mut self) {
        for c in &self.0 {
            // SAFETY: kill only sends a signal to a child we started.
            unsafe {
                libc::kill(c.id() as i32, libc::SIGTERM);
            }
        }
        for c in &mut self.0 {
            let _ = c.wait();
        }
    }
}

/// Peak RSS of the real model process against a synthetic 30 fps frame stream.
fn measure_rss(cli: &Cli, spec: &Spec, scratch: &Path) -> Result<Rss> {
    let label = spec.label.replace(' ', "_");
    let spawn = |name: &str, args: &[String], log: &str| -> Result<Child> {
        let log = std::fs::File::create(scratch.join(log))?;
        Command::new(release_bin(name)?)
            .args(args)
            .current_dir(scratch)
            .env("IOX2_LOG_LEVEL", "Error")
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()
            .with_context(|| format!("cannot start {name}"))
    };
    let log_name = format!("{}-{label}.log", spec.process);
    let model_proc = spawn(
        spec.process,
        &[
            "--model".into(),
            spec.path.display().to_string(),
            "--summary-secs".into(),
            "0".into(),
        ],
        &log_name,
    )?;
    let pid = model_proc.id();
    let mut running = Running(vec![model_proc]);
    let server = spawn(
        "frame-server",
        &[
            "--source".into(),
            "synthetic".into(),
            "--fps".into(),
            "30".into(),
        ],
        &format!("frame-server-{label}.log"),
    )?;
    running.0.push(server);
    // Warm-up: model load and plan optimisation, then the measured window.
    std::thread::sleep(Duration::from_secs(3));
    let (t0, _) = proc_usage(pid).ok_or_else(|| {
        anyhow!(
            "{} exited early (see {})",
            spec.process,
            scratch.join(&log_name).display()
        )
    })?;
    let started = Instant::now();
    std::thread::sleep(Duration::from_secs_f64(cli.rss_seconds.max(0.5)));
    let (t1, hwm) = proc_usage(pid).ok_or_else(|| {
        anyhow!(
            "{} exited during the run (see {})",
            spec.process,
            scratch.join(&log_name).display()
        )
    })?;
    // SAFETY: sysconf only reads a system constant.
    let tck = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    let cpu_pct = (t1 - t0) as f64 / tck / started.elapsed().as_secs_f64() * 100.0;
    drop(running);
    let log = std::fs::read_to_string(scratch.join(&log_name)).unwrap_or_default();
    let spin_line = log
        .lines()
        .find(|l| l.contains("frames caught while spinning"))
        .map(|l| l.trim().to_string());
    Ok(Rss {
        peak_mb: hwm as f64 / 1024.0,
        cpu_pct,
        spin_line,
    })
}

fn ms(us: f64) -> String {
    if us.is_nan() {
        "–".into()
    } else if us < 10_000.0 {
        format!("{:.3}", us / 1e3)
    } else {
        format!("{:.1}", us / 1e3)
    }
}

fn mb(bytes: u64) -> f64 {
    bytes as f64 / 1e6
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .split_whitespace()
        .take(3)
        .collect::<Vec<_>>()
        .join(" ")
}

fn verdict(ok: bool) -> &'static str {
    if ok {
        "met"
    } else {
        "NOT met"
    }
}

fn run_ipc_bench(cli: &Cli, out: &Path) -> Result<Value> {
    let bin = release_bin("ipc-bench")?;
    let json_path = out.join("ipc-bench.json");
    let status = Command::new(&bin)
        .args(["--samples", &cli.ipc_samples.to_string()])
        .args(["--e2e-seconds", &cli.e2e_seconds.to_string()])
        .arg("--steer-model")
        .arg(resolve(&cli.modified))
        .arg("--brake-model")
        .arg(resolve(&cli.detector))
        .arg("--out")
        .arg(out.join("ipc-bench.md"))
        .arg("--json")
        .arg(&json_path)
        .current_dir(workspace())
        .stdout(Stdio::null())
        .status()
        .with_context(|| format!("cannot run {}", bin.display()))?;
    if !status.success() {
        bail!("ipc-bench failed ({status})");
    }
    let text = std::fs::read_to_string(&json_path)
        .with_context(|| format!("cannot read {}", json_path.display()))?;
    serde_json::from_str(&text).context("ipc-bench JSON")
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    logging::init("warn", false);
    if cli.profile {
        return profile::run(&cli);
    }
    let warmup = cli.warmup.unwrap_or((cli.iterations / 10).max(10));
    let out = resolve_out(&cli.out);
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let scratch = scratch_dir(&out)?;
    let load_start = loadavg();
    let specs = [
        Spec {
            label: "PilotNet",
            path: resolve(&cli.pilotnet),
            kind: Kind::Steering,
            process: "steer-proc",
            paper: Some(Paper {
                latency_ms: 246.0,
                size_mb: 9.48,
                ram_mb: 367.0,
                params: 801_419,
            }),
        },
        Spec {
            label: "modified PilotNet",
            path: resolve(&cli.modified),
            kind: Kind::Steering,
            process: "steer-proc",
            paper: Some(Paper {
                latency_ms: 167.0,
                size_mb: 3.66,
                ram_mb: 314.0,
                params: 303_180,
            }),
        },
        Spec {
            label: "detector",
            path: resolve(&cli.detector),
            kind: Kind::Detector,
            process: "brake-proc",
            paper: None,
        },
    ];
    let mut rows = Vec::new();
    for spec in &specs {
        eprintln!("bench: {} ({})", spec.label, spec.path.display());
        let size_bytes = std::fs::metadata(&spec.path)
            .with_context(|| format!("cannot stat {}", spec.path.display()))?
            .len();
        let (params, _constants) = parameter_count(&spec.path)?;
        let mut model = load(spec)?;
        let plan = format!(
            "{}, graph rewrites: {}",
            model.plan_kind(),
            inference::describe_rewrites(model.rewrites())
        );
        let shape = model.metadata().input.shape();
        let (mut tract, input, first) = time_tract(&mut model, warmup, cli.iterations)?;
        // The rewrites' share, measured alternately with the runtime's own load.
        let mut unrewritten = if model.rewrites().is_empty() {
            None
        } else {
            Some(load_with(spec, Rewrites::Skip)?)
        };
        let mut tract_unrewritten: Option<Timing> = None;
        let mut ort: Option<Timing> = None;
        let mut ort_first = Vec::new();
        let mut ort_note = cli.skip_ort.then(|| "skipped (--skip-ort)".to_string());
        for round in 0..cli.rounds {
            if round > 0 {
                let (t, _, _) = time_tract(&mut model, warmup, cli.iterations)?;
                if t.p50_us < tract.p50_us {
                    tract = t;
                }
            }
            if let Some(m) = unrewritten.as_mut() {
                let (t, _, _) = time_tract(m, warmup, cli.iterations)?;
                if tract_unrewritten
                    .as_ref()
                    .is_none_or(|o| t.p50_us < o.p50_us)
                {
                    tract_unrewritten = Some(t);
                }
            }
            if ort_note.is_none() {
                match time_ort(&cli, spec, &input, &shape, warmup, &scratch) {
                    Ok((t, f)) => {
                        ort_first = f;
                        if ort.as_ref().is_none_or(|o| t.p50_us < o.p50_us) {
                            ort = Some(t);
                        }
                    }
                    Err(e) => ort_note = Some(format!("{e:#}")),
                }
            }
        }
        drop(model);
        drop(unrewritten);
        let mut row = Row {
            label: spec.label.to_string(),
            file: spec.path.display().to_string(),
            plan,
            size_bytes,
            params,
            tract,
            tract_unrewritten,
            process: spec.process,
            ..Row::default()
        };
        if ort.is_some() {
            row.ort_diff = Some(
                first
                    .iter()
                    .zip(&ort_first)
                    .map(|(a, b)| (f64::from(*a) - b).abs())
                    .fold(0.0, f64::max),
            );
        }
        row.ort = ort;
        row.ort_note = ort_note;
        if cli.skip_rss {
            row.rss_note = Some("skipped (--skip-rss)".into());
        } else {
            match measure_rss(&cli, spec, &scratch) {
                Ok(r) => row.rss = Some(r),
                Err(e) => row.rss_note = Some(format!("{e:#}")),
            }
        }
        rows.push(row);
    }
    let ipc = if cli.skip_ipc {
        None
    } else {
        eprintln!("bench: ipc-bench (IPC hop and frame → key, about two minutes)");
        Some(run_ipc_bench(&cli, &out).map_err(|e| format!("{e:#}")))
    };
    let load_end = loadavg();
    let (md, csv) = render(
        &cli,
        warmup,
        &specs,
        &rows,
        ipc.as_ref(),
        &load_start,
        &load_end,
    );
    std::fs::write(out.join("table3.md"), &md).context("cannot write table3.md")?;
    std::fs::write(out.join("table3.csv"), &csv).context("cannot write table3.csv")?;
    if rows.iter().all(|r| r.rss_note.is_none() || cli.skip_rss) {
        let _ = std::fs::remove_dir_all(&scratch);
    }
    print!("{md}");
    eprintln!(
        "bench: wrote {} and {}",
        out.join("table3.md").display(),
        out.join("table3.csv").display()
    );
    Ok(())
}

fn resolve_out(out: &Path) -> PathBuf {
    if out.is_absolute() {
        out.to_path_buf()
    } else if out == Path::new("target/bench") {
        workspace().join(out)
    } else {
        out.to_path_buf()
    }
}

/// One Table III row: its name, our cell, the paper's cell.
type TableLine = (
    &'static str,
    Box<dyn Fn(&Row) -> String>,
    Box<dyn Fn(&Paper) -> String>,
);

fn render(
    cli: &Cli,
    warmup: u64,
    specs: &[Spec],
    rows: &[Row],
    ipc: Option<&Result<Value, String>>,
    load_start: &str,
    load_end: &str,
) -> (String, String) {
    let mut md = String::new();
    let cpus = std::thread::available_parallelism().map_or(0, |n| n.get());
    md.push_str("# dualdrive Table III: models, latency, size, memory\n\n");
    md.push_str(&format!(
        "Machine: {cpus} CPUs, load average {load_start} at start, {load_end} at the end (other jobs share the machine: \
         compare ratios measured in this run). tract: one thread, batch 1, {warmup} warm-up + {} timed runs on a \
         mid-gray frame through the model's own preprocessing, loaded as steer-proc / brake-proc load it. \
         onnxruntime: Python, intra_op = inter_op = 1, sequential, all graph optimisations, the same input, \
         warm-up and runs. The two engines are timed alternately, {} rounds each; each engine's best round \
         (lowest p50) is shown. Peak RSS: VmHWM of the real release process on a synthetic 30 fps stream \
         ({:.0} s after a 3 s warm-up). Paper: Keras on an i7-12700H.\n\n",
        cli.iterations, cli.rounds, cli.rss_seconds
    ));
    // Table III layout: one column per model, ours next to the paper's.
    md.push_str("| | PilotNet (ours) | PilotNet (paper) | modified PilotNet (ours) | modified PilotNet (paper) | detector (ours) |\n|---|---|---|---|---|---|\n");
    let paper = |i: usize| specs.get(i).and_then(|s| s.paper.as_ref());
    let cell = |i: usize, f: &dyn Fn(&Row) -> String| rows.get(i).map_or("–".to_string(), f);
    let pcell = |i: usize, f: &dyn Fn(&Paper) -> String| paper(i).map_or("–".to_string(), f);
    let lines: Vec<TableLine> = vec![
        (
            "inference p50, ms (tract, 1 thread)",
            Box::new(|r: &Row| ms(r.tract.p50_us)),
            Box::new(|p: &Paper| format!("~{:.0} (Keras)", p.latency_ms)),
        ),
        (
            "inference p99, ms (tract)",
            Box::new(|r: &Row| ms(r.tract.p99_us)),
            Box::new(|_| "–".into()),
        ),
        (
            "onnxruntime p50 / p99, ms (1 thread)",
            Box::new(|r: &Row| {
                r.ort.as_ref().map_or("–".into(), |o| {
                    format!("{} / {}", ms(o.p50_us), ms(o.p99_us))
                })
            }),
            Box::new(|_| "–".into()),
        ),
        (
            "tract / onnxruntime (p50)",
            Box::new(|r: &Row| {
                r.ort.as_ref().map_or("–".into(), |o| {
                    format!("{:.2}x", r.tract.p50_us / o.p50_us)
                })
            }),
            Box::new(|_| "–".into()),
        ),
        (
            "tract alone (no load-time kernels / rewrites): p50, ms (/ onnxruntime)",
            Box::new(|r: &Row| {
                let Some(u) = &r.tract_unrewritten else {
                    return "same plan".into();
                };
                match &r.ort {
                    Some(o) => format!("{} ({:.2}x)", ms(u.p50_us), u.p50_us / o.p50_us),
                    None => ms(u.p50_us),
                }
            }),
            Box::new(|_| "–".into()),
        ),
        (
            "model size, MB",
            Box::new(|r: &Row| format!("{:.2} (ONNX)", mb(r.size_bytes))),
            Box::new(|p: &Paper| format!("{:.2} (Keras)", p.size_mb)),
        ),
        (
            "parameters",
            Box::new(|r: &Row| r.params.to_string()),
            Box::new(|p: &Paper| p.params.to_string()),
        ),
        (
            "peak RSS of the process, MB",
            Box::new(|r: &Row| {
                r.rss.as_ref().map_or("–".into(), |x| {
                    format!("{:.1} ({})", x.peak_mb, r.process)
                })
            }),
            Box::new(|p: &Paper| format!("~{:.0}", p.ram_mb)),
        ),
    ];
    for (name, ours, theirs) in &lines {
        md.push_str(&format!(
            "| {name} | {} | {} | {} | {} | {} |\n",
            cell(0, ours.as_ref()),
            pcell(0, theirs.as_ref()),
            cell(1, ours.as_ref()),
            pcell(1, theirs.as_ref()),
            cell(2, ours.as_ref()),
        ));
    }
    md.push_str("\nDetails per model:\n\n");
    for r in rows {
        md.push_str(&format!(
            "- {}: `{}`, plan {}; tract mean {} ms over {} runs",
            r.label,
            r.file,
            r.plan,
            ms(r.tract.mean_us),
            r.tract.n
        ));
        if let Some(u) = &r.tract_unrewritten {
            md.push_str(&format!(
                "; tract alone, without the load-time kernels / rewrites (same rounds), p50 {} ms, so they take {:.0}% off",
                ms(u.p50_us),
                (1.0 - r.tract.p50_us / u.p50_us) * 100.0
            ));
        }
        if let Some(o) = &r.ort {
            md.push_str(&format!(", onnxruntime mean {} ms", ms(o.mean_us)));
        }
        if let Some(d) = r.ort_diff {
            md.push_str(&format!(
                ", max |tract − onnxruntime| of the first outputs {d:.2e}"
            ));
        }
        if let Some(n) = &r.ort_note {
            md.push_str(&format!("; onnxruntime: {n}"));
        }
        if let Some(x) = &r.rss {
            md.push_str(&format!("; {} CPU {:.1}% at 30 fps", r.process, x.cpu_pct));
            if let Some(l) = &x.spin_line {
                md.push_str(&format!("; its log at exit: `{}`", l.replace('`', "'")));
            }
        }
        if let Some(n) = &r.rss_note {
            md.push_str(&format!("; RSS: {n}"));
        }
        md.push('\n');
    }

    // Targets.
    md.push_str("\n## Targets (issue 4)\n\n");
    let find = |label: &str| rows.iter().find(|r| r.label == label);
    if let (Some(orig), Some(modi)) = (find("PilotNet"), find("modified PilotNet")) {
        let ratio = modi.tract.p50_us / orig.tract.p50_us;
        md.push_str(&format!(
            "- modified PilotNet p50 ≤ 0.5 ms: {} ms ({})\n- modified ≤ 0.30x the original's p50: {ratio:.2}x ({})\n",
            ms(modi.tract.p50_us),
            verdict(modi.tract.p50_us <= 500.0),
            verdict(ratio <= 0.30)
        ));
    }
    for r in rows {
        match &r.ort {
            Some(o) => {
                let ratio = r.tract.p50_us / o.p50_us;
                md.push_str(&format!(
                    "- {} within 1.5x of onnxruntime single-thread: {ratio:.2}x ({})\n",
                    r.label,
                    verdict(ratio <= 1.5)
                ));
            }
            None => md.push_str(&format!(
                "- {} within 1.5x of onnxruntime: not measured\n",
                r.label
            )),
        }
    }
    for r in rows {
        if let Some(x) = &r.rss {
            md.push_str(&format!(
                "- {} with {} peak RSS ≤ 50 MB: {:.1} MB ({})\n",
                r.process,
                r.label,
                x.peak_mb,
                verdict(x.peak_mb <= 50.0)
            ));
        }
    }

    // Pipeline figures from ipc-bench.
    md.push_str("\n## Pipeline: IPC hop and frame → key (ipc-bench)\n\n");
    match ipc {
        None => md.push_str("skipped (--skip-ipc)\n"),
        Some(Err(e)) => md.push_str(&format!("ipc-bench failed: {e}\n")),
        Some(Ok(v)) => {
            md.push_str(&format!(
                "Load average {} at its start, spin budget {} µs. Full report: ipc-bench.md.\n\n",
                v["load_average_start"].as_str().unwrap_or("?"),
                v["spin_us"]
            ));
            md.push_str("| frame | transport | receiver | pinned | p50 µs | p99 µs | rx CPU % | caught spinning % |\n|---|---|---|---|---|---|---|---|\n");
            for h in v["hops"].as_array().into_iter().flatten() {
                let caught = h["caught_pct"]
                    .as_f64()
                    .map_or("–".to_string(), |c| format!("{c:.0}"));
                md.push_str(&format!(
                    "| {} | {} | {} | {} | {:.1} | {:.1} | {:.1} | {caught} |\n",
                    h["frame"].as_str().unwrap_or("?"),
                    h["transport"].as_str().unwrap_or("?"),
                    h["receiver"].as_str().unwrap_or("?"),
                    if h["pinned"].as_bool().unwrap_or(false) {
                        "yes"
                    } else {
                        "no"
                    },
                    h["p50_us"].as_f64().unwrap_or(f64::NAN),
                    h["p99_us"].as_f64().unwrap_or(f64::NAN),
                    h["rx_cpu_pct"].as_f64().unwrap_or(f64::NAN),
                ));
            }
            let e2e = &v["e2e"];
            if e2e.is_object() {
                md.push_str("\n| frame → key at 30 fps, both models | n | p50 ms | p99 ms |\n|---|---|---|---|\n");
                for (name, key) in [
                    ("steering key decision", "steer_key"),
                    ("braking key decision", "brake_key"),
                    ("decision with both commands", "both"),
                ] {
                    let s = &e2e[key];
                    md.push_str(&format!(
                        "| {name} | {} | {:.2} | {:.2} |\n",
                        s["n"],
                        s["p50_ms"].as_f64().unwrap_or(f64::NAN),
                        s["p99_ms"].as_f64().unwrap_or(f64::NAN)
                    ));
                }
            }
        }
    }

    let mut csv = String::from(
        "model,file,plan,onnx_size_mb,parameters,tract_p50_ms,tract_p99_ms,tract_mean_ms,ort_p50_ms,ort_p99_ms,tract_over_ort_p50,process,peak_rss_mb,process_cpu_pct,paper_latency_ms,paper_size_mb,paper_ram_mb,paper_parameters\n",
    );
    for (r, s) in rows.iter().zip(specs) {
        let num = |x: f64| {
            if x.is_nan() {
                String::new()
            } else {
                format!("{x:.4}")
            }
        };
        let ort = r.ort.clone();
        csv.push_str(&format!(
            "{},{},{},{:.3},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            r.label,
            r.file,
            r.plan.replace(',', ";"),
            mb(r.size_bytes),
            r.params,
            num(r.tract.p50_us / 1e3),
            num(r.tract.p99_us / 1e3),
            num(r.tract.mean_us / 1e3),
            ort.as_ref().map_or(String::new(), |o| num(o.p50_us / 1e3)),
            ort.as_ref().map_or(String::new(), |o| num(o.p99_us / 1e3)),
            ort.as_ref()
                .map_or(String::new(), |o| num(r.tract.p50_us / o.p50_us)),
            r.process,
            r.rss.as_ref().map_or(String::new(), |x| num(x.peak_mb)),
            r.rss.as_ref().map_or(String::new(), |x| num(x.cpu_pct)),
            s.paper
                .as_ref()
                .map_or(String::new(), |p| num(p.latency_ms)),
            s.paper.as_ref().map_or(String::new(), |p| num(p.size_mb)),
            s.paper.as_ref().map_or(String::new(), |p| num(p.ram_mb)),
            s.paper
                .as_ref()
                .map_or(String::new(), |p| p.params.to_string()),
        ));
    }
    (md, csv)
}
