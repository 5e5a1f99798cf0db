//! Time to collision with the nearest in-lane vehicle, from its distance over time.
//!
//! One track: the nearest in-lane vehicle. A new measurement continues the track when it comes
//! within `max_gap_s` of the last one and lies within the gate around the predicted distance
//! (`max(gate_m, gate_fraction × predicted)`); otherwise the track restarts (a different vehicle
//! became the nearest). The distance and closing speed are a least-squares line over the last
//! `window_s` of the track (smoothing the per-frame noise of a monocular estimate); TTC is the
//! smoothed distance over the closing speed, +inf when the vehicle is not closing faster than
//! `min_closing_mps` or the track is too short to tell.
//!
//! A miss coasts on the track's prediction for up to `max_gap_s`, or for up to `danger_coast_s`
//! while the prediction says the vehicle is closing with a TTC under `danger_ttc_s`: a car
//! that was closing in fast cannot vanish in a few frames, but a small box near the camera's
//! bottom edge or a night frame can drop out of the detector for longer than a distant one.

/// Settings of the tracker.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackConfig {
    pub window_s: f32,
    pub max_gap_s: f32,
    /// Longer coasting through misses while the predicted TTC is under `danger_ttc_s`.
    pub danger_coast_s: f32,
    pub danger_ttc_s: f32,
    pub gate_m: f32,
    pub gate_fraction: f32,
    pub min_closing_mps: f32,
    /// At least this many samples spanning `min_span_s` before a TTC is reported.
    pub min_samples: usize,
    pub min_span_s: f32,
}

impl Default for TrackConfig {
    fn default() -> Self {
        Self {
            window_s: 0.6,
            max_gap_s: 0.5,
            danger_coast_s: 1.5,
            danger_ttc_s: 2.5,
            gate_m: 2.0,
            gate_fraction: 0.25,
            min_closing_mps: 0.2,
            min_samples: 3,
            min_span_s: 0.1,
        }
    }
}

/// The tracker's view after one update.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackState {
    /// Smoothed distance (m), NaN when no vehicle this frame.
    pub distance_m: f32,
    /// Closing speed (m/s, positive = getting nearer), 0 when unknown.
    pub closing_mps: f32,
    /// Seconds to collision, +inf when not closing or unknown.
    pub ttc_s: f32,
    /// Frames with a measurement since the track (re)started; a coasted frame keeps the count.
    /// 1 = the vehicle was seen for the first time (see `DecisionConfig::confirm_frames`).
    pub track_frames: u32,
}

impl TrackState {
    pub const NONE: Self = Self {
        distance_m: f32::NAN,
        closing_mps: 0.0,
        ttc_s: f32::INFINITY,
        track_frames: 0,
    };
}

/// Distance history of the nearest in-lane vehicle.
#[derive(Debug, Clone)]
pub struct Tracker {
    config: TrackConfig,
    /// (time s, distance m), oldest first; bounded.
    samples: Vec<(f64, f32)>,
    last_time: Option<f64>,
    /// Measurements since the track (re)started.
    track_frames: u32,
    /// A coasted prediction closes in at most this fast (m/s); see [`Tracker::set_max_closing`].
    max_closing_mps: f32,
}

const MAX_SAMPLES: usize = 64;

impl Tracker {
    pub fn new(config: TrackConfig) -> Self {
        Self {
            config,
            samples: Vec::with_capacity(MAX_SAMPLES),
            last_time: None,
            track_frames: 0,
            max_closing_mps: f32::INFINITY,
        }
    }

    /// Caps the closing speed of coasted predictions (the ego speed plus what a vehicle ahead
    /// may back up; +inf = uncapped). A monocular distance that jumps between frames can fit a
    /// closing speed three times the ego's; coasted on it, a car that left the lane 26 m ahead
    /// was "reached" in 1.4 s and braked the ego to a stop (city night rain, seed 1).
    pub fn set_max_closing(&mut self, max_closing_mps: f32) {
        self.max_closing_mps = if max_closing_mps.is_nan() {
            f32::INFINITY
        } else {
            max_closing_mps.max(0.0)
        };
    }

    /// Least-squares line over the samples: (distance now at `t`, slope m/s).
    fn fit(&self, t: f64) -> Option<(f32, f32)> {
        let n = self.samples.len();
        if n < 2 {
            return None;
        }
        let mean_t = self.samples.iter().map(|s| s.0).sum::<f64>() / n as f64;
        let mean_d = self.samples.iter().map(|s| f64::from(s.1)).sum::<f64>() / n as f64;
        let (mut stt, mut std) = (0.0, 0.0);
        for &(ti, di) in &self.samples {
            stt += (ti - mean_t) * (ti - mean_t);
            std += (ti - mean_t) * (f64::from(di) - mean_d);
        }
        if stt <= 0.0 {
            return None;
        }
        let slope = std / stt;
        Some(((mean_d + slope * (t - mean_t)) as f32, slope as f32))
    }

    /// The track's prediction at `time_s` without a measurement, NONE when the track is empty
    /// or too short to predict from.
    fn coast(&self, time_s: f64) -> TrackState {
        if self.samples.len() < self.config.min_samples {
            return TrackState::NONE;
        }
        match self.fit(time_s) {
            Some((mut predicted, slope)) => {
                let mut closing = -slope;
                if closing > self.max_closing_mps {
                    if let Some((at_last, _)) = self.samples.last().and_then(|s| self.fit(s.0)) {
                        let since = (time_s - self.samples.last().map_or(time_s, |s| s.0)) as f32;
                        closing = self.max_closing_mps;
                        predicted = at_last - closing * since.max(0.0);
                    }
                }
                let distance = predicted.max(0.0);
                TrackState {
                    distance_m: distance,
                    closing_mps: closing,
                    ttc_s: if closing > self.config.min_closing_mps {
                        distance / closing
                    } else {
                        f32::INFINITY
                    },
                    track_frames: self.track_frames,
                }
            }
            None => TrackState::NONE,
        }
    }

    /// Feeds one frame: `time_s` (world time) and the nearest in-lane distance, if any.
    pub fn update(&mut self, time_s: f64, distance_m: Option<f32>) -> TrackState {
        if let Some(last) = self.last_time {
            let mut allowed = self.config.max_gap_s;
            if time_s >= last && self.coast(time_s).ttc_s < self.config.danger_ttc_s {
                allowed = allowed.max(self.config.danger_coast_s);
            }
            if time_s < last || time_s - last > f64::from(allowed) {
                self.samples.clear();
            }
        }
        let Some(d) = distance_m.filter(|d| d.is_finite() && *d > 0.0) else {
            // A short miss (the detector lost the vehicle for a frame or two, common for small
            // distant boxes) coasts on the track's prediction, so braking does not flicker
            // off; the gap check above ends the track after `max_gap_s`.
            return self.coast(time_s);
        };
        let predicted = self
            .fit(time_s)
            .map(|(p, _)| p)
            .or_else(|| self.samples.last().map(|s| s.1));
        if let Some(p) = predicted {
            let gate = self.config.gate_m.max(self.config.gate_fraction * p);
            if (d - p).abs() > gate {
                self.samples.clear();
            }
        }
        if self.samples.is_empty() {
            self.track_frames = 0;
        }
        if self.samples.last().is_some_and(|s| s.0 == time_s) {
            // The same instant again (a lockstep world republishing its still frame while the
            // models load): no new information, so it replaces the sample instead of weighing
            // the fit by how many copies arrived - which would make a drive depend on start-up
            // timing.
            self.samples.pop();
        } else {
            self.track_frames = self.track_frames.saturating_add(1);
            if self.samples.len() == MAX_SAMPLES {
                self.samples.remove(0);
            }
        }
        self.samples.push((time_s, d));
        self.last_time = Some(time_s);
        let window = f64::from(self.config.window_s);
        // Keep the last window, but never fewer than min_samples: after a coast through misses
        // the reacquired vehicle keeps its closing speed instead of starting from nothing.
        let recent = self
            .samples
            .iter()
            .filter(|s| time_s - s.0 <= window)
            .count();
        let keep = recent.max(self.config.min_samples).min(self.samples.len());
        self.samples.drain(..self.samples.len() - keep);

        let span = self.samples.first().map_or(0.0, |s| time_s - s.0);
        let enough = self.samples.len() >= self.config.min_samples
            && span >= f64::from(self.config.min_span_s);
        match self.fit(time_s).filter(|_| enough) {
            Some((smoothed, slope)) => {
                let distance = smoothed.max(0.0);
                let closing = -slope;
                let ttc = if closing > self.config.min_closing_mps {
                    distance / closing
                } else {
                    f32::INFINITY
                };
                TrackState {
                    distance_m: distance,
                    closing_mps: closing,
                    ttc_s: ttc,
                    track_frames: self.track_frames,
                }
            }
            None => TrackState {
                distance_m: d,
                closing_mps: 0.0,
                ttc_s: f32::INFINITY,
                track_frames: self.track_frames,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_closing_speed_gives_the_true_ttc() {
        let mut t = Tracker::new(TrackConfig::default());
        // 30 fps, starting at 20 m, closing at 5 m/s.
        let mut state = TrackState::NONE;
        for i in 0..30 {
            let time = i as f64 / 30.0;
            state = t.update(time, Some(20.0 - 5.0 * time as f32));
        }
        let now = 29.0 / 30.0;
        let distance = 20.0 - 5.0 * now as f32;
        assert!((state.distance_m - distance).abs() < 1e-3);
        assert!((state.closing_mps - 5.0).abs() < 1e-3);
        assert!((state.ttc_s - distance / 5.0).abs() < 1e-2);
    }

    #[test]
    fn steady_or_receding_is_infinite() {
        let mut t = Tracker::new(TrackConfig::default());
        let mut state = TrackState::NONE;
        for i in 0..20 {
            state = t.update(i as f64 * 0.033, Some(15.0 + 0.01 * i as f32));
        }
        assert!(state.ttc_s.is_infinite());
        assert!(state.distance_m > 15.0);
    }

    #[test]
    fn noise_is_smoothed() {
        let mut t = Tracker::new(TrackConfig::default());
        let mut state = TrackState::NONE;
        for i in 0..30 {
            let noise = if i % 2 == 0 { 0.3 } else { -0.3 };
            state = t.update(i as f64 / 30.0, Some(10.0 + noise));
        }
        assert!(state.ttc_s > 10.0, "{state:?}");
        assert!((state.distance_m - 10.0).abs() < 0.1);
    }

    #[test]
    fn a_jump_or_a_gap_restarts_the_track() {
        let mut t = Tracker::new(TrackConfig::default());
        for i in 0..10 {
            t.update(i as f64 * 0.033, Some(30.0 - 0.3 * i as f32));
        }
        // A different, much nearer vehicle cuts in: no TTC until it has its own history.
        let state = t.update(10.0 * 0.033, Some(8.0));
        assert!(state.ttc_s.is_infinite());
        assert_eq!(state.distance_m, 8.0);
        // A long gap also restarts.
        let state = t.update(5.0, Some(7.0));
        assert!(state.ttc_s.is_infinite());
        // No vehicle: NaN distance, infinite TTC.
        let state = t.update(5.1, None);
        assert!(state.distance_m.is_nan() && state.ttc_s.is_infinite());
    }

    #[test]
    fn a_short_miss_coasts_on_the_prediction_and_a_long_one_ends_the_track() {
        let mut t = Tracker::new(TrackConfig::default());
        // Closing at 10 m/s from 60 m, 10 frames per second: TTC ~5 s, not dangerous.
        let mut last = TrackState::NONE;
        for i in 0..5 {
            last = t.update(i as f64 * 0.1, Some(60.0 - i as f32));
        }
        assert!((last.closing_mps - 10.0).abs() < 0.5, "{last:?}");
        let coast = t.update(0.5, None);
        assert!((coast.distance_m - 55.0).abs() < 0.5, "{coast:?}");
        assert!(
            coast.ttc_s.is_finite() && (coast.ttc_s - 5.5).abs() < 0.3,
            "{coast:?}"
        );
        // Past max_gap_s without a measurement: no track.
        let gone = t.update(1.2, None);
        assert!(
            gone.distance_m.is_nan() && gone.ttc_s.is_infinite(),
            "{gone:?}"
        );
    }

    #[test]
    fn a_coasted_track_closes_no_faster_than_the_cap() {
        let mut t = Tracker::new(TrackConfig::default());
        t.set_max_closing(7.8);
        // Jumpy estimates that fit a closing speed of 15 m/s.
        for k in 0..6 {
            let time = 0.1 * f64::from(k);
            t.update(time, Some(26.0 - 15.0 * time as f32));
        }
        let last = 26.0 - 15.0 * 0.5;
        let coast = t.update(0.9, None);
        assert!((coast.closing_mps - 7.8).abs() < 1e-4, "{coast:?}");
        assert!(
            (coast.distance_m - (last - 7.8 * 0.4)).abs() < 0.3,
            "{coast:?}"
        );
        // Uncapped (no ego speed), the prediction keeps the fitted 15 m/s.
        let mut u = Tracker::new(TrackConfig::default());
        u.set_max_closing(f32::NAN);
        for k in 0..6 {
            let time = 0.1 * f64::from(k);
            u.update(time, Some(26.0 - 15.0 * time as f32));
        }
        let coast = u.update(0.9, None);
        assert!((coast.closing_mps - 15.0).abs() < 0.1, "{coast:?}");
        // Measurements are never capped.
        let seen = t.update(1.0, Some(10.0));
        assert!(seen.distance_m < last - 7.8 * 0.5, "{seen:?}");
    }

    #[test]
    fn a_dangerous_track_coasts_longer_through_misses() {
        let mut t = Tracker::new(TrackConfig::default());
        // Closing at 8 m/s from 20 m: TTC ~2.3 s at the last sighting.
        for i in 0..5 {
            t.update(i as f64 * 0.1, Some(20.0 - 0.8 * i as f32));
        }
        // 1.0 s of misses (past max_gap_s): still tracked, nearer, braking-worthy.
        let coast = t.update(1.4, None);
        assert!((coast.distance_m - 8.8).abs() < 0.5, "{coast:?}");
        assert!(coast.ttc_s < 1.5, "{coast:?}");
        // Seen again where predicted: the same track continues.
        let seen = t.update(1.5, Some(8.0));
        assert!((seen.closing_mps - 8.0).abs() < 1.0, "{seen:?}");
        // Gone past danger_coast_s: the track ends.
        let gone = t.update(3.1, None);
        assert!(gone.distance_m.is_nan(), "{gone:?}");
        // A vehicle holding its distance ends after max_gap_s as before.
        let mut t = Tracker::new(TrackConfig::default());
        for i in 0..5 {
            t.update(i as f64 * 0.1, Some(12.0));
        }
        assert!(t.update(1.0, None).distance_m.is_nan());
    }

    #[test]
    fn repeated_frames_of_one_instant_count_once() {
        // However many copies of the t = 0 frame came in, the track afterwards is the same.
        let run = |copies: usize| {
            let mut t = Tracker::new(TrackConfig::default());
            for _ in 0..copies {
                t.update(0.0, Some(30.0));
            }
            let mut last = TrackState::NONE;
            for i in 1..=12 {
                // Closing at 15 m/s with the estimate's jitter (exactly linear samples would
                // fit the same line however the first one is weighted).
                let jitter = if i % 2 == 0 { 0.3 } else { -0.3 };
                last = t.update(i as f64 / 30.0, Some(30.0 - 0.5 * i as f32 + jitter));
            }
            (last.distance_m, last.ttc_s)
        };
        let once = run(1);
        assert!(once.1.is_finite(), "a closing track: {once:?}");
        for copies in [2, 5, 8, 40] {
            assert_eq!(run(copies), once, "{copies} copies of the first frame");
        }
    }

    #[test]
    fn track_frames_count_measurements_since_the_track_started() {
        let mut t = Tracker::new(TrackConfig::default());
        assert_eq!(t.update(0.0, Some(20.0)).track_frames, 1);
        // The same instant again (a republished still frame) is not a new sighting.
        assert_eq!(t.update(0.0, Some(20.0)).track_frames, 1);
        assert_eq!(t.update(1.0 / 30.0, Some(19.6)).track_frames, 2);
        assert_eq!(t.update(2.0 / 30.0, Some(19.2)).track_frames, 3);
        // A miss coasts and keeps the count; the next sighting continues it.
        assert_eq!(t.update(3.0 / 30.0, None).track_frames, 3);
        assert_eq!(t.update(4.0 / 30.0, Some(18.4)).track_frames, 4);
        // A jump restarts the track at 1.
        assert_eq!(t.update(5.0 / 30.0, Some(6.0)).track_frames, 1);
        // So does a gap longer than max_gap_s.
        assert_eq!(t.update(6.0 / 30.0, Some(5.9)).track_frames, 2);
        assert_eq!(t.update(2.0, Some(5.9)).track_frames, 1);
    }
}
