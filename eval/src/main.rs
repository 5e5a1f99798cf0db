//! `eval`: closed-loop evaluation of dualdrive (the paper's Table IV, and braking scenarios).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Parser;
use eval::plan::{self, BrakeMode, Kind, PlanSpec, Session, SteerModel};
use eval::results::{self, SessionResult};
use eval::{plot, report};

/// Closed-loop evaluation: drives the real pipeline (frame-server with the simulator,
/// steer-proc, brake-proc, actuator, under the supervisor) for every condition and steering
/// model, and writes the paper's Table IV measured here.
///
/// Each session is a supervisor run in its own run directory (logs, summaries, a per-tick trace)
/// and its own iceoryx2 namespace, so it never meets another drive on the machine. The clock is
/// lockstep by default: deterministic for a seed and faster than real time (the world waits for
/// the actuator's keys for every frame; the actuator's deadlines are raised so that a slow
/// moment of a loaded machine cannot count as a dead process).
///
/// Outputs (in --out): table4.md (Table IV + braking scenarios + targets), sessions.csv,
/// autonomy.png, offsets.png, and sessions/<name>/ with each run.
///
/// Examples:
///   eval                                     # 8 conditions x both models, 5 min each, + braking
///   eval --minutes 1 --conditions city-day-sunny,city-night-rain
///   eval --models models/pilotnet_modified.onnx --no-scenarios
///   eval --clock realtime --minutes 2        # latency counts, as in the paper
#[derive(Parser, Debug)]
#[command(version, about, long_about, verbatim_doc_comment)]
struct Cli {
    /// Conditions: `all` (the paper's eight), `none` (braking scenarios only) or a comma list of road-time-weather
    /// (highway|city, day|night, sunny|rain|clear).
    #[arg(long, default_value = "all")]
    conditions: String,
    /// Steering models (comma list of ONNX files), each driven in every condition.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "models/pilotnet.onnx,models/pilotnet_modified.onnx"
    )]
    models: Vec<PathBuf>,
    /// Detector for brake-proc.
    #[arg(long, default_value = "models/detector.onnx")]
    brake_model: PathBuf,
    /// Braking in the Table IV sessions.
    #[arg(long, value_enum, default_value = "geometric")]
    brake_mode: BrakeMode,
    /// Simulated minutes per session (the paper: 5).
    #[arg(long, default_value_t = 5.0)]
    minutes: f64,
    /// World seed (same seed, models and flags = same drive in lockstep).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Traffic density, 0 (empty) to 3.
    #[arg(long, default_value_t = 1.0)]
    traffic: f32,
    /// Simulator clock: lockstep (deterministic) or realtime (wall clock, latency counts).
    #[arg(long, value_enum, default_value = "lockstep")]
    clock: ClockArg,
    /// The pilot's cruise speed on highways, m/s (actuator --target-speed). A camera-only
    /// pilot cannot see a corner's radius before it is in it, so it cruises at a speed its
    /// curves allow; the training data was recorded at similar speeds.
    #[arg(long, default_value_t = 14.0)]
    highway_speed: f32,
    /// The pilot's cruise speed in the city, m/s (its corners have 13-18 m radii).
    #[arg(long, default_value_t = 6.0)]
    city_speed: f32,
    /// Braking scenarios (lead vehicle stops, cut-in) in these scenes, with each of
    /// --scenario-modes, driven by the first model.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "highway-day-sunny,city-day-sunny"
    )]
    scenario_scenes: Vec<String>,
    #[arg(
        long,
        value_delimiter = ',',
        value_enum,
        default_value = "geometric,paper,off"
    )]
    scenario_modes: Vec<BrakeMode>,
    /// Simulated minutes per braking-scenario session.
    #[arg(long, default_value_t = 2.0)]
    scenario_minutes: f64,
    /// Traffic density of the braking scenarios.
    #[arg(long, default_value_t = 2.0)]
    scenario_traffic: f32,
    /// Skip the braking scenarios.
    #[arg(long)]
    no_scenarios: bool,
    /// Extra brake-proc flags for every session (e.g. "--paper-threshold 0.6"), one
    /// whitespace-separated string.
    #[arg(long, allow_hyphen_values = true)]
    brake_args: Option<String>,
    /// Extra actuator flags for every session (e.g. "--no-steer-carry --dead-band 0.05"), one
    /// whitespace-separated string, after the ones eval sets.
    #[arg(long, allow_hyphen_values = true)]
    actuator_args: Option<String>,
    /// Record every free-drive session (not the braking scenarios) as on-policy training data
    /// into this dataset directory, one drive per session: the pilot's frames labelled with the
    /// expert's command (DAgger). Use other seeds than the evaluation's.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Output directory (default: target/eval/<UTC time>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Directory of the dualdrive binaries (default: this binary's directory).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Actuator input deadline in lockstep, ms (realtime uses the actuator's default).
    #[arg(long, default_value_t = 3000)]
    lockstep_deadline_ms: u64,
    /// Give up on a session that takes longer than this (wall clock, s).
    #[arg(long, default_value_t = 1800)]
    session_timeout_s: u64,
    /// No progress bar (logs only).
    #[arg(long)]
    no_progress: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum ClockArg {
    Lockstep,
    Realtime,
}

fn absolute(p: &Path) -> Result<PathBuf> {
    if !p.exists() {
        bail!("{} does not exist", p.display());
    }
    std::fs::canonicalize(p).with_context(|| format!("cannot resolve {}", p.display()))
}

fn bin_dir(cli: &Cli) -> Result<PathBuf> {
    let dir = match &cli.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()
            .context("cannot find this executable")?
            .parent()
            .map(Path::to_path_buf)
            .context("this executable has no directory")?,
    };
    for b in [
        "supervisor",
        "frame-server",
        "steer-proc",
        "brake-proc",
        "actuator",
    ] {
        if !dir.join(b).is_file() {
            bail!(
                "{} is missing: build the binaries with `cargo build --release --workspace --bins`",
                dir.join(b).display()
            );
        }
    }
    Ok(dir)
}

/// Everything a session run needs besides the session.
struct Runner {
    bins: PathBuf,
    brake_args: Option<String>,
    actuator_args: Option<String>,
    brake_model: PathBuf,
    record: Option<PathBuf>,
    clock: ClockArg,
    lockstep_deadline_ms: u64,
    timeout: Duration,
    stop: Arc<AtomicBool>,
}

fn count_lines(path: &Path) -> u64 {
    std::fs::read(path)
        .map(|b| b.iter().filter(|c| **c == b'\n').count() as u64)
        .unwrap_or(0)
}

impl Runner {
    fn command(&self, s: &Session, dir: &Path) -> Command {
        let mut cmd = Command::new(self.bins.join("supervisor"));
        let mut actuator = format!("--target-speed {}", s.target_speed_mps);
        if s.brake == BrakeMode::Off {
            // brake-proc runs (the mode stays normal), but no brake level ever presses space.
            actuator.push_str(" --brake-threshold 1");
        }
        if let Some(extra) = &self.actuator_args {
            actuator.push(' ');
            actuator.push_str(extra);
        }
        let mut fsargs = format!(
            "--traffic {} --scenario {} --trace {}",
            s.traffic,
            s.scenario,
            dir.join("trace.csv").display()
        );
        if let Some(v) = s.world_speed_limit_mps {
            fsargs.push_str(&format!(" --speed-limit {v}"));
        }
        if let Some(dir) = self.record.as_ref().filter(|_| s.scenario == "free") {
            fsargs.push_str(&format!(" --record {}", dir.display()));
        }
        if self.clock == ClockArg::Lockstep {
            // Models that are still loading must not let the world run away either.
            fsargs.push_str(" --lockstep-timeout-ms 5000");
        }
        cmd.arg("--source")
            .arg("sim")
            .arg("--scene")
            .arg(&s.scene)
            .arg("--seed")
            .arg(s.seed.to_string())
            .arg("--clock")
            .arg(match self.clock {
                ClockArg::Lockstep => "lockstep",
                ClockArg::Realtime => "realtime",
            })
            .arg("--duration")
            .arg(format!("{}", s.seconds))
            .arg("--steer-model")
            .arg(&s.model.path)
            .arg("--brake-model")
            .arg(&self.brake_model)
            .arg("--brake-mode")
            .arg(match s.brake {
                BrakeMode::Paper => "paper",
                _ => "geometric",
            })
            .arg("--output")
            .arg("sim")
            .arg("--run-dir")
            .arg(dir)
            .arg("--viewer")
            .arg("off")
            .arg("--quiet")
            .arg("--restart")
            .arg("never")
            .arg("--frame-server-args")
            .arg(fsargs)
            .arg("--actuator-args")
            .arg(actuator);
        if let Some(b) = &self.brake_args {
            cmd.arg("--brake-args").arg(b);
        }
        if self.clock == ClockArg::Lockstep {
            cmd.arg("--deadline-ms")
                .arg(self.lockstep_deadline_ms.to_string());
        }
        cmd
    }

    /// Runs one session to its end; `tick(world_seconds_so_far)` reports progress.
    fn run(
        &self,
        index: usize,
        s: &Session,
        dir: &Path,
        mut tick: impl FnMut(f64),
    ) -> Result<SessionResult> {
        std::fs::create_dir_all(dir.join("config"))
            .with_context(|| format!("cannot create {}", dir.display()))?;
        // A private iceoryx2 namespace (iceoryx2 reads config/iceoryx2.toml in the working dir).
        std::fs::write(
            dir.join("config").join("iceoryx2.toml"),
            format!(
                "[global]\nprefix = \"dde{}s{index}_\"\n",
                std::process::id()
            ),
        )
        .with_context(|| format!("cannot write the iceoryx2 config in {}", dir.display()))?;
        let log = std::fs::File::create(dir.join("supervisor.log"))
            .with_context(|| format!("cannot create {}/supervisor.log", dir.display()))?;
        let err = log.try_clone().context("cannot clone the log handle")?;
        let started = Instant::now();
        let mut child: Child = self
            .command(s, dir)
            .current_dir(dir)
            .env("IOX2_LOG_LEVEL", "Error")
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(err)
            .spawn()
            .with_context(|| format!("cannot start {}", self.bins.join("supervisor").display()))?;
        let trace = dir.join("trace.csv");
        let status = loop {
            if let Some(st) = child.try_wait().context("cannot wait for the supervisor")? {
                break st;
            }
            if self.stop.load(Ordering::Relaxed) || started.elapsed() > self.timeout {
                // SAFETY: kill only sends a signal to our own child's pid.
                unsafe {
                    libc::kill(child.id() as i32, libc::SIGTERM);
                }
                let st = child.wait().context("cannot wait for the supervisor")?;
                if self.stop.load(Ordering::Relaxed) {
                    bail!("interrupted");
                }
                bail!(
                    "session {} took longer than {:?} and was stopped ({st}); see {}",
                    s.name(),
                    self.timeout,
                    dir.display()
                );
            }
            tick(count_lines(&trace).saturating_sub(1) as f64 / 30.0);
            std::thread::sleep(Duration::from_millis(500));
        };
        let wall = started.elapsed().as_secs_f64();
        if !status.success() {
            bail!(
                "session {} failed ({status}); logs in {}",
                s.name(),
                dir.display()
            );
        }
        let mut result = results::read_session(s, dir, wall)?;
        match results::interventions_at_corners(&trace) {
            Ok(n) => result.interventions_at_corners = Some(n),
            Err(e) => tracing::warn!("{}: interventions not classed by corner: {e}", s.name()),
        }
        Ok(result)
    }
}

fn write_reports(out: &Path, results: &[SessionResult], failures: &[String]) -> Result<()> {
    let mut md = String::from("# dualdrive closed-loop evaluation (Table IV)\n\n");
    md.push_str(&report::table_iv(results));
    let braking = report::braking_table(results);
    if !braking.is_empty() {
        md.push_str("\n## Braking scenarios\n\n");
        md.push_str(&braking);
    }
    md.push_str("\n## Targets\n\n");
    for (what, met) in report::targets(results) {
        md.push_str(&format!("- [{}] {what}\n", if met { "x" } else { " " }));
    }
    if !failures.is_empty() {
        md.push_str("\n## Sessions that did not finish\n\n");
        for f in failures {
            md.push_str(&format!("- {f}\n"));
        }
    }
    let table = out.join("table4.md");
    std::fs::write(&table, &md).with_context(|| format!("cannot write {}", table.display()))?;
    let csv = out.join("sessions.csv");
    std::fs::write(&csv, report::csv(results))
        .with_context(|| format!("cannot write {}", csv.display()))?;
    plot::autonomy_bars(results, &out.join("autonomy.png"))?;
    let mut series = Vec::new();
    for r in results.iter().filter(|r| r.kind == "autonomy") {
        let trace = out.join("sessions").join(&r.session).join("trace.csv");
        match results::read_offsets(&trace) {
            Ok(pts) => series.push((r.scene.clone(), r.model.clone(), pts)),
            Err(e) => tracing::warn!("no offset plot for {}: {e}", r.session),
        }
    }
    if !series.is_empty() {
        plot::offset_panels(&series, &out.join("offsets.png"))?;
    }
    Ok(())
}

fn main() {
    logging::init("info", false);
    let cli = Cli::parse();
    match run(&cli) {
        Ok(true) => {}
        Ok(false) => std::process::exit(1),
        Err(e) => {
            eprintln!("eval: error: {e:#}");
            std::process::exit(1);
        }
    }
}

/// Returns whether every session finished.
fn run(cli: &Cli) -> Result<bool> {
    let models: Vec<SteerModel> = cli
        .models
        .iter()
        .map(|p| absolute(p).map(SteerModel::from_path))
        .collect::<Result<_>>()
        .context("--models")?;
    let brake_model = absolute(&cli.brake_model).context("--brake-model")?;
    let spec = PlanSpec {
        conditions: plan::parse_conditions(&cli.conditions).context("--conditions")?,
        models,
        brake: cli.brake_mode,
        seed: cli.seed,
        minutes: cli.minutes,
        traffic: cli.traffic,
        highway_speed_mps: cli.highway_speed,
        city_speed_mps: cli.city_speed,
        scenario_scenes: if cli.no_scenarios {
            Vec::new()
        } else {
            cli.scenario_scenes.clone()
        },
        scenario_minutes: cli.scenario_minutes,
        scenario_modes: cli.scenario_modes.clone(),
        scenario_traffic: cli.scenario_traffic,
    };
    let sessions = plan::build(&spec)?;
    let out = cli
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("target/eval").join(logging::utc_stamp()));
    std::fs::create_dir_all(out.join("sessions"))
        .with_context(|| format!("cannot create {}", out.display()))?;
    let out = std::fs::canonicalize(&out)?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed))
            .context("cannot install the SIGINT/SIGTERM handler")?;
    }
    let runner = Runner {
        bins: bin_dir(cli)?,
        brake_args: cli.brake_args.clone(),
        actuator_args: cli.actuator_args.clone(),
        record: match &cli.record {
            Some(d) => {
                std::fs::create_dir_all(d)
                    .with_context(|| format!("cannot create the recording {}", d.display()))?;
                Some(absolute(d)?)
            }
            None => None,
        },
        brake_model,
        clock: cli.clock,
        lockstep_deadline_ms: cli.lockstep_deadline_ms,
        timeout: Duration::from_secs(cli.session_timeout_s.max(1)),
        stop: stop.clone(),
    };
    let total_s: f64 = sessions.iter().map(|s| s.seconds).sum();
    tracing::info!(
        sessions = sessions.len(),
        world_minutes = total_s / 60.0,
        "evaluating into {}",
        out.display()
    );
    let bar = if cli.no_progress {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(total_s as u64)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} world s, eta {eta} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut results: Vec<SessionResult> = Vec::new();
    let mut failures = Vec::new();
    let mut done_s = 0.0;
    for (i, s) in sessions.iter().enumerate() {
        if stop.load(Ordering::Relaxed) {
            failures.push(format!("{}: not run (interrupted)", s.name()));
            continue;
        }
        bar.set_message(format!("{}/{} {}", i + 1, sessions.len(), s.name()));
        let dir = out.join("sessions").join(s.name());
        let _ = std::fs::remove_dir_all(&dir);
        let r = runner.run(i, s, &dir, |world_s| {
            bar.set_position((done_s + world_s.min(s.seconds)) as u64)
        });
        done_s += s.seconds;
        bar.set_position(done_s as u64);
        match r {
            Ok(r) => {
                let line = match s.kind {
                    Kind::Autonomy => format!(
                        "{}: {} interventions, autonomy {:.1}%, {} collisions, mean |offset| {:.3} m ({:.0} s)",
                        r.session, r.interventions, r.autonomy_pct, r.collisions, r.mean_abs_offset_m, r.wall_seconds
                    ),
                    Kind::Braking => format!(
                        "{}: {} collisions, brake events {} needed / {} false ({:.0} s)",
                        r.session, r.collisions, r.brake_events_needed, r.brake_events_false, r.wall_seconds
                    ),
                };
                bar.println(&line);
                tracing::info!("{line}");
                results.push(r);
            }
            Err(e) => {
                let line = format!("{}: {e:#}", s.name());
                bar.println(format!("FAILED {line}"));
                tracing::error!("{line}");
                failures.push(line);
            }
        }
        // Keep what is recorded so far, whatever happens next.
        write_reports(&out, &results, &failures)?;
    }
    bar.finish_and_clear();
    write_reports(&out, &results, &failures)?;
    let table = std::fs::read_to_string(out.join("table4.md")).unwrap_or_default();
    println!("{table}");
    println!(
        "written: {}/{{table4.md, sessions.csv, autonomy.png, offsets.png, sessions/}}",
        out.display()
    );
    Ok(failures.is_empty())
}
