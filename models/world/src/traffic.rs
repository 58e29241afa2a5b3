//! Traffic: vehicles riding lane flows. A flow moves all its vehicles with one speed
//! profile (steady, or stop-and-go), so vehicles of a lane never overlap, and traffic
//! is a pure function of time: it does not react to the ego, which keeps any ego path
//! renderable as ground truth.

use crate::palette::Rgb;
use crate::world::World;
use dw_data::Pose;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

const CAR_COLOURS: [Rgb; 10] = [
    [0.80, 0.10, 0.10],
    [0.10, 0.20, 0.60],
    [0.90, 0.90, 0.90],
    [0.10, 0.10, 0.12],
    [0.55, 0.56, 0.58],
    [0.15, 0.45, 0.20],
    [0.90, 0.75, 0.15],
    [0.35, 0.20, 0.12],
    [0.20, 0.55, 0.75],
    [0.95, 0.45, 0.10],
];

/// One lane's (or the shoulder's) traffic.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LaneFlow {
    pub road: usize,
    /// +1 drives along +s, -1 against.
    pub dir: i32,
    /// Lateral offset of the vehicles' centres from the centreline.
    pub d: f64,
    /// Mean speed (m/s) and stop-and-go amplitude (m/s) and angular frequency (rad/s).
    pub speed: f64,
    pub amp: f64,
    pub omega: f64,
    pub phase: f64,
}

impl LaneFlow {
    /// Distance travelled since t = 0; the speed v + amp cos(omega t + phase) never goes
    /// negative because amp <= speed.
    pub fn travelled(&self, t: f64) -> f64 {
        let wave = if self.omega > 0.0 {
            self.amp / self.omega * ((self.omega * t + self.phase).sin() - self.phase.sin())
        } else {
            0.0
        };
        self.speed * t + wave
    }

    pub fn speed_at(&self, t: f64) -> f64 {
        self.speed + self.amp * (self.omega * t + self.phase).cos()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VehicleKind {
    Car,
    Van,
    Truck,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Vehicle {
    pub flow: usize,
    /// Arc length at t = 0.
    pub s0: f64,
    pub kind: VehicleKind,
    pub length: f64,
    pub width: f64,
    pub height: f64,
    pub colour: Rgb,
}

/// A vehicle at one instant.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct VehicleState {
    pub id: usize,
    pub pose: Pose,
    pub speed: f64,
    pub kind: VehicleKind,
    pub length: f64,
    pub width: f64,
    pub height: f64,
    pub colour: Rgb,
}

/// Stretches (start s, length) of each road that hold no traffic: side roads skip their
/// junction zones, so crossing flows never drive through each other (main-road traffic
/// does pass through junctions; vehicles simply jump the gap on side roads).
pub fn side_gaps(world: &World) -> Vec<Vec<(f64, f64)>> {
    world
        .roads
        .iter()
        .map(|road| {
            if road.id == 0 {
                return Vec::new();
            }
            let mut gaps: Vec<(f64, f64)> = world
                .junctions
                .iter()
                .filter_map(|j| {
                    let &(_, sj) = j.roads.iter().find(|(r, _)| *r == road.id)?;
                    let g = world.roads[j.roads[0].0].reach().max(world.roads[j.roads[1].0].reach()) + 18.0;
                    Some((sj - g, 2.0 * g))
                })
                .collect();
            gaps.sort_by(|a, b| a.0.total_cmp(&b.0));
            gaps
        })
        .collect()
}

/// Keep vehicles this far from road ends, where they wrap around.
const END_MARGIN: f64 = 20.0;

impl World {
    /// Where vehicle `id` is at time `t`.
    pub fn vehicle_at(&self, id: usize, t: f64) -> VehicleState {
        let v = &self.vehicles[id];
        let f = &self.flows[v.flow];
        let road = &self.roads[f.road];
        let gaps = &self.side_gaps[f.road];
        let skipped: f64 = gaps.iter().map(|g| g.1).sum();
        let span = (road.length() - 2.0 * END_MARGIN - skipped).max(1.0);
        let mut s = END_MARGIN + (v.s0 - END_MARGIN + f.dir as f64 * f.travelled(t)).rem_euclid(span);
        for &(start, len) in gaps {
            if s >= start {
                s += len;
            }
        }
        let (x, y) = road.point_at(s, f.d);
        let heading = road.sample(s).heading + if f.dir > 0 { 0.0 } else { std::f64::consts::PI };
        VehicleState {
            id,
            pose: Pose::new(x, y, dw_data::clip::wrap_angle(heading)),
            speed: f.speed_at(t),
            kind: v.kind,
            length: v.length,
            width: v.width,
            height: v.height,
            colour: v.colour,
        }
    }

    /// All vehicles at time `t` whose centre lies within `radius` of (x, y).
    pub fn vehicles_near(&self, x: f64, y: f64, radius: f64, t: f64) -> Vec<VehicleState> {
        (0..self.vehicles.len())
            .map(|i| self.vehicle_at(i, t))
            .filter(|v| (v.pose.x - x).hypot(v.pose.y - y) < radius)
            .collect()
    }
}

fn random_vehicle(flow: usize, s0: f64, rng: &mut ChaCha8Rng) -> Vehicle {
    let kind = match rng.random_range(0..10) {
        0 => VehicleKind::Truck,
        1 | 2 => VehicleKind::Van,
        _ => VehicleKind::Car,
    };
    let (length, width, height) = match kind {
        VehicleKind::Car => (rng.random_range(4.0..4.9), rng.random_range(1.7..1.9), rng.random_range(1.4..1.6)),
        VehicleKind::Van => (rng.random_range(4.8..5.6), 1.95, rng.random_range(1.9..2.3)),
        VehicleKind::Truck => (rng.random_range(7.0..9.5), 2.4, rng.random_range(2.8..3.4)),
    };
    Vehicle { flow, s0, kind, length, width, height, colour: CAR_COLOURS[rng.random_range(0..CAR_COLOURS.len())] }
}

/// Lane flows and their vehicles for every road of `world`.
pub fn populate(world: &World, rng: &mut ChaCha8Rng) -> (Vec<LaneFlow>, Vec<Vehicle>) {
    let mut flows = Vec::new();
    let mut vehicles = Vec::new();
    for road in &world.roads {
        for dir in [1i32, -1] {
            for lane in 0..road.lanes(dir) {
                // Inner lanes are faster; some lanes crawl in stop-and-go waves.
                let speed = rng.random_range(3.0..8.0) + 3.0 * lane as f64 + rng.random_range(0.0..6.0);
                let stop_and_go = rng.random_bool(0.25);
                let flow = LaneFlow {
                    road: road.id,
                    dir,
                    d: road.lane_centre(dir, lane),
                    speed,
                    amp: if stop_and_go { speed } else { 0.0 },
                    omega: if stop_and_go { rng.random_range(0.08..0.2) } else { 0.0 },
                    phase: rng.random_range(0.0..std::f64::consts::TAU),
                };
                let fid = flows.len();
                flows.push(flow);
                let mut s = rng.random_range(END_MARGIN..END_MARGIN + 60.0);
                while s < road.length() - END_MARGIN - 10.0 {
                    vehicles.push(random_vehicle(fid, s, rng));
                    s += rng.random_range(45.0..world.config.traffic_gap * 2.5);
                }
            }
            // Parked cars on the right shoulder, here and there.
            if rng.random_bool(0.5) {
                let (re, le) = road.edges();
                let d = if dir > 0 { re - road.shoulder * 0.5 - 0.4 } else { le + road.shoulder * 0.5 + 0.4 };
                let fid = flows.len();
                flows.push(LaneFlow { road: road.id, dir, d, speed: 0.0, amp: 0.0, omega: 0.0, phase: 0.0 });
                let mut s = rng.random_range(50.0..200.0);
                while s < road.length() - END_MARGIN - 10.0 {
                    let mut v = random_vehicle(fid, s, rng);
                    if v.kind == VehicleKind::Truck {
                        v = random_vehicle(fid, s, rng);
                    }
                    vehicles.push(v);
                    s += rng.random_range(60.0..400.0);
                }
            }
        }
    }
    // Flows of crossing roads meet in junctions without signals; they may pass through
    // each other there. Known simplification, rarely on screen for long.
    (flows, vehicles)
}
