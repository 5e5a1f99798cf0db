//! supervisor: starts dualdrive's four processes, logs each to its own file under a run
//! directory, restarts crashed ones with exponential back-off, and stops everything cleanly on
//! Ctrl-C/SIGTERM or when the run is over.

mod policy;

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use clap::{Parser, ValueEnum};
use policy::{Exit, Restart, RestartPolicy, RestartState, Verdict};
use serde_json::json;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum SourceArg {
    Synthetic,
    Images,
    Sim,
    /// A game window (--window) or screen region (--region) captured from the screen.
    Screen,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum OutputArg {
    Log,
    Sim,
    Keyboard,
}

/// Runs dualdrive: frame-server → steer-proc + brake-proc → actuator, supervised.
///
/// With no arguments it drives dualdrive's simulator (highway-day-sunny, lockstep clock) with
/// the shipped models for 30 s of world time and prints a summary; the run directory
/// (target/runs/<time>/) holds each process's log and pid file, the summaries, the key log
/// and a PNG strip of the drive.
///
/// Examples:
///   supervisor                                          # drive the simulator, print a summary
///   supervisor --scene city-night-rain --seed 4 --duration 60
///   supervisor --source screen --window "Grand Theft Auto V" --output keyboard
///   supervisor --source synthetic --output log --duration 10
///   supervisor --source images --dir data/drive1 --output log
///   supervisor --steer-model models/pilotnet.onnx --brake-mode paper
///
/// Every default can also be set in the environment (DUALDRIVE_SOURCE, DUALDRIVE_STEER_MODEL, ...).
#[derive(Debug, Parser)]
#[command(version, about, long_about, verbatim_doc_comment)]
struct Cli {
    /// Where frames come from (frame-server --source).
    #[arg(long, value_enum, default_value = "sim", env = "DUALDRIVE_SOURCE")]
    source: SourceArg,
    /// Dataset directory for --source images.
    #[arg(long)]
    dir: Option<PathBuf>,
    /// --source screen: the window to capture, by title (frame-server --window).
    #[arg(long, conflicts_with = "region")]
    window: Option<String>,
    /// --source screen: the screen region to capture, X,Y,W,H (frame-server --region).
    #[arg(long)]
    region: Option<String>,
    /// Simulator condition (road-time-weather) and seed.
    #[arg(long, default_value = "highway-day-sunny", env = "DUALDRIVE_SCENE")]
    scene: String,
    #[arg(long, default_value_t = 1, env = "DUALDRIVE_SEED")]
    seed: u64,
    /// Simulator clock: lockstep (deterministic, as fast as the models) or realtime.
    #[arg(long, default_value = "lockstep", env = "DUALDRIVE_CLOCK")]
    clock: String,
    /// Frame rate (wall clock, or the simulator's tick rate in lockstep).
    #[arg(long)]
    fps: Option<f64>,
    /// Frame size and format passed to frame-server.
    #[arg(long)]
    width: Option<u32>,
    #[arg(long)]
    height: Option<u32>,
    #[arg(long)]
    format: Option<String>,
    /// Steering model (ONNX) for steer-proc.
    #[arg(
        long,
        default_value = "models/pilotnet_modified.onnx",
        env = "DUALDRIVE_STEER_MODEL"
    )]
    steer_model: PathBuf,
    /// Detector model (ONNX) for brake-proc.
    #[arg(
        long,
        default_value = "models/detector.onnx",
        env = "DUALDRIVE_BRAKE_MODEL"
    )]
    brake_model: PathBuf,
    /// brake-proc's decision: paper or geometric (default: brake-proc's).
    #[arg(long, env = "DUALDRIVE_BRAKE_MODE")]
    brake_mode: Option<String>,
    /// Where the keys go (actuator --output). `sim` needs --source sim.
    #[arg(long, value_enum, env = "DUALDRIVE_OUTPUT")]
    output: Option<OutputArg>,
    /// --output keyboard: the key map (actuator --key-map: inline `w=up,a=left,...` or a file).
    /// The supervisor also uses it to release every mapped key when the actuator dies by a
    /// signal (kill -9 cannot be caught), before restarting it.
    #[arg(long, env = "DUALDRIVE_KEY_MAP")]
    key_map: Option<String>,
    /// Length of the run in seconds (world time for the simulator in lockstep, else wall clock);
    /// the run ends when frame-server finishes. Default: 30 for the simulator, else until Ctrl-C.
    #[arg(long, env = "DUALDRIVE_DURATION")]
    duration: Option<f64>,
    /// Actuator input deadline in ms.
    #[arg(long)]
    deadline_ms: Option<u64>,
    /// Run directory for logs, pid files and summaries (default: target/runs/<UTC time>).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Restart policy for crashed processes.
    #[arg(long, value_enum, default_value = "on-failure")]
    restart: Restart,
    /// Restarts allowed per process; past it the run stops with an error.
    #[arg(long, default_value_t = 5)]
    max_restarts: u32,
    /// Back-off before the first restart (ms); doubles per quick failure up to --backoff-cap-ms.
    #[arg(long, default_value_t = 250)]
    backoff_base_ms: u64,
    #[arg(long, default_value_t = 8000)]
    backoff_cap_ms: u64,
    /// A process that ran this long (s) before crashing starts the back-off from the base again.
    #[arg(long, default_value_t = 10.0)]
    stable_s: f64,
    /// On stop: SIGTERM, then SIGKILL after this many ms.
    #[arg(long, default_value_t = 3000)]
    grace_ms: u64,
    /// Directory of the dualdrive binaries (default: the supervisor's own directory).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Only start these processes (comma list of frame-server, steer-proc, brake-proc,
    /// actuator); for tests and partial setups.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// Extra arguments for each process, as one whitespace-separated string.
    #[arg(long, allow_hyphen_values = true)]
    frame_server_args: Option<String>,
    #[arg(long, allow_hyphen_values = true)]
    steer_args: Option<String>,
    #[arg(long, allow_hyphen_values = true)]
    brake_args: Option<String>,
    #[arg(long, allow_hyphen_values = true)]
    actuator_args: Option<String>,
    /// Do not print the end-of-run summary.
    #[arg(long)]
    quiet: bool,
    /// Show the drive live in the viewer's window: auto = when a display exists ($DISPLAY) and
    /// the viewer binary is built. The viewer only listens, so it never disturbs the drive.
    #[arg(long, value_enum, default_value = "auto", env = "DUALDRIVE_VIEWER")]
    viewer: ViewerArg,
    /// Extra flags for the viewer (e.g. "--scale 3 --record drive.gif").
    #[arg(long, allow_hyphen_values = true)]
    viewer_args: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum ViewerArg {
    Auto,
    On,
    Off,
}

/// Whether a graphical display is there for the viewer's window.
fn display_available() -> bool {
    ["DISPLAY", "WAYLAND_DISPLAY"]
        .iter()
        .any(|v| std::env::var_os(v).is_some_and(|d| !d.is_empty()))
}

const NAMES: [&str; 4] = ["actuator", "steer-proc", "brake-proc", "frame-server"];
/// Started after the four, only where wanted (`--viewer`); not part of `--only`'s choice.
const VIEWER: &str = "viewer";

struct Proc {
    name: &'static str,
    program: PathBuf,
    args: Vec<String>,
    child: Option<Child>,
    started: Instant,
    state: RestartState,
    restart_at: Option<Instant>,
    down: bool,
}

fn split_args(s: &Option<String>) -> Vec<String> {
    s.as_deref()
        .map(|s| s.split_whitespace().map(str::to_string).collect())
        .unwrap_or_default()
}

/// The default run directory's name: the UTC time, with a suffix when a run started in the same
/// second already took it (two runs must never share logs and pid files).
fn fresh_run_name(bin_dir: &Path) -> String {
    let stamp = logging::utc_stamp();
    let runs = bin_dir.parent().unwrap_or(bin_dir).join("runs");
    (1..)
        .map(|n| {
            if n == 1 {
                stamp.clone()
            } else {
                format!("{stamp}-{n}")
            }
        })
        .find(|name| !runs.join(name).exists())
        .unwrap_or(stamp)
}

/// Resolves a model path: as given when it exists, else relative to the workspace root (the
/// binaries live in <root>/target/release).
fn resolve(path: &Path, bin_dir: &Path) -> PathBuf {
    if path.is_absolute() || path.exists() {
        return path.to_path_buf();
    }
    for up in [bin_dir.parent().and_then(Path::parent), bin_dir.parent()]
        .into_iter()
        .flatten()
    {
        let candidate = up.join(path);
        if candidate.exists() {
            return candidate;
        }
    }
    path.to_path_buf()
}

struct Plan {
    procs: Vec<Proc>,
    run_dir: PathBuf,
    duration: Option<f64>,
    /// With `--output keyboard`: the key map to release after the actuator dies.
    keyboard: Option<os_keys::KeyMap>,
}

/// The pilot's cruise speed in the simulator (actuator --target-speed), by road: a camera-only
/// pilot cannot see a corner's radius before it is in it, so it cruises at a speed its corners
/// allow (the city's have 13-18 m radii); the training data was recorded at similar speeds.
fn cruise_speed(scene: &str) -> f32 {
    if scene.starts_with("city") {
        6.0
    } else {
        14.0
    }
}

fn plan(cli: &Cli) -> Result<Plan> {
    let exe = std::env::current_exe().context("cannot find the supervisor's own path")?;
    let bin_dir = match &cli.bin_dir {
        Some(d) => d.clone(),
        None => exe
            .parent()
            .map(Path::to_path_buf)
            .ok_or_else(|| anyhow!("the supervisor's path has no parent directory"))?,
    };
    let run_dir = match &cli.run_dir {
        Some(d) => d.clone(),
        None => bin_dir
            .parent()
            .unwrap_or(&bin_dir)
            .join("runs")
            .join(fresh_run_name(&bin_dir)),
    };
    std::fs::create_dir_all(&run_dir)
        .with_context(|| format!("cannot create the run directory {}", run_dir.display()))?;
    let is_sim = cli.source == SourceArg::Sim;
    let output = cli.output.unwrap_or(if is_sim {
        OutputArg::Sim
    } else {
        OutputArg::Log
    });
    if output == OutputArg::Sim && !is_sim {
        bail!("--output sim feeds the keys back into the simulator: it needs --source sim");
    }
    let duration = cli.duration.or(if is_sim { Some(30.0) } else { None });
    if let Some(d) = duration {
        if !(d.is_finite() && d > 0.0) {
            bail!("--duration must be a positive number of seconds, got {d}");
        }
    }
    let rd = |f: &str| run_dir.join(f).display().to_string();

    let mut fs: Vec<String> = vec![
        "--source".into(),
        format!("{:?}", cli.source).to_lowercase(),
    ];
    match cli.source {
        SourceArg::Images => {
            let dir = cli
                .dir
                .as_ref()
                .ok_or_else(|| anyhow!("--source images needs --dir DATASET_DIR"))?;
            fs.extend(["--dir".into(), dir.display().to_string()]);
        }
        SourceArg::Sim => {
            fs.extend([
                "--scene".into(),
                cli.scene.clone(),
                "--seed".into(),
                cli.seed.to_string(),
                "--clock".into(),
                cli.clock.clone(),
                "--strip".into(),
                rd("strip.png"),
            ]);
        }
        SourceArg::Screen => {
            if let Some(w) = &cli.window {
                fs.extend(["--window".into(), w.clone()]);
            }
            if let Some(r) = &cli.region {
                fs.extend(["--region".into(), r.clone()]);
            }
        }
        SourceArg::Synthetic => {}
    }
    if cli.source != SourceArg::Screen && (cli.window.is_some() || cli.region.is_some()) {
        bail!("--window and --region are for --source screen");
    }
    if let Some(f) = cli.fps {
        fs.extend(["--fps".into(), f.to_string()]);
    }
    for (flag, v) in [("--width", cli.width), ("--height", cli.height)] {
        if let Some(v) = v {
            fs.extend([flag.into(), v.to_string()]);
        }
    }
    if let Some(f) = &cli.format {
        fs.extend(["--format".into(), f.clone()]);
    }
    if let Some(d) = duration {
        fs.extend(["--duration".into(), d.to_string()]);
    }
    fs.extend(["--summary".into(), rd("frame-server-summary.json")]);
    fs.extend(split_args(&cli.frame_server_args));

    let mut steer = vec![
        "--model".into(),
        resolve(&cli.steer_model, &bin_dir).display().to_string(),
    ];
    steer.extend(split_args(&cli.steer_args));
    let mut brake = vec![
        "--model".into(),
        resolve(&cli.brake_model, &bin_dir).display().to_string(),
    ];
    if let Some(m) = &cli.brake_mode {
        brake.extend(["--brake-mode".into(), m.clone()]);
    }
    brake.extend(split_args(&cli.brake_args));
    let mut act: Vec<String> = vec!["--output".into(), format!("{output:?}").to_lowercase()];
    match output {
        OutputArg::Log => act.extend(["--log-file".into(), rd("keys.jsonl")]),
        _ => act.extend(["--key-log".into(), rd("keys.jsonl")]),
    }
    let keyboard = match (output, &cli.key_map) {
        (OutputArg::Keyboard, Some(m)) => {
            act.extend(["--key-map".into(), m.clone()]);
            Some(os_keys::KeyMap::load(m).with_context(|| format!("invalid --key-map {m:?}"))?)
        }
        (OutputArg::Keyboard, None) => Some(os_keys::KeyMap::default()),
        (_, Some(_)) => bail!("--key-map is for --output keyboard"),
        (_, None) => None,
    };
    act.extend(["--summary".into(), rd("actuator-summary.json")]);
    if let Some(d) = cli.deadline_ms {
        act.extend(["--deadline-ms".into(), d.to_string()]);
    }
    let extra_act = split_args(&cli.actuator_args);
    if cli.source == SourceArg::Sim && !extra_act.iter().any(|a| a == "--target-speed") {
        act.extend([
            "--target-speed".into(),
            cruise_speed(&cli.scene).to_string(),
        ]);
    }
    act.extend(extra_act);

    for name in &cli.only {
        if !NAMES.contains(&name.as_str()) {
            bail!(
                "--only: unknown process {name:?} (one of {})",
                NAMES.join(", ")
            );
        }
    }
    let mut procs = Vec::new();
    for (name, args) in NAMES.into_iter().zip([act, steer, brake, fs]) {
        if !cli.only.is_empty() && !cli.only.iter().any(|o| o == name) {
            continue;
        }
        let program = bin_dir.join(name);
        if !program.exists() {
            bail!(
                "{} not found; build the binaries first: cargo build --release --workspace --bins (or run scripts/drive)",
                program.display()
            );
        }
        procs.push(Proc {
            name,
            program,
            args,
            child: None,
            started: Instant::now(),
            state: RestartState::default(),
            restart_at: None,
            down: false,
        });
    }
    let viewer_program = bin_dir.join(VIEWER);
    let want_viewer = match cli.viewer {
        ViewerArg::Off => false,
        ViewerArg::On => true,
        ViewerArg::Auto => display_available() && viewer_program.exists(),
    };
    if want_viewer {
        if !viewer_program.exists() {
            bail!(
                "--viewer on: {} not found; build it: cargo build --release -p viewer",
                viewer_program.display()
            );
        }
        procs.push(Proc {
            name: VIEWER,
            program: viewer_program,
            args: split_args(&cli.viewer_args),
            child: None,
            started: Instant::now(),
            state: RestartState::default(),
            restart_at: None,
            down: false,
        });
    }
    Ok(Plan {
        procs,
        run_dir,
        duration,
        keyboard,
    })
}

struct Events(File);

impl Events {
    fn log(&mut self, event: &str, fields: serde_json::Value) {
        let mut v = json!({"t_ns": schemas::monotonic_ns(), "event": event});
        if let (Some(o), serde_json::Value::Object(extra)) = (v.as_object_mut(), fields) {
            o.extend(extra);
        }
        let _ = writeln!(self.0, "{v}");
    }
}

fn spawn(p: &mut Proc, run_dir: &Path, events: &mut Events) -> Result<()> {
    let log_path = run_dir.join(format!("{}.log", p.name));
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("cannot open {}", log_path.display()))?;
    let err = log
        .try_clone()
        .context("cannot duplicate the log file handle")?;
    let mut cmd = Command::new(&p.program);
    cmd.args(&p.args)
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err)
        .env(
            "IOX2_LOG_LEVEL",
            std::env::var("IOX2_LOG_LEVEL").unwrap_or_else(|_| "Error".into()),
        );
    // SAFETY: prctl is async-signal-safe; it only asks the kernel to SIGTERM the child when the
    // supervisor dies, so no process outlives a killed supervisor holding keys.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let child = cmd
        .spawn()
        .with_context(|| format!("cannot start {}", p.program.display()))?;
    let pid = child.id();
    std::fs::write(run_dir.join(format!("{}.pid", p.name)), format!("{pid}\n"))
        .with_context(|| format!("cannot write {}.pid", p.name))?;
    tracing::info!(pid, "started {} {}", p.name, p.args.join(" "));
    events.log(
        "start",
        json!({"process": p.name, "pid": pid, "args": p.args}),
    );
    p.child = Some(child);
    p.started = Instant::now();
    p.restart_at = None;
    Ok(())
}

fn signal(child: &Child, sig: i32) {
    // SAFETY: kill(2) on our own child's pid; a pid that already exited is harmless (ESRCH).
    unsafe {
        libc::kill(child.id() as i32, sig);
    }
}

/// Releases every key of `map` through a fresh connection to `$DISPLAY` (the actuator's), for
/// when the actuator could not (killed by a signal).
fn release_keys(map: &os_keys::KeyMap, events: &mut Events, why: String) {
    match os_keys::emergency_release(None, map) {
        Ok(()) => {
            tracing::info!("released every mapped key after the actuator exited ({why})");
            events.log("keys_released", json!({"why": why}));
        }
        Err(e) => {
            tracing::error!("cannot release the keys after the actuator exited ({why}): {e}");
            events.log(
                "keys_release_failed",
                json!({"why": why, "error": e.to_string()}),
            );
        }
    }
}

/// SIGTERM everyone, wait up to `grace`, SIGKILL the rest. Frame-server first, so the models and
/// the actuator see the end of the stream rather than a dead model.
fn stop_all(procs: &mut [Proc], grace: Duration, events: &mut Events, run_dir: &Path) {
    let order = [
        "frame-server",
        "steer-proc",
        "brake-proc",
        "actuator",
        VIEWER,
    ];
    for name in order {
        if let Some(c) = procs
            .iter()
            .find(|p| p.name == name)
            .and_then(|p| p.child.as_ref())
        {
            signal(c, libc::SIGTERM);
        }
    }
    let deadline = Instant::now() + grace;
    loop {
        let mut alive = 0;
        for p in procs.iter_mut() {
            if let Some(c) = p.child.as_mut() {
                match c.try_wait() {
                    Ok(Some(status)) => {
                        let exit = Exit::from_status(status);
                        events.log(
                            "stopped",
                            json!({"process": p.name, "exit": exit.describe()}),
                        );
                        tracing::info!("{} stopped ({})", p.name, exit.describe());
                        p.child = None;
                    }
                    Ok(None) => alive += 1,
                    Err(_) => p.child = None,
                }
            }
        }
        if alive == 0 {
            break;
        }
        if Instant::now() >= deadline {
            for p in procs.iter_mut() {
                if let Some(mut c) = p.child.take() {
                    tracing::warn!("{} did not stop within {grace:?}: SIGKILL", p.name);
                    events.log("killed", json!({"process": p.name}));
                    signal(&c, libc::SIGKILL);
                    let _ = c.wait();
                }
            }
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    for p in procs.iter() {
        let _ = std::fs::remove_file(run_dir.join(format!("{}.pid", p.name)));
    }
}

fn read_json(path: &Path) -> Option<serde_json::Value> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

fn print_summary(run_dir: &Path, restarts: &BTreeMap<&str, u32>, wall: f64, outcome: &str) {
    println!("dualdrive run: {outcome} after {wall:.1} s");
    println!("  run directory: {}", run_dir.display());
    if let Some(fs) = read_json(&run_dir.join("frame-server-summary.json")) {
        println!(
            "  frames: {} published ({} unconsumed) at {:.1}/s from {}",
            fs["frames_published"],
            fs["frames_unconsumed"],
            fs["fps_achieved"].as_f64().unwrap_or(0.0),
            fs["source"].as_str().unwrap_or("?")
        );
        let s = &fs["source_summary"];
        if s.get("autonomy_pct").is_some() {
            println!(
                "  drive: {} {} seed {}: {:.1} s world time, {:.0} m, {} interventions, {} collisions, autonomy {:.1}%, mean |offset| {:.2} m, lockstep timeouts {}",
                s["scene"].as_str().unwrap_or("?"),
                s["clock"].as_str().unwrap_or("?"),
                s["seed"],
                s["world_seconds"].as_f64().unwrap_or(0.0),
                s["distance_m"].as_f64().unwrap_or(0.0),
                s["interventions"],
                s["collisions"],
                s["autonomy_pct"].as_f64().unwrap_or(0.0),
                s["mean_abs_lateral_offset_m"].as_f64().unwrap_or(0.0),
                s["lockstep_timeouts"],
            );
        }
    }
    if let Some(a) = read_json(&run_dir.join("actuator-summary.json")) {
        let lat = &a["latency_capture_to_key_us"];
        println!(
            "  actuator: {} frames, {} steer / {} brake commands, {} mode changes; normal {:.1} s, degraded {:.1} s, failsafe {:.1} s; frame→key p50 {} µs, p99 {} µs",
            a["frames_seen"], a["steer_commands"], a["brake_commands"], a["mode_changes"],
            a["seconds_normal"].as_f64().unwrap_or(0.0), a["seconds_degraded"].as_f64().unwrap_or(0.0), a["seconds_failsafe"].as_f64().unwrap_or(0.0),
            lat["p50"], lat["p99"],
        );
    }
    let r: Vec<String> = restarts.iter().map(|(n, c)| format!("{n} {c}")).collect();
    println!("  restarts: {}", r.join(", "));
    if run_dir.join("strip.png").exists() {
        println!(
            "  strip of the drive: {}",
            run_dir.join("strip.png").display()
        );
    }
    println!(
        "  logs: {}/<process>.log, keys: {}/keys.jsonl",
        run_dir.display(),
        run_dir.display()
    );
}

fn main() {
    logging::init("info", false);
    let cli = Cli::parse();
    match run(&cli) {
        Ok(true) => {}
        Ok(false) => std::process::exit(1),
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("supervisor: error: {e:#}");
            std::process::exit(1);
        }
    }
}

/// Returns whether the run ended well.
fn run(cli: &Cli) -> Result<bool> {
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("cannot install the SIGINT/SIGTERM handler")?;
    }
    let Plan {
        mut procs,
        run_dir,
        duration,
        keyboard,
    } = plan(cli)?;
    let cleaned = schemas::remove_dead_nodes();
    if cleaned > 0 {
        tracing::info!("removed the iceoryx2 resources of {cleaned} dead nodes");
    }
    let policy = RestartPolicy {
        restart: cli.restart,
        max_restarts: cli.max_restarts,
        backoff_base: Duration::from_millis(cli.backoff_base_ms),
        backoff_cap: Duration::from_millis(cli.backoff_cap_ms.max(cli.backoff_base_ms)),
        stable_after: Duration::from_secs_f64(cli.stable_s.max(0.0)),
    };
    let mut events = Events(
        File::create(run_dir.join("events.jsonl"))
            .context("cannot create events.jsonl in the run directory")?,
    );
    events.log(
        "run",
        json!({"run_dir": run_dir.display().to_string(), "duration_s": duration}),
    );
    tracing::info!("run directory {}", run_dir.display());
    for p in procs.iter_mut() {
        spawn(p, &run_dir, &mut events)?;
    }
    let started = Instant::now();
    // A lockstep world may run slower than real time (slow models): allow it generously.
    let wall_cap = duration.map(|d| Duration::from_secs_f64(d * 4.0 + 60.0));
    let has_fs = procs.iter().any(|p| p.name == "frame-server");
    let mut outcome = "stopped by Ctrl-C/SIGTERM";
    let mut ok = true;
    'run: while !stop.load(Ordering::Relaxed) {
        if let (Some(cap), Some(d)) = (wall_cap, duration) {
            if started.elapsed() >= cap || (!has_fs && started.elapsed().as_secs_f64() >= d) {
                outcome = if has_fs {
                    "wall-clock cap reached"
                } else {
                    "duration reached"
                };
                if has_fs {
                    tracing::warn!("the run did not finish within {cap:?} of wall clock; stopping");
                }
                break;
            }
        }
        for i in 0..procs.len() {
            let p = &mut procs[i];
            if let Some(at) = p.restart_at {
                if Instant::now() >= at {
                    events.log(
                        "restart",
                        json!({"process": p.name, "restart": p.state.restarts}),
                    );
                    tracing::info!("restarting {} (restart {})", p.name, p.state.restarts);
                    spawn(p, &run_dir, &mut events)?;
                }
                continue;
            }
            let Some(child) = p.child.as_mut() else {
                continue;
            };
            let Some(status) = child.try_wait().context("waiting for a child")? else {
                continue;
            };
            let exit = Exit::from_status(status);
            let ran = p.started.elapsed();
            p.child = None;
            if p.name == "actuator" && matches!(exit, Exit::Signal(_)) {
                if let Some(map) = &keyboard {
                    // A signal it could not catch (SIGKILL) may have left keys down.
                    release_keys(map, &mut events, exit.describe());
                }
            }
            events.log(
                "exit",
                json!({"process": p.name, "exit": exit.describe(), "ran_s": ran.as_secs_f64()}),
            );
            if p.name == "frame-server" && exit.success() {
                tracing::info!("frame-server finished its source: the run is over");
                outcome = "finished";
                break 'run;
            }
            if p.name == VIEWER {
                // Only an observer: a closed or failed window must not end or restart the drive.
                tracing::warn!("viewer {}; the drive goes on without it", exit.describe());
                p.down = true;
                continue;
            }
            match policy.on_exit(&mut p.state, exit, ran) {
                Verdict::RestartAfter(delay) => {
                    tracing::warn!(
                        "{} {} after {:.1} s; restarting in {delay:?}",
                        p.name,
                        exit.describe(),
                        ran.as_secs_f64()
                    );
                    events.log(
                        "backoff",
                        json!({"process": p.name, "delay_ms": delay.as_millis() as u64}),
                    );
                    p.restart_at = Some(Instant::now() + delay);
                }
                Verdict::StayDown => {
                    tracing::warn!(
                        "{} {}; not restarted (--restart {:?})",
                        p.name,
                        exit.describe(),
                        cli.restart
                    );
                    p.down = true;
                    if procs
                        .iter()
                        .all(|p| p.child.is_none() && p.restart_at.is_none())
                    {
                        outcome = "every process exited";
                        ok = false;
                        break 'run;
                    }
                }
                Verdict::GiveUp => {
                    tracing::error!(
                        "{} {}; gave up after {} restarts",
                        p.name,
                        exit.describe(),
                        p.state.restarts
                    );
                    outcome = "a process kept failing";
                    ok = false;
                    break 'run;
                }
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    stop_all(
        &mut procs,
        Duration::from_millis(cli.grace_ms),
        &mut events,
        &run_dir,
    );
    if let Some(map) = &keyboard {
        // The actuator releases its keys on SIGTERM; after a SIGKILL at the end of the grace
        // period it could not: release them all once more (harmless when none is down).
        release_keys(map, &mut events, "end of run".to_string());
    }
    let restarts: BTreeMap<&str, u32> = procs.iter().map(|p| (p.name, p.state.restarts)).collect();
    events.log("end", json!({"outcome": outcome, "restarts": restarts}));
    if !cli.quiet {
        print_summary(
            &run_dir,
            &restarts,
            started.elapsed().as_secs_f64(),
            outcome,
        );
    }
    Ok(ok)
}
