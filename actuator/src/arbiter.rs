//! The actuator's decision logic, free of IPC and clocks so it can be unit-tested: a watchdog per
//! input (steering, braking, frames) that sets the mode, and the arbitration of the latest
//! commands into per-key duty cycles over one control period.
//!
//! Keys (GTA V semantics): W throttle, A/D steer left/right, S brake/reverse (used only to shed
//! speed before a sharp turn when the speed is known), space brake. Braking always beats throttle.

use schemas::{keys, ActuatorMode, CommandStatus};

/// Index of each key in a duty array (the order of [`schemas::KeyState::duty`]).
pub const W: usize = 0;
pub const A: usize = 1;
pub const S: usize = 2;
pub const D: usize = 3;
pub const SPACE: usize = 4;
/// The key bit of each duty index.
pub const KEY_BITS: [u32; 5] = [keys::W, keys::A, keys::S, keys::D, keys::SPACE];

const MS: u64 = 1_000_000;

/// Tuning of the arbitration and the watchdog. Times in nanoseconds of the monotonic clock.
#[derive(Debug, Clone, PartialEq)]
pub struct ArbiterConfig {
    /// Length of one control period; duties are fractions of it.
    pub control_period_ns: u64,
    /// An input older than its deadline is silent.
    pub steer_deadline_ns: u64,
    pub brake_deadline_ns: u64,
    pub frame_deadline_ns: u64,
    /// |angle| below this is driven straight (no A/D).
    pub dead_band: f32,
    /// A/D duty = gain * |angle|, capped at 1. Above 1 it makes up for the keyboard's lag
    /// (the wheel follows the held keys with a delay, so corners are entered late).
    pub steer_gain: f32,
    /// Pulses shorter than this are dropped (a key tap a game would not register).
    pub min_pulse_ns: u64,
    /// Carry the steering a step could not express (a demand under the shortest pulse) into the
    /// next steps (first-order sigma-delta), so that small steady angles still steer on average
    /// instead of drifting; zero-mean jitter cancels in the carry.
    pub steer_carry: bool,
    /// Lead (ns of the world clock): the A/D demand is `angle + lead * d(angle)/dt`, which
    /// cancels a first-order lag of the same time constant between keys and wheel (the wheel
    /// follows held keys with a delay, so corners are otherwise entered late). 0 = off.
    pub steer_lead_ns: u64,
    /// W duty on a straight when the speed is unknown.
    pub cruise_throttle: f32,
    /// Throttle (or target speed) is scaled by `1 - turn_slowdown * |angle|` in turns.
    pub turn_slowdown: f32,
    /// Target speed on a straight when the frames carry the ego speed.
    pub target_speed_mps: f32,
    /// Proportional gain from speed error (m/s) to W duty.
    pub speed_gain: f32,
    /// In degraded mode (no braking input) the speed is held at or under these.
    pub degraded_speed_mps: f32,
    pub degraded_throttle: f32,
    /// Failsafe brakes until the ego speed is under this (when known) ...
    pub stopped_speed_mps: f32,
    /// ... or, when the speed is unknown, for this long after entering failsafe.
    pub failsafe_brake_ns: u64,
    /// Brake levels above this brake (space, W released).
    pub brake_threshold: f32,
    /// Brake levels above `brake_threshold` but under this only lift off the throttle (coast,
    /// no space): brake-proc's gentle early stage (a following gap just under its time gap, a
    /// TTC just under its start) is a throttle matter, not a brake press.
    pub coast_threshold: f32,
}

impl Default for ArbiterConfig {
    fn default() -> Self {
        Self {
            control_period_ns: 50 * MS,
            steer_deadline_ns: 150 * MS,
            brake_deadline_ns: 150 * MS,
            frame_deadline_ns: 150 * MS,
            dead_band: 0.01,
            steer_gain: 1.5,
            min_pulse_ns: 2 * MS,
            steer_carry: true,
            steer_lead_ns: 0,
            cruise_throttle: 0.6,
            turn_slowdown: 0.6,
            target_speed_mps: 14.0,
            speed_gain: 0.25,
            degraded_speed_mps: 6.0,
            degraded_throttle: 0.3,
            stopped_speed_mps: 0.3,
            failsafe_brake_ns: 3000 * MS,
            brake_threshold: 0.05,
            coast_threshold: 0.25,
        }
    }
}

/// The latest steering command as the actuator saw it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SteerInput {
    pub frame_seq: u64,
    pub frame_capture_ns: u64,
    pub angle: f32,
    pub valid: bool,
}

/// The latest brake command as the actuator saw it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BrakeInput {
    pub frame_seq: u64,
    pub frame_capture_ns: u64,
    pub brake: f32,
    pub valid: bool,
}

/// One control decision: targets and the duty of each key (W, A, S, D, space) over a period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    pub mode: ActuatorMode,
    pub duty: [f32; 5],
    pub steer: f32,
    pub throttle: f32,
    pub brake: f32,
    /// The newest frame whose commands this decision used.
    pub frame_seq: Option<u64>,
}

impl Decision {
    pub fn idle(mode: ActuatorMode) -> Self {
        Self {
            mode,
            duty: [0.0; 5],
            steer: 0.0,
            throttle: 0.0,
            brake: 0.0,
            frame_seq: None,
        }
    }

    /// Keys held at `elapsed_ns` into the period: key k is down during the first
    /// `duty[k] * period` of it.
    pub fn held_at(&self, elapsed_ns: u64, period_ns: u64) -> u32 {
        let mut held = 0;
        for (k, bit) in KEY_BITS.iter().enumerate() {
            let on_ns = (self.duty[k].clamp(0.0, 1.0) as f64 * period_ns as f64) as u64;
            if self.duty[k] >= 1.0 || elapsed_ns < on_ns {
                held |= bit;
            }
        }
        held
    }

    /// The next moment (ns into the period, exclusive of `elapsed_ns`) at which a held key is
    /// released; `period_ns` when none is.
    pub fn next_release(&self, elapsed_ns: u64, period_ns: u64) -> u64 {
        let mut next = period_ns;
        for k in 0..5 {
            let on_ns = (self.duty[k].clamp(0.0, 1.0) as f64 * period_ns as f64) as u64;
            if self.duty[k] < 1.0 && on_ns > elapsed_ns && on_ns < next {
                next = on_ns;
            }
        }
        next
    }
}

/// Which input the mode is about (for the log and the published reason).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModeStatus {
    pub mode: ActuatorMode,
    pub reason: String,
}

/// The arbiter: feed it inputs with the time they arrived, ask it for the mode and decisions.
#[derive(Debug)]
pub struct Arbiter {
    cfg: ArbiterConfig,
    started_ns: u64,
    steer: Option<SteerInput>,
    brake: Option<BrakeInput>,
    steer_rx_ns: Option<u64>,
    steer_valid_ns: Option<u64>,
    brake_rx_ns: Option<u64>,
    brake_valid_ns: Option<u64>,
    frame_rx_ns: Option<u64>,
    /// When the last decision that answered a new frame was made: frames "silent" only counts
    /// from there, because in the lockstep clock the world waits for that answer.
    answered_ns: Option<u64>,
    last_frame_seq: Option<u64>,
    ego_speed_mps: f32,
    status: ModeStatus,
    /// When failsafe was entered from a driving mode (braking runs from here), if it was.
    failsafe_since_ns: Option<u64>,
    /// Whether we were ever in a driving mode: at start-up there is nothing to brake for.
    ever_drove: bool,
    carry: SteerCarry,
    lead: SteerLead,
    /// World time of the latest frames by sequence number (the lead's clock), newest last.
    frame_times: std::collections::VecDeque<(u64, u64)>,
}

/// State of the steering lead: the angle's rate of change over the world clock.
#[derive(Debug, Default, Clone, Copy)]
struct SteerLead {
    seq: Option<u64>,
    world_ns: Option<u64>,
    angle: f32,
    /// Smoothed d(angle)/dt in 1/s.
    rate: f32,
}

/// Frames whose world time is remembered for the lead (a second at 30 fps, plenty for
/// steer-proc's latency).
const FRAME_TIMES: usize = 32;

/// State of the steering carry: one step per steering command (one world tick in lockstep,
/// one frame in realtime), however often a step's decision is recomputed.
#[derive(Debug, Default, Clone, Copy)]
struct SteerCarry {
    /// Signed A/D duty (D positive) demanded but not yet emitted, in steps of full duty.
    residual: f32,
    /// The step (steering command's frame) `demand`/`emitted` belong to.
    seq: Option<u64>,
    /// That frame's world time, when known.
    world_ns: Option<u64>,
    demand: f32,
    emitted: f32,
}

/// Per step, the carry forgets this share of itself (a ~0.7 s memory at 30 steps/s), so that a
/// residual left from a curve does not fire long after it.
const CARRY_LEAK: f32 = 0.05;

impl Arbiter {
    pub fn new(cfg: ArbiterConfig, now_ns: u64) -> Self {
        Self {
            cfg,
            started_ns: now_ns,
            steer: None,
            brake: None,
            steer_rx_ns: None,
            steer_valid_ns: None,
            brake_rx_ns: None,
            brake_valid_ns: None,
            frame_rx_ns: None,
            answered_ns: None,
            last_frame_seq: None,
            ego_speed_mps: f32::NAN,
            status: ModeStatus {
                mode: ActuatorMode::Failsafe,
                reason: "starting: waiting for frames, steer-proc and brake-proc".to_string(),
            },
            failsafe_since_ns: None,
            ever_drove: false,
            carry: SteerCarry::default(),
            lead: SteerLead::default(),
            frame_times: std::collections::VecDeque::with_capacity(FRAME_TIMES),
        }
    }

    /// Records frame `seq`'s world time (the simulator's clock, or the capture time), the clock
    /// the steering lead differentiates over.
    pub fn on_frame_time(&mut self, seq: u64, world_ns: u64) {
        if self.frame_times.len() == FRAME_TIMES {
            self.frame_times.pop_front();
        }
        self.frame_times.push_back((seq, world_ns));
    }

    pub fn config(&self) -> &ArbiterConfig {
        &self.cfg
    }

    pub fn status(&self) -> &ModeStatus {
        &self.status
    }

    pub fn steer(&self) -> Option<&SteerInput> {
        self.steer.as_ref()
    }

    pub fn brake(&self) -> Option<&BrakeInput> {
        self.brake.as_ref()
    }

    pub fn last_frame_seq(&self) -> Option<u64> {
        self.last_frame_seq
    }

    pub fn on_frame(&mut self, seq: u64, ego_speed_mps: f32, now_ns: u64) {
        self.frame_rx_ns = Some(now_ns);
        // The newest frame received (frames arrive in order; a lower number means frame-server
        // restarted and counts from 0 again).
        self.last_frame_seq = Some(seq);
        self.ego_speed_mps = ego_speed_mps;
    }

    pub fn on_steer(&mut self, input: SteerInput, now_ns: u64) {
        self.steer_rx_ns = Some(now_ns);
        if input.valid && input.angle.is_finite() {
            self.steer_valid_ns = Some(now_ns);
            self.steer = Some(input);
        } else if let Some(prev) = self.steer.as_mut() {
            // An invalid command proves the process is alive but carries no angle: keep the
            // previous valid one; its age still runs out.
            prev.frame_seq = input.frame_seq;
        } else {
            self.steer = Some(SteerInput {
                angle: 0.0,
                valid: false,
                ..input
            });
        }
    }

    pub fn on_brake(&mut self, input: BrakeInput, now_ns: u64) {
        self.brake_rx_ns = Some(now_ns);
        if input.valid && input.brake.is_finite() {
            self.brake_valid_ns = Some(now_ns);
            self.brake = Some(input);
        } else if let Some(prev) = self.brake.as_mut() {
            prev.frame_seq = input.frame_seq;
        } else {
            self.brake = Some(BrakeInput {
                brake: 0.0,
                valid: false,
                ..input
            });
        }
    }

    /// Records that a decision answering `frame_seq` went out at `now_ns`.
    pub fn answered(&mut self, now_ns: u64) {
        self.answered_ns = Some(now_ns);
    }

    fn silence(
        &self,
        rx: Option<u64>,
        valid: Option<u64>,
        now_ns: u64,
        deadline: u64,
        who: &str,
    ) -> Option<String> {
        let age = |t: Option<u64>| now_ns.saturating_sub(t.unwrap_or(self.started_ns));
        let rx_age = age(rx);
        if rx.is_none() {
            return Some(format!("waiting for {who}"));
        }
        if rx_age > deadline {
            return Some(format!("{who} silent for {} ms", rx_age / MS));
        }
        let valid_age = age(valid);
        if valid_age > deadline {
            return Some(format!(
                "{who} sent no valid command for {} ms",
                valid_age / MS
            ));
        }
        None
    }

    /// The mode the inputs call for at `now_ns`, without changing anything.
    pub fn evaluate(&self, now_ns: u64) -> ModeStatus {
        let frame_ref = match (self.frame_rx_ns, self.answered_ns) {
            (Some(f), Some(a)) => Some(f.max(a)),
            (f, _) => f,
        };
        if let Some(reason) = self.silence(
            frame_ref,
            frame_ref,
            now_ns,
            self.cfg.frame_deadline_ns,
            "frames (frame-server)",
        ) {
            return ModeStatus {
                mode: ActuatorMode::Failsafe,
                reason,
            };
        }
        if let Some(reason) = self.silence(
            self.steer_rx_ns,
            self.steer_valid_ns,
            now_ns,
            self.cfg.steer_deadline_ns,
            "steer-proc",
        ) {
            // steer-proc answered every frame it got: the frames stopped, not steer-proc.
            let reason = match (self.frame_rx_ns, self.steer_rx_ns) {
                (Some(f), Some(s))
                    if f <= s && now_ns.saturating_sub(s) > self.cfg.steer_deadline_ns =>
                {
                    format!(
                        "frames (frame-server) silent for {} ms",
                        now_ns.saturating_sub(f) / MS
                    )
                }
                _ => reason,
            };
            return ModeStatus {
                mode: ActuatorMode::Failsafe,
                reason,
            };
        }
        if let Some(reason) = self.silence(
            self.brake_rx_ns,
            self.brake_valid_ns,
            now_ns,
            self.cfg.brake_deadline_ns,
            "brake-proc",
        ) {
            return ModeStatus {
                mode: ActuatorMode::Degraded,
                reason: format!("{reason}: steering on, speed held low"),
            };
        }
        ModeStatus {
            mode: ActuatorMode::Normal,
            reason: String::new(),
        }
    }

    /// Re-evaluates the watchdog; returns the previous status when the mode or the kind of
    /// reason changed (a transition to log).
    pub fn update(&mut self, now_ns: u64) -> Option<ModeStatus> {
        let next = self.evaluate(now_ns);
        if next.mode == self.status.mode {
            // Same mode: keep the reason text current (the silence grows) without a transition.
            self.status.reason = next.reason;
            return None;
        }
        if next.mode == ActuatorMode::Failsafe {
            self.failsafe_since_ns = if self.ever_drove { Some(now_ns) } else { None };
        } else {
            // Normal or degraded: the car may move from here on, so a later failsafe brakes.
            self.ever_drove = true;
        }
        Some(std::mem::replace(&mut self.status, next))
    }

    /// The frame the current decision answers: both commands' frame in normal mode, the
    /// steering's in degraded mode (braking is silent), the newest frame in failsafe.
    pub fn decision_seq(&self) -> Option<u64> {
        match self.status.mode {
            ActuatorMode::Normal => match (self.steer, self.brake) {
                (Some(s), Some(b)) => Some(s.frame_seq.min(b.frame_seq)),
                _ => None,
            },
            ActuatorMode::Degraded => self.steer.map(|s| s.frame_seq),
            ActuatorMode::Failsafe => self.last_frame_seq,
        }
    }

    /// Capture time of the frame the decision answers, where known (for latency accounting).
    pub fn decision_capture_ns(&self) -> Option<u64> {
        match self.status.mode {
            ActuatorMode::Normal => match (self.steer, self.brake) {
                (Some(s), Some(b)) if s.frame_seq <= b.frame_seq => Some(s.frame_capture_ns),
                (Some(_), Some(b)) => Some(b.frame_capture_ns),
                _ => None,
            },
            ActuatorMode::Degraded => self.steer.map(|s| s.frame_capture_ns),
            ActuatorMode::Failsafe => None,
        }
    }

    fn speed_known(&self, now_ns: u64) -> Option<f32> {
        let fresh = self
            .frame_rx_ns
            .is_some_and(|t| now_ns.saturating_sub(t) <= self.cfg.frame_deadline_ns);
        (fresh && self.ego_speed_mps.is_finite()).then_some(self.ego_speed_mps.max(0.0))
    }

    /// Signed A/D duty (D positive) the angle asks for: dead band, gain, cap at full duty.
    fn steer_demand(&self, angle: f32) -> f32 {
        if angle.abs() < self.cfg.dead_band {
            return 0.0;
        }
        (angle * self.cfg.steer_gain).clamp(-1.0, 1.0)
    }

    /// The signed duty to emit for `demand` in the step of steering command `seq`.
    fn carried_steer(&mut self, demand: f32, seq: Option<u64>) -> f32 {
        if !self.cfg.steer_carry {
            return demand;
        }
        let world = self.world_time_of(seq);
        let c = &mut self.carry;
        let quantum = (self.cfg.min_pulse_ns as f64 / self.cfg.control_period_ns as f64) as f32;
        if seq != c.seq {
            if world.is_some() && world == c.world_ns {
                // A new frame of the same instant (a lockstep world republishing its still frame
                // while the models load): no time passed, nothing was steered, so nothing
                // carries - otherwise the drive would depend on how many copies were answered.
                c.residual = 0.0;
            } else {
                // A new step: what the previous one demanded but did not emit carries over.
                c.residual = ((c.residual + c.demand - c.emitted) * (1.0 - CARRY_LEAK))
                    .clamp(-2.0 * quantum, 2.0 * quantum);
            }
            c.seq = seq;
            c.world_ns = world;
        }
        let want = demand + c.residual;
        let emitted = if want.abs() < quantum {
            0.0
        } else {
            want.clamp(-1.0, 1.0)
        };
        c.demand = demand;
        c.emitted = emitted;
        emitted
    }

    /// World time of frame `seq` (see [`Arbiter::on_frame_time`]), when still remembered.
    fn world_time_of(&self, seq: Option<u64>) -> Option<u64> {
        let q = seq?;
        self.frame_times
            .iter()
            .rev()
            .find(|(fs, _)| *fs == q)
            .map(|(_, t)| *t)
    }

    /// `angle` plus the lead term, the rate measured between steering commands' frames.
    fn led_angle(&mut self, angle: f32, seq: Option<u64>) -> f32 {
        if self.cfg.steer_lead_ns == 0 {
            return angle;
        }
        let world = self.world_time_of(seq);
        let l = &mut self.lead;
        if seq != l.seq {
            let rate = match (world, l.world_ns) {
                // Consecutive commands no further apart than a few frames: a rate; otherwise
                // (start, a restart, a long gap) none.
                (Some(t), Some(prev)) if t > prev && t - prev <= 200 * MS => {
                    (angle - l.angle) / ((t - prev) as f32 * 1e-9)
                }
                _ => 0.0,
            };
            // Halve the per-frame noise of a differentiated model output.
            l.rate = 0.5 * l.rate + 0.5 * rate;
            *l = SteerLead {
                seq,
                world_ns: world,
                angle,
                rate: l.rate,
            };
        }
        angle + self.cfg.steer_lead_ns as f32 * 1e-9 * l.rate
    }

    fn steer_duty(&mut self, angle: f32, duty: &mut [f32; 5]) {
        let seq = self.steer.map(|s| s.frame_seq);
        let angle = self.led_angle(angle, seq);
        let demand = self.steer_demand(angle);
        let d = self.carried_steer(demand, seq);
        if d < 0.0 {
            duty[A] = -d;
        } else if d > 0.0 {
            duty[D] = d;
        }
    }

    /// The decision for the current mode and inputs at `now_ns`.
    pub fn decide(&mut self, now_ns: u64) -> Decision {
        let mode = self.status.mode;
        let seq = self.decision_seq();
        let mut d = Decision {
            frame_seq: seq,
            ..Decision::idle(mode)
        };
        let speed = self.speed_known(now_ns);
        match mode {
            ActuatorMode::Failsafe => {
                self.carry = SteerCarry::default();
                self.lead = SteerLead::default();
                let braking = match (speed, self.failsafe_since_ns) {
                    (_, None) => false,
                    (Some(v), Some(_)) => v > self.cfg.stopped_speed_mps,
                    (None, Some(since)) => {
                        now_ns.saturating_sub(since) < self.cfg.failsafe_brake_ns
                    }
                };
                if braking {
                    d.brake = 1.0;
                    d.duty[SPACE] = 1.0;
                }
            }
            ActuatorMode::Normal | ActuatorMode::Degraded => {
                let angle = self.steer.map_or(0.0, |s| s.angle).clamp(-1.0, 1.0);
                d.steer = angle;
                self.steer_duty(angle, &mut d.duty);
                let turn = (1.0 - self.cfg.turn_slowdown * angle.abs()).clamp(0.0, 1.0);
                let brake = match mode {
                    ActuatorMode::Normal => self.brake.map_or(0.0, |b| b.brake).clamp(0.0, 1.0),
                    _ => 0.0,
                };
                if brake > self.cfg.brake_threshold {
                    // Braking beats throttle; a gentle level only coasts.
                    d.brake = brake;
                    if brake >= self.cfg.coast_threshold {
                        d.duty[SPACE] = brake;
                    }
                } else {
                    let (target, open_loop) = match mode {
                        ActuatorMode::Degraded => {
                            (self.cfg.degraded_speed_mps, self.cfg.degraded_throttle)
                        }
                        _ => (self.cfg.target_speed_mps, self.cfg.cruise_throttle),
                    };
                    match speed {
                        Some(v) => {
                            let target = target * turn;
                            let err = target - v;
                            if err >= 0.0 {
                                d.throttle = (err * self.cfg.speed_gain).clamp(0.0, 1.0);
                                d.duty[W] = d.throttle;
                            } else if err < -1.5 {
                                // Well over the target (a sharp turn ahead, or degraded): shed
                                // speed with S, as the paper did in turns.
                                d.duty[S] = ((-err - 1.5) * self.cfg.speed_gain).clamp(0.0, 0.5);
                            }
                        }
                        None => {
                            d.throttle = (open_loop * turn).clamp(0.0, 1.0);
                            d.duty[W] = d.throttle;
                        }
                    }
                }
            }
        }
        // Drop pulses too short to register.
        let period = self.cfg.control_period_ns as f64;
        for k in 0..5 {
            if d.duty[k] > 0.0
                && d.duty[k] < 1.0
                && (d.duty[k] as f64 * period) < self.cfg.min_pulse_ns as f64
            {
                d.duty[k] = 0.0;
            }
        }
        d
    }
}

/// Maps a command's status to validity.
pub fn is_valid(status: CommandStatus) -> bool {
    status == CommandStatus::Valid
}

#[cfg(test)]
mod tests {
    use super::*;

    fn steer(seq: u64, angle: f32) -> SteerInput {
        SteerInput {
            frame_seq: seq,
            frame_capture_ns: 0,
            angle,
            valid: true,
        }
    }
    fn brake(seq: u64, level: f32) -> BrakeInput {
        BrakeInput {
            frame_seq: seq,
            frame_capture_ns: 0,
            brake: level,
            valid: true,
        }
    }

    /// An arbiter with fresh inputs at `t` (all three), in normal mode.
    fn fresh(t: u64, angle: f32, level: f32) -> Arbiter {
        let mut a = Arbiter::new(ArbiterConfig::default(), 0);
        a.on_frame(1, f32::NAN, t);
        a.on_steer(steer(1, angle), t);
        a.on_brake(brake(1, level), t);
        a.update(t);
        a
    }

    #[test]
    fn starts_in_failsafe_without_braking() {
        let mut a = Arbiter::new(ArbiterConfig::default(), 0);
        assert_eq!(a.status().mode, ActuatorMode::Failsafe);
        let d = a.decide(10 * MS);
        assert_eq!(d.duty, [0.0; 5], "nothing to brake for at start-up");
    }

    #[test]
    fn fresh_inputs_give_normal_and_throttle() {
        let mut a = fresh(MS, 0.0, 0.0);
        assert_eq!(a.status().mode, ActuatorMode::Normal);
        let d = a.decide(2 * MS);
        assert!(d.duty[W] > 0.5);
        assert_eq!(d.duty[A], 0.0);
        assert_eq!(d.duty[D], 0.0);
        assert_eq!(d.duty[SPACE], 0.0);
        assert_eq!(d.frame_seq, Some(1));
    }

    #[test]
    fn steering_duty_is_proportional_with_dead_band() {
        let gain = ArbiterConfig::default().steer_gain;
        let mut a = fresh(MS, -0.5, 0.0);
        let d = a.decide(MS);
        assert!((d.duty[A] - 0.5 * gain).abs() < 1e-6);
        assert_eq!(d.duty[D], 0.0);
        let mut a = fresh(MS, 0.25, 0.0);
        let d = a.decide(MS);
        assert!((d.duty[D] - 0.25 * gain).abs() < 1e-6);
        let mut a = fresh(MS, 0.005, 0.0);
        let d = a.decide(MS);
        assert_eq!(d.duty[A] + d.duty[D], 0.0, "inside the dead band");
        let mut a = fresh(MS, 1.7, 0.0);
        assert_eq!(a.decide(MS).duty[D], 1.0, "angle clamped");
    }

    /// Drives `steps` steering commands of `angle(step)` through the arbiter, deciding twice per
    /// step (as the realtime loop does on inputs and period ends); returns the signed D - A
    /// duty of each step's last decision.
    fn steer_steps(cfg: ArbiterConfig, steps: u64, angle: impl Fn(u64) -> f32) -> Vec<f32> {
        let mut a = Arbiter::new(cfg, 0);
        let mut out = Vec::new();
        for i in 1..=steps {
            let t = i * 33 * MS;
            a.on_frame(i, f32::NAN, t);
            a.on_steer(steer(i, angle(i)), t);
            a.on_brake(brake(i, 0.0), t);
            a.update(t);
            a.decide(t);
            let d = a.decide(t + MS);
            out.push(d.duty[D] - d.duty[A]);
        }
        out
    }

    #[test]
    fn small_steady_angles_steer_on_average_through_the_carry() {
        let quantum = 2.0 / 50.0; // min pulse / period
        let gain = ArbiterConfig::default().steer_gain;
        for angle in [0.012f32, 0.02, -0.025] {
            let duty = steer_steps(ArbiterConfig::default(), 300, |_| angle);
            let mean = duty.iter().sum::<f32>() / duty.len() as f32;
            assert!(
                (mean - gain * angle).abs() < 0.15 * gain * angle.abs(),
                "angle {angle}: mean duty {mean}"
            );
            for d in &duty {
                assert!(
                    *d == 0.0 || (d.abs() >= quantum - 1e-6 && d.signum() == angle.signum()),
                    "angle {angle}: pulse {d} shorter than the minimum or of the wrong sign"
                );
            }
        }
        // Without the carry such angles never steer (the drift this prevents).
        let cfg = ArbiterConfig {
            steer_carry: false,
            ..ArbiterConfig::default()
        };
        assert!(steer_steps(cfg, 300, |_| 0.02).iter().all(|d| *d == 0.0));
    }

    #[test]
    fn carry_cancels_zero_mean_jitter_and_passes_large_angles_through() {
        let jitter = steer_steps(ArbiterConfig::default(), 300, |i| {
            if i % 2 == 0 {
                0.03
            } else {
                -0.03
            }
        });
        let mean = jitter.iter().sum::<f32>() / jitter.len() as f32;
        assert!(mean.abs() < 0.003, "jitter made a bias of {mean}");
        let gain = ArbiterConfig::default().steer_gain;
        let large = steer_steps(ArbiterConfig::default(), 50, |_| -0.4);
        assert!(
            large.iter().all(|d| (d + 0.4 * gain).abs() < 1e-6),
            "{large:?}"
        );
    }

    #[test]
    fn repeated_frames_of_one_instant_do_not_charge_the_carry() {
        // A lockstep world shows its first frame again and again until the models are up; the
        // steering after it must not depend on how many copies were answered in normal mode.
        let frame_ns = 33_333_333;
        let run = |copies: u64| {
            let mut a = Arbiter::new(ArbiterConfig::default(), 0);
            let mut seq = 0;
            let mut wall = MS;
            let mut duty = Vec::new();
            for i in 0..copies + 20 {
                seq += 1;
                wall += 5 * MS;
                let world = i.saturating_sub(copies - 1) * frame_ns;
                a.on_frame(seq, 0.0, wall);
                a.on_frame_time(seq, world);
                a.on_steer(steer(seq, 0.012), wall);
                a.on_brake(brake(seq, 0.0), wall);
                a.update(wall);
                let d = a.decide(wall);
                if i + 1 >= copies {
                    duty.push(d.duty[D]);
                }
            }
            duty
        };
        let once = run(1);
        assert!(once.iter().any(|d| *d > 0.0), "the carry steers: {once:?}");
        for copies in [2, 3, 7] {
            assert_eq!(run(copies), once, "{copies} copies of the first frame");
        }
    }

    #[test]
    fn steering_lead_lifts_a_rising_angle_and_settles_on_a_steady_one() {
        let cfg = ArbiterConfig {
            steer_lead_ns: 180 * MS,
            steer_carry: false,
            ..ArbiterConfig::default()
        };
        let gain = cfg.steer_gain;
        let mut a = Arbiter::new(cfg, 0);
        let frame_ns = 33_333_333;
        let angle = |i: u64| (i.min(10) as f32 * 0.03).min(0.3);
        let mut duty = Vec::new();
        for i in 1..=40u64 {
            let t = i * frame_ns;
            a.on_frame(i, f32::NAN, t);
            a.on_frame_time(i, t);
            a.on_steer(steer(i, angle(i)), t);
            a.on_brake(brake(i, 0.0), t);
            a.update(t);
            duty.push(a.decide(t).duty[D]);
        }
        // Rising at 0.9/s: ahead of the plain gain x angle by up to ~lead x rate.
        assert!(duty[8] > gain * angle(9) + 0.05, "{duty:?}");
        // Steady: the lead term has decayed.
        assert!((duty[39] - gain * 0.3).abs() < 0.01, "{duty:?}");
    }

    #[test]
    fn a_gentle_brake_level_coasts_and_a_firm_one_presses_space() {
        let d = fresh(MS, 0.0, 0.15).decide(MS);
        assert_eq!((d.duty[W], d.duty[SPACE]), (0.0, 0.0), "coast: {d:?}");
        assert!((d.brake - 0.15).abs() < 1e-6);
        let d = fresh(MS, 0.0, 0.6).decide(MS);
        assert_eq!(d.duty[W], 0.0);
        assert!((d.duty[SPACE] - 0.6).abs() < 1e-6);
    }

    #[test]
    fn failsafe_clears_the_carry() {
        let mut a = fresh(MS, 0.015, 0.0);
        a.decide(MS);
        a.on_steer(steer(2, 0.015), 2 * MS);
        a.decide(2 * MS);
        assert!(a.carry.residual > 0.0);
        a.update(500 * MS); // every input silent
        assert_eq!(a.status().mode, ActuatorMode::Failsafe);
        a.decide(500 * MS);
        assert_eq!(a.carry.residual, 0.0);
    }

    #[test]
    fn throttle_is_reduced_in_sharp_turns() {
        let straight = fresh(MS, 0.0, 0.0).decide(MS).duty[W];
        let turn = fresh(MS, 0.9, 0.0).decide(MS).duty[W];
        assert!(turn < straight * 0.6, "{turn} vs {straight}");
    }

    #[test]
    fn braking_beats_throttle() {
        let mut a = fresh(MS, 0.2, 0.8);
        let d = a.decide(MS);
        assert_eq!(d.duty[W], 0.0);
        assert!((d.duty[SPACE] - 0.8).abs() < 1e-6);
        assert!(d.duty[D] > 0.0, "steering continues while braking");
    }

    #[test]
    fn speed_control_when_speed_known() {
        let mut a = fresh(MS, 0.0, 0.0);
        a.on_frame(2, 0.0, MS);
        assert_eq!(a.decide(MS).duty[W], 1.0, "far under target: full throttle");
        a.on_frame(3, 14.0, MS);
        assert_eq!(a.decide(MS).duty[W], 0.0, "at target: coast");
        a.on_frame(4, 20.0, MS);
        let d = a.decide(MS);
        assert!(d.duty[S] > 0.0 && d.duty[W] == 0.0, "over target: S");
    }

    #[test]
    fn watchdog_transitions() {
        let t0 = 100 * MS;
        let mut a = fresh(t0, 0.1, 0.0);
        assert_eq!(a.status().mode, ActuatorMode::Normal);
        a.decide(t0); // drove
                      // Brake silent past the deadline, steering and frames fresh → degraded.
        let t1 = t0 + 160 * MS;
        a.on_frame(2, f32::NAN, t1);
        a.on_steer(steer(2, 0.1), t1);
        let prev = a.update(t1).expect("a transition");
        assert_eq!(prev.mode, ActuatorMode::Normal);
        assert_eq!(a.status().mode, ActuatorMode::Degraded);
        assert!(
            a.status().reason.contains("brake-proc"),
            "{}",
            a.status().reason
        );
        let d = a.decide(t1);
        assert!(d.duty[D] > 0.0, "degraded keeps steering");
        assert!(d.duty[W] <= a.config().degraded_throttle + 1e-6);
        assert_eq!(
            d.frame_seq,
            Some(2),
            "degraded answers the steering's frame"
        );
        // Brake back → normal.
        a.on_brake(brake(2, 0.0), t1 + MS);
        a.update(t1 + MS).expect("back to normal");
        assert_eq!(a.status().mode, ActuatorMode::Normal);
        // Steering silent → failsafe, brake, no A/D/W.
        let t2 = t1 + 200 * MS;
        a.on_frame(3, f32::NAN, t2);
        a.on_brake(brake(3, 0.0), t2);
        a.update(t2).expect("failsafe");
        assert_eq!(a.status().mode, ActuatorMode::Failsafe);
        assert!(a.status().reason.contains("steer-proc"));
        let d = a.decide(t2);
        assert_eq!(d.duty[SPACE], 1.0);
        assert_eq!(d.duty[W] + d.duty[A] + d.duty[D], 0.0);
        assert_eq!(d.frame_seq, Some(3), "failsafe answers the newest frame");
        // Speed unknown: braking ends after the configured time.
        let later = t2 + a.config().failsafe_brake_ns + MS;
        a.on_frame(4, f32::NAN, later);
        a.on_brake(brake(4, 0.0), later);
        assert_eq!(a.decide(later).duty, [0.0; 5]);
        // Steering back → normal.
        a.on_steer(steer(4, 0.0), later);
        a.update(later).expect("normal again");
        assert_eq!(a.status().mode, ActuatorMode::Normal);
    }

    #[test]
    fn frames_silent_is_failsafe_and_known_speed_brakes_until_stopped() {
        let t0 = 10 * MS;
        let mut a = fresh(t0, 0.0, 0.0);
        a.on_frame(2, 10.0, t0);
        a.decide(t0);
        // Steering silent, frames fresh with speed: brake while moving.
        let t1 = t0 + 200 * MS;
        a.on_frame(3, 8.0, t1);
        a.on_brake(brake(3, 0.0), t1);
        a.update(t1);
        assert_eq!(a.status().mode, ActuatorMode::Failsafe);
        assert_eq!(a.decide(t1).duty[SPACE], 1.0);
        a.on_frame(4, 0.1, t1 + MS);
        assert_eq!(a.decide(t1 + MS).duty[SPACE], 0.0, "stopped: release");
        // Frames silent too.
        let t2 = t1 + 400 * MS;
        a.update(t2);
        assert_eq!(a.status().mode, ActuatorMode::Failsafe);
        assert!(
            a.status().reason.contains("frames"),
            "{}",
            a.status().reason
        );
    }

    #[test]
    fn invalid_commands_keep_alive_but_run_out() {
        let t0 = 10 * MS;
        let mut a = fresh(t0, 0.4, 0.0);
        let invalid = SteerInput {
            valid: false,
            angle: f32::NAN,
            ..steer(2, 0.0)
        };
        let t1 = t0 + 100 * MS;
        a.on_frame(2, f32::NAN, t1);
        a.on_brake(brake(2, 0.0), t1);
        a.on_steer(invalid, t1);
        a.update(t1);
        assert_eq!(a.status().mode, ActuatorMode::Normal);
        assert!(
            (a.decide(t1).steer - 0.4).abs() < 1e-6,
            "the last valid angle"
        );
        let t2 = t0 + 200 * MS;
        a.on_frame(3, f32::NAN, t2);
        a.on_brake(brake(3, 0.0), t2);
        a.on_steer(
            SteerInput {
                frame_seq: 3,
                ..invalid
            },
            t2,
        );
        a.update(t2);
        assert_eq!(a.status().mode, ActuatorMode::Failsafe);
        assert!(
            a.status().reason.contains("no valid"),
            "{}",
            a.status().reason
        );
    }

    #[test]
    fn duty_cycle_schedule_within_a_period() {
        let p = 50 * MS;
        let mut d = Decision::idle(ActuatorMode::Normal);
        d.duty[A] = 0.4;
        d.duty[W] = 1.0;
        assert_eq!(d.held_at(0, p), keys::A | keys::W);
        assert_eq!(d.held_at(19 * MS, p), keys::A | keys::W);
        assert_eq!(d.held_at(20 * MS, p), keys::W);
        assert_eq!(d.held_at(49 * MS, p), keys::W);
        assert_eq!(d.next_release(0, p), 20 * MS);
        assert_eq!(d.next_release(20 * MS, p), p);
        let idle = Decision::idle(ActuatorMode::Normal);
        assert_eq!(idle.held_at(0, p), 0);
    }

    #[test]
    fn frames_stopping_is_blamed_on_the_frames_not_on_steer_proc() {
        // The last frame and its commands arrive together; then nothing.
        let t0 = 10 * MS;
        let mut a = fresh(t0, 0.0, 0.0);
        a.answered(t0 + 2 * MS);
        a.on_steer(steer(1, 0.0), t0 + MS);
        a.update(t0 + 200 * MS);
        assert_eq!(a.status().mode, ActuatorMode::Failsafe);
        assert!(
            a.status().reason.starts_with("frames"),
            "{}",
            a.status().reason
        );
    }

    #[test]
    fn lockstep_frame_wait_does_not_trip_the_frame_watchdog() {
        // The world waits for our answer; frame age counts from the answer.
        let t0 = 10 * MS;
        let mut a = fresh(t0, 0.0, 0.0);
        a.answered(t0 + 140 * MS);
        a.on_steer(steer(1, 0.0), t0 + 140 * MS);
        a.on_brake(brake(1, 0.0), t0 + 140 * MS);
        assert_eq!(a.evaluate(t0 + 200 * MS).mode, ActuatorMode::Normal);
    }
}
