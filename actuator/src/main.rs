//! actuator: subscribes to steering, braking and frames, arbitrates them into key presses
//! (duty-cycled A/D, W throttle, space brake), watches every input with a deadline, and sends
//! the keys to an output backend. Every key is released on every exit path.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use actuator::arbiter::{is_valid, Arbiter, ArbiterConfig, BrakeInput, Decision, SteerInput};
use actuator::output::{
    duty_names, KeyOutput, KeyboardOutput, LogOutput, OutputError, ReleaseGuard, SimOutput, Tee,
};
use anyhow::{anyhow, Context, Result};
use clap::{Parser, ValueEnum};
use iceoryx2::prelude::*;
use schemas::text::FixedText;
use schemas::{ActuatorMode, ActuatorState};
use serde_json::json;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum OutputKind {
    /// JSON lines of every key transition and mode change (to --log-file, else stdout).
    Log,
    /// Publish the key state over iceoryx2 for dualdrive's simulator (frame-server --source sim).
    Sim,
    /// Real OS key events for W/A/S/D/space (XTest on X11, hardware scancodes on Windows), to
    /// the focused window; see --key-map. Released on every exit path.
    Keyboard,
}

/// Arbitrates steer-proc's and brake-proc's commands into key presses.
///
/// Steering becomes a duty cycle of A (left) or D (right) within each control period,
/// proportional to |angle| outside a dead band; W gives throttle, reduced in sharp turns; space
/// brakes, and braking always beats throttle. Each input has a deadline: steering or frames
/// silent → failsafe (A/D/W released, brake until stopped), braking silent → degraded (steering
/// on, speed held low). The mode returns to normal by itself when the input is fresh again.
#[derive(Debug, Parser)]
#[command(version, about, long_about)]
struct Cli {
    /// Where the keys go.
    #[arg(long, value_enum, default_value = "log")]
    output: OutputKind,
    /// `--output keyboard`: which OS key each of w, a, s, d, space sends: an inline map
    /// (`w=Up,a=Left,s=Down,d=Right,space=space`; keys not named keep their default) or a file
    /// (JSON, or `w = "up"` lines). Default: the W/A/S/D/space keys.
    #[arg(long)]
    key_map: Option<String>,
    /// `--output keyboard`: X11 display to send key events to (default: $DISPLAY).
    #[arg(long)]
    display: Option<String>,
    /// File for the `log` output's JSON lines (default: stdout).
    #[arg(long)]
    log_file: Option<PathBuf>,
    /// Also write the JSON key log to this file, whatever the output (e.g. with --output sim).
    #[arg(long)]
    key_log: Option<PathBuf>,
    /// Length of one control period in milliseconds (duty cycles are fractions of it).
    #[arg(long, default_value_t = 50)]
    control_period_ms: u64,
    /// Deadline for every input in milliseconds; the per-input flags below override it.
    #[arg(long, default_value_t = 150)]
    deadline_ms: u64,
    #[arg(long)]
    steer_deadline_ms: Option<u64>,
    #[arg(long)]
    brake_deadline_ms: Option<u64>,
    #[arg(long)]
    frame_deadline_ms: Option<u64>,
    /// |steering angle| under this drives straight (no A/D).
    #[arg(long, default_value_t = 0.01)]
    dead_band: f32,
    /// Drop what a step cannot express (a demand under the 2 ms shortest pulse) instead of
    /// carrying it into the next steps. With the carry (default), small steady angles still
    /// steer on average; without it they never do (use with --dead-band 0.05 for the old
    /// behaviour).
    #[arg(long)]
    no_steer_carry: bool,
    /// Steering lead in ms of the world clock: A/D follow angle + lead x d(angle)/dt, making up
    /// for the lag between held keys and the wheel (0 = off).
    #[arg(long, default_value_t = 0)]
    steer_lead_ms: u64,
    /// A/D duty = gain x |angle| (capped at 1). Above 1 it makes up for the keyboard's lag (the
    /// wheel follows held keys with a delay, so corners are entered late); 1.5 was the best of
    /// 1.0-2.0 in closed loop on the simulator (seed 2, not the evaluation's seed).
    #[arg(long, default_value_t = 1.5)]
    steer_gain: f32,
    /// W duty on a straight when the frames do not carry the ego speed.
    #[arg(long, default_value_t = 0.6)]
    cruise_throttle: f32,
    /// Throttle / target speed is scaled by (1 - turn_slowdown x |angle|).
    #[arg(long, default_value_t = 0.6)]
    turn_slowdown: f32,
    /// Target speed on a straight in m/s when the frames carry the ego speed (simulator).
    #[arg(long, default_value_t = 14.0)]
    target_speed: f32,
    /// Speed (m/s, when known) and W duty (when not) held in degraded mode.
    #[arg(long, default_value_t = 6.0)]
    degraded_speed: f32,
    #[arg(long, default_value_t = 0.3)]
    degraded_throttle: f32,
    /// In failsafe with an unknown speed, brake for this long (ms); with a known speed, brake
    /// until it is under --stopped-speed.
    #[arg(long, default_value_t = 3000)]
    failsafe_brake_ms: u64,
    #[arg(long, default_value_t = 0.3)]
    stopped_speed: f32,
    /// Brake levels above this press space (and release W).
    #[arg(long, default_value_t = 0.05)]
    brake_threshold: f32,
    /// Brake levels over --brake-threshold but under this only release W (coast, no space):
    /// brake-proc's gentle early stage is a throttle matter, not a brake press.
    #[arg(long, default_value_t = 0.25)]
    coast_threshold: f32,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    duration_s: Option<f64>,
    /// Write a JSON summary (counters, latency frame capture → key decision) here at exit.
    #[arg(long)]
    summary: Option<PathBuf>,
    /// iceoryx2 node name.
    #[arg(long, default_value = "actuator")]
    node_name: String,
    /// Test hook: panic this many ms after start (checks that a panic releases every key).
    #[arg(long, hide = true)]
    panic_after_ms: Option<u64>,
}

impl Cli {
    fn arbiter_config(&self) -> Result<ArbiterConfig> {
        if self.control_period_ms == 0 {
            return Err(anyhow!("--control-period-ms must be at least 1"));
        }
        let ms = |v: u64| v * 1_000_000;
        let unit = |name: &str, v: f32| {
            if (0.0..=1.0).contains(&v) {
                Ok(v)
            } else {
                Err(anyhow!("--{name} must be in [0, 1], got {v}"))
            }
        };
        let positive = |name: &str, v: f32| {
            if v.is_finite() && v >= 0.0 {
                Ok(v)
            } else {
                Err(anyhow!("--{name} must be a non-negative number, got {v}"))
            }
        };
        Ok(ArbiterConfig {
            control_period_ns: ms(self.control_period_ms),
            steer_deadline_ns: ms(self.steer_deadline_ms.unwrap_or(self.deadline_ms)),
            brake_deadline_ns: ms(self.brake_deadline_ms.unwrap_or(self.deadline_ms)),
            frame_deadline_ns: ms(self.frame_deadline_ms.unwrap_or(self.deadline_ms)),
            dead_band: unit("dead-band", self.dead_band)?,
            steer_carry: !self.no_steer_carry,
            steer_lead_ns: ms(self.steer_lead_ms),
            steer_gain: positive("steer-gain", self.steer_gain)?,
            cruise_throttle: unit("cruise-throttle", self.cruise_throttle)?,
            turn_slowdown: unit("turn-slowdown", self.turn_slowdown)?,
            target_speed_mps: positive("target-speed", self.target_speed)?,
            degraded_speed_mps: positive("degraded-speed", self.degraded_speed)?,
            degraded_throttle: unit("degraded-throttle", self.degraded_throttle)?,
            stopped_speed_mps: positive("stopped-speed", self.stopped_speed)?,
            failsafe_brake_ns: ms(self.failsafe_brake_ms),
            brake_threshold: unit("brake-threshold", self.brake_threshold)?,
            coast_threshold: unit("coast-threshold", self.coast_threshold)?,
            ..ArbiterConfig::default()
        })
    }
}

fn build_output(cli: &Cli, node: &schemas::IpcNode) -> Result<Box<dyn KeyOutput>> {
    let mut outputs: Vec<Box<dyn KeyOutput>> = Vec::new();
    match cli.output {
        OutputKind::Log => outputs.push(Box::new(match &cli.log_file {
            Some(path) => LogOutput::file(path)?,
            None => LogOutput::stdout(),
        })),
        OutputKind::Sim => outputs.push(Box::new(SimOutput::new(node)?)),
        OutputKind::Keyboard => {
            let map = match &cli.key_map {
                Some(arg) => os_keys::KeyMap::load(arg)
                    .map_err(OutputError::from)
                    .with_context(|| format!("invalid --key-map {arg:?}"))?,
                None => os_keys::KeyMap::default(),
            };
            // Named explicitly, so a connection error says which display it tried.
            let display = cli
                .display
                .clone()
                .or_else(|| std::env::var("DISPLAY").ok());
            let kb = KeyboardOutput::new(display, map)?;
            // A panic anywhere releases the keys before the default hook runs.
            os_keys::install_panic_hook();
            tracing::info!(map = %kb.map(), "keyboard output: real OS key events");
            outputs.push(Box::new(kb));
        }
    }
    if let Some(path) = &cli.key_log {
        outputs.push(Box::new(LogOutput::file(path)?));
    }
    Ok(if outputs.len() == 1 {
        outputs.remove(0)
    } else {
        Box::new(Tee(outputs))
    })
}

/// Counters for the accounting the system tests and the summary read.
#[derive(Debug, Default)]
struct Counters {
    frames_seen: u64,
    frames_missed: u64,
    frame_restarts: u64,
    steer_commands: u64,
    steer_invalid: u64,
    brake_commands: u64,
    brake_invalid: u64,
    decisions: u64,
    answered: u64,
    mode_changes: u64,
    mode_ns: [u64; 3],
    /// Frame capture → key decision for every answered frame (both commands in), in µs.
    latency_us: Vec<u32>,
    /// Frame capture → the key decision made on each steering / brake command's arrival, in µs.
    latency_steer_us: Vec<u32>,
    latency_brake_us: Vec<u32>,
}

fn push_latency(v: &mut Vec<u32>, now: u64, capture: u64) {
    if v.len() < 4_000_000 && capture > 0 {
        v.push((now.saturating_sub(capture) / 1000).min(u32::MAX as u64) as u32);
    }
}

fn latency_json(v: &[u32]) -> serde_json::Value {
    let mut lat = v.to_vec();
    lat.sort_unstable();
    json!({
        "count": lat.len(),
        "p50": percentile(&lat, 0.50),
        "p99": percentile(&lat, 0.99),
        "max": lat.last(),
    })
}

fn percentile(sorted: &[u32], p: f64) -> Option<u32> {
    if sorted.is_empty() {
        return None;
    }
    let idx = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted.get(idx).copied()
}

impl Counters {
    fn summary(&self) -> serde_json::Value {
        let s = |ns: u64| ns as f64 / 1e9;
        json!({
            "frames_seen": self.frames_seen,
            "frames_missed": self.frames_missed,
            "frame_restarts": self.frame_restarts,
            "steer_commands": self.steer_commands,
            "steer_invalid": self.steer_invalid,
            "brake_commands": self.brake_commands,
            "brake_invalid": self.brake_invalid,
            "decisions": self.decisions,
            "answered_frames": self.answered,
            "mode_changes": self.mode_changes,
            "seconds_normal": s(self.mode_ns[0]),
            "seconds_degraded": s(self.mode_ns[1]),
            "seconds_failsafe": s(self.mode_ns[2]),
            "latency_capture_to_key_us": latency_json(&self.latency_us),
            "latency_capture_to_steer_key_us": latency_json(&self.latency_steer_us),
            "latency_capture_to_brake_key_us": latency_json(&self.latency_brake_us),
        })
    }
}

fn mode_index(mode: ActuatorMode) -> usize {
    match mode {
        ActuatorMode::Normal => 0,
        ActuatorMode::Degraded => 1,
        ActuatorMode::Failsafe => 2,
    }
}

fn waitset_err(e: impl std::fmt::Debug) -> anyhow::Error {
    anyhow!("iceoryx2 WaitSet: {e:?}")
}

/// The actuator's wait: spin-then-block around the expected arrival of each input. Frames and
/// commands come at a steady rate, so one [`schemas::ArrivalPredictor`] per input says when the
/// next one is due; the wait sleeps in the WaitSet until half the spin budget before it, polls
/// the inputs for at most the budget (`DUALDRIVE_SPIN_US`, default [`schemas::DEFAULT_SPIN`],
/// 0 = sleep only), then sleeps again. Never longer than the caller's timeout.
struct SpinWait {
    spin: Duration,
    predictors: [schemas::ArrivalPredictor; 3],
}

type Pending<'a> = &'a dyn Fn() -> Result<bool, schemas::ReceiveError>;

impl SpinWait {
    fn from_env() -> Self {
        let spin = schemas::spin_budget_from_env();
        if !spin.is_zero() {
            schemas::set_timer_slack(Duration::from_micros(5));
        }
        tracing::info!(
            spin_us = spin.as_micros() as u64,
            "input wait: spin-then-block ({} to change, 0 = sleep only)",
            schemas::SPIN_ENV
        );
        Self {
            spin,
            predictors: Default::default(),
        }
    }

    fn any(inputs: &[Pending<'_>; 3]) -> Result<bool> {
        for pending in inputs {
            if pending()? {
                return Ok(true);
            }
        }
        Ok(false)
    }

    fn wait(
        &mut self,
        waitset: &WaitSet<schemas::Ipc>,
        inputs: [Pending<'_>; 3],
        timeout: Duration,
    ) -> Result<()> {
        let started = std::time::Instant::now();
        let deadline = started + timeout;
        let window = self
            .predictors
            .iter()
            .filter_map(|p| p.spin_start(self.spin))
            .filter(|&start| start + self.spin > started && start < deadline)
            .min();
        let mut block = true;
        let mut caught = false;
        if let Some(start) = window {
            if start > started && !Self::any(&inputs)? {
                waitset
                    .wait_and_process_once_with_timeout(
                        |_| CallbackProgression::Continue,
                        start - started,
                    )
                    .map_err(waitset_err)?;
            }
            let now = std::time::Instant::now();
            let end = (start + self.spin).min(deadline);
            if now < start || Self::any(&inputs)? {
                block = false;
            } else if now < end && schemas::spin_until(end, || Self::any(&inputs))? {
                block = false;
                caught = true;
            }
        }
        if block && !Self::any(&inputs)? {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if !left.is_zero() {
                waitset
                    .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, left)
                    .map_err(waitset_err)?;
            }
        }
        let now = std::time::Instant::now();
        for (predictor, pending) in self.predictors.iter_mut().zip(inputs) {
            if pending()? {
                if caught {
                    predictor.observe(now);
                } else {
                    predictor.observe_woken(now, self.spin);
                }
            }
        }
        Ok(())
    }
}

fn run(
    cli: &Cli,
    stop: &AtomicBool,
    guard: &mut ReleaseGuard,
    node: &schemas::IpcNode,
) -> Result<Counters> {
    let cfg = cli.arbiter_config()?;
    let period = cfg.control_period_ns;
    let frames_in = schemas::frames(node)?.subscriber()?;
    let steer_in = schemas::steering(node)?.subscriber()?;
    let brake_in = schemas::braking(node)?.subscriber()?;
    let state_out = schemas::actuator_state(node)?.publisher()?;
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<schemas::Ipc>()
        .map_err(waitset_err)?;
    let _guards = [
        waitset
            .attach_notification(frames_in.listener())
            .map_err(waitset_err)?,
        waitset
            .attach_notification(steer_in.listener())
            .map_err(waitset_err)?,
        waitset
            .attach_notification(brake_in.listener())
            .map_err(waitset_err)?,
    ];

    let start = schemas::monotonic_ns();
    let end = cli.duration_s.map(|s| start + (s.max(0.0) * 1e9) as u64);
    let panic_at = cli.panic_after_ms.map(|ms| start + ms * 1_000_000);
    let mut arb = Arbiter::new(cfg.clone(), start);
    let mut counters = Counters::default();
    let mut decision = Decision::idle(arb.status().mode);
    let mut period_start = start;
    let mut last_answer: Option<u64> = None;
    let mut last_frame: Option<u64> = None;
    let mut mode_since = start;
    let mut last_state_ns = 0u64;
    guard.output().note(
        start,
        "start",
        json!({"output": format!("{:?}", cli.output).to_lowercase(), "control_period_ms": cli.control_period_ms,
               "steer_deadline_ms": cfg.steer_deadline_ns / 1_000_000, "brake_deadline_ms": cfg.brake_deadline_ns / 1_000_000,
               "frame_deadline_ms": cfg.frame_deadline_ns / 1_000_000, "mode": arb.status().mode.name(), "reason": arb.status().reason}),
    );
    tracing::info!(
        output = ?cli.output,
        period_ms = cli.control_period_ms,
        "actuator running: {}",
        arb.status().reason
    );

    const TICK_NS: u64 = 10_000_000;
    let mut spin_wait = SpinWait::from_env();
    while !stop.load(Ordering::Relaxed) {
        let now = schemas::monotonic_ns();
        if end.is_some_and(|e| now >= e) {
            tracing::info!("--duration-s reached");
            break;
        }
        if panic_at.is_some_and(|p| now >= p) {
            panic!("--panic-after-ms test hook fired");
        }
        // Sleep until the next key release, the period's end or the watchdog tick.
        let elapsed = now.saturating_sub(period_start);
        let wake = (period_start + decision.next_release(elapsed, period))
            .min(period_start + period)
            .min(now + TICK_NS);
        let timeout = Duration::from_nanos(wake.saturating_sub(now).max(200_000));
        spin_wait.wait(
            &waitset,
            [
                &|| frames_in.has_pending(),
                &|| steer_in.has_pending(),
                &|| brake_in.has_pending(),
            ],
            timeout,
        )?;

        let now = schemas::monotonic_ns();
        let mut inputs = false;
        let mut steer_capture = None;
        let mut brake_capture = None;
        frames_in.clear_wakeups();
        while let Some(frame) = frames_in.receive()? {
            counters.frames_seen += 1;
            match last_frame {
                Some(prev) if frame.seq > prev + 1 => {
                    counters.frames_missed += frame.seq - prev - 1
                }
                Some(prev) if frame.seq <= prev => {
                    counters.frame_restarts += 1;
                    tracing::info!(
                        seq = frame.seq,
                        prev,
                        "frame numbers restarted (frame-server restarted)"
                    );
                }
                _ => {}
            }
            last_frame = Some(frame.seq);
            arb.on_frame(frame.seq, frame.ego_speed_mps, now);
            arb.on_frame_time(frame.seq, frame.world_ns);
            inputs = true;
        }
        steer_in.clear_wakeups();
        while let Some(cmd) = steer_in.receive()? {
            if cmd.version != schemas::SCHEMA_VERSION {
                tracing::warn!(
                    version = cmd.version,
                    "steering command of another schema version dropped"
                );
                continue;
            }
            counters.steer_commands += 1;
            let valid = is_valid(cmd.status);
            if !valid {
                counters.steer_invalid += 1;
            } else {
                steer_capture = Some(cmd.frame_capture_ns);
            }
            arb.on_steer(
                SteerInput {
                    frame_seq: cmd.frame_seq,
                    frame_capture_ns: cmd.frame_capture_ns,
                    angle: cmd.angle,
                    valid,
                },
                now,
            );
            inputs = true;
        }
        brake_in.clear_wakeups();
        while let Some(cmd) = brake_in.receive()? {
            if cmd.version != schemas::SCHEMA_VERSION {
                tracing::warn!(
                    version = cmd.version,
                    "brake command of another schema version dropped"
                );
                continue;
            }
            counters.brake_commands += 1;
            let valid = is_valid(cmd.status);
            if !valid {
                counters.brake_invalid += 1;
            } else {
                brake_capture = Some(cmd.frame_capture_ns);
            }
            arb.on_brake(
                BrakeInput {
                    frame_seq: cmd.frame_seq,
                    frame_capture_ns: cmd.frame_capture_ns,
                    brake: cmd.brake,
                    valid,
                },
                now,
            );
            inputs = true;
        }

        // Watchdog.
        let mut publish = false;
        if let Some(prev) = arb.update(now) {
            let next = arb.status().clone();
            counters.mode_changes += 1;
            counters.mode_ns[mode_index(prev.mode)] += now - mode_since;
            mode_since = now;
            match next.mode {
                ActuatorMode::Normal => tracing::info!("mode {} → normal", prev.mode.name()),
                _ => tracing::warn!(
                    "mode {} → {}: {}",
                    prev.mode.name(),
                    next.mode.name(),
                    next.reason
                ),
            }
            guard
                .output()
                .mode_change(now, prev.mode, next.mode, &next.reason)?;
            publish = true;
        }
        // Control period.
        if now >= period_start + period {
            let behind = now - (period_start + period);
            period_start = if behind > period {
                now
            } else {
                period_start + period
            };
            publish = true;
        }
        let seq = arb.decision_seq();
        let answer = seq.is_some() && seq != last_answer;
        if inputs || publish || answer {
            decision = arb.decide(now);
        }
        let held = decision.held_at(now.saturating_sub(period_start), period);
        let keys_changed = held != guard.held();
        guard.set_keys(now, held)?;
        if answer {
            arb.answered(now);
            last_answer = seq;
            counters.answered += 1;
            if let Some(capture) = arb.decision_capture_ns() {
                push_latency(&mut counters.latency_us, now, capture);
            }
        }
        if let Some(capture) = steer_capture {
            push_latency(&mut counters.latency_steer_us, now, capture);
        }
        if let Some(capture) = brake_capture {
            push_latency(&mut counters.latency_brake_us, now, capture);
        }
        // A new decision goes out on every input (fresh keys for a realtime world), every period
        // and every answered frame (the lockstep handshake: frame_seq only grows when both
        // commands for a frame are in).
        if answer || publish || inputs {
            counters.decisions += 1;
            guard.output().decision(now, &decision, held)?;
            tracing::trace!(seq = ?decision.frame_seq, keys = %duty_names(&decision.duty), "decision");
        }
        if answer
            || publish
            || inputs
            || keys_changed
            || now.saturating_sub(last_state_ns) >= period
        {
            last_state_ns = now;
            let mut state = ActuatorState::new();
            state.mode = arb.status().mode;
            state.time_ns = now;
            state.keys_held = held;
            state.steer_target = decision.steer;
            state.throttle_target = decision.throttle;
            state.brake_target = decision.brake;
            state.last_frame_seq = arb.last_frame_seq().unwrap_or(0);
            state.last_steer_seq = arb.steer().map_or(0, |s| s.frame_seq);
            state.last_brake_seq = arb.brake().map_or(0, |b| b.frame_seq);
            state.frames_seen = counters.frames_seen;
            state.steer_commands = counters.steer_commands;
            state.brake_commands = counters.brake_commands;
            state.reason = FixedText::new(&arb.status().reason);
            if let Err(e) = state_out.send(state) {
                tracing::warn!("cannot publish the actuator state: {e}");
            }
        }
    }
    let now = schemas::monotonic_ns();
    counters.mode_ns[mode_index(arb.status().mode)] += now - mode_since;
    Ok(counters)
}

fn main() {
    logging::init("info", false);
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        tracing::error!("actuator panicked: {info}; releasing every key");
        default_hook(info);
    }));
    let cli = Cli::parse();
    let code = match start(&cli) {
        Ok(()) => 0,
        Err(e) => {
            tracing::error!("{e:#}");
            eprintln!("actuator: error: {e:#}");
            1
        }
    };
    std::process::exit(code);
}

fn start(cli: &Cli) -> Result<()> {
    if cli.output != OutputKind::Keyboard && (cli.key_map.is_some() || cli.display.is_some()) {
        return Err(anyhow!("--key-map and --display are for --output keyboard"));
    }
    let stop = Arc::new(AtomicBool::new(false));
    let done = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        let done = done.clone();
        ctrlc::set_handler(move || {
            stop.store(true, Ordering::Relaxed);
            // The main loop notices within a tick and releases through the guard. Should it be
            // stuck, release real OS keys from here and exit anyway: a key never stays held.
            let deadline = std::time::Instant::now() + Duration::from_millis(3000);
            while std::time::Instant::now() < deadline {
                if done.load(Ordering::Relaxed) {
                    return;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            let n = os_keys::release_all_registered();
            eprintln!("actuator: main loop did not stop after the signal; released {n} key(s)");
            std::process::exit(130);
        })
        .context("cannot install the SIGINT/SIGTERM handler")?;
    }
    let result = start_inner(cli, &stop);
    // Whatever happened above, no real OS key of this process stays down (no-op for the log
    // and sim outputs, and after the guard's release).
    let n = os_keys::release_all_registered();
    if n > 0 {
        tracing::warn!("released {n} key(s) still held at exit");
    }
    done.store(true, Ordering::Relaxed);
    result
}

fn start_inner(cli: &Cli, stop: &Arc<AtomicBool>) -> Result<()> {
    let stop = stop.clone();
    cli.arbiter_config()?;
    let node = schemas::create_node(&cli.node_name)?;
    let mut guard = ReleaseGuard::new(build_output(cli, &node).context("cannot open the output")?);
    let result = run(cli, &stop, &mut guard, &node);
    let why = match (&result, stop.load(Ordering::Relaxed)) {
        (Err(_), _) => "error",
        (Ok(_), true) => "signal (SIGINT/SIGTERM)",
        (Ok(_), false) => "duration reached",
    };
    let release = guard.release(why);
    match result {
        Ok(counters) => {
            let summary = counters.summary();
            guard
                .output()
                .note(schemas::monotonic_ns(), "exit", summary.clone());
            tracing::info!(%summary, "actuator stopped ({why}); every key released");
            if let Some(path) = &cli.summary {
                let text = serde_json::to_string_pretty(&summary)?;
                std::fs::write(path, text)
                    .with_context(|| format!("cannot write the summary {}", path.display()))?;
            }
            release.context("releasing the keys at exit")?;
            Ok(())
        }
        Err(e) => {
            if let Err(r) = release {
                tracing::error!("releasing the keys after the error failed too: {r}");
            }
            Err(e)
        }
    }
}
