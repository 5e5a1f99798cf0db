//! Traffic: vehicles following their lanes with the intelligent driver model (IDM), lead
//! vehicles that brake to a stop, cut-ins from the next lane or the kerb, and parked cars.

use crate::condition::{Road, Scenario};
use crate::rng::Rng;
use crate::road::RoadNet;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Category {
    Car,
    Truck,
}

impl Category {
    /// COCO category id in `detections.json`.
    pub fn coco_id(self) -> u32 {
        match self {
            Category::Car => 1,
            Category::Truck => 2,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Category::Car => "car",
            Category::Truck => "truck",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Behaviour {
    Cruise,
    /// Braking to a stop at `decel`, then waiting `hold` seconds.
    Stopping {
        decel: f64,
        hold: f64,
    },
    /// Moving laterally into lane `to` over the remaining `left` seconds.
    Merging {
        to: usize,
        from_d: f64,
        total: f64,
        left: f64,
    },
}

#[derive(Debug, Clone, PartialEq)]
pub struct Vehicle {
    /// Object id in the id buffer and the dataset (1.. ; 0 is "nothing").
    pub id: u16,
    pub s: f64,
    pub d: f64,
    pub v: f64,
    pub v_want: f64,
    /// Lane index into `RoadNet::lanes`; parked cars have none.
    pub lane: Option<usize>,
    pub dir: i8,
    pub length: f32,
    pub width: f32,
    pub height: f32,
    pub category: Category,
    pub colour: [u8; 3],
    pub braking: bool,
    pub behaviour: Behaviour,
    pub parked: bool,
    accel: f64,
}

#[derive(Debug, Clone)]
pub struct Traffic {
    pub vehicles: Vec<Vehicle>,
    rng: Rng,
    scenario: Scenario,
    next_event: f64,
    limit: f64,
}

const PALETTE: [[u8; 3]; 12] = [
    [200, 30, 30],
    [230, 230, 230],
    [30, 30, 35],
    [40, 70, 160],
    [160, 160, 165],
    [90, 90, 95],
    [220, 180, 40],
    [30, 110, 60],
    [120, 20, 30],
    [240, 240, 235],
    [60, 140, 200],
    [150, 110, 70],
];

/// Radius around the ego within which traffic interacts.
pub const NEAR_M: f64 = 600.0;

/// The common free-flow speed of a lane (vehicles far from the ego all move at it).
pub fn lane_speed(road: &RoadNet, lane: Option<usize>, limit: f64) -> f64 {
    match (road.kind, lane) {
        (Road::Highway, Some(l)) => limit * (0.78 + 0.06 * (l % 4) as f64),
        _ => limit * 0.85,
    }
}

fn random_vehicle(rng: &mut Rng, id: u16) -> Vehicle {
    let truck = rng.chance(0.15);
    let (length, width, height, category) = if truck {
        (
            rng.range(8.0, 12.0),
            2.5,
            rng.range(3.0, 3.8),
            Category::Truck,
        )
    } else {
        let kind = rng.below(3);
        match kind {
            0 => (
                rng.range(3.8, 4.4),
                rng.range(1.7, 1.8),
                rng.range(1.4, 1.5),
                Category::Car,
            ), // hatch/sedan
            1 => (
                rng.range(4.5, 5.0),
                rng.range(1.8, 1.95),
                rng.range(1.6, 1.8),
                Category::Car,
            ), // SUV
            _ => (
                rng.range(5.0, 5.6),
                rng.range(1.95, 2.05),
                rng.range(2.0, 2.4),
                Category::Car,
            ), // van
        }
    };
    let colour = PALETTE[rng.below(PALETTE.len() as u32) as usize];
    Vehicle {
        id,
        s: 0.0,
        d: 0.0,
        v: 0.0,
        v_want: 0.0,
        lane: None,
        dir: 1,
        length,
        width,
        height,
        category,
        colour,
        braking: false,
        behaviour: Behaviour::Cruise,
        parked: false,
        accel: 0.0,
    }
}

impl Traffic {
    /// Places vehicles around the loop. `ego_s` is kept clear so the start is calm.
    pub fn new(
        road: &RoadNet,
        seed: u64,
        density: f32,
        scenario: Scenario,
        limit: f64,
        ego_s: f64,
    ) -> Traffic {
        let mut rng = Rng::new(seed ^ 0x007A_FF1C);
        let mut vehicles = Vec::new();
        let mut id: u16 = 1;
        let density = density.clamp(0.0, 3.0) as f64;
        // Vehicles per km per lane at density 1: a busy but flowing road.
        let per_km = match road.kind {
            Road::Highway => 14.0,
            Road::City => 16.0,
        } * density;
        let count_per_lane = ((road.length / 1000.0) * per_km).round() as usize;
        for (li, lane) in road.lanes.iter().enumerate() {
            let n = count_per_lane.min(((road.length / 25.0) as usize).max(1));
            if n == 0 {
                continue;
            }
            let spacing = road.length / n as f64;
            for k in 0..n {
                let s = road.wrap(k as f64 * spacing + rng.range(0.0, 0.5) as f64 * spacing);
                // Keep the start clear: nothing within 40 m in front or 15 m behind in our lanes.
                let ahead = road.s_dist(ego_s, s);
                if lane.dir > 0 && (-15.0..40.0).contains(&ahead) {
                    continue;
                }
                let mut veh = random_vehicle(&mut rng, id);
                if id == u16::MAX {
                    break;
                }
                id += 1;
                veh.s = s;
                veh.d = lane.d as f64;
                veh.lane = Some(li);
                veh.dir = lane.dir;
                // Slower in the right lanes; trucks slower still.
                let truck = if veh.category == Category::Truck {
                    0.9
                } else {
                    1.0
                };
                veh.v_want = lane_speed(road, Some(li), limit) * truck * rng.range(0.9, 1.1) as f64;
                veh.v = lane_speed(road, Some(li), limit);
                vehicles.push(veh);
            }
        }
        // Parked cars in the city's parking strips.
        for &pd in &road.parking_d {
            let mut s = 10.0;
            while s < road.length {
                let len = rng.range(5.5, 14.0) as f64;
                let inside = road.junctions.iter().any(|j| {
                    let a = road.s_dist(j.s0 - 10.0, s);
                    a >= 0.0 && a <= j.s1 - j.s0 + 20.0
                });
                if !inside && rng.chance(0.55 * density.min(1.5) as f32 + 0.1) && id < u16::MAX {
                    let mut veh = random_vehicle(&mut rng, id);
                    if veh.category == Category::Truck {
                        veh.category = Category::Car;
                        veh.length = 4.6;
                        veh.width = 1.85;
                        veh.height = 1.6;
                    }
                    id += 1;
                    veh.s = s;
                    veh.d = pd as f64 + rng.range(-0.15, 0.15) as f64;
                    veh.dir = if pd < 0.0 { 1 } else { -1 };
                    veh.parked = true;
                    vehicles.push(veh);
                }
                s += len;
            }
        }
        Traffic {
            vehicles,
            rng,
            scenario,
            next_event: 8.0,
            limit,
        }
    }

    /// Advances every vehicle by `dt`. `ego` is (s, d, v) so traffic respects it.
    ///
    /// Only vehicles within [`NEAR_M`] of the ego interact (IDM against their leader); the rest
    /// move at their lane's common speed, which keeps their spacing and costs O(1) each.
    pub fn step(&mut self, road: &RoadNet, ego: (f64, f64, f64), time: f64, dt: f64) {
        // Per-lane lists of nearby moving vehicles sorted by s, for leader look-ups.
        let nl = road.lanes.len();
        let mut lists: Vec<Vec<(f64, usize)>> = vec![Vec::new(); nl];
        for (i, v) in self.vehicles.iter().enumerate() {
            if v.parked || road.s_dist(ego.0, v.s).abs() > NEAR_M {
                continue;
            }
            for (li, lane) in road.lanes.iter().enumerate() {
                if lane.dir == v.dir && (lane.d as f64 - v.d).abs() < 2.2 {
                    lists[li].push((road.s_dist(ego.0, v.s), i));
                }
            }
        }
        for l in &mut lists {
            l.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        }
        let mut gaps: Vec<(f64, f64)> = vec![(f64::INFINITY, 0.0); self.vehicles.len()];
        for (li, list) in lists.iter().enumerate() {
            let dir = road.lanes[li].dir as f64;
            for (k, &(rel, i)) in list.iter().enumerate() {
                let vi = &self.vehicles[i];
                let lead = if dir > 0.0 {
                    list.get(k + 1)
                } else if k > 0 {
                    list.get(k - 1)
                } else {
                    None
                };
                if let Some(&(rel_j, j)) = lead {
                    let vj = &self.vehicles[j];
                    let gap = (rel_j - rel) * dir - 0.5 * (vi.length + vj.length) as f64;
                    if gap < gaps[i].0 {
                        gaps[i] = (gap, vj.v);
                    }
                }
                // Vehicles behind the ego in its lane follow it.
                if dir > 0.0 && (ego.1 - road.lanes[li].d as f64).abs() < 2.2 && rel < 0.0 {
                    let gap = -rel - 0.5 * (vi.length + crate::ego::EGO_LENGTH_M) as f64;
                    if gap < gaps[i].0 {
                        gaps[i] = (gap, ego.2);
                    }
                }
            }
        }
        let limit = self.limit;
        for (i, veh) in self.vehicles.iter_mut().enumerate() {
            if veh.parked {
                continue;
            }
            let near = road.s_dist(ego.0, veh.s).abs() <= NEAR_M;
            if !near {
                // Far away: the lane's common speed, no interaction, nothing to see.
                let lane_v = lane_speed(road, veh.lane, limit);
                veh.v = lane_v;
                veh.braking = false;
                veh.behaviour = Behaviour::Cruise;
                if let Some(l) = veh.lane {
                    veh.d = road.lanes[l].d as f64;
                }
                veh.s = road.wrap(veh.s + lane_v * dt * veh.dir as f64);
                continue;
            }
            let (gap, lead_v) = gaps[i];
            let mut a = idm(veh.v, veh.v_want, gap, lead_v);
            match veh.behaviour {
                Behaviour::Stopping { decel, hold } => {
                    a = a.min(-decel);
                    if veh.v <= 0.05 {
                        let left = hold - dt;
                        veh.behaviour = if left <= 0.0 {
                            Behaviour::Cruise
                        } else {
                            Behaviour::Stopping { decel, hold: left }
                        };
                    }
                }
                Behaviour::Merging {
                    to,
                    from_d,
                    total,
                    left,
                } => {
                    let left = left - dt;
                    let target = road.lanes[to].d as f64;
                    let f = (1.0 - left / total).clamp(0.0, 1.0);
                    let smooth = f * f * (3.0 - 2.0 * f);
                    veh.d = from_d + (target - from_d) * smooth;
                    if left <= 0.0 {
                        veh.d = target;
                        veh.lane = Some(to);
                        veh.behaviour = Behaviour::Cruise;
                    } else {
                        veh.behaviour = Behaviour::Merging {
                            to,
                            from_d,
                            total,
                            left,
                        };
                    }
                }
                Behaviour::Cruise => {}
            }
            // Brake lights on when decelerating harder than coasting, or standing.
            veh.braking = a < -0.8 || (veh.v < 0.5 && a <= 0.0);
            veh.accel = a;
            let v0 = veh.v;
            veh.v = (veh.v + a * dt).max(0.0);
            veh.s = road.wrap(veh.s + 0.5 * (v0 + veh.v) * dt * veh.dir as f64);
        }
        if time >= self.next_event {
            self.event(road, ego);
            self.next_event = time + self.rng.range(12.0, 25.0) as f64;
        }
    }

    /// Starts the scenario's next event near the ego.
    fn event(&mut self, road: &RoadNet, ego: (f64, f64, f64)) {
        let ego_lane = road.lane_at(ego.1 as f32);
        let Some(ego_lane) = ego_lane else { return };
        let kind = match self.scenario {
            Scenario::Free => {
                if self.rng.chance(0.25) {
                    Scenario::LeadVehicleStops
                } else {
                    return;
                }
            }
            s => s,
        };
        match kind {
            Scenario::LeadVehicleStops | Scenario::Free => {
                // The nearest vehicle ahead in the ego lane within 80 m brakes to a stop.
                let lead = self
                    .vehicles
                    .iter_mut()
                    .filter(|v| {
                        !v.parked
                            && v.lane == Some(ego_lane)
                            && matches!(v.behaviour, Behaviour::Cruise)
                    })
                    .map(|v| (road.s_dist(ego.0, v.s), v))
                    .filter(|(a, _)| *a > 12.0 && *a < 80.0)
                    .min_by(|a, b| a.0.total_cmp(&b.0));
                if let Some((_, v)) = lead {
                    let decel = self.rng.range(2.0, 4.5) as f64;
                    v.behaviour = Behaviour::Stopping {
                        decel,
                        hold: self.rng.range(2.0, 6.0) as f64,
                    };
                }
            }
            Scenario::CutIn => {
                // A vehicle from a neighbouring same-direction lane (or a parked car in the city)
                // moves into the ego lane just ahead of the ego.
                let target_d = road.lanes[ego_lane].d as f64;
                let limit = self.limit;
                let rng = &mut self.rng;
                let cand = self
                    .vehicles
                    .iter_mut()
                    .filter(|v| {
                        let side_ok = (v.d - target_d).abs() > 1.5 && (v.d - target_d).abs() < 4.5;
                        let dir_ok = v.dir > 0;
                        side_ok && dir_ok && matches!(v.behaviour, Behaviour::Cruise)
                    })
                    .map(|v| (road.s_dist(ego.0, v.s), v))
                    .filter(|(a, v)| *a > if v.parked { 20.0 } else { 12.0 } && *a < 45.0)
                    .min_by(|a, b| a.0.total_cmp(&b.0));
                if let Some((_, v)) = cand {
                    let total = rng.range(1.8, 3.2) as f64;
                    if v.parked {
                        v.parked = false;
                        v.v = 2.0;
                        v.v_want = limit * 0.7;
                    }
                    v.behaviour = Behaviour::Merging {
                        to: ego_lane,
                        from_d: v.d,
                        total,
                        left: total,
                    };
                }
            }
        }
    }

    /// Moves a vehicle that the ego hit out of the way (far ahead on its lane).
    pub fn relocate(&mut self, road: &RoadNet, idx: usize, ego_s: f64) {
        if let Some(v) = self.vehicles.get_mut(idx) {
            v.s = road.wrap(ego_s + 0.5 * road.length);
            v.behaviour = Behaviour::Cruise;
            if let Some(l) = v.lane {
                v.d = road.lanes[l].d as f64;
            }
        }
    }
}

/// Intelligent driver model acceleration.
fn idm(v: f64, v0: f64, gap: f64, lead_v: f64) -> f64 {
    let a_max = 1.5;
    let b = 2.5;
    let t_headway = 1.4;
    let s0 = 2.5;
    let v0 = v0.max(0.1);
    let free = 1.0 - (v / v0).powi(4);
    if !gap.is_finite() {
        return a_max * free;
    }
    let dv = v - lead_v;
    let s_star = s0 + (v * t_headway + v * dv / (2.0 * (a_max * b).sqrt())).max(0.0);
    let gap = gap.max(0.1);
    (a_max * (free - (s_star / gap).powi(2))).max(-9.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn traffic_flows_without_overlaps() {
        let road = RoadNet::generate(Road::Highway, 3);
        let mut t = Traffic::new(&road, 3, 1.0, Scenario::LeadVehicleStops, 30.0, 0.0);
        assert!(t.vehicles.len() > 20);
        let mut time = 0.0;
        for _ in 0..(30 * 60) {
            t.step(&road, (-1000.0, 0.0, 0.0), time, 1.0 / 30.0);
            time += 1.0 / 30.0;
        }
        let moving: Vec<&Vehicle> = t.vehicles.iter().filter(|v| !v.parked).collect();
        for a in &moving {
            for b in &moving {
                if a.id < b.id && a.lane == b.lane {
                    let gap = road.s_dist(a.s, b.s).abs() - 0.5 * (a.length + b.length) as f64;
                    assert!(
                        gap > -0.5,
                        "vehicles {} and {} overlap by {gap}",
                        a.id,
                        b.id
                    );
                }
            }
        }
    }
}
