//! The `sim` source: dualdrive's own world as the camera, with the actuator's key state fed
//! back into it (the closed loop).
//!
//! Clocks:
//! - `lockstep`: render frame N, publish it, wait for the actuator's [`schemas::KeyState`] with
//!   `frame_seq >= N` (timeout counted), apply its duty cycles for one tick, step. Deterministic
//!   for a seed and as fast as the models. Until the actuator first reports `normal` (models
//!   still loading) the world does not move: the same scene is re-rendered (warm-up).
//! - `realtime`: the server ticks at `--fps`; each tick applies the newest key state (released
//!   when it is older than the key deadline, e.g. a dead actuator), steps, renders.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::time::Duration;

use schemas::{ActuatorMode, CameraIntrinsics, KeyState, PixelFormat, SourceKind};
use serde_json::json;

use crate::source::{FrameInfo, FrameSpec, Source, SourceError};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Clock {
    /// One world tick per frame, once the actuator has answered it.
    Lockstep,
    /// Wall-clock ticks at --fps; latency counts, as in the paper.
    Realtime,
}

#[derive(Debug, Clone)]
pub struct SimOptions {
    pub scene: String,
    pub seed: u64,
    pub clock: Clock,
    pub fps: f64,
    pub traffic: f32,
    pub scenario: String,
    pub speed_limit_mps: Option<f32>,
    pub hfov_deg: Option<f32>,
    pub camera_height_m: Option<f32>,
    pub pitch_deg: Option<f32>,
    pub lockstep_timeout: Duration,
    pub warmup: Duration,
    /// In realtime, a key state older than this is treated as "no key down".
    pub key_deadline: Duration,
    /// Write one CSV row per world tick here (offset, speed, keys, lead vehicle, ...).
    pub trace: Option<PathBuf>,
    /// Record the pilot's own drive as a dataset (on-policy / DAgger data).
    pub record: Option<RecordOptions>,
}

/// On-policy recording: the frames the pilot sees while it drives, labelled with the clean
/// expert's command for the state the pilot put the car in (DAgger). Off-policy data only shows
/// the expert's states; the pilot's mistakes (late into a corner) lead to states it never saw.
#[derive(Debug, Clone)]
pub struct RecordOptions {
    /// A dataset directory (created, or appended to: one drive per session).
    pub dir: PathBuf,
    /// Record every N-th world tick (3 at 30 fps = the datasets' 10 fps).
    pub every: u64,
}

/// The open recording of one session.
struct Recorder {
    writer: sim::dataset::DatasetWriter,
    drive: u32,
    every: u64,
    condition: sim::Condition,
    seed: u64,
}

/// A brake event (a run of ticks with space held) was needed when, during it, a vehicle ahead
/// in the ego lane came closer than this time-to-collision ...
const NEEDED_TTC_S: f32 = 4.0;
/// ... or than this time headway (gap / ego speed), or this gap.
const NEEDED_HEADWAY_S: f32 = 1.0;
const NEEDED_GAP_M: f32 = 6.0;
/// Space duty above this counts as braking.
const BRAKING_DUTY: f32 = 0.05;

const TRACE_HEADER: &str = "tick,time_s,lateral_offset_m,heading_error_rad,speed_mps,wheel,w,a,s,d,space,takeover,lead_gap_m,lead_speed_mps,expert_brake,interventions,collisions,curvature_1pm\n";

/// Brake events split by the world's ground truth.
#[derive(Debug, Default, Clone, Copy)]
struct BrakeEvents {
    needed: u32,
    false_alarms: u32,
    braking_ticks: u64,
    /// The event in progress: whether any of its ticks needed braking.
    open: Option<bool>,
}

impl BrakeEvents {
    fn tick(&mut self, braking: bool, needed_now: bool) {
        match (self.open, braking) {
            (None, true) => self.open = Some(needed_now),
            (Some(n), true) => self.open = Some(n || needed_now),
            (Some(n), false) => {
                self.close(n);
            }
            (None, false) => {}
        }
        if braking {
            self.braking_ticks += 1;
        }
    }
    fn close(&mut self, needed: bool) {
        if needed {
            self.needed += 1;
        } else {
            self.false_alarms += 1;
        }
        self.open = None;
    }
    /// Counts with the event in progress closed.
    fn totals(&self) -> (u32, u32) {
        let mut t = *self;
        if let Some(n) = t.open {
            t.close(n);
        }
        (t.needed, t.false_alarms)
    }
}

/// p-th percentile (0..=100) of `v` (nearest rank), 0 when empty.
fn percentile(v: &[f32], p: f64) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let rank = ((p / 100.0) * s.len() as f64).ceil().max(1.0) as usize;
    s[rank.min(s.len()) - 1]
}

pub struct SimSource {
    world: sim::World,
    spec: FrameSpec,
    opts: SimOptions,
    keys_in: schemas::Inbox<KeyState>,
    latest: Option<KeyState>,
    latest_rx_ns: u64,
    warmed_up: bool,
    warmup_started_ns: Option<u64>,
    pub lockstep_timeouts: u64,
    pub warmup_frames: u64,
    pub ticks: u64,
    stale_keys: u64,
    sum_abs_offset: f64,
    max_abs_offset: f32,
    /// |lateral offset| of every tick the pilot drove (not the human's takeovers).
    abs_offsets: Vec<f32>,
    sum_speed: f64,
    brake_events: BrakeEvents,
    trace: Option<(PathBuf, BufWriter<File>)>,
    last_seq: u64,
    /// During the lockstep warm-up the world stands still: its frame is rendered once and
    /// republished, so the drive after warm-up does not depend on how long the models took.
    still_frame: Vec<u8>,
    recorder: Option<Recorder>,
    recorded_frames: u64,
    /// Why recording stopped early (a write failed), for the summary.
    record_error: Option<String>,
}

fn sim_err(e: impl std::fmt::Display) -> SourceError {
    SourceError::Sim(e.to_string())
}

impl SimSource {
    pub fn new(
        node: &schemas::IpcNode,
        spec: FrameSpec,
        opts: SimOptions,
    ) -> Result<Self, SourceError> {
        let condition: sim::Condition = opts.scene.parse().map_err(sim_err)?;
        let scenario: sim::Scenario = opts.scenario.parse().map_err(sim_err)?;
        let mut cfg = sim::WorldConfig::new(opts.seed, condition);
        cfg.camera.width = spec.width;
        cfg.camera.height = spec.height;
        cfg.camera.layout = match spec.format {
            PixelFormat::Gray8 => sim::PixelLayout::Gray8,
            PixelFormat::Rgb8 => sim::PixelLayout::Rgb8,
        };
        if let Some(v) = opts.hfov_deg {
            cfg.camera.hfov_deg = v;
        }
        if let Some(v) = opts.camera_height_m {
            cfg.camera.height_m = v;
        }
        if let Some(v) = opts.pitch_deg {
            cfg.camera.pitch_deg = v;
        }
        cfg.traffic = opts.traffic;
        cfg.scenario = scenario;
        if let Some(v) = opts.speed_limit_mps {
            cfg.speed_limit_mps = v;
        }
        let recorder = match &opts.record {
            Some(r) => {
                let mut writer =
                    sim::dataset::DatasetWriter::open(&r.dir, &cfg.camera).map_err(|e| {
                        SourceError::Sim(format!(
                            "cannot open the recording {}: {e}",
                            r.dir.display()
                        ))
                    })?;
                let drive = writer.begin_drive(sim::dataset::DriveInfo {
                    id: 0,
                    condition: condition.to_string(),
                    seed: opts.seed,
                    scenario: opts.scenario.clone(),
                    traffic: opts.traffic,
                    expert_noise: 0.0,
                    derived: Some(
                        "on-policy: driven by the pilot, labelled by the expert (DAgger)".into(),
                    ),
                });
                tracing::info!(dir = %r.dir.display(), drive, every = r.every, "recording the pilot's drive");
                Some(Recorder {
                    writer,
                    drive,
                    every: r.every.max(1),
                    condition,
                    seed: opts.seed,
                })
            }
            None => None,
        };
        let world = sim::World::new(cfg).map_err(sim_err)?;
        let trace = match &opts.trace {
            Some(path) => {
                let mut w = File::create(path).map(BufWriter::new).map_err(|e| {
                    SourceError::Sim(format!("cannot create the trace {}: {e}", path.display()))
                })?;
                w.write_all(TRACE_HEADER.as_bytes()).map_err(|e| {
                    SourceError::Sim(format!("cannot write the trace {}: {e}", path.display()))
                })?;
                Some((path.clone(), w))
            }
            None => None,
        };
        let keys_in = schemas::key_state(node)
            .and_then(|t| t.subscriber())
            .map_err(|e| SourceError::Ipc(e.to_string()))?;
        Ok(Self {
            world,
            spec,
            warmed_up: opts.clock == Clock::Realtime || opts.warmup.is_zero(),
            opts,
            keys_in,
            latest: None,
            latest_rx_ns: 0,
            warmup_started_ns: None,
            lockstep_timeouts: 0,
            warmup_frames: 0,
            ticks: 0,
            stale_keys: 0,
            sum_abs_offset: 0.0,
            max_abs_offset: 0.0,
            abs_offsets: Vec::new(),
            sum_speed: 0.0,
            brake_events: BrakeEvents::default(),
            trace,
            last_seq: 0,
            still_frame: Vec::new(),
            recorded_frames: 0,
            record_error: None,
            recorder,
        })
    }

    /// Records the frame just rendered when the pilot drives and the tick is on the grid; a
    /// failed write stops the recording (the rows written so far stay valid) but not the drive.
    fn record(&mut self, pixels: &[u8]) {
        let Some(rec) = self.recorder.as_mut() else {
            return;
        };
        if !self.warmed_up || self.world.in_takeover() || !self.ticks.is_multiple_of(rec.every) {
            return;
        }
        let gt = self.world.ground_truth();
        let (row, boxes) = sim::dataset::row_from_truth(&gt, rec.drive, rec.condition, rec.seed);
        match rec.writer.write_frame(pixels, row, boxes) {
            Ok(_) => self.recorded_frames += 1,
            Err(e) => {
                tracing::error!(
                    "recording stopped after {} frames: {e}",
                    self.recorded_frames
                );
                self.record_error = Some(e.to_string());
                self.finish_recording();
            }
        }
    }

    /// Writes the recording's index files (dataset.json, detections.json).
    fn finish_recording(&mut self) {
        if let Some(rec) = self.recorder.take() {
            let dir = rec.writer.dir().to_path_buf();
            match rec.writer.finish() {
                Ok(total) => tracing::info!(
                    dir = %dir.display(),
                    recorded = self.recorded_frames,
                    total,
                    "recording closed"
                ),
                Err(e) => tracing::error!("cannot close the recording {}: {e}", dir.display()),
            }
        }
    }

    fn dt(&self) -> f64 {
        1.0 / self.opts.fps.max(1e-3)
    }

    /// Takes every pending key state; keeps the newest.
    fn drain_keys(&mut self) -> Result<(), SourceError> {
        self.keys_in.clear_wakeups();
        while let Some(sample) = self
            .keys_in
            .receive()
            .map_err(|e| SourceError::Ipc(e.to_string()))?
        {
            if sample.version == schemas::SCHEMA_VERSION {
                self.latest = Some(*sample);
                self.latest_rx_ns = schemas::monotonic_ns();
            }
        }
        Ok(())
    }

    fn input_of(state: Option<&KeyState>) -> sim::DriverInput {
        match state {
            Some(k) => sim::DriverInput::Keys {
                duty: k.duty.map(|d| {
                    if d.is_finite() {
                        d.clamp(0.0, 1.0)
                    } else {
                        0.0
                    }
                }),
            },
            None => sim::DriverInput::NONE,
        }
    }

    fn step(&mut self, input: sim::DriverInput) {
        // Whether the pilot or the human (after an intervention) drives this tick.
        let pilot = !self.world.in_takeover();
        let lead = self.world.lead_gap();
        let speed0 = self.world.ground_truth().speed_mps;
        self.world.step(&input, self.dt());
        self.ticks += 1;
        let gt = self.world.ground_truth();
        let off = gt.lateral_offset_m.abs();
        if off.is_finite() {
            self.sum_abs_offset += off as f64;
            self.max_abs_offset = self.max_abs_offset.max(off);
            if pilot {
                self.abs_offsets.push(off);
            }
        }
        if gt.speed_mps.is_finite() {
            self.sum_speed += gt.speed_mps as f64;
        }
        let duty = match input {
            sim::DriverInput::Keys { duty } => duty,
            _ => [0.0; 5],
        };
        let needed_now = lead.is_some_and(|(gap, lead_v)| {
            let v = speed0.max(0.0);
            let closing = v - lead_v;
            (closing > 0.1 && gap / closing < NEEDED_TTC_S)
                || gap < NEEDED_GAP_M
                || (v > 1.0 && gap / v < NEEDED_HEADWAY_S)
        });
        if pilot {
            self.brake_events.tick(duty[4] > BRAKING_DUTY, needed_now);
        }
        if let Some((path, w)) = self.trace.as_mut() {
            let stats = self.world.stats();
            let (_, _, expert_brake) = self.world.expert_controls();
            let (gap, lead_v) = lead.unwrap_or((f32::NAN, f32::NAN));
            let row = format!(
                "{},{:.4},{:.4},{:.5},{:.3},{:.4},{:.3},{:.3},{:.3},{:.3},{:.3},{},{:.2},{:.2},{:.3},{},{},{:.5}\n",
                gt.tick,
                gt.time_s,
                gt.lateral_offset_m,
                gt.heading_error_rad,
                gt.speed_mps,
                gt.steering,
                duty[0],
                duty[1],
                duty[2],
                duty[3],
                duty[4],
                u8::from(!pilot),
                gap,
                lead_v,
                expert_brake,
                stats.interventions,
                stats.collisions,
                gt.curvature_1pm,
            );
            if let Err(e) = w.write_all(row.as_bytes()) {
                tracing::error!(
                    "cannot write the trace {}: {e}; tracing stops",
                    path.display()
                );
                self.trace = None;
            }
        }
    }

    /// Flushes the trace file (also done on drop).
    pub fn flush_trace(&mut self) {
        if let Some((path, w)) = self.trace.as_mut() {
            if let Err(e) = w.flush() {
                tracing::error!("cannot flush the trace {}: {e}", path.display());
            }
        }
    }

    /// Lockstep: waits for the actuator's answer to frame `seq`.
    fn wait_answer(&mut self, seq: u64) -> Result<Option<KeyState>, SourceError> {
        let deadline = schemas::monotonic_ns() + self.opts.lockstep_timeout.as_nanos() as u64;
        let result = loop {
            self.drain_keys()?;
            if let Some(k) = self.latest.filter(|k| k.frame_seq >= seq) {
                break Some(k);
            }
            let now = schemas::monotonic_ns();
            if now >= deadline || crate::stop_requested() {
                break None;
            }
            let wait = Duration::from_nanos((deadline - now).min(50_000_000));
            // Sleeps until the actuator's notifier fires (or the timeout); a notification that
            // came between the drain above and this wait is still pending, so none is lost.
            self.keys_in
                .listener()
                .timed_wait(|_| {}, wait)
                .map_err(|e| SourceError::Ipc(format!("key state listener: {e:?}")))?;
        };
        Ok(result)
    }

    pub fn stats(&self) -> sim::DriveStats {
        self.world.stats()
    }
}

impl Drop for SimSource {
    fn drop(&mut self) {
        self.flush_trace();
        self.finish_recording();
    }
}

impl Source for SimSource {
    fn kind(&self) -> SourceKind {
        SourceKind::Sim
    }
    fn spec(&self) -> FrameSpec {
        self.spec
    }
    fn wall_clock_paced(&self) -> bool {
        self.opts.clock == Clock::Realtime
    }

    fn prepare(&mut self, seq: u64) -> Result<Option<FrameInfo>, SourceError> {
        self.last_seq = seq;
        if self.opts.clock == Clock::Realtime && seq > 0 {
            self.drain_keys()?;
            let now = schemas::monotonic_ns();
            let fresh =
                now.saturating_sub(self.latest_rx_ns) <= self.opts.key_deadline.as_nanos() as u64;
            let state = if fresh { self.latest } else { None };
            if !fresh && self.latest.is_some() {
                self.stale_keys += 1;
            }
            self.step(Self::input_of(state.as_ref()));
        }
        let gt = self.world.ground_truth();
        let i = self.world.intrinsics();
        Ok(Some(FrameInfo {
            world_ns: Some((self.world.time_s() * 1e9) as u64),
            ego_speed_mps: gt.speed_mps,
            ego_yaw_rate_rps: gt.yaw_rate_rps,
            camera: CameraIntrinsics {
                known: 1,
                fx: i.fx,
                fy: i.fy,
                cx: i.cx,
                cy: i.cy,
                height_m: i.height_m,
                pitch_rad: i.pitch_rad,
            },
        }))
    }

    fn fill(&mut self, pixels: &mut [u8]) {
        if !self.warmed_up && self.still_frame.len() == pixels.len() {
            pixels.copy_from_slice(&self.still_frame);
            return;
        }
        if let Err(e) = self.world.try_render(pixels) {
            // The frame spec was validated against the world's camera, so this is a bug.
            tracing::error!("simulator render failed: {e}");
            pixels.fill(0);
        }
        if !self.warmed_up {
            self.still_frame = pixels.to_vec();
        }
        self.record(pixels);
    }

    fn published(&mut self, seq: u64) -> Result<(), SourceError> {
        if self.opts.clock != Clock::Lockstep {
            return Ok(());
        }
        let answer = self.wait_answer(seq)?;
        if answer.is_none() {
            self.lockstep_timeouts += 1;
            if self.lockstep_timeouts == 1 || self.lockstep_timeouts.is_power_of_two() {
                tracing::warn!(
                    seq,
                    timeouts = self.lockstep_timeouts,
                    "no key state for frame {seq} within {:?} (is the actuator running with --output sim?); stepping with no key down",
                    self.opts.lockstep_timeout
                );
            }
        }
        if !self.warmed_up {
            let now = schemas::monotonic_ns();
            let started = *self.warmup_started_ns.get_or_insert(now);
            let normal = answer.is_some_and(|k| k.mode == ActuatorMode::Normal);
            if normal || now.saturating_sub(started) >= self.opts.warmup.as_nanos() as u64 {
                self.warmed_up = true;
                if normal {
                    tracing::info!(
                        frames = self.warmup_frames,
                        "actuator normal: the world starts moving"
                    );
                } else {
                    tracing::warn!("warm-up timed out ({:?}) without the actuator reaching normal; the world starts anyway", self.opts.warmup);
                }
            } else {
                // Models still loading: do not move the world, show the same scene again, at
                // the tick rate (a failsafe actuator answers at once; spinning would starve
                // the models' start-up on a small machine).
                self.warmup_frames += 1;
                std::thread::sleep(Duration::from_secs_f64(self.dt()));
                return Ok(());
            }
        }
        self.step(Self::input_of(answer.as_ref()));
        Ok(())
    }

    fn moving(&self) -> bool {
        self.warmed_up
    }

    fn summary(&self) -> serde_json::Value {
        let s = self.world.stats();
        let (needed, false_alarms) = self.brake_events.totals();
        json!({
            "takeover_s": s.takeover_s,
            "p95_abs_lateral_offset_m": percentile(&self.abs_offsets, 95.0),
            "mean_speed_mps": if self.ticks > 0 { self.sum_speed / self.ticks as f64 } else { 0.0 },
            "brake_events_needed": needed,
            "brake_events_false": false_alarms,
            "braking_s": self.brake_events.braking_ticks as f64 * self.dt(),
            "scene": self.opts.scene,
            "seed": self.opts.seed,
            "clock": format!("{:?}", self.opts.clock).to_lowercase(),
            "world_seconds": s.elapsed_s,
            "ticks": self.ticks,
            "distance_m": s.distance_m,
            "interventions": s.interventions,
            "collisions": s.collisions,
            "autonomy_pct": s.autonomy_pct,
            "mean_abs_lateral_offset_m": if self.ticks > 0 { self.sum_abs_offset / self.ticks as f64 } else { 0.0 },
            "max_abs_lateral_offset_m": self.max_abs_offset,
            "lockstep_timeouts": self.lockstep_timeouts,
            "warmup_frames": self.warmup_frames,
            "stale_key_ticks": self.stale_keys,
            "recorded_frames": self.opts.record.as_ref().map(|_| self.recorded_frames),
            "record_error": self.record_error,
        })
    }

    fn progress(&self) -> Option<String> {
        let s = self.world.stats();
        Some(format!(
            "world {:.1} s, {:.0} m, {} interventions, {} collisions, autonomy {:.1}%, lockstep timeouts {}",
            s.elapsed_s, s.distance_m, s.interventions, s.collisions, s.autonomy_pct, self.lockstep_timeouts
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn brake_events_are_split_by_whether_any_tick_needed_braking() {
        let mut e = BrakeEvents::default();
        // A false alarm: 3 ticks of braking, never needed.
        for _ in 0..3 {
            e.tick(true, false);
        }
        e.tick(false, false);
        // A needed event: needed only in its middle tick.
        e.tick(true, false);
        e.tick(true, true);
        e.tick(true, false);
        e.tick(false, true);
        // One still open at the end, needed.
        e.tick(true, true);
        assert_eq!(e.totals(), (2, 1));
        assert_eq!(e.braking_ticks, 7);
    }

    #[test]
    fn percentile_is_nearest_rank() {
        let v: Vec<f32> = (1..=100).map(|x| x as f32).collect();
        assert_eq!(percentile(&v, 95.0), 95.0);
        assert_eq!(percentile(&v, 100.0), 100.0);
        assert_eq!(percentile(&[], 95.0), 0.0);
        assert_eq!(percentile(&[3.0], 50.0), 3.0);
    }
}
