//! Scene building (road slices, junctions, buildings, lamps, rails, vehicles, the ego's hood)
//! and deferred shading for the eight conditions: sunny contrast, wet roads with puddles that
//! hide the lines, rain streaks and fog, headlight cones and street-light pools at night.

use crate::camera::{Intrinsics, PixelLayout, Pose};
use crate::condition::{Road, TimeOfDay};
use crate::ego::Ego;
use crate::math::{clamp01, smoothstep, v3, V3};
use crate::raster::{pack, GBuffer, Tri};
use crate::rng::{ffloor, hash2, index, value_noise, Rng};
use crate::road::{RoadNet, Surface, LAMP_HEIGHT};
use crate::traffic::{Category, Traffic, Vehicle};
use crate::world::{VehicleTruth, WorldConfig};

/// Materials. Those with `ATTR_FLAG` carry interpolated attributes.
pub const ATTR_FLAG: u8 = 0x80;
const M_SKY: u8 = 0;
const M_FLAT: u8 = 1;
const M_BODY: u8 = 2;
const M_GLASS: u8 = 3;
const M_EMIT: u8 = 4;
const M_SHADOW: u8 = 5;
/// A hot light (tail and brake lights at night): emissive like `M_EMIT`, but its packed
/// colour is scaled by `LAMP_GAIN`, so it can be brighter than a byte per channel allows.
/// A red lamp that a colour camera shows as pure red saturates a gray camera at night.
const M_LAMP: u8 = 6;
/// Emission gain of `M_LAMP`: the night tail colour [190, 20, 15] (luma 70) reads as 183
/// (72 % gray) before fog; a brake light [255, 40, 30] (luma 103) saturates.
const LAMP_GAIN: f32 = 2.6;
/// Peak brightness a rain streak adds at night (gray levels, see `streaks`).
const STREAK_NIGHT: f32 = 22.0;
/// At night a vehicle is labelled only while its brightest visible light stands out from
/// the fog by at least this many gray levels after the shader's fog (`(L - fog) * fog(z /
/// visibility)`): fainter than a rain streak, it is lost in the streaks (and the glow of
/// other lights).
const NIGHT_MIN_CONTRAST: f32 = STREAK_NIGHT;

/// True for the materials that emit light (listed for the glow and the wet reflections).
#[inline]
fn is_emissive(mat: u8) -> bool {
    mat == M_EMIT || mat == M_LAMP
}
const M_ROAD: u8 = ATTR_FLAG | 1;
const M_JUNCTION: u8 = ATTR_FLAG | 2;
const M_FACADE: u8 = ATTR_FLAG | 3;
/// Cross-street road (its s is its own, not the loop's).
const M_STUB: u8 = ATTR_FLAG | 4;
/// The loop's road inside a crossing where it turns (a corner): junction asphalt with the
/// lane markings continued as dashed guide lines (`Junction::guided`).
const M_GUIDED: u8 = ATTR_FLAG | 5;

/// How a condition looks.
#[derive(Debug, Clone, Copy)]
struct Look {
    night: bool,
    rain: bool,
    city: bool,
    ambient: f32,
    sky_top: [f32; 3],
    sky_horizon: [f32; 3],
    fog: [f32; 3],
    /// Distance at which fog has taken ~63 % of the contrast.
    visibility: f32,
    view_m: f64,
}

impl Look {
    fn new(cfg: &WorldConfig) -> Look {
        let c = cfg.condition;
        let night = c.time == TimeOfDay::Night;
        let rain = c.weather.is_rain();
        let city = c.road == Road::City;
        let (ambient, sky_top, sky_horizon, visibility) = match (night, rain) {
            (false, false) => (1.0, [70.0, 125.0, 205.0], [185.0, 205.0, 228.0], 450.0),
            (false, true) => (0.55, [95.0, 100.0, 108.0], [140.0, 144.0, 150.0], 55.0),
            (true, false) => {
                if city {
                    (0.05, [4.0, 5.0, 10.0], [28.0, 24.0, 26.0], 300.0)
                } else {
                    (0.02, [2.0, 3.0, 8.0], [8.0, 9.0, 14.0], 300.0)
                }
            }
            (true, true) => {
                if city {
                    (0.045, [10.0, 10.0, 12.0], [30.0, 28.0, 28.0], 45.0)
                } else {
                    (0.02, [5.0, 5.0, 7.0], [12.0, 12.0, 14.0], 45.0)
                }
            }
        };
        let view_m = if city { 180.0 } else { 320.0 };
        Look {
            night,
            rain,
            city,
            ambient,
            sky_top,
            sky_horizon,
            fog: sky_horizon,
            visibility,
            view_m,
        }
    }
}

pub struct Renderer {
    g: GBuffer,
    tris: Vec<Tri>,
    intr: Intrinsics,
    look: Look,
    layout: PixelLayout,
    /// Per-column x/z and per-row y/z of pixel centres.
    xn: Vec<f32>,
    yn: Vec<f32>,
    /// Headlight cone factor per column (it depends only on x / z).
    cone: Vec<f32>,
    inv_fx: f32,
    /// Ridge elevation per column (highway), empty when none.
    hill: Vec<f32>,
    /// Per quarter metre of depth: headlight intensity along the axis and fog transmission.
    z_lut: Vec<(f32, f32)>,
    /// Street-light pool intensity per m^2 of squared horizontal distance.
    lamp_lut: Vec<f32>,
    emissive: Vec<(u32, [f32; 3])>,
    bbox: Vec<[i32; 5]>,
    /// Per vehicle id: the largest fog contrast `(L - fog) * fog(z / visibility)` of its
    /// visible light pixels (gray levels), for the night labels.
    light_contrast: Vec<f32>,
    seed: u64,
    /// Lamp heads near the camera (camera-centred world frame).
    lamps: Vec<(f32, f32)>,
    /// The same lamps as (s, d) on the loop.
    lamp_sd: Vec<(f32, f32)>,
    origin: (f64, f64),
    /// The road's cross-section, copied for the shader.
    section: Section,
}

/// What the road shader needs of the cross-section, as lookup tables over d so a pixel costs
/// a couple of loads instead of loops over bands and markings.
#[derive(Debug, Clone, Default)]
struct Section {
    bands: Vec<crate::road::Band>,
    markings: Vec<crate::road::Marking>,
    /// 1 / dash period of each marking (0 for solid lines).
    inv_period: Vec<f32>,
    d0: f32,
    /// Surface per 5 cm of d.
    surface: Vec<Surface>,
    /// Nearest marking per 5 cm of d.
    nearest: Vec<u8>,
    /// Two noise channels (puddles, asphalt patches) on a periodic grid of TEX_S x TEX_D cells.
    tex: Vec<[u8; 2]>,
}

const SEC_RES: f32 = 20.0;
const Z_LUT_RES: f32 = 4.0;
const Z_LUT_LEN: usize = 4 * 600;
const LAMP_LUT_LEN: usize = 1024;
const TEX_S: usize = 256;
const TEX_D: usize = 128;
/// Texture cell size along s and d, metres.
const TEX_CELL_S: f32 = 0.5;
const TEX_CELL_D: f32 = 0.25;

impl Section {
    fn new(road: &RoadNet) -> Section {
        let d0 = road.d_min - 1.0;
        let n = ((road.d_max + 1.0 - d0) * SEC_RES) as usize + 1;
        let mut surface = Vec::with_capacity(n);
        let mut nearest = Vec::with_capacity(n);
        for k in 0..n {
            let d = d0 + (k as f32 + 0.5) / SEC_RES;
            let s = road
                .bands
                .iter()
                .find(|b| d >= b.d0 && d < b.d1)
                .map(|b| b.surface)
                .unwrap_or(Surface::Asphalt);
            surface.push(s);
            let m = road
                .markings
                .iter()
                .enumerate()
                .min_by(|a, b| (a.1.d - d).abs().total_cmp(&(b.1.d - d).abs()))
                .map(|(i, _)| i as u8)
                .unwrap_or(255);
            nearest.push(m);
        }
        let mut tex = Vec::with_capacity(TEX_S * TEX_D);
        for j in 0..TEX_D {
            for i in 0..TEX_S {
                let (s, d) = (i as f32 * TEX_CELL_S, j as f32 * TEX_CELL_D);
                // Periodic in s over the table: blend the noise with its shifted copy.
                let per = TEX_S as f32 * TEX_CELL_S;
                let w = s / per;
                let pud = |s: f32| {
                    // Puddles a few metres long: big enough to swallow a dash, not a lane.
                    value_noise(s * 0.3, d * 0.8, 23) * 0.65
                        + value_noise(s * 0.9, d * 2.0, 29) * 0.35
                };
                let p = pud(s) * (1.0 - w) + pud(s - per) * w;
                let patch = |s: f32| value_noise(s * 0.08, d * 0.3, 11);
                let q = patch(s) * (1.0 - w) + patch(s - per) * w;
                tex.push([(p * 255.0) as u8, (q * 255.0) as u8]);
            }
        }
        let inv_period = road
            .markings
            .iter()
            .map(|m| m.dash.map(|(_, p)| 1.0 / p).unwrap_or(0.0))
            .collect();
        Section {
            inv_period,
            bands: road.bands.clone(),
            markings: road.markings.clone(),
            d0,
            surface,
            nearest,
            tex,
        }
    }

    #[inline]
    fn cell(&self, d: f32) -> usize {
        index((d - self.d0) * SEC_RES, self.surface.len() - 1)
    }

    /// Nearest-cell lookup of the asphalt patch channel (low frequency: steps are invisible).
    #[inline]
    fn patch(&self, s: f32, d: f32) -> f32 {
        let i = (ffloor(s * (1.0 / TEX_CELL_S)) as i32 as usize) & (TEX_S - 1);
        let j = (ffloor((d - self.d0) * (1.0 / TEX_CELL_D)) as i32 as usize) & (TEX_D - 1);
        self.tex[j * TEX_S + i][1] as f32 * (1.0 / 255.0)
    }

    /// Bilinear lookup of the puddle channel in [0, 1].
    #[inline]
    fn puddle(&self, s: f32, d: f32) -> f32 {
        let u = s * (1.0 / TEX_CELL_S);
        let v = (d - self.d0) * (1.0 / TEX_CELL_D);
        let (uf, vf) = (ffloor(u), ffloor(v));
        let (fu, fv) = (u - uf, v - vf);
        let i0 = (uf as i32 as usize) & (TEX_S - 1);
        let j0 = (vf as i32 as usize) & (TEX_D - 1);
        let i1 = (i0 + 1) & (TEX_S - 1);
        let j1 = (j0 + 1) & (TEX_D - 1);
        let a = self.tex[j0 * TEX_S + i0][0] as f32;
        let b = self.tex[j0 * TEX_S + i1][0] as f32;
        let c = self.tex[j1 * TEX_S + i0][0] as f32;
        let e = self.tex[j1 * TEX_S + i1][0] as f32;
        let top = a + (b - a) * fu;
        let bot = c + (e - c) * fu;
        (top + (bot - top) * fv) * (1.0 / 255.0)
    }
}

/// The camera's pose in a frame centred on the camera (f64 world -> f32 local keeps
/// precision), and that frame's origin in world coordinates.
pub fn camera_pose(road: &RoadNet, ego: &Ego, height_m: f32, pitch_rad: f32) -> (Pose, (f64, f64)) {
    let (ex, ey) = road.pos(ego.s, ego.d);
    let heading = road.heading_at(ego.s) + ego.psi;
    let (sh, ch) = heading.sin_cos();
    let cam_fwd = 1.2; // camera above the front of the cabin
    let origin = (ex + ch * cam_fwd, ey + sh * cam_fwd);
    (
        Pose::new(v3(0.0, 0.0, height_m), heading as f32, pitch_rad),
        origin,
    )
}

/// World pose of a vehicle as drawn: ground centre (world) and heading.
pub fn vehicle_pose(road: &RoadNet, v: &Vehicle) -> ((f64, f64), f64) {
    let (x, y) = road.pos(v.s, v.d);
    let mut h = road.heading_at(v.s);
    if v.dir < 0 {
        h += std::f64::consts::PI;
    }
    if let crate::traffic::Behaviour::Merging {
        to,
        from_d,
        total,
        left,
    } = v.behaviour
    {
        // Yaw into the merge.
        let target = road.lanes[to].d as f64;
        let f = (1.0 - left / total).clamp(0.0, 1.0);
        let lat_v = (target - from_d) * 6.0 * f * (1.0 - f) / total;
        h += (lat_v / v.v.max(2.0)).atan() * v.dir as f64;
    }
    ((x, y), h)
}

/// Sun direction (towards the sun), for face shading by day.
const SUN: V3 = v3(0.45, 0.55, 0.70);

impl Renderer {
    pub fn new(cfg: &WorldConfig) -> Renderer {
        let c = cfg.camera;
        let intr = c.intrinsics();
        let (w, h) = (c.width as usize, c.height as usize);
        let xn = (0..w)
            .map(|u| (u as f32 + 0.5 - intr.cx) / intr.fx)
            .collect();
        let yn = (0..h)
            .map(|v| (v as f32 + 0.5 - intr.cy) / intr.fy)
            .collect();
        let cone = (0..w)
            .map(|u| {
                let xn = (u as f32 + 0.5 - intr.cx) / intr.fx;
                1.0 - smoothstep(0.26, 0.58, xn.abs())
            })
            .collect();
        let look = Look::new(cfg);
        let z_lut = (0..Z_LUT_LEN)
            .map(|k| {
                let z = k as f32 / Z_LUT_RES;
                let range = if look.rain { 0.75 } else { 1.0 };
                let head = range * 1.35 / (1.0 + z * z * (1.0 / 300.0)) * smoothstep(1.5, 9.0, z);
                (head, fog(z / look.visibility))
            })
            .collect();
        let lamp_lut = (0..LAMP_LUT_LEN)
            .map(|r2| 70.0 / (20.0 + r2 as f32 + LAMP_HEIGHT * LAMP_HEIGHT))
            .collect();
        Renderer {
            z_lut,
            lamp_lut,
            g: GBuffer::new(w, h, intr.fx, intr.fy, intr.cx, intr.cy),
            tris: Vec::with_capacity(4096),
            intr,
            look: Look::new(cfg),
            layout: c.layout,
            xn,
            yn,
            cone,
            inv_fx: 1.0 / intr.fx,
            hill: Vec::new(),
            emissive: Vec::new(),
            bbox: Vec::new(),
            light_contrast: Vec::new(),
            seed: cfg.seed,
            lamps: Vec::new(),
            lamp_sd: Vec::new(),
            origin: (0.0, 0.0),
            section: Section::default(),
        }
    }

    pub fn ids(&self) -> &[u16] {
        &self.g.id
    }

    #[allow(clippy::too_many_arguments)]
    pub fn render(
        &mut self,
        cfg: &WorldConfig,
        road: &RoadNet,
        traffic: &Traffic,
        ego: &Ego,
        _time: f64,
        tick: u64,
        out: &mut [u8],
    ) -> Vec<VehicleTruth> {
        // Camera pose in a frame centred on the camera (f64 world -> f32 local keeps precision).
        let (pose, origin) = camera_pose(road, ego, cfg.camera.height_m, self.intr.pitch_rad);
        if self.section.surface.is_empty() || self.section.bands != road.bands {
            self.section = Section::new(road);
        }
        let mut sb = SceneBuilder {
            pose,
            origin,
            tris: std::mem::take(&mut self.tris),
            look: self.look,
        };
        sb.tris.clear();
        sb.road(road, ego.s);
        if self.look.city {
            sb.junctions(road, ego.s);
            sb.buildings(road, ego.s);
            sb.lamps(road, ego.s);
        } else {
            sb.rails(road, ego.s);
            self.hills(&pose);
        }
        let mut drawn = Vec::new();
        for (i, v) in traffic.vehicles.iter().enumerate() {
            let ahead = road.s_dist(ego.s, v.s);
            if ahead > -15.0 && ahead < self.look.view_m.min(220.0) {
                sb.vehicle(road, v);
                drawn.push(i);
            }
        }
        sb.trees(road, ego.s);
        sb.hood();
        self.tris = sb.tris;
        self.g.clear();
        for t in &self.tris {
            self.g.draw(t);
        }
        // Lamp heads near the camera, in the camera-centred frame, for the light pools.
        self.lamps.clear();
        self.lamp_sd.clear();
        if self.look.city && self.look.night {
            for l in &road.lamps {
                let a = road.s_dist(ego.s, l.s);
                if a > -30.0 && a < 150.0 {
                    let (hx, hy) = road.pos(l.s, 0.0);
                    // Lateral position of the head: its distance from the centreline, signed.
                    let h = road.heading_at(l.s);
                    let d = (-(l.head.0 as f64 - hx) * h.sin() + (l.head.1 as f64 - hy) * h.cos())
                        as f32;
                    self.lamp_sd.push((l.s as f32, d));
                    // Pixels carry wrapped s in [0, length): near the seam, add the lamp's twin.
                    let len = road.length as f32;
                    if (l.s as f32) < 40.0 {
                        self.lamp_sd.push((l.s as f32 + len, d));
                    } else if (l.s as f32) > len - 40.0 {
                        self.lamp_sd.push((l.s as f32 - len, d));
                    }
                    if a < 60.0 {
                        self.lamps.push((
                            (l.head.0 as f64 - origin.0) as f32,
                            (l.head.1 as f64 - origin.1) as f32,
                        ));
                    }
                }
            }
        }
        self.origin = origin;
        self.shade(&pose, tick, out);
        self.boxes(road, traffic, ego, &drawn)
    }

    fn boxes(
        &mut self,
        road: &RoadNet,
        traffic: &Traffic,
        ego: &Ego,
        drawn: &[usize],
    ) -> Vec<VehicleTruth> {
        let max_id = traffic
            .vehicles
            .iter()
            .map(|v| v.id as usize)
            .max()
            .unwrap_or(0);
        if self.bbox.len() < max_id + 1 {
            self.bbox.resize(max_id + 1, [0; 5]);
            self.light_contrast.resize(max_id + 1, 0.0);
        }
        for &i in drawn {
            self.bbox[traffic.vehicles[i].id as usize] = [i32::MAX, i32::MAX, -1, -1, 0];
            self.light_contrast[traffic.vehicles[i].id as usize] = f32::NEG_INFINITY;
        }
        let w = self.g.w;
        let fog_gray = luma(self.look.fog);
        for (i, &id) in self.g.id.iter().enumerate() {
            if id != 0 {
                let b = &mut self.bbox[id as usize];
                let (x, y) = ((i % w) as i32, (i / w) as i32);
                b[0] = b[0].min(x);
                b[1] = b[1].min(y);
                b[2] = b[2].max(x);
                b[3] = b[3].max(y);
                b[4] += 1;
                let mc = self.g.mc[i];
                let mat = (mc & 0xff) as u8;
                if self.look.night && is_emissive(mat) && self.g.iz[i] > 0.0 {
                    // What the shader does to an emissive pixel: `emit * f + fog * (1 - f)`.
                    let col = [
                        ((mc >> 8) & 0xff) as f32,
                        ((mc >> 16) & 0xff) as f32,
                        (mc >> 24) as f32,
                    ];
                    let gain = if mat == M_LAMP { LAMP_GAIN } else { 1.0 };
                    let f = fog(1.0 / self.g.iz[i] / self.look.visibility);
                    let k = (luma(col) * gain - fog_gray) * f;
                    let lc = &mut self.light_contrast[id as usize];
                    *lc = lc.max(k);
                }
            }
        }
        let lane_d = road.forward_lanes().map(|i| road.lanes[i]).min_by(|a, b| {
            (a.d as f64 - ego.d)
                .abs()
                .total_cmp(&(b.d as f64 - ego.d).abs())
        });
        let mut out = Vec::new();
        for &i in drawn {
            let v = &traffic.vehicles[i];
            let b = self.bbox[v.id as usize];
            if b[4] < 8 {
                continue;
            }
            let gap =
                road.s_dist(ego.s, v.s).abs() - 0.5 * (crate::ego::EGO_LENGTH_M + v.length) as f64;
            // Drop vehicles the fog has hidden (nothing a detector could see).
            let trans = (-(gap.max(0.0) as f32) / self.look.visibility).exp();
            if self.look.night {
                // At night the body is dark beyond the headlights: a vehicle shows by its
                // lights, which fade like every emissive pixel. Without a visible light (seen
                // from the side, lights hidden) its body is all there is: the day rule.
                let lc = self.light_contrast[v.id as usize];
                if lc.is_finite() {
                    if lc < NIGHT_MIN_CONTRAST {
                        continue;
                    }
                } else if trans < 0.12 {
                    continue;
                }
            } else if trans < 0.12 {
                continue;
            }
            let in_lane = lane_d.is_some_and(|l| (v.d - l.d as f64).abs() < 0.5 * l.width as f64)
                && !v.parked;
            out.push(VehicleTruth {
                id: v.id,
                bbox: [
                    b[0] as f32,
                    b[1] as f32,
                    (b[2] - b[0] + 1) as f32,
                    (b[3] - b[1] + 1) as f32,
                ],
                pixels: b[4] as u32,
                distance_m: gap.max(0.0) as f32,
                in_ego_lane: in_lane,
                category: v.category,
                braking: v.braking,
            });
        }
        out.sort_by_key(|v| v.id);
        out
    }

    fn shade(&mut self, pose: &Pose, tick: u64, out: &mut [u8]) {
        let gray = self.layout == PixelLayout::Gray8;
        let look = self.look;
        let (w, h) = (self.g.w, self.g.h);
        self.emissive.clear();
        let cam_z = pose.origin.z;
        let hill_col = if look.night {
            [3.0, 4.0, 6.0]
        } else {
            [70.0, 90.0, 80.0]
        };
        for y in 0..h {
            let yn = self.yn[y];
            // World z of the ray direction for this row (right has no z component).
            let dz = pose.down.z * yn + pose.fwd.z;
            let sky = if dz >= 0.0 {
                lerp3(look.sky_horizon, look.sky_top, clamp01(dz * 2.5))
            } else {
                look.sky_horizon
            };
            // Background ground distance for this row (camera z).
            let ground_z = if dz < -1e-4 {
                cam_z / -dz
            } else {
                f32::INFINITY
            };
            for x in 0..w {
                let i = y * w + x;
                let iz = self.g.iz[i];
                let mc = self.g.mc[i];
                let mat = (mc & 0xff) as u8;
                let col = [
                    ((mc >> 8) & 0xff) as f32,
                    ((mc >> 16) & 0xff) as f32,
                    (mc >> 24) as f32,
                ];
                let (z, xc, yc) = if iz > 0.0 {
                    let z = 1.0 / iz;
                    (z, self.xn[x] * z, yn * z)
                } else if let Some(&hz) =
                    self.hill.get(x).filter(|&&hz| dz < hz && ground_z > 500.0)
                {
                    // The ridge stands in front of the far ground and the sky.
                    put(
                        out,
                        i,
                        gray,
                        lerp3(hill_col, look.fog, 0.55 + 0.4 * (dz / hz).max(0.0)),
                    );
                    continue;
                } else if ground_z.is_finite() {
                    (ground_z, self.xn[x] * ground_z, yn * ground_z)
                } else {
                    put(out, i, gray, sky);
                    continue;
                };
                let mut albedo;
                let mut emit = [0.0f32; 3];
                let mut wet_refl = 0.0f32;
                match mat {
                    M_SKY => {
                        // Background ground: fields beyond the road.
                        let wp = pose.to_world(v3(xc, yc, z));
                        let gx = (wp.x as f64 + self.origin.0) as f32;
                        let gy = (wp.y as f64 + self.origin.1) as f32;
                        let n = self.section.patch(gx * 0.3, gy * 0.1);
                        albedo = if look.city {
                            [70.0, 68.0, 64.0]
                        } else {
                            [60.0 + 30.0 * n, 85.0 + 25.0 * n, 45.0]
                        };
                        if look.rain {
                            albedo = mul3(albedo, 0.7);
                        }
                    }
                    M_ROAD | M_JUNCTION | M_GUIDED | M_STUB => {
                        let a = self.g.attr[i];
                        // Ground footprint of the pixel (metres) and its inverse, without a divide.
                        let foot = z * self.inv_fx;
                        let ground = match mat {
                            M_JUNCTION => Ground::Crossing,
                            M_GUIDED => Ground::GuidedCrossing,
                            _ => Ground::Road,
                        };
                        let (alb, puddle) =
                            road_albedo(&self.section, ground, a[0], a[1], foot, look);
                        albedo = alb;
                        if look.rain {
                            // Wet asphalt mirrors the sky at grazing angles; puddles are mirrors.
                            wet_refl = if puddle {
                                0.75
                            } else {
                                0.12 + 0.35 * smoothstep(3.0, 60.0, z)
                            };
                        }
                    }
                    M_FACADE => {
                        let a = self.g.attr[i];
                        let (alb, e) = facade(col, a[0], a[1], mc, look);
                        albedo = alb;
                        emit = e;
                    }
                    M_GLASS => {
                        albedo = [col[0] * 0.3, col[1] * 0.3, col[2] * 0.35];
                        if !look.night {
                            wet_refl = 0.35;
                        }
                    }
                    M_EMIT => {
                        albedo = [0.0; 3];
                        emit = col;
                    }
                    M_LAMP => {
                        albedo = [0.0; 3];
                        emit = mul3(col, LAMP_GAIN);
                    }
                    M_SHADOW => {
                        albedo = col;
                    }
                    _ => albedo = col,
                }
                // Lighting: ambient, headlight cone, street-light pools.
                let mut light = look.ambient;
                let (head, f) = self.z_lut[index(z * Z_LUT_RES, Z_LUT_LEN - 1)];
                if look.night {
                    // Low beams: the cone (per column) times the fall-off with depth, cut off
                    // above about 2 m (the road itself is at height 0: no cut-off there).
                    let beam = if mat & ATTR_FLAG != 0 && mat != M_FACADE {
                        1.0
                    } else {
                        // Height of the point above the road (right has no z component).
                        let height = cam_z + pose.down.z * yc + pose.fwd.z * z;
                        1.0 - smoothstep(0.9, 2.4, height)
                    };
                    light += head * self.cone[x] * beam;
                    if look.city {
                        light += match mat {
                            M_ROAD => {
                                let a = self.g.attr[i];
                                self.lamp_pool(a[0], a[1])
                            }
                            M_BODY | M_GLASS | M_FLAT | M_SHADOW if !self.lamps.is_empty() => {
                                self.lamp_light(pose, xc, yc, z)
                            }
                            M_JUNCTION | M_GUIDED | M_STUB => 0.12,
                            _ => 0.04,
                        };
                    }
                }
                let mut c = [
                    albedo[0] * light + emit[0],
                    albedo[1] * light + emit[1],
                    albedo[2] * light + emit[2],
                ];
                if wet_refl > 0.0 {
                    // By day the wet road mirrors the grey sky; at night it mirrors darkness
                    // (puddles become black holes that swallow the lines).
                    let (refl, k) = if look.night {
                        ([3.0, 3.0, 4.0], 0.9)
                    } else {
                        (look.sky_horizon, 0.85)
                    };
                    c = lerp3(c, refl, wet_refl * k);
                }
                if is_emissive(mat) {
                    self.emissive.push((i as u32, c));
                }
                // Fog: contrast decays with distance towards the fog colour.

                let fogc = look.fog;
                put(
                    out,
                    i,
                    gray,
                    [
                        c[0] * f + fogc[0] * (1.0 - f),
                        c[1] * f + fogc[1] * (1.0 - f),
                        c[2] * f + fogc[2] * (1.0 - f),
                    ],
                );
            }
        }
        self.glow_and_reflections(out);
        if look.rain {
            self.streaks(tick, out);
        }
    }

    /// A distant ridge line above the horizon (highway), as an elevation per column.
    fn hills(&mut self, pose: &Pose) {
        let heading = pose.right.x.atan2(-pose.right.y);
        self.hill.clear();
        for &xn in &self.xn {
            let az = heading - xn.atan();
            let (c, s) = (az.cos() * 3.0, az.sin() * 3.0);
            let n = value_noise(c + 10.0, s + 10.0, 41) * 0.7
                + value_noise(c * 3.0 + 5.0, s * 3.0, 43) * 0.3;
            self.hill.push(0.008 + 0.07 * n * n);
        }
    }

    /// Street-light pools on the loop road from its (s, d): only lamps within 30 m along s.
    #[inline]
    fn lamp_pool(&self, s: f32, d: f32) -> f32 {
        let mut l = 0.0;
        // Lamps near the loop's seam are listed at both s and s +/- length, so no wrap here.
        for &(ls, ld) in &self.lamp_sd {
            let ds = s - ls;
            if ds.abs() < 30.0 {
                let dd = d - ld;
                l += self.lamp_lut[index(ds * ds + dd * dd, LAMP_LUT_LEN - 1)];
            }
        }
        l
    }

    /// Street-light pools (city night), from the pixel's position.
    #[inline]
    fn lamp_light(&self, pose: &Pose, xc: f32, yc: f32, z: f32) -> f32 {
        let wp = pose.to_world(v3(xc, yc, z));
        let dh = LAMP_HEIGHT - wp.z;
        let dh2 = dh * dh;
        let mut l = 0.0;
        for &(lx, ly) in &self.lamps {
            let dx = wp.x - lx;
            let dy = wp.y - ly;
            l += 40.0 / (30.0 + dx * dx + dy * dy + dh2);
        }
        l
    }

    /// Bloom around lights, and on wet roads their long reflections.
    fn glow_and_reflections(&mut self, out: &mut [u8]) {
        let gray = self.layout == PixelLayout::Gray8;
        let (w, h) = (self.g.w as i32, self.g.h as i32);
        let look = self.look;
        let scale = (h as f32 / 120.0).max(1.0);
        let emissive = std::mem::take(&mut self.emissive);
        for &(i, c) in &emissive {
            let (x, y) = ((i as i32) % w, (i as i32) / w);
            if look.night {
                // A plus-shaped halo: cheap, and reads as bloom at these sizes.
                let r = scale as i32;
                for k in 1..=r {
                    let kf = 0.18 / k as f32;
                    for (dx, dy) in [(k, 0), (-k, 0), (0, k), (0, -k)] {
                        let (px, py) = (x + dx, y + dy);
                        if px >= 0 && py >= 0 && px < w && py < h {
                            add(out, (py * w + px) as usize, gray, c, kf);
                        }
                    }
                }
            }
            // Reflections hang from the bottom edge of each light only (once per column).
            let below_is_light =
                y + 1 < h && is_emissive((self.g.mc[(i as usize) + w as usize] & 0xff) as u8);
            if look.rain && !below_is_light {
                let iz = self.g.iz[i as usize];
                let len = ((12.0 * scale) * (iz * 25.0).clamp(0.2, 1.5)) as i32;
                for k in 1..len {
                    let py = y + k;
                    if py >= h {
                        break;
                    }
                    let j = (py * w + x) as usize;
                    let m = (self.g.mc[j] & 0xff) as u8;
                    if m != M_ROAD && m != M_JUNCTION && m != M_GUIDED {
                        continue;
                    }
                    let f = (1.0 - k as f32 / len as f32) * if look.night { 0.35 } else { 0.12 };
                    add(out, j, gray, c, f);
                }
            }
        }
        self.emissive = emissive;
    }

    /// Rain streaks: short slanted bright lines, a fresh set every tick.
    fn streaks(&mut self, tick: u64, out: &mut [u8]) {
        let gray = self.layout == PixelLayout::Gray8;
        let (w, h) = (self.g.w as i32, self.g.h as i32);
        let mut rng = Rng::new(self.seed.wrapping_mul(31).wrapping_add(tick));
        let n = (w * h) / 260;
        let len = (h as f32 * 0.07).max(4.0);
        let amount = if self.look.night { STREAK_NIGHT } else { 38.0 };
        for _ in 0..n {
            let x0 = rng.range(0.0, w as f32);
            let y0 = rng.range(-len, h as f32);
            let l = len * rng.range(0.5, 1.2);
            let steps = l as i32;
            for k in 0..steps {
                let t = k as f32;
                let (px, py) = ((x0 + 0.25 * t) as i32, (y0 + t) as i32);
                if px < 0 || py < 0 || px >= w || py >= h {
                    continue;
                }
                let a = (amount * (1.0 - (2.0 * t / l - 1.0).abs())) as u8;
                let i = (py * w + px) as usize;
                if gray {
                    out[i] = out[i].saturating_add(a);
                } else {
                    for o in &mut out[i * 3..i * 3 + 3] {
                        *o = o.saturating_add(a);
                    }
                }
            }
        }
    }
}

/// Gray value of a colour (the weights `put` uses).
#[inline]
fn luma(c: [f32; 3]) -> f32 {
    0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
}

/// Writes a shaded pixel (gray = 0.299 R + 0.587 G + 0.114 B, as the ONNX metadata says).
#[inline]
fn put(out: &mut [u8], i: usize, gray: bool, c: [f32; 3]) {
    if gray {
        out[i] = to_u8(0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]);
    } else if let Some(o) = out.get_mut(i * 3..i * 3 + 3) {
        o[0] = to_u8(c[0]);
        o[1] = to_u8(c[1]);
        o[2] = to_u8(c[2]);
    }
}

/// Clamps to [0, 255] and converts. `as u8` on a float is a saturating cast with NaN checks,
/// which costs several instructions per channel in the hottest loop; after the clamp those
/// checks are moot.
#[inline]
#[allow(clippy::manual_clamp)] // `clamp` keeps NaN; `max`/`min` drop it, which the cast relies on
fn to_u8(x: f32) -> u8 {
    let y = x.max(0.0).min(255.0);
    // SAFETY: `max`/`min` return the non-NaN operand, so `y` is finite and within [0, 255],
    // which `i32` represents exactly.
    unsafe { y.to_int_unchecked::<i32>() as u8 }
}

/// Adds light `c * k` to a written pixel, saturating.
#[inline]
fn add(out: &mut [u8], i: usize, gray: bool, c: [f32; 3], k: f32) {
    if gray {
        let v = out[i] as f32 + (0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]) * k;
        out[i] = v.clamp(0.0, 255.0) as u8;
    } else {
        for ch in 0..3 {
            let v = out[i * 3 + ch] as f32 + c[ch] * k;
            out[i * 3 + ch] = v.clamp(0.0, 255.0) as u8;
        }
    }
}

/// Fractional part in [0, 1) (floor-based; no libm call).
#[inline]
fn frac(x: f32) -> f32 {
    x - ffloor(x)
}

/// Fog transmission at `t` = distance / visibility.
fn fog(t: f32) -> f32 {
    1.0 / (1.0 + t + 0.5 * t * t)
}

#[inline]
fn lerp3(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

#[inline]
fn mul3(a: [f32; 3], k: f32) -> [f32; 3] {
    [a[0] * k, a[1] * k, a[2] * k]
}

/// Which kind of road surface a pixel of the loop's road lies on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Ground {
    /// The loop's road with its section (`s` along the loop).
    Road,
    /// Inside a crossing: plain asphalt, a zebra at the entry (`s` from the crossing's start).
    Crossing,
    /// Inside a crossing where the loop turns: as `Crossing`, and the lane markings go on as
    /// dashed guide lines along the turn.
    GuidedCrossing,
}

/// Guide lines through a turning crossing: dash length and period (metres), after the zebra.
const GUIDE_DASH: (f32, f32) = (1.5, 3.0);
/// Where the guide lines begin (`s` from the crossing's start): past the zebra (1..4 m).
const GUIDE_FROM_S: f32 = 5.0;

/// Ground albedo of the road at Frenet (s, d), with box-filtered lines so that distant
/// markings fade instead of flickering. Returns (albedo, is_puddle).
#[inline]
fn road_albedo(
    sec: &Section,
    ground: Ground,
    s: f32,
    d: f32,
    foot: f32,
    look: Look,
) -> ([f32; 3], bool) {
    let cell = sec.cell(d);
    let junction = ground != Ground::Road;
    let surface = if junction {
        Surface::Asphalt
    } else {
        sec.surface[cell]
    };
    // Fine grain only where it is larger than a pixel (farther it would only alias).
    let grain = if foot < 0.05 {
        // One multiply-xorshift hash of the 10 cm cell: cheap, and plenty for grain.
        let h = ((s * 10.0) as i32 as u32).wrapping_mul(0x9E37_79B1)
            ^ ((d * 10.0) as i32 as u32).wrapping_mul(0x85EB_CA77);
        let h = h.wrapping_mul(0xC2B2_AE3D);
        ((h >> 16) as f32 * (1.0 / 65536.0) - 0.5) * 0.5
    } else {
        0.0
    };
    let mut c = match surface {
        Surface::Asphalt => {
            let v = 88.0 + 14.0 * sec.patch(s, d) + 10.0 * grain;
            [v, v, v + 2.0]
        }
        Surface::Parking => [98.0 + 8.0 * grain, 98.0 + 8.0 * grain, 100.0],
        Surface::Sidewalk => {
            let tile = if frac(s * 0.8) < 0.06 || frac(d * 0.8) < 0.06 {
                0.8
            } else {
                1.0
            };
            let v = (150.0 + 10.0 * grain) * tile;
            [v, v * 0.97, v * 0.93]
        }
        Surface::Kerb => [175.0, 175.0, 170.0],
        Surface::Grass => [60.0 + 12.0 * grain, 95.0 + 12.0 * grain, 45.0],
        Surface::Gravel => [120.0 + 20.0 * grain, 112.0 + 20.0 * grain, 100.0],
    };
    let mut puddle = false;
    if look.rain && (surface == Surface::Asphalt || surface == Surface::Parking) {
        c = mul3(c, 0.55);
        // Bilinear so puddle edges are smooth curves, not cells.
        puddle = sec.puddle(s, d) > 0.64;
    }
    if puddle {
        return (c, true);
    }
    let paint = if look.rain { 0.75 } else { 1.0 };
    if junction {
        // Zebra crossings at the crossing's entry.
        if (1.0..4.0).contains(&s) && d.abs() < 3.4 && frac(d) < 0.5 {
            c = lerp3(c, [215.0, 215.0, 210.0], 0.9 * paint);
        }
        if ground == Ground::Crossing || s < GUIDE_FROM_S {
            return (c, false);
        }
    }
    let mi = sec.nearest[cell];
    if let Some(m) = sec.markings.get(mi as usize) {
        let half = m.half_width;
        let dist = (d - m.d).abs();
        // Coverage of the line within the pixel's footprint (box filter).
        let fw = foot.max(0.02);
        let inv_fw = 1.0 / fw;
        let cover = clamp01((half + 0.5 * fw - dist) * inv_fw).min(clamp01(2.0 * half * inv_fw));
        if cover > 0.0 {
            let on = if junction {
                let (len, period) = GUIDE_DASH;
                frac(s * (1.0 / period)) * period < len
            } else {
                match m.dash {
                    None => true,
                    Some((len, period)) => frac(s * sec.inv_period[mi as usize]) * period < len,
                }
            };
            if on {
                let paintc = if m.yellow {
                    [220.0, 180.0, 40.0]
                } else {
                    [225.0, 225.0, 220.0]
                };
                c = lerp3(c, paintc, cover * paint);
            }
        }
    }
    (c, false)
}

/// Building facade: a window grid (lit at random at night) over a ground-floor band.
fn facade(col: [f32; 3], u: f32, v: f32, mc: u32, look: Look) -> ([f32; 3], [f32; 3]) {
    let salt = mc >> 8;
    const INV_CELL: f32 = 1.0 / 3.2;
    let cu = ffloor(u * INV_CELL);
    let cv = ffloor(v * INV_CELL);
    let fu = u * INV_CELL - cu;
    let fv = v * INV_CELL - cv;
    let window = v > 3.5 && (0.2..0.8).contains(&fu) && (0.3..0.8).contains(&fv);
    if window {
        let lit = look.night && hash2(cu as i32, cv as i32, salt) > 0.6;
        if lit {
            return ([0.0; 3], [210.0, 180.0, 110.0]);
        }
        return ([40.0, 48.0, 60.0], [0.0; 3]);
    }
    if v < 3.2
        && look.night
        && frac(u / 9.0) < 0.7
        && v > 0.4
        && v < 2.8
        && hash2(cu as i32, -1, salt) > 0.5
    {
        // Lit shop window on the ground floor.
        return ([0.0; 3], [170.0, 160.0, 140.0]);
    }
    (col, [0.0; 3])
}

struct SceneBuilder {
    pose: Pose,
    origin: (f64, f64),
    tris: Vec<Tri>,
    look: Look,
}

impl SceneBuilder {
    #[inline]
    fn local(&self, p: (f64, f64), z: f32) -> V3 {
        v3(
            (p.0 - self.origin.0) as f32,
            (p.1 - self.origin.1) as f32,
            z,
        )
    }

    /// Pushes a quad (corners in order) in world-local coordinates.
    fn quad(&mut self, q: [V3; 4], a: [[f32; 2]; 4], mc: u32, id: u16) {
        let c = q.map(|p| self.pose.to_cam(p));
        if c.iter().all(|p| p.z < crate::raster::NEAR) {
            return;
        }
        self.tris.push(Tri {
            p: [c[0], c[1], c[2]],
            a: [a[0], a[1], a[2]],
            mc,
            id,
        });
        self.tris.push(Tri {
            p: [c[0], c[2], c[3]],
            a: [a[0], a[2], a[3]],
            mc,
            id,
        });
    }

    fn face_shade(&self, n: V3) -> f32 {
        if self.look.night {
            1.0
        } else if self.look.rain {
            0.8 + 0.2 * n.dot(SUN).max(0.0)
        } else {
            0.55 + 0.6 * n.dot(SUN).max(0.0)
        }
    }

    fn road(&mut self, road: &RoadNet, s_ego: f64) {
        // Slice positions: dense near the camera, sparse far away, dense in tight curves, and
        // split exactly at crossing boundaries.
        let mut xs = Vec::with_capacity(128);
        let mut x = -8.0f64;
        while x < self.look.view_m {
            xs.push(x);
            let k = road
                .curvature_at(s_ego + x)
                .abs()
                .max(road.curvature_at(s_ego + x + 2.0).abs());
            let mut step = (0.6 + 0.07 * x.max(0.0)).min(12.0);
            if k > 1e-5 {
                step = step.min((0.3 / k).sqrt()).max(0.5);
            }
            x += step;
        }
        xs.push(self.look.view_m);
        for j in &road.junctions {
            for b in [j.s0, j.s1] {
                let r = road.s_dist(s_ego, b);
                if r > -8.0 && r < self.look.view_m {
                    xs.push(r);
                }
            }
        }
        xs.sort_by(|a, b| a.total_cmp(b));
        xs.dedup_by(|a, b| (*a - *b).abs() < 0.05);
        let (d0, d1) = (road.d_min as f64, road.d_max as f64);
        for w in xs.windows(2) {
            let (a, b) = (s_ego + w[0], s_ego + w[1]);
            let mid = 0.5 * (a + b);
            let junction = road.junction_at(mid);
            let (mat, sa, sb) = match junction {
                Some(j) => {
                    let r0 = road.s_dist(j.s0, a) as f32;
                    let mat = if j.guided { M_GUIDED } else { M_JUNCTION };
                    (mat, r0, r0 + (b - a) as f32)
                }
                None => (
                    M_ROAD,
                    road.wrap(a) as f32,
                    road.wrap(a) as f32 + (b - a) as f32,
                ),
            };
            let q = [
                self.local(road.pos(a, d0), 0.0),
                self.local(road.pos(b, d0), 0.0),
                self.local(road.pos(b, d1), 0.0),
                self.local(road.pos(a, d1), 0.0),
            ];
            let at = [
                [sa, d0 as f32],
                [sb, d0 as f32],
                [sb, d1 as f32],
                [sa, d1 as f32],
            ];
            self.quad(q, at, pack(mat, [0; 3]), 0);
        }
    }

    fn junctions(&mut self, road: &RoadNet, s_ego: f64) {
        let road_half = road.d_max as f64;
        for j in &road.junctions {
            let half = j.half;
            let r = road.s_dist(s_ego, 0.5 * (j.s0 + j.s1));
            if r < -60.0 || r > self.look.view_m + 60.0 {
                continue;
            }
            let (c, ax) = (j.centre, j.axis);
            let (u, n) = ((ax.cos(), ax.sin()), (-ax.sin(), ax.cos()));
            let p = |a: f64, b: f64| (c.0 + u.0 * a + n.0 * b, c.1 + u.1 * a + n.1 * b);
            let q = [
                self.local(p(-half, -half), -0.02),
                self.local(p(half, -half), -0.02),
                self.local(p(half, half), -0.02),
                self.local(p(-half, half), -0.02),
            ];
            let hf = half as f32;
            self.quad(
                q,
                [
                    [100.0 - hf, -hf],
                    [100.0 + hf, -hf],
                    [100.0 + hf, hf],
                    [100.0 - hf, hf],
                ],
                pack(M_JUNCTION, [0; 3]),
                0,
            );
            for &arm in &j.arms {
                let (au, an) = ((arm.cos(), arm.sin()), (-arm.sin(), arm.cos()));
                let p = |a: f64, b: f64| (c.0 + au.0 * a + an.0 * b, c.1 + au.1 * a + an.1 * b);
                let mut a = half;
                while a < half + 80.0 {
                    let b = a + 20.0;
                    let q = [
                        self.local(p(a, -road_half), -0.02),
                        self.local(p(b, -road_half), -0.02),
                        self.local(p(b, road_half), -0.02),
                        self.local(p(a, road_half), -0.02),
                    ];
                    // The stub's s starts where its zebra would be (0 at the square's edge).
                    let (sa, sb) = ((a - half) as f32, (b - half) as f32);
                    let h = road_half as f32;
                    self.quad(
                        q,
                        [[sa, -h], [sb, -h], [sb, h], [sa, h]],
                        pack(M_STUB, [0; 3]),
                        0,
                    );
                    a = b;
                }
            }
        }
    }

    fn buildings(&mut self, road: &RoadNet, s_ego: f64) {
        for b in &road.buildings {
            let r = road.s_dist(s_ego, b.s);
            if r < -40.0 || r > self.look.view_m {
                continue;
            }
            let salt = b.salt & 0xff_ffff;
            let h = b.height;
            let c = b
                .corners
                .map(|(x, y)| self.local((x as f64, y as f64), 0.0));
            // Walls (outward normals from a counter-clockwise footprint) facing the camera.
            let cam = self.pose.origin;
            for k in 0..4 {
                let (p, q) = (c[k], c[(k + 1) % 4]);
                let e = q - p;
                let n = v3(e.y, -e.x, 0.0) * (1.0 / e.len().max(1e-3));
                if n.dot(cam - p) <= 0.0 {
                    continue;
                }
                let shade = self.face_shade(n);
                let col = [
                    (b.albedo[0] as f32 * shade).min(255.0) as u8,
                    (b.albedo[1] as f32 * shade).min(255.0) as u8,
                    (b.albedo[2] as f32 * shade).min(255.0) as u8,
                ];
                // Colour in the packed word; salt keyed into the window hash via the colour bits.
                let mc = pack(M_FACADE, col) ^ ((salt & 0x7) << 8);
                let len = e.len();
                self.quad(
                    [p, q, v3(q.x, q.y, h), v3(p.x, p.y, h)],
                    [[0.0, 0.0], [len, 0.0], [len, h], [0.0, h]],
                    mc,
                    0,
                );
            }
            if cam.z > h {
                let roof = [c[0], c[1], c[2], c[3]].map(|p| v3(p.x, p.y, h));
                self.quad(roof, [[0.0; 2]; 4], pack(M_FLAT, [90, 88, 85]), 0);
            }
        }
    }

    fn lamps(&mut self, road: &RoadNet, s_ego: f64) {
        for l in &road.lamps {
            let r = road.s_dist(s_ego, l.s);
            if r < -10.0 || r > self.look.view_m.min(150.0) {
                continue;
            }
            let foot = self.local((l.foot.0 as f64, l.foot.1 as f64), 0.0);
            let head = self.local((l.head.0 as f64, l.head.1 as f64), 0.0);
            let h = road.heading_at(l.s);
            let t = v3(h.cos() as f32, h.sin() as f32, 0.0) * 0.12;
            let pole = [0.0f32, LAMP_HEIGHT];
            let pc = pack(M_FLAT, [70, 72, 75]);
            self.quad(
                [
                    foot - t,
                    foot + t,
                    v3(foot.x + t.x, foot.y + t.y, pole[1]),
                    v3(foot.x - t.x, foot.y - t.y, pole[1]),
                ],
                [[0.0; 2]; 4],
                pc,
                0,
            );
            let up = v3(0.0, 0.0, 0.12);
            let a0 = v3(foot.x, foot.y, LAMP_HEIGHT);
            let a1 = v3(head.x, head.y, LAMP_HEIGHT);
            self.quad([a0, a1, a1 + up, a0 + up], [[0.0; 2]; 4], pc, 0);
            let lamp = if self.look.night {
                pack(M_EMIT, [255, 230, 170])
            } else {
                pack(M_FLAT, [200, 200, 195])
            };
            let half = t * 3.0;
            let hz = LAMP_HEIGHT - 0.05;
            self.quad(
                [
                    v3(head.x - half.x, head.y - half.y, hz - 0.25),
                    v3(head.x + half.x, head.y + half.y, hz - 0.25),
                    v3(head.x + half.x, head.y + half.y, hz),
                    v3(head.x - half.x, head.y - half.y, hz),
                ],
                [[0.0; 2]; 4],
                lamp,
                0,
            );
        }
    }

    fn trees(&mut self, road: &RoadNet, s_ego: f64) {
        let view = self.look.view_m.min(260.0);
        let trunk = pack(M_FLAT, [70, 55, 40]);
        for t in &road.trees {
            let r = road.s_dist(s_ego, t.s);
            if r < -15.0 || r > view {
                continue;
            }
            let c = self.local((t.pos.0 as f64, t.pos.1 as f64), 0.0);
            // Canopies turned 45 degrees to the road read less like boxes.
            let h = road.heading_at(t.s) + std::f64::consts::FRAC_PI_4;
            let fwd = v3(h.cos() as f32, h.sin() as f32, 0.0);
            let left = v3(-fwd.y, fwd.x, 0.0);
            let k = 0.18;
            self.boxx(
                c,
                fwd,
                left,
                (-k, k),
                (-k, k),
                (0.0, t.height * 0.4),
                [trunk; 5],
                0,
            );
            let rr = t.radius;
            let leaves = pack(M_FLAT, t.green);
            self.boxx(
                c,
                fwd,
                left,
                (-rr, rr),
                (-rr, rr),
                (t.height * 0.35, t.height),
                [leaves; 5],
                0,
            );
        }
    }

    fn rails(&mut self, road: &RoadNet, s_ego: f64) {
        let mut x = -6.0f64;
        let view = self.look.view_m.min(250.0);
        let col = pack(
            M_FLAT,
            if self.look.night {
                [150, 150, 150]
            } else {
                [165, 168, 170]
            },
        );
        let post = pack(M_FLAT, [90, 90, 92]);
        while x < view {
            let step = (2.0 + 0.08 * x.max(0.0)).min(16.0);
            let (a, b) = (s_ego + x, s_ego + x + step);
            for &d in &road.rails {
                let d = d as f64;
                let p0 = self.local(road.pos(a, d), 0.0);
                let p1 = self.local(road.pos(b, d), 0.0);
                self.quad(
                    [
                        v3(p0.x, p0.y, 0.45),
                        v3(p1.x, p1.y, 0.45),
                        v3(p1.x, p1.y, 0.78),
                        v3(p0.x, p0.y, 0.78),
                    ],
                    [[0.0; 2]; 4],
                    col,
                    0,
                );
                if x < 60.0 {
                    // Posts every 4 m near the camera.
                    let mut sp = (a / 4.0).ceil() * 4.0;
                    while sp < b {
                        let q0 = self.local(road.pos(sp, d), 0.0);
                        let q1 = self.local(road.pos(sp + 0.15, d), 0.0);
                        self.quad(
                            [q0, q1, v3(q1.x, q1.y, 0.5), v3(q0.x, q0.y, 0.5)],
                            [[0.0; 2]; 4],
                            post,
                            0,
                        );
                        sp += 4.0;
                    }
                }
            }
            x += step;
        }
    }

    /// A box with per-face colours; only faces that face the camera are emitted.
    #[allow(clippy::too_many_arguments)]
    fn boxx(
        &mut self,
        c: V3,
        fwd: V3,
        left: V3,
        l: (f32, f32),
        w: (f32, f32),
        z: (f32, f32),
        mats: [u32; 5],
        id: u16,
    ) {
        // Faces: front (+fwd), back (-fwd), left (+left), right (-left), top.
        let up = v3(0.0, 0.0, 1.0);
        let p = |a: f32, b: f32, h: f32| c + fwd * a + left * b + up * h;
        let cam = self.pose.origin;
        let faces: [(V3, [V3; 4]); 5] = [
            (
                fwd,
                [
                    p(l.1, w.0, z.0),
                    p(l.1, w.1, z.0),
                    p(l.1, w.1, z.1),
                    p(l.1, w.0, z.1),
                ],
            ),
            (
                fwd * -1.0,
                [
                    p(l.0, w.1, z.0),
                    p(l.0, w.0, z.0),
                    p(l.0, w.0, z.1),
                    p(l.0, w.1, z.1),
                ],
            ),
            (
                left,
                [
                    p(l.1, w.1, z.0),
                    p(l.0, w.1, z.0),
                    p(l.0, w.1, z.1),
                    p(l.1, w.1, z.1),
                ],
            ),
            (
                left * -1.0,
                [
                    p(l.0, w.0, z.0),
                    p(l.1, w.0, z.0),
                    p(l.1, w.0, z.1),
                    p(l.0, w.0, z.1),
                ],
            ),
            (
                up,
                [
                    p(l.0, w.0, z.1),
                    p(l.1, w.0, z.1),
                    p(l.1, w.1, z.1),
                    p(l.0, w.1, z.1),
                ],
            ),
        ];
        for (k, (n, q)) in faces.iter().enumerate() {
            if n.dot(cam - q[0]) <= 0.0 {
                continue;
            }
            let mc = mats[k];
            let mat = (mc & 0xff) as u8;
            let mc = if mat == M_BODY || mat == M_FLAT || mat == M_GLASS {
                let s = self.face_shade(*n);
                let col = [
                    ((mc >> 8) & 0xff) as f32 * s,
                    ((mc >> 16) & 0xff) as f32 * s,
                    (mc >> 24) as f32 * s,
                ];
                pack(mat, col.map(|x| x.min(255.0) as u8))
            } else {
                mc
            };
            self.quad(*q, [[0.0; 2]; 4], mc, id);
        }
    }

    fn vehicle(&mut self, road: &RoadNet, v: &Vehicle) {
        let ((x, y), h) = vehicle_pose(road, v);
        let c = self.local((x, y), 0.0);
        let fwd = v3(h.cos() as f32, h.sin() as f32, 0.0);
        let left = v3(-fwd.y, fwd.x, 0.0);
        let (hl, hw) = (0.5 * v.length, 0.5 * v.width);
        let body = pack(M_BODY, v.colour);
        let dark = pack(M_FLAT, [25, 25, 28]);
        let glass = pack(M_GLASS, [110, 130, 150]);
        let night = self.look.night;
        let id = v.id;
        // Shadow underneath by day.
        if !night {
            let k = if self.look.rain { 0.15 } else { 0.5 };
            let off = v3(-SUN.x, -SUN.y, 0.0) * k;
            let p = |a: f32, b: f32| c + off + fwd * a + left * b + v3(0.0, 0.0, 0.02);
            let sh = pack(
                M_SHADOW,
                if self.look.rain {
                    [30, 30, 32]
                } else {
                    [38, 38, 42]
                },
            );
            self.quad(
                [
                    p(-hl - 0.1, -hw - 0.1),
                    p(hl + 0.1, -hw - 0.1),
                    p(hl + 0.1, hw + 0.1),
                    p(-hl - 0.1, hw + 0.1),
                ],
                [[0.0; 2]; 4],
                sh,
                0,
            );
        }
        // Wheels/underbody.
        self.boxx(
            c,
            fwd,
            left,
            (-hl + 0.35, hl - 0.35),
            (-hw + 0.05, hw - 0.05),
            (0.0, 0.35),
            [dark; 5],
            id,
        );
        let tail_col = if v.braking {
            [255, 40, 30]
        } else if night {
            [190, 20, 15]
        } else {
            [150, 25, 20]
        };
        let tail = if night {
            pack(M_LAMP, tail_col)
        } else if v.braking {
            pack(M_EMIT, tail_col)
        } else {
            pack(M_FLAT, tail_col)
        };
        let head = if night {
            pack(M_EMIT, [255, 250, 225])
        } else {
            pack(M_FLAT, [215, 215, 205])
        };
        let z_lights = match v.category {
            Category::Truck => {
                let cab_len = 2.3f32;
                let trailer_h = v.height;
                // Trailer then cab.
                let tcol = pack(
                    M_BODY,
                    [
                        v.colour[0].max(150),
                        v.colour[1].max(150),
                        v.colour[2].max(150),
                    ],
                );
                self.boxx(
                    c,
                    fwd,
                    left,
                    (-hl, hl - cab_len - 0.3),
                    (-hw, hw),
                    (0.9, trailer_h),
                    [tcol; 5],
                    id,
                );
                self.boxx(
                    c,
                    fwd,
                    left,
                    (-hl, hl - cab_len - 0.3),
                    (-hw + 0.2, hw - 0.2),
                    (0.35, 0.9),
                    [dark; 5],
                    id,
                );
                self.boxx(
                    c,
                    fwd,
                    left,
                    (hl - cab_len, hl),
                    (-hw, hw),
                    (0.35, 2.0),
                    [body; 5],
                    id,
                );
                self.boxx(
                    c,
                    fwd,
                    left,
                    (hl - cab_len + 0.3, hl - 0.05),
                    (-hw + 0.08, hw - 0.08),
                    (2.0, 2.9),
                    [glass, body, glass, glass, body],
                    id,
                );
                (0.55, 0.85)
            }
            Category::Car => {
                let hb = 0.35 + 0.45 * (v.height - 0.35);
                self.boxx(
                    c,
                    fwd,
                    left,
                    (-hl, hl),
                    (-hw, hw),
                    (0.35, hb),
                    [body; 5],
                    id,
                );
                let van = v.height > 1.9;
                let (c0, c1) = if van {
                    (-hl + 0.1, hl - 1.0)
                } else {
                    (-hl + 0.25 * v.length, hl - 0.35 * v.length)
                };
                self.boxx(
                    c,
                    fwd,
                    left,
                    (c0, c1),
                    (-hw + 0.12, hw - 0.12),
                    (hb, v.height),
                    [glass, glass, glass, glass, body],
                    id,
                );
                (hb - 0.22, hb - 0.05)
            }
        };
        // Tail lights (rear face) and headlights (front face), facing the camera only.
        let cam = self.pose.origin;
        let rear = c - fwd * (hl + 0.02);
        let front = c + fwd * (hl + 0.02);
        let lw = if v.category == Category::Truck {
            0.3
        } else {
            0.38
        };
        for (centre, n, mc) in [(rear, fwd * -1.0, tail), (front, fwd, head)] {
            if n.dot(cam - centre) <= 0.0 {
                continue;
            }
            for side in [-1.0f32, 1.0] {
                let b0 = side * (hw - 0.12);
                let b1 = side * (hw - 0.12 - lw);
                let p = |b: f32, z: f32| centre + left * b + v3(0.0, 0.0, z);
                let q = if side > 0.0 {
                    [
                        p(b1, z_lights.0),
                        p(b0, z_lights.0),
                        p(b0, z_lights.1),
                        p(b1, z_lights.1),
                    ]
                } else {
                    [
                        p(b0, z_lights.0),
                        p(b1, z_lights.0),
                        p(b1, z_lights.1),
                        p(b0, z_lights.1),
                    ]
                };
                self.quad(q, [[0.0; 2]; 4], mc, id);
            }
        }
    }

    /// The ego's own hood at the bottom of the view, as in a game's hood camera.
    fn hood(&mut self) {
        let pose = self.pose;
        let cam = pose.origin;
        // Nearly horizontal plane 0.6 m below the camera, reaching 1.3 m ahead: a thin strip
        // at the bottom of the frame.
        let f = v3(-pose.right.y, pose.right.x, 0.0);
        let r = pose.right;
        let z = cam.z - 0.6;
        let p = |a: f32, b: f32, dz: f32| {
            v3(cam.x + f.x * a + r.x * b, cam.y + f.y * a + r.y * b, z + dz)
        };
        let col = if self.look.night {
            [14, 16, 22]
        } else {
            [32, 45, 80]
        };
        let mc = pack(M_BODY, col);
        self.quad(
            [
                p(-0.5, -1.0, 0.0),
                p(-0.5, 1.0, 0.0),
                p(1.3, 0.85, -0.05),
                p(1.3, -0.85, -0.05),
            ],
            [[0.0; 2]; 4],
            mc,
            0,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixel_conversion_saturates_and_drops_nan() {
        assert_eq!(to_u8(f32::NAN), 0);
        assert_eq!(to_u8(-5.0), 0);
        assert_eq!(to_u8(300.0), 255);
        assert_eq!(to_u8(127.9), 127);
        let mut out = [0u8; 3];
        put(&mut out, 0, false, [f32::INFINITY, f32::NAN, 10.0]);
        assert_eq!(out, [255, 0, 10]);
    }

    /// One car `gap` m (bumper to bumper) ahead in the ego lane, nothing else on the road,
    /// rendered once. Returns the renderer (for its G-buffer), the frame, the labels and the
    /// car's id.
    fn lone_car(
        cond: &str,
        gap: f64,
        braking: bool,
        camera: crate::CameraConfig,
    ) -> (Renderer, Vec<u8>, Vec<VehicleTruth>, u16) {
        let mut cfg = WorldConfig::new(7, cond.parse().expect("condition"));
        cfg.camera = camera;
        let road = RoadNet::generate(cfg.condition.road, cfg.seed);
        let lane = road.lanes[road.ego_lane];
        let ego = Ego::new(5.0, lane.d as f64, 14.0, 18.0);
        let mut traffic = Traffic::new(&road, cfg.seed, 1.0, crate::Scenario::Free, 18.0, 5.0);
        let mut v = traffic
            .vehicles
            .iter()
            .find(|v| v.category == Category::Car && !v.parked && v.height < 1.9)
            .cloned()
            .expect("a car");
        v.s = ego.s + gap + 0.5 * (crate::ego::EGO_LENGTH_M + v.length) as f64;
        v.d = lane.d as f64;
        v.lane = Some(road.ego_lane);
        v.dir = lane.dir;
        v.braking = braking;
        v.behaviour = crate::traffic::Behaviour::Cruise;
        let id = v.id;
        traffic.vehicles = vec![v];
        let mut r = Renderer::new(&cfg);
        let mut out = vec![0u8; cfg.camera.frame_bytes()];
        let truth = r.render(&cfg, &road, &traffic, &ego, 0.0, 0, &mut out);
        (r, out, truth, id)
    }

    fn mean(v: &[u8]) -> f32 {
        v.iter().map(|&x| x as f32).sum::<f32>() / v.len().max(1) as f32
    }

    /// Gray levels of the car's light pixels, its body and the road in the rows it covers.
    fn tail_body_road(r: &Renderer, out: &[u8], id: u16) -> (Vec<u8>, Vec<u8>, Vec<u8>) {
        let (mut tail, mut body, mut road) = (Vec::new(), Vec::new(), Vec::new());
        let w = r.g.w;
        let rows: Vec<usize> = (0..r.g.id.len())
            .filter(|&i| r.g.id[i] == id)
            .map(|i| i / w)
            .collect();
        let (y0, y1) = (rows.iter().min().copied(), rows.iter().max().copied());
        for (i, &px) in out.iter().enumerate().take(r.g.id.len()) {
            let mat = (r.g.mc[i] & 0xff) as u8;
            if r.g.id[i] == id {
                if is_emissive(mat) {
                    tail.push(px);
                } else if mat == M_BODY {
                    body.push(px);
                }
            } else if mat == M_ROAD
                && y0.is_some_and(|y0| i / w >= y0)
                && y1.is_some_and(|y1| i / w <= y1 + 2)
            {
                road.push(px);
            }
        }
        (tail, body, road)
    }

    #[test]
    fn night_tail_lights_outshine_the_car_and_the_road() {
        for (cond, gaps, floor) in [
            ("highway-night-clear", [10.0, 20.0, 30.0], 140.0),
            ("city-night-clear", [10.0, 20.0, 30.0], 140.0),
            ("highway-night-rain", [8.0, 12.0, 16.0], 110.0),
        ] {
            for gap in gaps {
                let (r, out, _, id) = lone_car(cond, gap, false, Default::default());
                let (tail, body, road) = tail_body_road(&r, &out, id);
                let (t, b, g) = (mean(&tail), mean(&body), mean(&road));
                let max = tail.iter().copied().max().unwrap_or(0);
                eprintln!(
                    "{cond} {gap} m: tail mean {t:.0} max {max} ({} px), body {b:.0}, road {g:.0}",
                    tail.len()
                );
                assert!(!tail.is_empty(), "{cond} {gap} m: no tail-light pixels");
                assert!(t > floor, "{cond} {gap} m: tail lights {t:.0} <= {floor}");
                assert!(
                    t > b + 60.0 && t > g + 60.0,
                    "{cond} {gap} m: {t:.0} / {b:.0} / {g:.0}"
                );
                let (rb, outb, _, idb) = lone_car(cond, gap, true, Default::default());
                let tb = mean(&tail_body_road(&rb, &outb, idb).0);
                // Brighter still, unless both have saturated close up.
                assert!(
                    tb > t + 15.0 || (tb >= 250.0 && tb >= t),
                    "{cond} {gap} m: brake {tb:.0} vs tail {t:.0}"
                );
            }
        }
        // The lights fade with the fog: the same car is dimmer further away in the rain.
        let (r, out, _, id) = lone_car("highway-night-rain", 40.0, false, Default::default());
        let far = mean(&tail_body_road(&r, &out, id).0);
        let (r, out, _, id) = lone_car("highway-night-rain", 10.0, false, Default::default());
        let near = mean(&tail_body_road(&r, &out, id).0);
        assert!(
            far < near - 30.0,
            "rain fog: {far:.0} at 40 m vs {near:.0} at 10 m"
        );
    }

    #[test]
    fn night_labels_end_where_the_fog_swallows_the_lights() {
        // A large camera, so the far car still covers plenty of pixels: it is the fog rule,
        // not the 8-pixel minimum, that drops it.
        let cam = crate::CameraConfig {
            width: 640,
            height: 480,
            ..Default::default()
        };
        // Where (L - fog) * fog(z / visibility) falls to NIGHT_MIN_CONTRAST for a tail light
        // in the night rain (visibility 45 m), about 125 m from the camera.
        for (cond, gap, labelled) in [
            ("highway-night-rain", 40.0, true),
            ("highway-night-rain", 100.0, true),
            ("highway-night-rain", 150.0, false),
            ("highway-night-rain", 200.0, false),
            ("highway-night-clear", 150.0, true),
            ("highway-night-clear", 200.0, true),
            // By day the rule is unchanged: exp(-gap / 55 m) >= 0.12, gap <= 116 m.
            ("highway-day-rain", 100.0, true),
            ("highway-day-rain", 150.0, false),
        ] {
            let (r, _, truth, id) = lone_car(cond, gap, false, cam);
            let px = r.g.id.iter().filter(|&&i| i == id).count();
            let lc = r.light_contrast.get(id as usize).copied().unwrap_or(0.0);
            eprintln!(
                "{cond} {gap} m: {px} px, light contrast {lc:.1}, {} labels",
                truth.len()
            );
            assert!(px >= 20, "{cond} {gap} m: only {px} pixels");
            assert_eq!(
                truth.iter().any(|v| v.id == id),
                labelled,
                "{cond} {gap} m: light contrast {lc:.1}"
            );
        }
    }

    /// FNV-1a of a frame.
    fn fnv(b: &[u8]) -> u64 {
        b.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &x| {
            (h ^ x as u64).wrapping_mul(0x0100_0000_01b3)
        })
    }

    #[test]
    fn day_frames_are_unchanged_by_the_night_lights() {
        // Hashes of frames from the renderer before night tail lights became `M_LAMP` (day
        // frames of the sim-v4 dataset are byte-identical to sim-v3's).
        let mut got = Vec::new();
        for cond in [
            "highway-day-sunny",
            "highway-day-rain",
            "city-day-sunny",
            "city-day-rain",
        ] {
            for braking in [false, true] {
                let (r, out, _, id) = lone_car(cond, 15.0, braking, Default::default());
                assert!(
                    r.g.mc.iter().all(|&mc| (mc & 0xff) as u8 != M_LAMP),
                    "{cond}: a night lamp by day"
                );
                assert!(r.g.id.contains(&id));
                got.push(fnv(&out));
            }
        }
        eprintln!("{got:?}");
        assert_eq!(got, DAY_HASHES);
    }

    const DAY_HASHES: [u64; 8] = [
        15570584298821869611,
        5139558019300232715,
        18194502229266877208,
        2604662457418455002,
        14474186142990160238,
        9051904562869088430,
        8499089265348913525,
        2615812107479421153,
    ];

    /// The frame and renderer of an empty city-day-sunny road with the ego 3 m before the
    /// first crossing that is (or is not) a turning one.
    fn before_crossing(guided: bool) -> (Renderer, Vec<u8>) {
        let cfg = WorldConfig::new(7, "city-day-sunny".parse().expect("condition"));
        let road = RoadNet::generate(cfg.condition.road, cfg.seed);
        let j = road
            .junctions
            .iter()
            .find(|j| j.guided == guided)
            .expect("a crossing of that kind");
        let lane = road.lanes[road.ego_lane];
        let ego = Ego::new(road.wrap(j.s0 - 3.0), lane.d as f64, 6.0, 7.0);
        let mut traffic = Traffic::new(&road, cfg.seed, 0.0, crate::Scenario::Free, 7.0, 5.0);
        traffic.vehicles.clear();
        let mut r = Renderer::new(&cfg);
        let mut out = vec![0u8; cfg.camera.frame_bytes()];
        r.render(&cfg, &road, &traffic, &ego, 0.0, 0, &mut out);
        (r, out)
    }

    /// (s, d) of the pixels of `mat` that are painted (much brighter than the asphalt's
    /// median there), and how many pixels of `mat` there are past the zebra.
    fn painted(r: &Renderer, out: &[u8], mat: u8) -> (Vec<[f32; 2]>, usize) {
        let idx: Vec<usize> = (0..out.len())
            .filter(|&i| (r.g.mc[i] & 0xff) as u8 == mat && r.g.attr[i][0] >= GUIDE_FROM_S)
            .collect();
        let mut gray: Vec<u8> = idx.iter().map(|&i| out[i]).collect();
        gray.sort_unstable();
        let median = gray.get(gray.len() / 2).copied().unwrap_or(0) as i32;
        let paint = idx
            .iter()
            .filter(|&&i| out[i] as i32 > median + 50)
            .map(|&i| r.g.attr[i])
            .collect();
        (paint, idx.len())
    }

    #[test]
    fn turning_crossings_carry_dashed_guide_lines_and_straight_ones_do_not() {
        let (r, out) = before_crossing(true);
        let (paint, seen) = painted(&r, &out, M_GUIDED);
        eprintln!("turning crossing: {} painted of {seen} px", paint.len());
        assert!(
            seen > 500,
            "the turning crossing is barely in view: {seen} px"
        );
        assert!(
            paint.len() > 25,
            "no guide lines in the turning crossing: {} px",
            paint.len()
        );
        let (len, period) = GUIDE_DASH;
        for [s, d] in &paint {
            // On one of the section's markings (centre line or an edge line, 0 / ±3.5 m)...
            let off = [0.0f32, -3.5, 3.5]
                .iter()
                .map(|m| (d - m).abs())
                .fold(f32::INFINITY, f32::min);
            assert!(off < 0.4, "paint at d = {d:.2} m, {off:.2} m off a marking");
            // ...and on a dash.
            assert!(
                (s / period).fract() * period < len + 0.05,
                "paint at s = {s:.2} m, between dashes"
            );
        }
        // The lines follow the turn: some paint lies well inside the turning part.
        assert!(paint.iter().any(|p| p[0] > 10.0), "guide lines end early");

        let (r, out) = before_crossing(false);
        assert!(!r.g.mc.iter().any(|&mc| (mc & 0xff) as u8 == M_GUIDED));
        let (paint, seen) = painted(&r, &out, M_JUNCTION);
        eprintln!("straight crossing: {} painted of {seen} px", paint.len());
        assert!(
            seen > 500,
            "the straight crossing is barely in view: {seen} px"
        );
        assert!(
            paint.is_empty(),
            "paint inside a straight crossing: {:?}",
            &paint[..paint.len().min(5)]
        );
    }

    #[test]
    fn a_short_buffer_is_refused_not_a_panic() {
        let mut w = crate::World::new(WorldConfig::default()).expect("world");
        let mut small = vec![0u8; 10];
        w.render(&mut small);
        assert!(w.try_render(&mut small).is_err());
    }
}
