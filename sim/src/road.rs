//! Procedural closed-loop roads. A road is a centreline (sampled every [`DS`] metres, with heading
//! and curvature) plus a cross-section: lanes, markings and bands on either side. Positions on
//! the road are Frenet coordinates `(s, d)`: `s` the arc length along the loop, `d` the signed
//! lateral distance, positive to the LEFT of the direction of travel.
//!
//! Loops are orthogonal polygons (a rectangle or an L) with rounded corners and gentle S-bends on
//! the legs, closed exactly by solving for the lengths of the two closing straights; that way a
//! session can drive for hours without the road ever ending.

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use crate::condition::Road;
use crate::rng::Rng;

/// Spacing of the stored centreline samples in metres.
pub const DS: f64 = 1.0;

/// One lane of the cross-section.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lane {
    /// Lateral position of the lane centre.
    pub d: f32,
    pub width: f32,
    /// +1 drives towards increasing `s` (with the ego), -1 is oncoming.
    pub dir: i8,
}

/// A painted line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Marking {
    pub d: f32,
    pub half_width: f32,
    /// Dash length and period in metres; `None` is a solid line.
    pub dash: Option<(f32, f32)>,
    pub yellow: bool,
}

/// What covers the ground between two lateral positions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    Asphalt,
    /// Asphalt where parked cars stand (city), slightly lighter.
    Parking,
    Sidewalk,
    Kerb,
    Grass,
    Gravel,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Band {
    pub d0: f32,
    pub d1: f32,
    pub surface: Surface,
}

/// A road crossing the loop (city): drawn as stubs; the loop's markings stop inside it, except as
/// dashed guide lines where the loop turns (`guided`).
#[derive(Debug, Clone, PartialEq)]
pub struct Junction {
    /// The loop's `s` interval covered by the crossing.
    pub s0: f64,
    pub s1: f64,
    pub centre: (f64, f64),
    /// Heading of the square's first axis.
    pub axis: f64,
    /// Headings of the stub roads leaving the centre (the loop itself covers the others).
    pub arms: Vec<f64>,
    /// Half size of the crossing's square of plain asphalt.
    pub half: f64,
    /// The loop turns inside this crossing (a corner): its lane markings go on through the
    /// crossing as dashed guide lines along the turn. Without them the corner is a plain
    /// four-way crossing and nothing in the picture says which way the road goes — a lane
    /// follower without a route cannot know (measured: most city interventions began there).
    pub guided: bool,
}

/// A box standing beside the road (city buildings).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Building {
    /// Footprint corners, counter-clockwise, world metres.
    pub corners: [(f32, f32); 4],
    pub height: f32,
    pub albedo: [u8; 3],
    /// Seeds the window pattern.
    pub salt: u32,
    /// Where along the loop it stands (for culling).
    pub s: f64,
}

/// A street light: pole foot position and the lamp head position (height `LAMP_HEIGHT`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lamp {
    pub foot: (f32, f32),
    pub head: (f32, f32),
    pub s: f64,
}

pub const LAMP_HEIGHT: f32 = 7.0;

/// A tree: trunk foot on the ground and a box canopy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tree {
    pub pos: (f32, f32),
    pub s: f64,
    pub height: f32,
    pub radius: f32,
    pub green: [u8; 3],
}

#[derive(Debug, Clone, Copy)]
struct Sample {
    x: f64,
    y: f64,
    /// Unwrapped: grows by 2*pi over the loop.
    heading: f64,
    curvature: f64,
}

#[derive(Debug, Clone)]
pub struct RoadNet {
    pub kind: Road,
    samples: Vec<Sample>,
    pub length: f64,
    pub lanes: Vec<Lane>,
    pub markings: Vec<Marking>,
    pub bands: Vec<Band>,
    /// Outer lateral extent of everything drawn as ground (both sides).
    pub d_min: f32,
    pub d_max: f32,
    /// Guard rails (highway): lateral positions.
    pub rails: Vec<f32>,
    pub junctions: Vec<Junction>,
    pub buildings: Vec<Building>,
    pub lamps: Vec<Lamp>,
    /// Roadside trees (highway verges, city sidewalks), sorted by s.
    pub trees: Vec<Tree>,
    /// Lateral centre of the parking strips (city), where parked cars stand.
    pub parking_d: Vec<f32>,
    /// Index into `lanes` of the lane the ego starts in.
    pub ego_lane: usize,
}

#[derive(Debug, Clone, Copy)]
enum Seg {
    Straight(f64),
    /// Curvature ramps linearly from k0 to k1 over the length (k0 == k1 is an arc).
    Curve {
        len: f64,
        k0: f64,
        k1: f64,
    },
}

impl Seg {
    fn len(self) -> f64 {
        match self {
            Seg::Straight(l) => l,
            Seg::Curve { len, .. } => len,
        }
    }
    fn turn(self) -> f64 {
        match self {
            Seg::Straight(_) => 0.0,
            Seg::Curve { len, k0, k1 } => 0.5 * (k0 + k1) * len,
        }
    }
}

/// A rounded corner (clothoid in, arc, clothoid out) turning by `angle` (signed, left positive).
fn corner(segs: &mut Vec<Seg>, angle: f64, radius: f64, transition: f64) {
    let k = angle.signum() / radius;
    let arc = angle.abs() * radius - transition;
    let (trans, arc) = if arc < 0.0 {
        (angle.abs() * radius * 0.5, 0.0)
    } else {
        (transition, arc)
    };
    segs.push(Seg::Curve {
        len: trans,
        k0: 0.0,
        k1: k,
    });
    if arc > 0.0 {
        segs.push(Seg::Curve {
            len: arc,
            k0: k,
            k1: k,
        });
    }
    segs.push(Seg::Curve {
        len: trans,
        k0: k,
        k1: 0.0,
    });
}

/// An S-bend: turn by `angle`, then back, returning to the original heading.
fn s_bend(segs: &mut Vec<Seg>, angle: f64, radius: f64, transition: f64, middle: f64) {
    corner(segs, angle, radius, transition);
    segs.push(Seg::Straight(middle));
    corner(segs, -angle, radius, transition);
}

struct Leg {
    /// Index of the leg's extendable straight in the segment list.
    straight: usize,
    heading: f64,
}

struct Design {
    segs: Vec<Seg>,
    legs: Vec<Leg>,
    /// Straights (segment index) where city cross streets may be placed.
    junction_straights: Vec<usize>,
}

fn integrate_end(segs: &[Seg]) -> (f64, f64) {
    let (mut x, mut y, mut h) = (0.0f64, 0.0f64, 0.0f64);
    for &seg in segs {
        let n = (seg.len() / 0.25).ceil().max(1.0) as usize;
        let step = seg.len() / n as f64;
        for i in 0..n {
            let t_mid = (i as f64 + 0.5) * step;
            let hm = h + heading_in(seg, t_mid);
            x += step * hm.cos();
            y += step * hm.sin();
        }
        h += seg.turn();
    }
    (x, y)
}

/// Heading change from a segment's start to distance `t` into it.
fn heading_in(seg: Seg, t: f64) -> f64 {
    match seg {
        Seg::Straight(_) => 0.0,
        Seg::Curve { len, k0, k1 } => k0 * t + 0.5 * (k1 - k0) * t * t / len,
    }
}

fn curvature_in(seg: Seg, t: f64) -> f64 {
    match seg {
        Seg::Straight(_) => 0.0,
        Seg::Curve { len, k0, k1 } => k0 + (k1 - k0) * t / len,
    }
}

fn design(kind: Road, rng: &mut Rng) -> Design {
    // Leg headings of the loop, counter-clockwise: a rectangle, or an L (rectangle with a notch).
    let l_shape = rng.chance(0.5);
    let headings: Vec<f64> = if l_shape {
        vec![0.0, FRAC_PI_2, PI, FRAC_PI_2, PI, 1.5 * PI]
    } else {
        vec![0.0, FRAC_PI_2, PI, 1.5 * PI]
    };
    let mut segs = Vec::new();
    let mut legs = Vec::new();
    let mut junction_straights = Vec::new();
    let n = headings.len();
    for (i, &h) in headings.iter().enumerate() {
        let closing = i >= n - 2;
        // The leg: optional S-bend, the extendable straight, optional S-bend.
        match kind {
            Road::Highway => {
                let base = rng.range(500.0, 1400.0) as f64;
                if rng.chance(0.7) {
                    let a = (rng.range(4.0, 9.0) as f64).to_radians()
                        * if rng.chance(0.5) { 1.0 } else { -1.0 };
                    s_bend(
                        &mut segs,
                        a,
                        rng.range(700.0, 1300.0) as f64,
                        90.0,
                        rng.range(50.0, 300.0) as f64,
                    );
                }
                legs.push(Leg {
                    straight: segs.len(),
                    heading: h,
                });
                segs.push(Seg::Straight(if closing { 0.0 } else { base }));
                if rng.chance(0.5) {
                    let a = (rng.range(3.0, 7.0) as f64).to_radians()
                        * if rng.chance(0.5) { 1.0 } else { -1.0 };
                    s_bend(
                        &mut segs,
                        a,
                        rng.range(800.0, 1500.0) as f64,
                        90.0,
                        rng.range(50.0, 200.0) as f64,
                    );
                }
                segs.push(Seg::Straight(100.0));
            }
            Road::City => {
                let block = rng.range(70.0, 110.0) as f64;
                let blocks = 2 + rng.below(3) as usize;
                segs.push(Seg::Straight(30.0));
                if rng.chance(0.5) {
                    let a = (rng.range(8.0, 20.0) as f64).to_radians()
                        * if rng.chance(0.5) { 1.0 } else { -1.0 };
                    s_bend(
                        &mut segs,
                        a,
                        rng.range(70.0, 160.0) as f64,
                        12.0,
                        rng.range(10.0, 40.0) as f64,
                    );
                    segs.push(Seg::Straight(25.0));
                }
                legs.push(Leg {
                    straight: segs.len(),
                    heading: h,
                });
                segs.push(Seg::Straight(if closing { 0.0 } else { block }));
                for _ in 1..blocks {
                    junction_straights.push(segs.len());
                    segs.push(Seg::Straight(block));
                }
                segs.push(Seg::Straight(30.0));
            }
        }
        // The corner to the next leg.
        let next = headings[(i + 1) % n] + if i + 1 == n { TAU } else { 0.0 };
        let angle = next - h;
        match kind {
            Road::Highway => corner(&mut segs, angle, rng.range(450.0, 900.0) as f64, 120.0),
            Road::City => corner(&mut segs, angle, rng.range(13.0, 18.0) as f64, 6.0),
        }
    }
    Design {
        segs,
        legs,
        junction_straights,
    }
}

/// Lengthens the closing straights so that the loop ends where it starts.
fn close(d: &mut Design, min_len: f64) {
    let (ex, ey) = integrate_end(&d.segs);
    // The last two legs head west (pi) and south (3pi/2): they absorb +x and +y errors.
    let n = d.legs.len();
    let (w, s) = (d.legs[n - 2].straight, d.legs[n - 1].straight);
    let (east, north) = (d.legs[0].straight, d.legs[1].straight);
    let mut fix = |err: f64, closing: usize, opposite: usize| {
        if err >= min_len {
            d.segs[closing] = Seg::Straight(err);
        } else {
            d.segs[closing] = Seg::Straight(min_len);
            let extra = min_len - err;
            if let Seg::Straight(l) = d.segs[opposite] {
                d.segs[opposite] = Seg::Straight(l + extra);
            }
        }
    };
    fix(ex, w, east);
    fix(ey, s, north);
    debug_assert!((d.legs[n - 2].heading - PI).abs() < 1e-9);
}

impl RoadNet {
    pub fn generate(kind: Road, seed: u64) -> RoadNet {
        let mut rng = Rng::new(seed ^ 0x0005_EED0_F0AD);
        let mut d = design(kind, &mut rng);
        close(&mut d, if kind == Road::City { 40.0 } else { 300.0 });
        let total: f64 = d.segs.iter().map(|s| s.len()).sum();
        let n = (total / DS).round() as usize;
        let length = n as f64 * DS;
        // Fine integration, then resample every DS metres of the (scaled) arc length.
        let mut samples = Vec::with_capacity(n);
        let (mut x, mut y, mut h) = (0.0f64, 0.0f64, 0.0f64);
        let scale = total / length;
        let mut seg_start = 0.0f64;
        let mut next_sample = 0usize;
        let mut seg_bounds = Vec::new();
        for &seg in &d.segs {
            let len = seg.len();
            let steps = (len / 0.25).ceil().max(1.0) as usize;
            let step = len / steps as f64;
            for i in 0..steps {
                let t = i as f64 * step;
                // Samples falling inside this step, placed exactly by a partial step.
                while next_sample < n && (next_sample as f64 * DS * scale) < seg_start + t + step {
                    let dt = (next_sample as f64 * DS * scale - seg_start - t).max(0.0);
                    let hm = h + heading_in(seg, t + 0.5 * dt);
                    samples.push(Sample {
                        x: x + dt * hm.cos(),
                        y: y + dt * hm.sin(),
                        heading: h + heading_in(seg, t + dt),
                        curvature: curvature_in(seg, t + dt),
                    });
                    next_sample += 1;
                }
                let hm = h + heading_in(seg, t + 0.5 * step);
                x += step * hm.cos();
                y += step * hm.sin();
            }
            seg_bounds.push((seg_start, seg_start + len));
            h += seg.turn();
            seg_start += len;
        }
        while samples.len() < n {
            samples.push(Sample {
                x,
                y,
                heading: h,
                curvature: 0.0,
            });
        }
        // Spread the tiny numerical closure error linearly along the loop (a constant tangent
        // shift, so curvature is unchanged and the seam has no kink).
        let (ex, ey) = (x - samples[0].x, y - samples[0].y);
        for (i, smp) in samples.iter_mut().enumerate() {
            let f = i as f64 / n as f64;
            smp.x -= ex * f;
            smp.y -= ey * f;
        }

        let mut net = RoadNet {
            kind,
            samples,
            length,
            lanes: Vec::new(),
            markings: Vec::new(),
            bands: Vec::new(),
            d_min: 0.0,
            d_max: 0.0,
            rails: Vec::new(),
            junctions: Vec::new(),
            buildings: Vec::new(),
            lamps: Vec::new(),
            trees: Vec::new(),
            parking_d: Vec::new(),
            ego_lane: 0,
        };
        match kind {
            Road::Highway => {
                net.highway_section(&mut rng);
                net.highway_trees(&mut rng);
            }
            Road::City => {
                net.city_section();
                net.city_junctions(&d, &seg_bounds, scale);
                net.city_dressing(&mut rng);
            }
        }
        net
    }

    fn highway_section(&mut self, rng: &mut Rng) {
        let n = 2 + rng.below(3) as usize;
        let w = 3.6f32;
        let median = 1.0f32; // half width of the central reservation to the barrier
        let inner = 0.8f32; // inner shoulder
        let outer = 2.5f32;
        // Our carriageway at d < 0, lanes numbered from the right; the oncoming one mirrored.
        for side in [-1.0f32, 1.0] {
            for i in 0..n {
                let d = side * (median + inner + (n - i) as f32 * w - 0.5 * w);
                self.lanes.push(Lane {
                    d,
                    width: w,
                    dir: if side < 0.0 { 1 } else { -1 },
                });
            }
            let edge_in = side * (median + inner);
            let edge_out = side * (median + inner + n as f32 * w);
            self.markings.push(Marking {
                d: edge_in,
                half_width: 0.1,
                dash: None,
                yellow: false,
            });
            self.markings.push(Marking {
                d: edge_out,
                half_width: 0.1,
                dash: None,
                yellow: false,
            });
            for i in 1..n {
                let d = side * (median + inner + i as f32 * w);
                self.markings.push(Marking {
                    d,
                    half_width: 0.075,
                    dash: Some((3.0, 12.0)),
                    yellow: false,
                });
            }
            let far = side * (median + inner + n as f32 * w + outer);
            self.bands.push(band(edge_out, far, Surface::Asphalt));
            self.bands
                .push(band(far, far + side * 2.0, Surface::Gravel));
            self.rails.push(far + side * 0.6);
        }
        self.bands.push(band(-median, median, Surface::Grass));
        self.rails.push(0.0);
        let full = median + inner + n as f32 * w + outer + 6.0;
        self.d_min = -full;
        self.d_max = full;
        // Start in any of our lanes (lanes 0..n are ours, rightmost first).
        self.ego_lane = rng.below(n as u32) as usize;
    }

    fn city_section(&mut self) {
        let w = 3.5f32;
        self.lanes.push(Lane {
            d: -0.5 * w,
            width: w,
            dir: 1,
        });
        self.lanes.push(Lane {
            d: 0.5 * w,
            width: w,
            dir: -1,
        });
        self.markings.push(Marking {
            d: 0.0,
            half_width: 0.08,
            dash: Some((3.0, 9.0)),
            yellow: false,
        });
        for side in [-1.0f32, 1.0] {
            self.markings.push(Marking {
                d: side * w,
                half_width: 0.08,
                dash: None,
                yellow: false,
            });
            self.bands
                .push(band(side * w, side * (w + 2.3), Surface::Parking));
            self.bands
                .push(band(side * (w + 2.3), side * (w + 2.6), Surface::Kerb));
            self.bands
                .push(band(side * (w + 2.6), side * (w + 6.5), Surface::Sidewalk));
            self.parking_d.push(side * (w + 1.2));
        }
        self.d_min = -(w + 6.5);
        self.d_max = w + 6.5;
        self.ego_lane = 0;
    }

    fn city_junctions(&mut self, d: &Design, seg_bounds: &[(f64, f64)], scale: f64) {
        let half = self.d_max as f64;
        // Corners: every corner's arc centre region is a crossing (the loop turns at it).
        let mut s = 0.0f64;
        let mut i = 0;
        while i < d.segs.len() {
            if let Seg::Curve { k0, .. } = d.segs[i] {
                if k0 == 0.0 {
                    // clothoid-in of a corner: collect the corner's segments until curvature is 0 again.
                    let start = s;
                    let mut j = i;
                    let mut end = s;
                    let mut turn = 0.0;
                    while j < d.segs.len() {
                        end += d.segs[j].len();
                        turn += d.segs[j].turn();
                        if let Seg::Curve { k1, .. } = d.segs[j] {
                            if k1 == 0.0 && j > i {
                                break;
                            }
                        }
                        j += 1;
                    }
                    if (turn.abs() - FRAC_PI_2).abs() < 1e-6 {
                        let (s0, s1) = (start / scale, end / scale);
                        let h_in = self.heading_at(s0);
                        let h_out = self.heading_at(s1);
                        let (x0, y0) = self.pos(s0, 0.0);
                        let (x1, y1) = self.pos(s1, 0.0);
                        // Corner point: where the incoming and outgoing lines cross.
                        let (dx0, dy0) = (h_in.cos(), h_in.sin());
                        let (dx1, dy1) = (h_out.cos(), h_out.sin());
                        let den = dx0 * dy1 - dy0 * dx1;
                        let t = ((x1 - x0) * dy1 - (y1 - y0) * dx1) / den;
                        let c = (x0 + t * dx0, y0 + t * dy0);
                        // The crossing's square must hold the whole turn: its half size is at
                        // least the corner point's distance from where the turn starts.
                        let t_out = ((x1 - c.0).powi(2) + (y1 - c.1).powi(2)).sqrt();
                        let sq = half.max(t).max(t_out);
                        self.junctions.push(Junction {
                            s0: s0 + t - sq,
                            s1: s1 - t_out + sq,
                            centre: c,
                            axis: h_in,
                            arms: vec![h_in, h_out + PI],
                            half: sq,
                            guided: true,
                        });
                    }
                    s = end;
                    i = j + 1;
                    continue;
                }
            }
            s += d.segs[i].len();
            i += 1;
        }
        // Cross streets at the start of the marked straights.
        for &k in &d.junction_straights {
            let sc = seg_bounds[k].0 / scale;
            let h = self.heading_at(sc);
            self.junctions.push(Junction {
                s0: sc - half,
                s1: sc + half,
                centre: self.pos(sc, 0.0),
                axis: h,
                arms: vec![h + FRAC_PI_2, h - FRAC_PI_2],
                half,
                guided: false,
            });
        }
        self.junctions.sort_by(|a, b| a.s0.total_cmp(&b.s0));
    }

    fn highway_trees(&mut self, rng: &mut Rng) {
        // Clumps and single trees beyond the verge on both sides, thinning out now and then.
        for side in [-1.0f64, 1.0] {
            let mut s = rng.range(0.0, 20.0) as f64;
            while s < self.length {
                let dense = value_noise_1d(s * 0.004, side as i32) > 0.45;
                let gap = if dense {
                    rng.range(4.0, 12.0)
                } else {
                    rng.range(20.0, 70.0)
                } as f64;
                let d = side * (self.d_max as f64 + rng.range(1.0, 25.0) as f64);
                let (x, y) = self.pos(s, d);
                let g = rng.range(0.6, 1.0);
                self.trees.push(Tree {
                    pos: (x as f32, y as f32),
                    s,
                    height: rng.range(5.0, 12.0),
                    radius: rng.range(1.5, 3.5),
                    green: [(40.0 * g) as u8, (80.0 * g) as u8, (35.0 * g) as u8],
                });
                s += gap;
            }
        }
        self.trees.sort_by(|a, b| a.s.total_cmp(&b.s));
    }

    fn city_dressing(&mut self, rng: &mut Rng) {
        let kerb = self.d_max + 0.5;
        let mut extra = Vec::new();
        // Buildings: both sides, in runs between crossings, set back behind the sidewalk.
        for side in [-1.0f32, 1.0] {
            let mut s = 0.0f64;
            while s < self.length {
                let width = rng.range(10.0, 28.0) as f64;
                let gap = rng.range(0.0, 4.0) as f64;
                let mid = s + 0.5 * width;
                let blocked = self.junctions.iter().any(|j| {
                    self.s_dist(mid, 0.5 * (j.s0 + j.s1)).abs()
                        < 0.5 * (j.s1 - j.s0) + 0.5 * width + 2.0
                });
                // Inner side of a corner: keep clear so the arc does not run through a building.
                let bend = self
                    .curvature_at(mid)
                    .abs()
                    .max(self.curvature_at(s).abs())
                    .max(self.curvature_at(s + width).abs());
                if !blocked && bend < 0.02 {
                    let depth = rng.range(10.0, 22.0);
                    let setback = kerb + rng.range(0.0, 1.5);
                    let h = rng.range(7.0, 32.0);
                    let (d0, d1) = (side * setback, side * (setback + depth));
                    let p = [
                        self.pos(s, d0 as f64),
                        self.pos(s + width, d0 as f64),
                        self.pos(s + width, d1 as f64),
                        self.pos(s, d1 as f64),
                    ];
                    let mut corners = p.map(|(x, y)| (x as f32, y as f32));
                    if side > 0.0 {
                        corners.reverse();
                    }
                    let tone = rng.range(0.45, 0.9);
                    let warm = rng.range(-0.1, 0.1);
                    let albedo = [
                        (255.0 * (tone + warm)).clamp(0.0, 255.0) as u8,
                        (255.0 * tone) as u8,
                        (255.0 * (tone - warm)).clamp(0.0, 255.0) as u8,
                    ];
                    self.buildings.push(Building {
                        corners,
                        height: h,
                        albedo,
                        salt: rng.next_u64() as u32,
                        s: mid,
                    });
                }
                s += width + gap;
            }
        }
        // Along the side streets too, so crossings look like streets and not open plains.
        let kerb = self.d_max as f64 + 0.5;
        for j in &self.junctions {
            let jc = 0.5 * (j.s0 + j.s1);
            for &arm in &j.arms {
                let (u, n) = ((arm.cos(), arm.sin()), (-arm.sin(), arm.cos()));
                let at = |a: f64, b: f64| {
                    (
                        j.centre.0 + u.0 * a + n.0 * b,
                        j.centre.1 + u.1 * a + n.1 * b,
                    )
                };
                for side in [-1.0f64, 1.0] {
                    let mut a = j.half + 1.0;
                    while a < j.half + 75.0 {
                        let width = rng.range(10.0, 24.0) as f64;
                        let depth = rng.range(10.0, 20.0) as f64;
                        let (d0, d1) = (side * kerb, side * (kerb + depth));
                        let p = [at(a, d0), at(a + width, d0), at(a + width, d1), at(a, d1)];
                        let mut corners = p.map(|(x, y)| (x as f32, y as f32));
                        if side > 0.0 {
                            corners.reverse();
                        }
                        let tone = rng.range(0.45, 0.9);
                        let warm = rng.range(-0.1, 0.1);
                        let albedo = [
                            (255.0 * (tone + warm)).clamp(0.0, 255.0) as u8,
                            (255.0 * tone) as u8,
                            (255.0 * (tone - warm)).clamp(0.0, 255.0) as u8,
                        ];
                        let height = rng.range(7.0, 30.0);
                        let salt = rng.next_u64() as u32;
                        // Never on the loop itself (side streets can reach another leg).
                        if !self.near_loop(&p, kerb - 0.5) {
                            extra.push(Building {
                                corners,
                                height,
                                albedo,
                                salt,
                                s: jc,
                            });
                        }
                        a += width + rng.range(0.0, 3.0) as f64;
                    }
                }
            }
        }
        self.buildings.append(&mut extra);
        self.buildings.sort_by(|a, b| a.s.total_cmp(&b.s));
        // Street lights every 30 m, alternating sides, not inside crossings.
        let mut s = 5.0;
        let mut side = -1.0f64;
        while s < self.length - 5.0 {
            let inside = self
                .junctions
                .iter()
                .any(|j| s > j.s0 - 2.0 && s < j.s1 + 2.0);
            if !inside {
                let foot_d = side * (self.d_max as f64 - 3.0);
                let head_d = side * (self.d_max as f64 - 5.0);
                let f = self.pos(s, foot_d);
                let h = self.pos(s, head_d);
                self.lamps.push(Lamp {
                    foot: (f.0 as f32, f.1 as f32),
                    head: (h.0 as f32, h.1 as f32),
                    s,
                });
            }
            s += 30.0;
            side = -side;
        }
        // Street trees on the sidewalks between the lamps, now and then.
        for side in [-1.0f64, 1.0] {
            let mut s = 20.0;
            while s < self.length - 5.0 {
                let inside = self
                    .junctions
                    .iter()
                    .any(|j| s > j.s0 - 4.0 && s < j.s1 + 4.0);
                if !inside && rng.chance(0.4) && self.curvature_at(s).abs() < 0.01 {
                    let (x, y) = self.pos(s, side * (self.d_max as f64 - 1.8));
                    let g = rng.range(0.6, 1.0);
                    self.trees.push(Tree {
                        pos: (x as f32, y as f32),
                        s,
                        height: rng.range(5.0, 8.0),
                        radius: rng.range(1.2, 2.0),
                        green: [(45.0 * g) as u8, (85.0 * g) as u8, (40.0 * g) as u8],
                    });
                }
                s += 30.0;
            }
        }
        self.trees.sort_by(|a, b| a.s.total_cmp(&b.s));
    }

    /// Whether any of `pts` (or the middle of the first and third) lies within `dist` of the
    /// centreline.
    fn near_loop(&self, pts: &[(f64, f64); 4], dist: f64) -> bool {
        let mid = (0.5 * (pts[0].0 + pts[2].0), 0.5 * (pts[0].1 + pts[2].1));
        let d2 = dist * dist;
        self.samples.iter().step_by(2).any(|smp| {
            pts.iter()
                .chain(std::iter::once(&mid))
                .any(|p| (p.0 - smp.x).powi(2) + (p.1 - smp.y).powi(2) < d2)
        })
    }

    fn sample(&self, s: f64) -> (Sample, Sample, f64) {
        let s = self.wrap(s);
        let f = s / DS;
        let i = (f.floor() as usize).min(self.samples.len() - 1);
        let t = f - i as f64;
        let a = self.samples[i];
        let mut b = self.samples[(i + 1) % self.samples.len()];
        if i + 1 == self.samples.len() {
            b.heading += TAU;
        }
        (a, b, t)
    }

    /// Wraps an arc length into [0, length).
    pub fn wrap(&self, s: f64) -> f64 {
        let r = s.rem_euclid(self.length);
        if r >= self.length {
            0.0
        } else {
            r
        }
    }

    /// Signed shortest distance along the loop from `a` to `b`.
    pub fn s_dist(&self, a: f64, b: f64) -> f64 {
        let mut d = (b - a).rem_euclid(self.length);
        if d > 0.5 * self.length {
            d -= self.length;
        }
        d
    }

    pub fn heading_at(&self, s: f64) -> f64 {
        let (a, b, t) = self.sample(s);
        a.heading + (b.heading - a.heading) * t
    }

    pub fn curvature_at(&self, s: f64) -> f64 {
        let (a, b, t) = self.sample(s);
        a.curvature + (b.curvature - a.curvature) * t
    }

    /// World position of Frenet point `(s, d)`.
    pub fn pos(&self, s: f64, d: f64) -> (f64, f64) {
        let (a, b, t) = self.sample(s);
        let x = a.x + (b.x - a.x) * t;
        let y = a.y + (b.y - a.y) * t;
        let h = a.heading + (b.heading - a.heading) * t;
        (x - d * h.sin(), y + d * h.cos())
    }

    /// Lane index whose span contains `d`, if any.
    pub fn lane_at(&self, d: f32) -> Option<usize> {
        self.lanes
            .iter()
            .position(|l| (d - l.d).abs() <= 0.5 * l.width)
    }

    /// The ego's lanes (same direction), ordered from the right.
    pub fn forward_lanes(&self) -> impl Iterator<Item = usize> + '_ {
        self.lanes
            .iter()
            .enumerate()
            .filter(|(_, l)| l.dir > 0)
            .map(|(i, _)| i)
    }

    pub fn junction_at(&self, s: f64) -> Option<&Junction> {
        let s = self.wrap(s);
        self.junctions.iter().find(|j| {
            let a = self.s_dist(j.s0, s);
            a >= 0.0 && a <= j.s1 - j.s0
        })
    }

    /// Largest |curvature| in `[s, s + ahead]`.
    pub fn max_curvature(&self, s: f64, ahead: f64) -> f64 {
        let mut k = 0.0f64;
        let mut t = 0.0;
        while t <= ahead {
            k = k.max(self.curvature_at(s + t).abs());
            t += 2.0;
        }
        k
    }
}

/// Smooth 1-D value noise in [0, 1).
fn value_noise_1d(x: f64, salt: i32) -> f32 {
    crate::rng::value_noise(x as f32, salt as f32 * 17.0, 5)
}

fn band(a: f32, b: f32, surface: Surface) -> Band {
    Band {
        d0: a.min(b),
        d1: a.max(b),
        surface,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loops_close_smoothly() {
        for kind in [Road::Highway, Road::City] {
            for seed in 0..6 {
                let r = RoadNet::generate(kind, seed);
                // Consecutive samples are DS apart, including across the seam.
                let n = r.samples.len();
                for i in 0..n {
                    let a = r.samples[i];
                    let b = r.samples[(i + 1) % n];
                    let step = ((b.x - a.x).powi(2) + (b.y - a.y).powi(2)).sqrt();
                    assert!(
                        (step - DS).abs() < 0.02,
                        "{kind} seed {seed}: step {step} at {i}/{n}"
                    );
                }
                let turn = r.heading_at(r.length - 1e-6) - r.heading_at(0.0);
                assert!((turn - TAU).abs() < 0.01, "{kind} seed {seed}: turn {turn}");
                let kmax = r
                    .samples
                    .iter()
                    .map(|s| s.curvature.abs())
                    .fold(0.0, f64::max);
                match kind {
                    Road::Highway => assert!(kmax < 1.0 / 400.0, "highway too tight: {kmax}"),
                    Road::City => {
                        assert!(kmax > 1.0 / 20.0, "city needs 90 degree turns");
                        assert!(
                            !r.junctions.is_empty()
                                && !r.buildings.is_empty()
                                && !r.lamps.is_empty()
                        );
                    }
                }
            }
        }
    }
}
