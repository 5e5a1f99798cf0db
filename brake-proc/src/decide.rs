//! The brake decision, in the paper's mode and in the geometric mode.
//!
//! * `paper`: the in-lane vehicle with the highest confidence is the nearest (bigger boxes get
//!   higher confidence); when that confidence is at least `paper_threshold` it is "too close":
//!   brake 1, else 0. Once braking, the brake stays on while that confidence is at least
//!   `paper_release` (hysteresis; `paper_release = paper_threshold` is the paper's rule as
//!   published): a lead car's score flickers around the threshold while it brakes ahead, and
//!   every release had the throttle accelerate the car back into it. The paper's premise is that
//!   confidence grows with proximity (true of its COCO detector on GTA V frames); ours is as
//!   confident at 40 m as at 10 m, so an in-lane vehicle that the ground plane places beyond the
//!   *reach* `paper_reach_m` does not count (a vehicle without a distance estimate does;
//!   `paper_reach_m = 0` is the rule as published). The reach is a distance, not a time gap, as
//!   the paper's proxy (a box big enough to score high) is: a reach that shrank with the speed
//!   made the binary brake a limit cycle behind a slower car (brake, the reach shrinks, release,
//!   accelerate, brake: 71 brake events in 2 minutes of the highway cut-in scenario).
//! * `geometric`: the nearest in-lane vehicle by estimated distance (see [`crate::geometry`]),
//!   tracked over time for its time to collision (see [`crate::ttc`]). Two graded levels, the
//!   brake is the larger:
//!   - distance: 1 at or below `d_full = min_gap + v × headway_full`, 0 at or above
//!     `d_start = 1.5 × min_gap + v × headway_start`, linear between (`v` = ego speed, so the
//!     thresholds grow with speed like a time gap);
//!   - TTC: 1 at or below `ttc_full`, 0 at or above `ttc_start`, linear between.
//!
//!   Both only for a confirmed vehicle: one measured in `confirm_frames` frames of its track
//!   (default 2), so a one-frame phantom never brakes.

use schemas::BrakeMode;

use crate::detect::Detection;
use crate::geometry::{estimate_distance, Camera, EstimateConfig};
use crate::lane::{EgoPath, LaneRegion};
use crate::ttc::{TrackState, Tracker};

/// Thresholds of both modes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecisionConfig {
    pub mode: BrakeMode,
    pub paper_threshold: f32,
    /// Paper mode: once braking, keep braking while the confidence is at least this.
    pub paper_release: f32,
    /// Paper mode: only in-lane vehicles estimated within this distance (m) count; 0 = all (the
    /// paper's rule as published). See [`DEFAULT_PAPER_REACH_M`].
    pub paper_reach_m: f32,
    pub min_gap_m: f32,
    pub headway_full_s: f32,
    pub headway_start_s: f32,
    pub ttc_full_s: f32,
    pub ttc_start_s: f32,
    /// Geometric mode: a vehicle brakes only once it has been measured in this many frames of
    /// its track (1 = at first sight). See [`DEFAULT_CONFIRM_FRAMES`].
    pub confirm_frames: u32,
    pub estimate: EstimateConfig,
}

/// A real vehicle is seen again in the next frame, where its distance continues the track; most
/// of the detector's phantoms are not (seed 1, highway night rain, second look on: 7 of 14
/// false brake events were one frame of a "car" 7-20 m ahead, each held 0.4 s by the brake
/// hold). Two frames cost one frame (33 ms at 30 fps) of reaction to a vehicle that appears.
pub const DEFAULT_CONFIRM_FRAMES: u32 = 2;

/// The paper rule's reach (m): the handbrake (6 m/s² in our world) stops the car from the
/// highway's 14 m/s in 16 m, plus a frame's reaction and the estimate's error at that range.
/// Without it the rule stopped the car 37 m short of a vehicle it saw at 0.84 (city
/// lead-vehicle-stops, seed 1, session 13's detector) and held it there for 55 s, until traffic
/// ran into it.
pub const DEFAULT_PAPER_REACH_M: f32 = 25.0;

impl Default for DecisionConfig {
    fn default() -> Self {
        Self {
            mode: BrakeMode::Geometric,
            paper_threshold: 0.8,
            paper_release: 0.5,
            paper_reach_m: DEFAULT_PAPER_REACH_M,
            min_gap_m: 3.0,
            headway_full_s: 0.5,
            headway_start_s: 1.5,
            ttc_full_s: 1.5,
            ttc_start_s: 3.0,
            confirm_frames: DEFAULT_CONFIRM_FRAMES,
            estimate: EstimateConfig::default(),
        }
    }
}

/// What one frame decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// 0..1.
    pub brake: f32,
    /// Nearest in-lane vehicle, NaN when none (or no distance could be estimated).
    pub distance_m: f32,
    /// +inf when not closing or none.
    pub ttc_s: f32,
    /// Confidence of the vehicle that decided, 0 when none.
    pub confidence: f32,
    pub detections: u32,
    pub in_lane: u32,
}

/// 1 at or below `full`, 0 at or above `start`, linear between.
pub fn ramp(value: f32, full: f32, start: f32) -> f32 {
    if value.is_nan() {
        return 0.0;
    }
    if value <= full {
        return 1.0;
    }
    if value >= start || start <= full {
        return 0.0;
    }
    (start - value) / (start - full)
}

/// A vehicle ahead in the ego lane closes at most this much faster than the ego drives (it
/// may back up slowly; traffic in the ego lane does not come head-on).
pub const MAX_CLOSING_OVER_EGO_MPS: f32 = 2.0;

/// The track's TTC with its closing speed capped at the ego speed + [`MAX_CLOSING_OVER_EGO_MPS`]
/// when the ego speed is known: a faster closing speed comes from a jumping distance estimate
/// or a vehicle crossing the lane (a crossing street, an oncoming car in a curve), and
/// braking for it is a false alarm. Without the ego speed (a real game) the TTC is as tracked.
pub fn plausible_ttc(track: &TrackState, speed_mps: f32) -> f32 {
    if !speed_mps.is_finite() || !track.ttc_s.is_finite() {
        return track.ttc_s;
    }
    let cap = speed_mps.max(0.0) + MAX_CLOSING_OVER_EGO_MPS;
    if track.closing_mps <= cap {
        track.ttc_s
    } else {
        track.distance_m / cap
    }
}

/// Distance thresholds `(d_full, d_start)` at ego speed `speed_mps`.
pub fn distance_thresholds(config: &DecisionConfig, speed_mps: f32) -> (f32, f32) {
    let v = speed_mps.max(0.0);
    (
        config.min_gap_m + v * config.headway_full_s,
        1.5 * config.min_gap_m + v * config.headway_start_s,
    )
}

/// The paper rule's reach (m); `None` when it is off (all in-lane vehicles count, as published).
pub fn paper_reach(config: &DecisionConfig) -> Option<f32> {
    (config.paper_reach_m > 0.0).then_some(config.paper_reach_m)
}

/// How long a brake level is held at least (s) before it may drop: one missed or low-scored
/// detection of the vehicle ahead must not release the brake for a frame (the brake would
/// flicker on and off, and the car would not slow down).
pub const DEFAULT_HOLD_S: f32 = 0.4;

/// Once braking for a vehicle has stopped the car, the brake stays on until the vehicle is
/// tracked farther away than the start-braking distance (it drove off), or it vanishes without
/// having come within that distance, or at most this long: a vehicle right in front can be too
/// close for the detector to see, and releasing then would roll the car into it.
pub const STANDSTILL_HOLD_S: f64 = 10.0;
/// A vehicle in the lane tracked within the start-braking distance at standstill (`1.5 ×
/// min_gap`) that then vanishes is taken as too close for the detector to see (it loses a car
/// that fills the view): the brake stays fully on for this long after the last such sighting,
/// long enough to bring the car to a stop, where the standstill hold takes over. Seen in the
/// highway lead-vehicle-stops scenario, paper mode: the car ahead went undetected 1.5 m in
/// front, the 0.4 s hold ran out at 1.1 m/s, and the throttle drove the car into it.
pub const LOST_CLOSE_HOLD_S: f64 = 1.0;
/// Ego speed (m/s) under which the car counts as stopped.
const STOPPED_MPS: f32 = 0.5;

/// Decides per frame, keeping the TTC track between frames.
#[derive(Debug, Clone)]
pub struct Decider {
    pub config: DecisionConfig,
    pub lane: LaneRegion,
    tracker: Tracker,
    hold_s: f32,
    /// (world time, level) of the highest brake level within the hold.
    held: Option<(f64, f32)>,
    /// When braking brought the car to a stop (world time).
    standstill_since: Option<f64>,
    /// Paper mode: the last frame's brake was on (held or not): its release threshold applies.
    paper_braking: bool,
    /// World time of the last frame with an in-lane vehicle within the standstill start
    /// distance (see [`LOST_CLOSE_HOLD_S`]).
    close_seen: Option<f64>,
}

impl Decider {
    pub fn new(config: DecisionConfig, lane: LaneRegion, tracker: Tracker) -> Self {
        Self {
            config,
            lane,
            tracker,
            hold_s: DEFAULT_HOLD_S,
            held: None,
            standstill_since: None,
            paper_braking: false,
            close_seen: None,
        }
    }

    /// Sets the brake hold (s); 0 decides every frame on its own.
    pub fn with_hold(mut self, hold_s: f32) -> Self {
        self.hold_s = if hold_s.is_finite() {
            hold_s.max(0.0)
        } else {
            0.0
        };
        self
    }

    /// Keeps a car that braking stopped standing until the vehicle ahead drives off.
    fn standstill(&mut self, time_s: f64, speed_mps: f32, level: f32, distance_m: f32) -> f32 {
        let stopped = speed_mps.is_finite() && speed_mps < STOPPED_MPS;
        match self.standstill_since {
            None => {
                if stopped && level > 0.0 {
                    self.standstill_since = Some(time_s);
                }
                level
            }
            Some(since) => {
                let (_, d_start) = distance_thresholds(&self.config, 0.0);
                let drove_off = distance_m.is_finite() && distance_m > d_start;
                let expired = time_s < since || time_s - since > STANDSTILL_HOLD_S;
                // Gone from view without ever having been close: a vehicle farther than the
                // start distance is not too close to see, so it left (or was a phantom). The
                // hold had kept the car standing 10 s for such "cars" (city night rain, seed 1).
                let seen_close = self
                    .close_seen
                    .is_some_and(|t| time_s >= t && time_s - t <= STANDSTILL_HOLD_S);
                let vanished = !distance_m.is_finite() && !seen_close;
                if drove_off || expired || vanished || !stopped {
                    self.standstill_since = None;
                    level
                } else {
                    1.0
                }
            }
        }
    }

    /// The frame's level, or the held one while the hold lasts (whichever is higher). A
    /// frame that reaches the held level again restarts the hold: the hold counts from the
    /// last frame that braked that hard, not the first (it had expired 0.4 s into any
    /// continuous braking, so one missed frame then released the brake).
    fn hold(&mut self, time_s: f64, level: f32) -> f32 {
        if let Some((t, l)) = self.held {
            let fresh = time_s >= t && time_s - t < f64::from(self.hold_s);
            if fresh && l > level {
                return l;
            }
        }
        self.held = (level > 0.0).then_some((time_s, level));
        level
    }

    /// [`Self::decide_on_path`] with the lane straight ahead.
    pub fn decide(
        &mut self,
        vehicles: &[Detection],
        camera: &Camera,
        time_s: f64,
        speed_mps: f32,
    ) -> Decision {
        self.decide_on_path(vehicles, camera, time_s, speed_mps, EgoPath::STRAIGHT)
    }

    /// `vehicles` are the vehicle detections after NMS; `camera` of this frame; `time_s` the
    /// frame's world time; `speed_mps` the ego speed; `path` the ego's predicted path, along
    /// which the lane region bends.
    pub fn decide_on_path(
        &mut self,
        vehicles: &[Detection],
        camera: &Camera,
        time_s: f64,
        speed_mps: f32,
        path: EgoPath,
    ) -> Decision {
        let mut in_lane = 0u32;
        // Without a usable camera no distance is trusted (the tracker gets none either).
        let usable = camera.is_usable();
        let reach = usable.then(|| paper_reach(&self.config)).flatten();
        // Paper mode: the most confident in-lane vehicle within the reach.
        let mut most_confident: Option<&Detection> = None;
        let mut nearest: Option<(f32, &Detection)> = None;
        let mut lowest: Option<&Detection> = None;
        for det in vehicles.iter() {
            let estimate = if usable {
                estimate_distance(camera, &det.bbox, &self.config.estimate)
            } else {
                None
            };
            let distance_m = estimate.map(|e| e.distance_m);
            if !self
                .lane
                .contains_box_on_path(&det.bbox, &path, camera, distance_m)
            {
                tracing::trace!(
                    score = det.score,
                    x1 = det.bbox.x1,
                    y1 = det.bbox.y1,
                    x2 = det.bbox.x2,
                    y2 = det.bbox.y2,
                    distance_m = ?distance_m,
                    path_curvature_1pm = path.curvature_1pm,
                    "vehicle outside the lane"
                );
                continue;
            }
            in_lane += 1;
            if lowest.is_none_or(|l| det.bbox.y2 > l.bbox.y2) {
                lowest = Some(det);
            }
            let within_reach = match (reach, estimate) {
                (Some(r), Some(e)) => e.distance_m <= r,
                _ => true,
            };
            if !within_reach && self.config.mode == BrakeMode::Paper {
                tracing::trace!(
                    score = det.score,
                    reach_m = reach,
                    "paper rule: in-lane vehicle beyond the reach"
                );
            }
            if within_reach && most_confident.is_none_or(|m| det.score > m.score) {
                most_confident = Some(det);
            }
            if let Some(e) = estimate {
                tracing::trace!(
                    score = det.score,
                    x1 = det.bbox.x1,
                    y1 = det.bbox.y1,
                    x2 = det.bbox.x2,
                    y2 = det.bbox.y2,
                    distance_m = e.distance_m,
                    ground_m = ?e.ground_m,
                    width_m = ?e.width_m,
                    rule = ?e.rule,
                    path_curvature_1pm = path.curvature_1pm,
                    "in-lane vehicle"
                );
                if nearest.is_none_or(|(d, _)| e.distance_m < d) {
                    nearest = Some((e.distance_m, det));
                }
            }
        }
        // Coasting through misses closes no faster than the ego can (see plausible_ttc).
        self.tracker.set_max_closing(if speed_mps.is_finite() {
            speed_mps.max(0.0) + MAX_CLOSING_OVER_EGO_MPS
        } else {
            f32::INFINITY
        });
        let track = if camera.is_usable() {
            self.tracker.update(time_s, nearest.map(|(d, _)| d))
        } else {
            TrackState::NONE
        };
        let mut decision = Decision {
            brake: 0.0,
            distance_m: track.distance_m,
            ttc_s: track.ttc_s,
            confidence: 0.0,
            detections: vehicles.len() as u32,
            in_lane,
        };
        match self.config.mode {
            BrakeMode::Paper => {
                let threshold = if self.paper_braking {
                    self.config.paper_release.min(self.config.paper_threshold)
                } else {
                    self.config.paper_threshold
                };
                if let Some(best) = most_confident {
                    decision.confidence = best.score;
                    if best.score >= threshold {
                        decision.brake = 1.0;
                    }
                }
            }
            BrakeMode::Geometric => {
                // Without any distance (no usable camera), the lowest box in the image is the
                // nearest; it cannot be graded, so only the paper rule's confidence is reported.
                decision.confidence = nearest
                    .map(|(_, d)| d.score)
                    .or(lowest.map(|d| d.score))
                    .unwrap_or(0.0);
                let (d_full, d_start) = distance_thresholds(&self.config, speed_mps);
                let by_distance = ramp(track.distance_m, d_full, d_start);
                let ttc = plausible_ttc(&track, speed_mps);
                decision.ttc_s = ttc;
                let by_ttc = ramp(ttc, self.config.ttc_full_s, self.config.ttc_start_s);
                if track.track_frames >= self.config.confirm_frames {
                    decision.brake = by_distance.max(by_ttc).clamp(0.0, 1.0);
                } else if by_distance.max(by_ttc) > 0.0 {
                    tracing::trace!(
                        distance_m = track.distance_m,
                        track_frames = track.track_frames,
                        "vehicle not confirmed yet: no brake"
                    );
                }
            }
        }
        let (_, close_m) = distance_thresholds(&self.config, 0.0);
        let confirmed = match self.config.mode {
            BrakeMode::Paper => true,
            BrakeMode::Geometric => track.track_frames >= self.config.confirm_frames,
        };
        if confirmed && nearest.is_some_and(|(d, _)| d <= close_m) {
            self.close_seen = Some(time_s);
        } else if in_lane == 0 {
            let lost_close = self
                .close_seen
                .is_some_and(|t| time_s >= t && time_s - t < LOST_CLOSE_HOLD_S);
            if lost_close {
                tracing::trace!("in-lane vehicle lost at close range: braking");
                decision.brake = 1.0;
            }
        }
        decision.brake = self.hold(time_s, decision.brake);
        decision.brake = self.standstill(time_s, speed_mps, decision.brake, track.distance_m);
        // The release threshold applies while the brake is on, also when the hold bridged a
        // frame that missed the car: one dropped detection at 13 m from a stopped car had reset
        // the hysteresis, the car's next scores (0.5-0.7) were under the start threshold, and the
        // throttle drove it into the car (eval, highway lead vehicle stops, session 6).
        self.paper_braking = decision.brake > 0.0;
        decision
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detect::BoxF;
    use crate::ttc::TrackConfig;

    fn camera() -> Camera {
        Camera::from_hfov(640.0, 480.0, 70.0, 1.2, 0.0)
    }

    /// A car box whose bottom is at `forward` metres straight ahead, 1.8 m wide.
    fn car_at(cam: &Camera, forward: f32, score: f32) -> Detection {
        let (u1, v) = cam.project_ground(forward, -0.9).unwrap();
        let (u2, _) = cam.project_ground(forward, 0.9).unwrap();
        Detection {
            class: 1,
            score,
            bbox: BoxF {
                x1: u1 / cam.width_px,
                y1: (v - 50.0) / cam.height_px,
                x2: u2 / cam.width_px,
                y2: v / cam.height_px,
            },
        }
    }

    /// The rules at first sight (`confirm_frames` 1); confirmation has its own tests below.
    fn decider(mode: BrakeMode) -> Decider {
        let config = DecisionConfig {
            mode,
            confirm_frames: 1,
            ..DecisionConfig::default()
        };
        Decider::new(
            config,
            LaneRegion::default(),
            Tracker::new(TrackConfig::default()),
        )
    }

    #[test]
    fn an_implausibly_fast_closing_speed_is_capped_by_the_ego_speed() {
        let track = TrackState {
            distance_m: 28.0,
            closing_mps: 25.0,
            ttc_s: 28.0 / 25.0,
            track_frames: 10,
        };
        // The ego at 5.6 m/s cannot close 25 m/s on traffic in its lane: TTC 28 / 7.6 s.
        let ttc = plausible_ttc(&track, 5.6);
        assert!((ttc - 28.0 / 7.6).abs() < 1e-4, "{ttc}");
        assert_eq!(ramp(ttc, 1.5, 3.0), 0.0, "no brake for it");
        // A plausible closing speed (a stopped car ahead) is left alone ...
        let stopped = TrackState {
            distance_m: 20.0,
            closing_mps: 14.0,
            ttc_s: 20.0 / 14.0,
            track_frames: 10,
        };
        assert_eq!(plausible_ttc(&stopped, 14.0), stopped.ttc_s);
        // ... and without the ego speed nothing is capped.
        assert_eq!(plausible_ttc(&track, f32::NAN), track.ttc_s);
    }

    #[test]
    fn ramp_is_graded() {
        assert_eq!(ramp(1.0, 2.0, 4.0), 1.0);
        assert_eq!(ramp(3.0, 2.0, 4.0), 0.5);
        assert_eq!(ramp(5.0, 2.0, 4.0), 0.0);
        assert_eq!(ramp(f32::NAN, 2.0, 4.0), 0.0);
        assert_eq!(ramp(f32::INFINITY, 2.0, 4.0), 0.0);
    }

    #[test]
    fn a_missed_detection_does_not_release_the_brake_within_the_hold() {
        let cam = camera();
        let mut d = decider(BrakeMode::Paper).with_hold(0.4);
        let confident = car_at(&cam, 10.0, 0.9);
        assert_eq!(d.decide(&[confident], &cam, 0.0, 15.0).brake, 1.0);
        // Lost for two frames: still braking.
        assert_eq!(d.decide(&[], &cam, 0.1, 15.0).brake, 1.0);
        assert_eq!(d.decide(&[], &cam, 0.3, 15.0).brake, 1.0);
        // Past the hold: released.
        assert_eq!(d.decide(&[], &cam, 0.45, 15.0).brake, 0.0);
        // Seen again: braking again, and a new hold starts from that frame.
        assert_eq!(d.decide(&[confident], &cam, 0.5, 15.0).brake, 1.0);
        assert_eq!(d.decide(&[], &cam, 0.85, 15.0).brake, 1.0);
        assert_eq!(d.decide(&[], &cam, 0.95, 15.0).brake, 0.0);
    }

    #[test]
    fn the_hold_counts_from_the_last_braking_frame_not_the_first() {
        let cam = camera();
        let mut d = decider(BrakeMode::Paper).with_hold(0.4);
        let confident = car_at(&cam, 10.0, 0.9);
        // Braking continuously for 1 s at 30 fps, then one frame misses the car.
        for k in 0..30 {
            let t = k as f64 / 30.0;
            assert_eq!(d.decide(&[confident], &cam, t, 15.0).brake, 1.0);
        }
        assert_eq!(d.decide(&[], &cam, 1.0, 15.0).brake, 1.0, "one miss");
        assert_eq!(d.decide(&[], &cam, 1.3, 15.0).brake, 1.0, "within the hold");
        assert_eq!(d.decide(&[], &cam, 1.4, 15.0).brake, 0.0, "past the hold");
    }

    #[test]
    fn a_car_stopped_by_braking_waits_until_the_vehicle_ahead_drives_off() {
        let cam = camera();
        let mut d = decider(BrakeMode::Geometric).with_hold(0.0);
        // Stopped 3 m behind a car: braking.
        assert_eq!(
            d.decide(&[car_at(&cam, 3.0, 0.9)], &cam, 0.0, 0.0).brake,
            1.0
        );
        // Too close to be detected any more: the brake stays on.
        assert_eq!(d.decide(&[], &cam, 0.5, 0.0).brake, 1.0);
        assert_eq!(d.decide(&[], &cam, 5.0, 0.0).brake, 1.0);
        // It drives off: seen farther than the start distance, released.
        let mut t = 5.1;
        let mut last = 1.0;
        for k in 0..6 {
            last = d
                .decide(&[car_at(&cam, 8.0 + k as f32, 0.9)], &cam, t, 0.0)
                .brake;
            t += 0.1;
        }
        assert_eq!(last, 0.0);
        // Never seen again: the hold ends after STANDSTILL_HOLD_S.
        let mut d = decider(BrakeMode::Geometric).with_hold(0.0);
        assert_eq!(
            d.decide(&[car_at(&cam, 3.0, 0.9)], &cam, 0.0, 0.0).brake,
            1.0
        );
        assert_eq!(d.decide(&[], &cam, 9.0, 0.0).brake, 1.0);
        assert_eq!(d.decide(&[], &cam, 10.5, 0.0).brake, 0.0);
    }

    #[test]
    fn a_vehicle_that_vanishes_far_away_does_not_hold_a_stopped_car() {
        let cam = camera();
        // Paper mode: braking for a "car" 6 m ahead brings the car to a stop ...
        let mut d = decider(BrakeMode::Paper).with_hold(0.0);
        assert_eq!(
            d.decide(&[car_at(&cam, 6.0, 0.95)], &cam, 0.0, 3.0).brake,
            1.0
        );
        assert_eq!(
            d.decide(&[car_at(&cam, 6.0, 0.95)], &cam, 0.1, 0.3).brake,
            1.0
        );
        // ... then it is gone, never having come within the 4.5 m start distance: released
        // once the tracker stops coasting it, not STANDSTILL_HOLD_S later.
        let released = (1..=20)
            .map(|k| 0.1 + 0.1 * f64::from(k))
            .find(|&t| d.decide(&[], &cam, t, 0.0).brake == 0.0);
        assert!(
            released.is_some_and(|t| t < 1.0),
            "paper: released at {released:?}"
        );
        // Geometric: braking for a car 5 m ahead at 3 m/s; the hold carries the brake into
        // the stop, where the car has vanished.
        let mut d = decider(BrakeMode::Geometric).with_hold(0.4);
        assert!(d.decide(&[car_at(&cam, 5.0, 0.95)], &cam, 0.0, 3.0).brake > 0.0);
        assert!(
            d.decide(&[], &cam, 0.1, 0.3).brake > 0.0,
            "held into the stop"
        );
        let released = (1..=20)
            .map(|k| 0.1 + 0.1 * f64::from(k))
            .find(|&t| d.decide(&[], &cam, t, 0.0).brake == 0.0);
        assert!(
            released.is_some_and(|t| t < 1.0),
            "geometric: released at {released:?}"
        );
    }

    #[test]
    fn a_vehicle_lost_at_close_range_keeps_the_brake_on_until_the_car_stops() {
        let cam = camera();
        for mode in [BrakeMode::Paper, BrakeMode::Geometric] {
            let mut d = decider(mode).with_hold(0.4);
            // Closing in on a car 3.5 m ahead at 2 m/s, braking.
            assert_eq!(
                d.decide(&[car_at(&cam, 3.5, 0.95)], &cam, 0.0, 2.0).brake,
                1.0
            );
            // It fills the view and the detector loses it: the 0.4 s hold is not enough.
            assert_eq!(
                d.decide(&[], &cam, 0.5, 1.1).brake,
                1.0,
                "{mode:?}: still rolling"
            );
            assert_eq!(d.decide(&[], &cam, 0.8, 0.6).brake, 1.0, "{mode:?}");
            // Stopped: the standstill hold keeps it on past the lost-vehicle window.
            assert_eq!(
                d.decide(&[], &cam, 0.9, 0.0).brake,
                1.0,
                "{mode:?}: stopped"
            );
            assert_eq!(
                d.decide(&[], &cam, 3.0, 0.0).brake,
                1.0,
                "{mode:?}: standstill"
            );
        }
        // A vehicle lost far away releases after the ordinary hold.
        let mut d = decider(BrakeMode::Paper).with_hold(0.4);
        assert_eq!(
            d.decide(&[car_at(&cam, 12.0, 0.95)], &cam, 0.0, 8.0).brake,
            1.0
        );
        assert_eq!(d.decide(&[], &cam, 0.5, 7.0).brake, 0.0);
        // And a close sighting long ago does not brake for an empty road.
        let mut d = decider(BrakeMode::Paper).with_hold(0.4);
        assert_eq!(
            d.decide(&[car_at(&cam, 3.5, 0.95)], &cam, 0.0, 2.0).brake,
            1.0
        );
        assert_eq!(d.decide(&[], &cam, 1.5, 2.0).brake, 0.0);
    }

    #[test]
    fn thresholds_grow_with_speed() {
        let c = DecisionConfig::default();
        assert_eq!(distance_thresholds(&c, 0.0), (3.0, 4.5));
        assert_eq!(distance_thresholds(&c, 20.0), (13.0, 34.5));
        assert_eq!(distance_thresholds(&c, f32::NAN.max(0.0)), (3.0, 4.5));
    }

    #[test]
    fn paper_mode_brakes_on_a_confident_in_lane_vehicle_only() {
        let cam = camera();
        // Every frame on its own (the hold is tested below).
        let mut d = decider(BrakeMode::Paper).with_hold(0.0);
        let confident = car_at(&cam, 10.0, 0.9);
        let decision = d.decide(&[confident], &cam, 0.0, 15.0);
        assert_eq!(decision.brake, 1.0);
        assert_eq!(decision.confidence, 0.9);
        assert_eq!(decision.in_lane, 1);

        // Braking continues while the car is seen with at least the release confidence...
        let unsure = car_at(&cam, 10.0, 0.6);
        assert_eq!(d.decide(&[unsure], &cam, 0.1, 15.0).brake, 1.0);
        // ... and ends under it (or when it is gone); then 0.6 does not start braking again.
        let faint = car_at(&cam, 10.0, 0.45);
        assert_eq!(d.decide(&[faint], &cam, 0.2, 15.0).brake, 0.0);
        assert_eq!(d.decide(&[unsure], &cam, 0.3, 15.0).brake, 0.0);
        assert_eq!(d.decide(&[confident], &cam, 0.4, 15.0).brake, 1.0);
        assert_eq!(d.decide(&[], &cam, 0.5, 15.0).brake, 0.0);
        assert_eq!(d.decide(&[unsure], &cam, 0.6, 15.0).brake, 0.0);

        // The paper's rule as published: no hysteresis.
        let mut published = decider(BrakeMode::Paper).with_hold(0.0);
        published.config.paper_release = published.config.paper_threshold;
        assert_eq!(published.decide(&[confident], &cam, 0.0, 15.0).brake, 1.0);
        assert_eq!(published.decide(&[unsure], &cam, 0.1, 15.0).brake, 0.0);

        // A confident car in the next lane does not count.
        let mut beside = car_at(&cam, 10.0, 0.95);
        beside.bbox.x1 -= 0.45;
        beside.bbox.x2 -= 0.45;
        let decision = d.decide(&[beside], &cam, 0.7, 15.0);
        assert_eq!(
            (decision.brake, decision.in_lane, decision.detections),
            (0.0, 0, 1)
        );
    }

    #[test]
    fn in_a_curve_the_lane_follows_the_ego_path() {
        let cam = camera();
        // The ego at 5 m/s turning right on a 20 m radius; a car parked straight ahead 10 m away
        // (the path is 2.7 m to its right there).
        let path = EgoPath::from_motion(5.0, 5.0 / 20.0);
        let parked = car_at(&cam, 10.0, 0.95);
        for mode in [BrakeMode::Geometric, BrakeMode::Paper] {
            let mut straight = decider(mode).with_hold(0.0);
            let d = straight.decide(&[parked], &cam, 0.0, 5.0);
            assert!(
                d.brake > 0.0 && d.in_lane == 1,
                "{mode:?}: straight ahead: {d:?}"
            );
            let mut bent = decider(mode).with_hold(0.0);
            let d = bent.decide_on_path(&[parked], &cam, 0.0, 5.0, path);
            assert_eq!((d.brake, d.in_lane), (0.0, 0), "{mode:?}: along the path");
            // A car stopped on the path 10 m ahead brakes.
            let (u1, v) = cam
                .project_ground(10.0, path.lateral_at(10.0).unwrap() - 0.9)
                .unwrap();
            let (u2, _) = cam
                .project_ground(10.0, path.lateral_at(10.0).unwrap() + 0.9)
                .unwrap();
            let on_path = Detection {
                bbox: BoxF {
                    x1: u1 / cam.width_px,
                    y1: (v - 50.0) / cam.height_px,
                    x2: u2 / cam.width_px,
                    y2: v / cam.height_px,
                },
                ..parked
            };
            let d = bent.decide_on_path(&[on_path], &cam, 0.1, 5.0, path);
            assert!(
                d.brake > 0.0 && d.in_lane == 1,
                "{mode:?}: on the path: {d:?}"
            );
        }
    }

    #[test]
    fn paper_mode_ignores_a_confident_vehicle_beyond_its_reach() {
        let cam = camera();
        let far = car_at(&cam, 37.0, 0.84);
        assert_eq!(paper_reach(&DecisionConfig::default()), Some(25.0));
        let mut d = decider(BrakeMode::Paper).with_hold(0.0);
        let decision = d.decide(&[far], &cam, 0.0, 6.0);
        assert_eq!((decision.brake, decision.in_lane), (0.0, 1));
        assert_eq!(
            decision.confidence, 0.0,
            "no vehicle within the reach decided"
        );
        // A car 20 m ahead is too close; the nearer one decides over a farther, more confident
        // one; the reach does not depend on the speed.
        let near = car_at(&cam, 20.0, 0.82);
        for speed in [0.0, 6.0, 14.0] {
            let decision = d.decide(&[car_at(&cam, 37.0, 0.97), near], &cam, 0.1, speed);
            assert_eq!(
                (decision.brake, decision.confidence),
                (1.0, 0.82),
                "at {speed} m/s"
            );
        }
        // Reach 0 is the paper's rule as published: every confident in-lane vehicle counts.
        let mut published = decider(BrakeMode::Paper).with_hold(0.0);
        published.config.paper_reach_m = 0.0;
        assert_eq!(paper_reach(&published.config), None);
        assert_eq!(published.decide(&[far], &cam, 0.0, 6.0).brake, 1.0);
        // Without a usable camera no distance is trusted, and the rule is as published too.
        let mut blind = decider(BrakeMode::Paper).with_hold(0.0);
        let no_camera = Camera::from_hfov(640.0, 480.0, 70.0, f32::NAN, 0.0);
        assert!(!no_camera.is_usable());
        assert_eq!(blind.decide(&[far], &no_camera, 0.0, 6.0).brake, 1.0);
        // The geometric mode does not use the paper's reach.
        let mut geometric = decider(BrakeMode::Geometric).with_hold(0.0);
        geometric.config.paper_reach_m = 100.0;
        assert_eq!(geometric.decide(&[far], &cam, 0.0, 6.0).brake, 0.0);
    }

    #[test]
    fn paper_mode_keeps_its_release_threshold_across_a_held_missed_frame() {
        let cam = camera();
        // With the default hold (0.4 s): one frame without the car ahead is bridged, and the
        // car's lower scores after it (>= release, < start) keep the brake on.
        let mut d = decider(BrakeMode::Paper);
        let confident = car_at(&cam, 15.0, 0.9);
        let unsure = car_at(&cam, 13.0, 0.6);
        assert_eq!(d.decide(&[confident], &cam, 0.0, 10.0).brake, 1.0);
        assert_eq!(d.decide(&[], &cam, 0.1, 10.0).brake, 1.0, "held");
        for k in 2..12 {
            let t = 0.1 * k as f64;
            assert_eq!(
                d.decide(&[unsure], &cam, t, 10.0).brake,
                1.0,
                "t = {t:.1} s"
            );
        }
        // Once released (past the hold, nothing seen), the start threshold applies again.
        assert_eq!(d.decide(&[], &cam, 1.2, 10.0).brake, 1.0, "held");
        assert_eq!(d.decide(&[], &cam, 1.7, 10.0).brake, 0.0);
        assert_eq!(d.decide(&[unsure], &cam, 1.8, 10.0).brake, 0.0);
    }

    #[test]
    fn geometric_mode_grades_by_distance_at_speed() {
        let cam = camera();
        // At 10 m/s: full at 8 m, none beyond 19.5 m.
        let mut d = decider(BrakeMode::Geometric);
        let far = d.decide(&[car_at(&cam, 40.0, 0.9)], &cam, 0.0, 10.0);
        assert_eq!(far.brake, 0.0);
        assert!((far.distance_m - 40.0).abs() < 1.0, "{far:?}");
        assert!(far.ttc_s.is_infinite());

        let mut d = decider(BrakeMode::Geometric);
        let near = d.decide(&[car_at(&cam, 6.0, 0.7)], &cam, 0.0, 10.0);
        assert_eq!(near.brake, 1.0);
        assert!((near.distance_m - 6.0).abs() < 0.3);
        assert_eq!(near.confidence, 0.7);

        let mut d = decider(BrakeMode::Geometric);
        let mid = d.decide(&[car_at(&cam, 13.75, 0.7)], &cam, 0.0, 10.0);
        assert!(mid.brake > 0.3 && mid.brake < 0.7, "{mid:?}");

        // Stopped: the same 13.75 m needs no braking.
        let mut d = decider(BrakeMode::Geometric);
        assert_eq!(
            d.decide(&[car_at(&cam, 13.75, 0.7)], &cam, 0.0, 0.0).brake,
            0.0
        );
    }

    #[test]
    fn geometric_mode_brakes_on_a_closing_vehicle_before_it_is_near() {
        let cam = camera();
        let mut d = decider(BrakeMode::Geometric);
        // 30 m ahead, closing at 15 m/s (a stopped car while driving 15 m/s would be beyond the
        // distance threshold of 1.5 × 3 + 15 × 1.5 = 27 m only after a few frames).
        let mut last = None;
        for i in 0..10 {
            let t = i as f64 / 30.0;
            let forward = 30.0 - 15.0 * t as f32;
            last = Some(d.decide(&[car_at(&cam, forward, 0.8)], &cam, t, 15.0));
        }
        let last = last.unwrap();
        assert!(last.ttc_s > 1.5 && last.ttc_s < 2.2, "{last:?}");
        assert!(last.brake > 0.5, "{last:?}");
    }

    #[test]
    fn no_vehicle_means_no_brake_nan_distance_infinite_ttc() {
        let cam = camera();
        for mode in [BrakeMode::Paper, BrakeMode::Geometric] {
            let mut d = decider(mode);
            let decision = d.decide(&[], &cam, 0.0, 10.0);
            assert_eq!(decision.brake, 0.0);
            assert!(decision.distance_m.is_nan());
            assert!(decision.ttc_s.is_infinite());
            assert_eq!((decision.detections, decision.in_lane), (0, 0));
        }
    }

    #[test]
    fn the_nearest_of_several_decides() {
        let cam = camera();
        let mut d = decider(BrakeMode::Geometric);
        let decision = d.decide(
            &[car_at(&cam, 30.0, 0.95), car_at(&cam, 7.0, 0.6)],
            &cam,
            0.0,
            10.0,
        );
        assert_eq!(decision.in_lane, 2);
        assert!((decision.distance_m - 7.0).abs() < 0.3);
        assert_eq!(decision.confidence, 0.6);
        assert_eq!(decision.brake, 1.0);
    }

    #[test]
    fn by_default_a_vehicle_brakes_only_once_it_is_seen_again() {
        let cam = camera();
        let mut d = Decider::new(
            DecisionConfig::default(),
            LaneRegion::default(),
            Tracker::new(TrackConfig::default()),
        );
        assert_eq!(DecisionConfig::default().confirm_frames, 2);
        let first = d.decide(&[car_at(&cam, 6.0, 0.9)], &cam, 0.0, 10.0);
        assert_eq!(first.brake, 0.0, "first sight: {first:?}");
        assert!(
            (first.distance_m - 6.0).abs() < 0.3,
            "reported all the same"
        );
        let again = d.decide(&[car_at(&cam, 5.8, 0.9)], &cam, 1.0 / 30.0, 10.0);
        assert_eq!(again.brake, 1.0, "{again:?}");
    }

    #[test]
    fn a_one_frame_phantom_brakes_never_not_even_by_the_lost_close_hold() {
        let cam = camera();
        let mut d = Decider::new(
            DecisionConfig::default(),
            LaneRegion::default(),
            Tracker::new(TrackConfig::default()),
        );
        // A "car" 4 m ahead (within the lost-close distance) for one frame, then nothing.
        assert_eq!(
            d.decide(&[car_at(&cam, 4.0, 0.8)], &cam, 0.0, 10.0).brake,
            0.0
        );
        for i in 1..20 {
            let after = d.decide(&[], &cam, i as f64 / 30.0, 10.0);
            assert_eq!(after.brake, 0.0, "frame {i}: {after:?}");
        }
        // A phantom that jumps (not continuing the track) restarts the count each time.
        for (i, forward) in [7.0, 15.0, 6.0, 14.0].into_iter().enumerate() {
            let t = 1.0 + i as f64 / 30.0;
            let jump = d.decide(&[car_at(&cam, forward, 0.8)], &cam, t, 10.0);
            assert_eq!(jump.brake, 0.0, "{forward} m: {jump:?}");
        }
    }
}
