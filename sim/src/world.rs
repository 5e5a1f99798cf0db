//! The world: road, traffic, ego, expert driver, interventions, ground truth and rendering.

use crate::camera::{CameraConfig, Intrinsics};
use crate::condition::{Condition, Road, Scenario};
use crate::ego::{max_wheel_angle, DriverInput, Ego, EGO_LENGTH_M, EGO_WIDTH_M, WHEELBASE_M};
use crate::error::SimError;
use crate::render::Renderer;
use crate::rng::Rng;
use crate::road::RoadNet;
use crate::traffic::{Category, Traffic};

/// Everything that defines a world. Same config + same inputs = same frames, bit for bit.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldConfig {
    pub seed: u64,
    pub condition: Condition,
    pub camera: CameraConfig,
    /// Traffic density: 0 = empty road, 1 = busy, up to 3.
    pub traffic: f32,
    pub scenario: Scenario,
    /// The ego's speed limiter and the traffic's reference speed.
    pub speed_limit_mps: f32,
    /// Strength of the expert's noise injection (0 = clean expert, 1 = default perturbations).
    pub expert_noise: f32,
    /// After an intervention the human (the clean expert) drives for this long before handing
    /// back, as the paper's driver did; it is the 6 s each intervention costs in the autonomy
    /// formula. A failure then counts once, not once per tick while the car is still off the
    /// lane. 0 hands back at once.
    pub takeover_s: f32,
}

impl WorldConfig {
    /// Defaults for a condition: 100 km/h on the highway, 50 km/h in the city, busy traffic.
    pub fn new(seed: u64, condition: Condition) -> WorldConfig {
        WorldConfig {
            seed,
            condition,
            camera: CameraConfig::default(),
            traffic: 1.0,
            scenario: Scenario::Free,
            speed_limit_mps: default_speed_limit(condition.road),
            expert_noise: 0.0,
            takeover_s: INTERVENTION_PENALTY_S as f32,
        }
    }
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig::new(0, Condition::default())
    }
}

pub fn default_speed_limit(road: Road) -> f32 {
    match road {
        Road::Highway => 27.0,
        Road::City => 13.0,
    }
}

/// One vehicle as the camera sees it in the last rendered frame.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleTruth {
    pub id: u16,
    /// `[x, y, w, h]` in pixels: the extent of the vehicle's visible pixels (occlusion-aware).
    pub bbox: [f32; 4],
    /// Visible pixel count.
    pub pixels: u32,
    /// Longitudinal distance from the ego's front bumper to the vehicle's nearest end, metres.
    pub distance_m: f32,
    pub in_ego_lane: bool,
    pub category: Category,
    pub braking: bool,
}

/// Ground truth of the current state. Signs are right-positive like the steering label.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    pub tick: u64,
    pub time_s: f64,
    /// Distance of the ego's centre from its lane centre, positive = right of the centre.
    pub lateral_offset_m: f32,
    /// Ego heading minus road heading, positive = pointing to the right of the road.
    pub heading_error_rad: f32,
    /// Mean road curvature over the next 20 m, positive = bending right.
    pub curvature_1pm: f32,
    pub speed_mps: f32,
    /// Ego yaw rate, rad/s, positive turning right (what a car's gyro reports).
    pub yaw_rate_rps: f32,
    /// The clean expert's steering for this state, in [-1, 1].
    pub expert_steering: f32,
    /// The steering wheel as applied, in [-1, 1] (-1 full left).
    pub steering: f32,
    pub throttle: f32,
    pub brake: f32,
    /// Vehicles visible in the last `render` (empty before the first).
    pub vehicles: Vec<VehicleTruth>,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DriveStats {
    pub elapsed_s: f64,
    pub interventions: u32,
    pub collisions: u32,
    pub distance_m: f64,
    /// `100 * (1 - interventions * 6 s / elapsed)`, the paper's autonomy, floored at 0.
    pub autonomy_pct: f64,
    /// World time the human (expert) drove after interventions.
    pub takeover_s: f64,
}

/// Noise injection: a yaw-rate pulse (rad/s) added to the applied steering. Yaw rate keeps
/// the disturbance similar in size at every speed.
#[derive(Debug, Clone, Copy)]
struct Pulse {
    start: f64,
    dur: f64,
    yaw_rate: f64,
}

pub struct World {
    cfg: WorldConfig,
    pub(crate) road: RoadNet,
    pub(crate) traffic: Traffic,
    pub(crate) ego: Ego,
    time: f64,
    tick: u64,
    stats: DriveStats,
    renderer: Renderer,
    /// A second camera (e.g. a large window view) rendered on demand.
    view: Option<(CameraConfig, Renderer)>,
    last_boxes: Vec<VehicleTruth>,
    noise_rng: Rng,
    next_pulse: f64,
    pulse: Option<Pulse>,
    /// World time until which the expert drives after an intervention.
    takeover_until: f64,
    /// The ego's speed when the takeover began: the human realigns the car without speeding
    /// up, so the pilot gets it back in the state it lost it in, not at the road's limit.
    takeover_speed: f64,
}

/// Largest integration step; `step` splits longer steps into equal parts of at most this.
const MAX_SUBSTEP_S: f64 = 1.0 / 60.0;
/// Lateral offset beyond which the world intervenes (PilotNet's criterion).
pub const INTERVENTION_OFFSET_M: f64 = 1.0;
/// Seconds each intervention counts as in the autonomy figure.
pub const INTERVENTION_PENALTY_S: f64 = 6.0;
const LAT_ACCEL: f64 = 2.5;

impl World {
    /// The rate the world is meant to be stepped at (`step` accepts any dt).
    pub const TICK_HZ: f64 = 30.0;

    pub fn new(cfg: WorldConfig) -> Result<World, SimError> {
        cfg.camera.validate()?;
        if !(cfg.traffic.is_finite() && (0.0..=3.0).contains(&cfg.traffic)) {
            return Err(SimError::Config {
                field: "traffic",
                value: cfg.traffic.to_string(),
                reason: "must be 0..=3",
            });
        }
        if !(cfg.speed_limit_mps.is_finite() && (1.0..=70.0).contains(&cfg.speed_limit_mps)) {
            return Err(SimError::Config {
                field: "speed_limit_mps",
                value: cfg.speed_limit_mps.to_string(),
                reason: "must be 1..=70 m/s",
            });
        }
        if !(cfg.takeover_s.is_finite() && (0.0..=60.0).contains(&cfg.takeover_s)) {
            return Err(SimError::Config {
                field: "takeover_s",
                value: cfg.takeover_s.to_string(),
                reason: "must be 0..=60 s",
            });
        }
        if !(cfg.expert_noise.is_finite() && (0.0..=3.0).contains(&cfg.expert_noise)) {
            return Err(SimError::Config {
                field: "expert_noise",
                value: cfg.expert_noise.to_string(),
                reason: "must be 0..=3",
            });
        }
        let road = RoadNet::generate(cfg.condition.road, cfg.seed);
        let lane = road.lanes[road.ego_lane];
        let limit = cfg.speed_limit_mps as f64;
        // Start on a straight-ish place: the first sample is on the first leg.
        let start_s = 5.0;
        let ego = Ego::new(start_s, lane.d as f64, limit * 0.8, limit);
        let traffic = Traffic::new(&road, cfg.seed, cfg.traffic, cfg.scenario, limit, start_s);
        let renderer = Renderer::new(&cfg);
        Ok(World {
            noise_rng: Rng::new(cfg.seed ^ 0x0015_E000),
            cfg,
            road,
            traffic,
            ego,
            time: 0.0,
            tick: 0,
            stats: DriveStats {
                autonomy_pct: 100.0,
                ..DriveStats::default()
            },
            renderer,
            view: None,
            last_boxes: Vec::new(),
            next_pulse: 3.0,
            pulse: None,
            takeover_until: 0.0,
            takeover_speed: f64::INFINITY,
        })
    }

    pub fn config(&self) -> &WorldConfig {
        &self.cfg
    }
    pub fn camera(&self) -> &CameraConfig {
        &self.cfg.camera
    }
    pub fn intrinsics(&self) -> Intrinsics {
        self.cfg.camera.intrinsics()
    }
    pub fn time_s(&self) -> f64 {
        self.time
    }
    pub fn tick(&self) -> u64 {
        self.tick
    }
    pub fn stats(&self) -> DriveStats {
        self.stats
    }
    pub fn road_length_m(&self) -> f64 {
        self.road.length
    }

    /// Index of the forward lane nearest the ego.
    fn ego_lane(&self) -> usize {
        let mut best = (f64::INFINITY, self.road.ego_lane);
        for i in self.road.forward_lanes() {
            let e = (self.ego.d - self.road.lanes[i].d as f64).abs();
            if e < best.0 {
                best = (e, i);
            }
        }
        best.1
    }

    fn lane_offset(&self) -> f64 {
        self.ego.d - self.road.lanes[self.ego_lane()].d as f64
    }

    /// Advances the world by `dt_s` seconds under `input` (any dt; split into steps of at most
    /// 1/60 s). Non-finite or non-positive dt does nothing.
    pub fn step(&mut self, input: &DriverInput, dt_s: f64) {
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return;
        }
        let takeover = self.in_takeover();
        let human;
        let input = if takeover {
            let (steer, throttle, brake) = self.expert_clean();
            human = DriverInput::Analog {
                steer: steer as f32,
                throttle: throttle as f32,
                brake: brake as f32,
            };
            &human
        } else {
            input
        };
        let n = (dt_s / MAX_SUBSTEP_S).ceil().max(1.0) as usize;
        let h = dt_s / n as f64;
        for _ in 0..n {
            self.ego.apply_input(input, h);
            let s0 = self.ego.s;
            let k = self.road.curvature_at(self.ego.s);
            self.ego.integrate(k, h);
            self.stats.distance_m += (self.ego.s - s0).abs();
            self.ego.s = self.road.wrap(self.ego.s);
            self.traffic.step(
                &self.road,
                (self.ego.s, self.ego.d, self.ego.v),
                self.time,
                h,
            );
            self.time += h;
            self.check_collision();
        }
        if takeover {
            self.stats.takeover_s += dt_s;
        } else if self.lane_offset().abs() > INTERVENTION_OFFSET_M || self.ego.psi.abs() > 0.8 {
            self.intervene();
        }
        self.tick += 1;
        self.stats.elapsed_s = self.time;
        self.stats.autonomy_pct = if self.time > 0.0 {
            (100.0 * (1.0 - self.stats.interventions as f64 * INTERVENTION_PENALTY_S / self.time))
                .max(0.0)
        } else {
            100.0
        };
    }

    /// The paper's human realigning the car: back to the centre of the nearest lane, straight.
    fn intervene(&mut self) {
        self.stats.interventions += 1;
        let lane = self.ego_lane();
        self.ego.d = self.road.lanes[lane].d as f64;
        self.ego.psi = 0.0;
        self.ego.wheel = 0.0;
        self.pulse = None;
        self.takeover_until = self.time + self.cfg.takeover_s as f64;
        self.takeover_speed = self.ego.v.max(3.0);
        tracing::debug!(time = self.time, "intervention");
    }

    fn check_collision(&mut self) {
        let hit = self.traffic.vehicles.iter().position(|v| {
            let ds = self.road.s_dist(self.ego.s, v.s).abs();
            let dd = (self.ego.d - v.d).abs();
            ds < 0.5 * (EGO_LENGTH_M + v.length) as f64
                && dd < 0.5 * (EGO_WIDTH_M + v.width) as f64 - 0.1
        });
        if let Some(i) = hit {
            self.stats.collisions += 1;
            let v = &self.traffic.vehicles[i];
            tracing::debug!(time = self.time, vehicle = v.id, "collision");
            self.ego.v = v.v.min(self.ego.v) * 0.5;
            self.traffic.relocate(&self.road, i, self.ego.s);
            self.intervene();
        }
    }

    /// True while the human (the clean expert) drives after an intervention; the driver's
    /// input is ignored then.
    pub fn in_takeover(&self) -> bool {
        self.time < self.takeover_until
    }

    /// The clean expert's controls for the current state: (steer, throttle, brake), each in
    /// the ranges of [`DriverInput::Analog`]. Its brake is the reference for "braking was
    /// needed" in evaluations.
    pub fn expert_controls(&self) -> (f32, f32, f32) {
        let (s, t, b) = self.expert_clean();
        (s as f32, t as f32, b as f32)
    }

    /// The nearest vehicle ahead in (or merging into) the ego's lane: bumper-to-bumper gap in
    /// metres and its speed along the ego's direction in m/s (0 when parked).
    pub fn lead_gap(&self) -> Option<(f32, f32)> {
        self.lead_vehicle().map(|(g, v)| (g as f32, v as f32))
    }

    /// The clean expert's controls for the current state: (steer, throttle, brake).
    fn expert_clean(&self) -> (f64, f64, f64) {
        let e = &self.ego;
        let v = e.v.max(1.0);
        let err = self.lane_offset();
        // Curvature the car should drive: the road's (with a short preview that covers the
        // wheel's slew), minus a critically damped correction of offset and heading.
        let k_road = self.road.curvature_at(e.s + 0.2 * v);
        let omega = if v > 15.0 { 0.9 } else { 1.4 };
        let k_cmd = k_road / (1.0 - k_road * e.d).max(0.2)
            - 2.0 * 0.9 * omega * e.psi.sin() / v
            - omega * omega * err / (v * v);
        let delta = (WHEELBASE_M * k_cmd).atan();
        let steer = (-delta / max_wheel_angle(e.v)).clamp(-1.0, 1.0);
        // Speed: limiter, curves ahead (decelerating comfortably), and the lead vehicle.
        let mut v_target = self.cfg.speed_limit_mps as f64;
        if self.in_takeover() {
            v_target = v_target.min(self.takeover_speed);
        }
        let mut a_curve = f64::INFINITY;
        let mut x = 0.0;
        while x < 120.0 {
            let k = self.road.curvature_at(e.s + x).abs();
            if k > 1e-4 {
                let vc = (LAT_ACCEL / k).sqrt();
                v_target = v_target.min((vc * vc + 2.0 * 2.0 * x).sqrt());
                // The deceleration that reaches the curve's speed a little before it.
                if vc < e.v {
                    a_curve = a_curve.min((vc * vc - e.v * e.v) / (2.0 * (x - 3.0).max(1.0)) * 1.2);
                }
            }
            x += 3.0;
        }
        let mut a = (0.8 * (v_target - e.v)).min(a_curve);
        if let Some((gap, lead_v)) = self.lead_vehicle() {
            let dv = e.v - lead_v;
            let s_star = 3.0 + (e.v * 1.2 + e.v * dv / (2.0 * (2.0f64 * 3.0).sqrt())).max(0.0);
            let idm =
                2.0 * (1.0 - (e.v / v_target.max(0.1)).powi(4) - (s_star / gap.max(0.1)).powi(2));
            a = a.min(idm);
        }
        let (throttle, brake) = if a >= 0.0 {
            ((a / 2.5).clamp(0.0, 1.0), 0.0)
        } else {
            (0.0, (-a / 7.0).clamp(0.0, 1.0))
        };
        (steer, throttle, brake)
    }

    /// Gap (bumper to bumper) and speed of the nearest vehicle ahead overlapping the ego's path.
    fn lead_vehicle(&self) -> Option<(f64, f64)> {
        let lane = self.ego_lane();
        let lane_d = self.road.lanes[lane].d as f64;
        self.traffic
            .vehicles
            .iter()
            .filter(|v| {
                // Vehicles in the lane, and those already merging into it (a careful driver
                // reads the indicator).
                let merging_in = matches!(v.behaviour, crate::traffic::Behaviour::Merging { to, .. } if to == lane);
                (v.d - lane_d).abs() < 0.5 * v.width as f64 + 1.3 || merging_in
            })
            .map(|v| {
                let ahead = self.road.s_dist(self.ego.s, v.s);
                (
                    ahead - 0.5 * (EGO_LENGTH_M + v.length) as f64,
                    if v.parked { 0.0 } else { v.v * v.dir as f64 },
                )
            })
            .filter(|(gap, _)| *gap > -1.0 && *gap < 150.0)
            .min_by(|a, b| a.0.total_cmp(&b.0))
    }

    /// The expert driver's input for this tick: the clean expert plus, when
    /// `expert_noise > 0`, occasional steering perturbations that it then recovers from.
    pub fn expert_input(&mut self) -> DriverInput {
        let (mut steer, throttle, brake) = self.expert_clean();
        if self.cfg.expert_noise > 0.0 {
            if self.pulse.is_none() && self.time >= self.next_pulse {
                let sign = if self.noise_rng.chance(0.5) {
                    1.0
                } else {
                    -1.0
                };
                self.pulse = Some(Pulse {
                    start: self.time,
                    dur: self.noise_rng.range(0.5, 1.2) as f64,
                    yaw_rate: sign
                        * self.noise_rng.range(0.04, 0.12) as f64
                        * self.cfg.expert_noise as f64,
                });
                self.next_pulse = self.time + self.noise_rng.range(3.0, 9.0) as f64;
            }
            if let Some(p) = self.pulse {
                let t = (self.time - p.start) / p.dur;
                if t >= 1.0 {
                    self.pulse = None;
                } else {
                    // Triangular pulse of yaw rate, as a wheel offset at this speed.
                    let tri = 1.0 - (2.0 * t - 1.0).abs();
                    let v = self.ego.v.max(3.0);
                    let dk = p.yaw_rate * tri / v;
                    let dw = (WHEELBASE_M * dk).atan() / max_wheel_angle(self.ego.v);
                    steer = (steer + dw).clamp(-1.0, 1.0);
                }
            }
        }
        DriverInput::Analog {
            steer: steer as f32,
            throttle: throttle as f32,
            brake: brake as f32,
        }
    }

    pub fn ground_truth(&self) -> GroundTruth {
        let (expert, _, _) = self.expert_clean();
        let mut k = 0.0;
        for i in 0..5 {
            k += self.road.curvature_at(self.ego.s + 5.0 * i as f64);
        }
        GroundTruth {
            tick: self.tick,
            time_s: self.time,
            lateral_offset_m: -self.lane_offset() as f32,
            heading_error_rad: -self.ego.psi as f32,
            curvature_1pm: -(k / 5.0) as f32,
            speed_mps: self.ego.v as f32,
            yaw_rate_rps: -self.ego.yaw_rate() as f32,
            expert_steering: expert as f32,
            steering: self.ego.wheel as f32,
            throttle: self.ego.throttle as f32,
            brake: self.ego.brake as f32,
            vehicles: self.last_boxes.clone(),
        }
    }

    /// Renders the current view into `out` (`width * height * bpp` bytes, rows top first).
    /// Also refreshes the vehicle boxes that `ground_truth` reports.
    pub fn render(&mut self, out: &mut [u8]) {
        let need = self.cfg.camera.frame_bytes();
        if out.len() < need {
            tracing::error!(
                need,
                got = out.len(),
                "render buffer too small; frame left untouched"
            );
            return;
        }
        let boxes = self.renderer.render(
            &self.cfg,
            &self.road,
            &self.traffic,
            &self.ego,
            self.time,
            self.tick,
            &mut out[..need],
        );
        self.last_boxes = boxes;
    }

    /// `render` that reports a too-small buffer as an error instead of logging it.
    pub fn try_render(&mut self, out: &mut [u8]) -> Result<(), SimError> {
        let need = self.cfg.camera.frame_bytes();
        if out.len() < need {
            return Err(SimError::Buffer {
                width: self.cfg.camera.width,
                height: self.cfg.camera.height,
                layout: self.cfg.camera.layout,
                expected: need,
                found: out.len(),
            });
        }
        self.render(out);
        Ok(())
    }

    /// Renders the current state through another camera (a window view, a gallery shot)
    /// without touching the ground-truth boxes of the world's own camera.
    pub fn render_view(&mut self, camera: &CameraConfig, out: &mut [u8]) -> Result<(), SimError> {
        camera.validate()?;
        let need = camera.frame_bytes();
        if out.len() < need {
            return Err(SimError::Buffer {
                width: camera.width,
                height: camera.height,
                layout: camera.layout,
                expected: need,
                found: out.len(),
            });
        }
        if self.view.as_ref().map(|(c, _)| c != camera).unwrap_or(true) {
            let cfg = WorldConfig {
                camera: *camera,
                ..self.cfg.clone()
            };
            self.view = Some((*camera, Renderer::new(&cfg)));
        }
        if let Some((c, r)) = self.view.as_mut() {
            let cfg = WorldConfig {
                camera: *c,
                ..self.cfg.clone()
            };
            r.render(
                &cfg,
                &self.road,
                &self.traffic,
                &self.ego,
                self.time,
                self.tick,
                &mut out[..need],
            );
        }
        Ok(())
    }

    /// The object-id buffer of the last render: 0 = no vehicle, else a vehicle id.
    pub fn id_buffer(&self) -> &[u16] {
        self.renderer.ids()
    }

    /// The box `[x, y, w, h]` (pixels, unclipped) that the 8 corners of vehicle `id`'s bounding
    /// cuboid project to, when the whole cuboid is in front of the camera. Independent of the
    /// rasterizer, so tests can check the id buffer against geometry.
    pub fn projected_box(&self, id: u16) -> Option<[f32; 4]> {
        let v = self.traffic.vehicles.iter().find(|v| v.id == id)?;
        let cam = &self.cfg.camera;
        let intr = cam.intrinsics();
        let (pose, origin) =
            crate::render::camera_pose(&self.road, &self.ego, cam.height_m, intr.pitch_rad);
        let ((x, y), h) = crate::render::vehicle_pose(&self.road, v);
        let (sh, ch) = h.sin_cos();
        let (hl, hw) = (0.5 * v.length as f64 + 0.05, 0.5 * v.width as f64);
        let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
        for (a, b) in [(-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw)] {
            let wx = x + ch * a - sh * b - origin.0;
            let wy = y + sh * a + ch * b - origin.1;
            let top = if v.category == Category::Truck {
                v.height.max(2.9)
            } else {
                v.height
            };
            for z in [0.0f32, top] {
                let c = pose.to_cam(crate::math::v3(wx as f32, wy as f32, z));
                if c.z <= crate::raster::NEAR {
                    return None;
                }
                let (u, w) = (intr.cx + intr.fx * c.x / c.z, intr.cy + intr.fy * c.y / c.z);
                x0 = x0.min(u);
                x1 = x1.max(u);
                y0 = y0.min(w);
                y1 = y1.max(w);
            }
        }
        Some([x0, y0, x1 - x0, y1 - y0])
    }

    /// Reports whether the ego is inside a city crossing (for HUD/diagnostics).
    pub fn in_junction(&self) -> bool {
        self.road.junction_at(self.ego.s).is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::condition::{TimeOfDay, Weather};

    /// Steps the clean expert without rendering and returns the largest |offset|.
    fn drive(seed: u64, cond: Condition, seconds: f64) -> (f64, DriveStats) {
        let mut cfg = WorldConfig::new(seed, cond);
        cfg.scenario = Scenario::Free;
        let mut w = World::new(cfg).expect("world");
        let mut worst = 0.0f64;
        let dt = 1.0 / World::TICK_HZ;
        let steps = (seconds / dt) as usize;
        for _ in 0..steps {
            let inp = w.expert_input();
            w.step(&inp, dt);
            worst = worst.max(w.ground_truth().lateral_offset_m.abs() as f64);
        }
        (worst, w.stats())
    }

    #[test]
    fn expert_stays_in_lane_for_five_minutes_everywhere() {
        for (k, cond) in Condition::paper_eight().into_iter().enumerate() {
            // Conditions change the look, not the dynamics: give each its own roads.
            for seed in [1u64, 2, 3].map(|s| s + 10 * k as u64) {
                let (worst, stats) = drive(seed, cond, 300.0);
                eprintln!(
                    "{cond} seed {seed}: worst |offset| {worst:.3} m over {:.0} m",
                    stats.distance_m
                );
                assert!(
                    worst < 0.3,
                    "{cond} seed {seed}: worst offset {worst:.3} m, {stats:?}"
                );
                assert_eq!(stats.interventions, 0, "{cond} seed {seed}: {stats:?}");
                assert!(
                    stats.distance_m > 300.0 * 4.0,
                    "{cond} seed {seed}: barely moved, {stats:?}"
                );
            }
        }
    }

    #[test]
    fn the_yaw_rate_follows_the_road_in_corners() {
        // The expert drives the city; in its corners the yaw rate / speed is the curvature of
        // the road under the car, with curvature_1pm's sign (positive = right).
        let cond: Condition = "city-day-sunny".parse().expect("condition");
        let mut w = World::new(WorldConfig::new(4, cond)).expect("world");
        let dt = 1.0 / 30.0;
        let (mut corners, mut same_sign, mut errors) = (0, 0, Vec::new());
        for _ in 0..(120.0 / dt) as usize {
            let inp = w.expert_input();
            w.step(&inp, dt);
            let gt = w.ground_truth();
            assert!(gt.yaw_rate_rps.is_finite());
            let here = -w.road.curvature_at(w.ego.s) as f32;
            if here.abs() > 0.03 && gt.speed_mps > 3.0 {
                corners += 1;
                let k = gt.yaw_rate_rps / gt.speed_mps;
                same_sign += usize::from(k.signum() == here.signum());
                errors.push((k - here).abs() / here.abs());
            }
        }
        assert!(corners > 30, "only {corners} corner ticks");
        assert!(
            same_sign * 10 >= corners * 9,
            "{same_sign} of {corners} with the road's sign"
        );
        errors.sort_by(f32::total_cmp);
        let median = errors[errors.len() / 2];
        assert!(
            median < 0.25,
            "median relative |yaw / v - curvature| {median}"
        );
    }

    #[test]
    fn braking_scenarios_make_the_expert_brake_without_collisions() {
        for road in ["highway-day-sunny", "city-day-sunny"] {
            for scenario in [Scenario::LeadVehicleStops, Scenario::CutIn] {
                let mut cfg = WorldConfig::new(8, road.parse().expect("cond"));
                cfg.scenario = scenario;
                let mut w = World::new(cfg).expect("world");
                let (mut min_v, mut braked, mut lights) = (f64::INFINITY, 0, 0);
                for _ in 0..(180 * 30) {
                    let i = w.expert_input();
                    if let DriverInput::Analog { brake, .. } = i {
                        braked += usize::from(brake > 0.3);
                    }
                    w.step(&i, 1.0 / 30.0);
                    min_v = min_v.min(w.ego.v);
                    lights += w
                        .traffic
                        .vehicles
                        .iter()
                        .filter(|v| v.braking && !v.parked)
                        .count()
                        .min(1);
                }
                let st = w.stats();
                assert_eq!(st.collisions, 0, "{road} {scenario}: {st:?}");
                assert!(
                    braked > 10 && lights > 10,
                    "{road} {scenario}: braked {braked} ticks, brake lights {lights}"
                );
                if scenario == Scenario::LeadVehicleStops {
                    assert!(
                        min_v < 3.0,
                        "{road}: the ego never slowed for a stopping lead (min {min_v:.1} m/s)"
                    );
                }
            }
        }
    }

    #[test]
    fn drifting_off_counts_an_intervention_and_recentres() {
        let cond = Condition::new(Road::Highway, TimeOfDay::Day, Weather::Sunny);
        let mut w = World::new(WorldConfig::new(5, cond)).expect("world");
        let hard_left = DriverInput::Analog {
            steer: -0.6,
            throttle: 0.3,
            brake: 0.0,
        };
        for _ in 0..90 {
            w.step(&hard_left, 1.0 / 30.0);
        }
        let s = w.stats();
        assert!(s.interventions >= 1, "{s:?}");
        assert!(w.ground_truth().lateral_offset_m.abs() < 1.0);
        assert!(s.autonomy_pct < 100.0);
    }

    #[test]
    fn a_failure_counts_once_and_the_expert_hands_back_after_the_takeover() {
        let cond = Condition::new(Road::City, TimeOfDay::Day, Weather::Sunny);
        let hard_left = DriverInput::Analog {
            steer: -1.0,
            throttle: 0.3,
            brake: 0.0,
        };
        // Takeover on: the driver keeps steering hard left, but after the first intervention
        // the expert drives for 6 s, so 5 s of world time count one intervention.
        let mut w = World::new(WorldConfig::new(5, cond)).expect("world");
        let mut first = None;
        let mut speed_at_failure = 0.0;
        for i in 0..150 {
            w.step(&hard_left, 1.0 / 30.0);
            if first.is_none() && w.stats().interventions == 1 {
                first = Some(i);
                speed_at_failure = w.ground_truth().speed_mps;
                assert!(w.in_takeover());
            }
        }
        let first = first.expect("hard left leaves the lane");
        let s = w.stats();
        assert_eq!(s.interventions, 1, "{s:?}");
        assert!(s.takeover_s > 0.0 && w.ground_truth().lateral_offset_m.abs() < 1.0);
        // The human did not speed up while realigning the car.
        assert!(
            w.ground_truth().speed_mps <= speed_at_failure + 0.5,
            "{} after the takeover, {speed_at_failure} at the failure",
            w.ground_truth().speed_mps
        );
        // After the takeover the driver has the wheel again and fails again.
        for _ in 0..(6 * 30 + 120 - (150 - first)) {
            w.step(&hard_left, 1.0 / 30.0);
        }
        assert!(!w.in_takeover() || w.stats().interventions >= 2);
        assert!(w.stats().interventions >= 2, "{:?}", w.stats());

        // Takeover off: the same driver fails over and over in the same 5 s.
        let mut cfg = WorldConfig::new(5, cond);
        cfg.takeover_s = 0.0;
        let mut w = World::new(cfg).expect("world");
        for _ in 0..150 {
            w.step(&hard_left, 1.0 / 30.0);
        }
        assert!(w.stats().interventions >= 3, "{:?}", w.stats());
    }

    #[test]
    fn bad_config_is_refused_with_the_field_named() {
        let cfg = WorldConfig {
            traffic: f32::NAN,
            ..WorldConfig::default()
        };
        let msg = World::new(cfg)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(msg.contains("traffic"), "{msg}");
    }
}
