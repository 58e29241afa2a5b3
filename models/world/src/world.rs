//! World generation from a seed: the road network with junctions, roadside props,
//! traffic flows and the look. Everything is a pure function of the seed, so the same
//! seed always gives the same world, and any time t and ego pose can be rendered.

use crate::grid::Grid;
use crate::palette::{Look, Palette, Rgb};
use crate::road::{trace, CentreLine, Piece, Road, RoadCoord, RoadPoint, STEP};
use crate::shape::Shape;
use crate::traffic::{LaneFlow, Vehicle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::{FRAC_PI_2, PI};

/// Knobs of world generation. The defaults are the bundled world.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WorldConfig {
    /// Length of the main road in metres.
    pub main_length: f64,
    /// Chance that a long straight of the main road gets a junction.
    pub junction_chance: f64,
    /// Length of each arm of a crossing road.
    pub arm_length: (f64, f64),
    /// Mean gap between vehicles in a lane, metres.
    pub traffic_gap: f64,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig { main_length: 3000.0, junction_chance: 0.7, arm_length: (350.0, 700.0), traffic_gap: 70.0 }
    }
}

/// Where two roads cross.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Junction {
    pub x: f64,
    pub y: f64,
    /// (road id, s) of the crossing point on each road.
    pub roads: [(usize, f64); 2],
}

/// What kind of thing a prop is (for the map and collision reports).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PropKind {
    Tree,
    Pole,
    Building,
    Wall,
}

/// A static roadside object: its solids and its footprint on the ground.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Prop {
    pub kind: PropKind,
    pub parts: Vec<Part>,
    pub footprint: Footprint,
}

/// One solid with a colour.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub struct Part {
    pub shape: Shape,
    pub colour: Rgb,
    /// Paint a grid of windows on vertical faces (buildings).
    pub windows: bool,
}

/// Ground footprint used by collision queries and the bird's-eye map.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Footprint {
    Circle { x: f64, y: f64, r: f64 },
    /// Rectangle centred at (x, y) with half length `hl` along `yaw` and half width `hw`.
    Rect { x: f64, y: f64, hl: f64, hw: f64, yaw: f64 },
}

/// Up to four roads near a point, each with the point in that road's frame.
#[derive(Debug, Clone, Copy)]
pub struct Nearby {
    pub items: [RoadCoord; 4],
    pub n: usize,
}

impl Nearby {
    pub fn as_slice(&self) -> &[RoadCoord] {
        &self.items[..self.n]
    }
}

/// What the ground is at a point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    Asphalt,
    Marking { yellow: bool },
    Shoulder,
    Curb,
    Offroad,
}

impl Surface {
    /// Drivable: asphalt or a painted line on it.
    pub fn is_road(self) -> bool {
        matches!(self, Surface::Asphalt | Surface::Marking { .. })
    }
}

/// The whole procedural world of one seed.
#[derive(Debug, Clone)]
pub struct World {
    pub seed: u64,
    pub config: WorldConfig,
    pub palette: Palette,
    pub roads: Vec<Road>,
    pub junctions: Vec<Junction>,
    pub props: Vec<Prop>,
    pub flows: Vec<LaneFlow>,
    pub vehicles: Vec<Vehicle>,
    /// Seed of the distant hill silhouette.
    pub hills_seed: u64,
    /// Per road, stretches without traffic (see [`crate::traffic::side_gaps`]).
    pub side_gaps: Vec<Vec<(f64, f64)>>,
    segments: Grid<(u32, u32)>,
    prop_grid: Grid<u32>,
}

/// Extra margin around a road's reach in which the grid keeps its segments.
const GRID_MARGIN: f64 = 3.0;

impl World {
    /// The bundled world of `seed`.
    pub fn generate(seed: u64) -> World {
        World::generate_with(seed, WorldConfig::default())
    }

    pub fn generate_with(seed: u64, config: WorldConfig) -> World {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xD21F_0A0D_5EED);
        let look = Look::ALL[rng.random_range(0..Look::ALL.len())];
        let palette = Palette::new(look, &mut rng);
        let (roads, junctions) = road_network(&config, &mut rng);
        let segments = segment_grid(&roads);
        let mut world = World {
            seed,
            config,
            palette,
            roads,
            junctions,
            props: Vec::new(),
            flows: Vec::new(),
            vehicles: Vec::new(),
            hills_seed: rng.random(),
            side_gaps: Vec::new(),
            prop_grid: Grid::new(0.0, 0.0, 1.0, 1.0, 1.0),
            segments,
        };
        world.props = crate::props::place_props(&world, &mut rng);
        world.prop_grid = prop_grid(&world.props, &world.bounds());
        world.side_gaps = crate::traffic::side_gaps(&world);
        let (flows, vehicles) = crate::traffic::populate(&world, &mut rng);
        world.flows = flows;
        world.vehicles = vehicles;
        world
    }

    /// Roads whose reach (plus a margin) covers (x, y), with the point in each road's frame.
    pub fn nearby_roads(&self, x: f64, y: f64) -> Nearby {
        // Find the nearest segment of each road by squared distance, then project once.
        let mut best: [(u32, u32, f64); 4] = [(u32::MAX, 0, f64::INFINITY); 4];
        let mut n = 0;
        for &(r, i) in self.segments.at(x, y) {
            let d2 = self.roads[r as usize].dist2_segment(i as usize, x, y);
            match best[..n].iter().position(|b| b.0 == r) {
                Some(k) => {
                    if d2 < best[k].2 {
                        best[k] = (r, i, d2);
                    }
                }
                None if n < 4 => {
                    best[n] = (r, i, d2);
                    n += 1;
                }
                None => {}
            }
        }
        let empty = RoadCoord { road: 0, s: 0.0, d: f64::INFINITY };
        let mut out = Nearby { items: [empty; 4], n };
        for k in 0..n {
            out.items[k] = self.roads[best[k].0 as usize].project_segment(best[k].1 as usize, x, y);
        }
        out
    }

    /// The ground surface at (x, y). Where roads overlap (junctions) asphalt wins and
    /// the lines of one road are not painted across the other's carriageway.
    pub fn surface(&self, x: f64, y: f64) -> Surface {
        let near = self.nearby_roads(x, y);
        let near = near.as_slice();
        let on_carriageway = |rc: &RoadCoord| {
            let road = &self.roads[rc.road];
            let (re, le) = road.edges();
            rc.d >= re && rc.d <= le && rc.s > 0.0 && rc.s < road.length()
        };
        let mut best = Surface::Offroad;
        for rc in near {
            let road = &self.roads[rc.road];
            let (re, le) = road.edges();
            if on_carriageway(rc) {
                let crosses_other = near.iter().any(|o| o.road != rc.road && on_carriageway(o));
                if !crosses_other {
                    if let Some(m) = marking(road, rc.s, rc.d) {
                        return m;
                    }
                }
                best = Surface::Asphalt;
            } else if best != Surface::Asphalt {
                let outer_r = re - road.shoulder;
                let outer_l = le + road.shoulder;
                if (rc.d - outer_r).abs() < 0.15 || (rc.d - outer_l).abs() < 0.15 {
                    best = Surface::Curb;
                } else if rc.d > outer_r && rc.d < outer_l && best != Surface::Curb {
                    best = Surface::Shoulder;
                }
            }
        }
        best
    }

    /// Props whose footprint may overlap the box [x0, x1] x [y0, y1].
    pub fn props_in_box(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> Vec<usize> {
        let mut ids = Vec::new();
        self.prop_grid.in_box(x0, y0, x1, y1, &mut ids);
        ids.sort_unstable();
        ids.dedup();
        ids.into_iter().map(|i| i as usize).collect()
    }

    /// Horizontal extent of the road network [x0, y0, x1, y1] (with margins).
    pub fn bounds(&self) -> [f64; 4] {
        bounds(&self.roads)
    }
}

/// Painted lines of `road` at (s, d), if any.
fn marking(road: &Road, s: f64, d: f64) -> Option<Surface> {
    let w = road.lane_width;
    let dash = |s: f64| s.rem_euclid(9.0) < 3.0;
    let (re, le) = road.edges();
    // Edge lines just inside the carriageway.
    if (d - (re + 0.2)).abs() < 0.07 || (d - (le - 0.2)).abs() < 0.07 {
        return Some(Surface::Marking { yellow: false });
    }
    if road.lanes_fwd > 0 && road.lanes_back > 0 {
        match road.centre_line {
            CentreLine::DoubleYellow => {
                if (d.abs() - 0.12).abs() < 0.06 {
                    return Some(Surface::Marking { yellow: true });
                }
            }
            CentreLine::SolidWhite => {
                if d.abs() < 0.07 {
                    return Some(Surface::Marking { yellow: false });
                }
            }
            CentreLine::DashedWhite => {
                if d.abs() < 0.07 && dash(s) {
                    return Some(Surface::Marking { yellow: false });
                }
            }
        }
    }
    // Dashed separators between lanes of one direction.
    let k = (d.abs() / w).round();
    let lanes = if d < 0.0 { road.lanes_fwd } else { road.lanes_back };
    if k >= 1.0 && (k as u32) < lanes && (d.abs() - k * w).abs() < 0.07 && dash(s) {
        return Some(Surface::Marking { yellow: false });
    }
    None
}

fn bounds(roads: &[Road]) -> [f64; 4] {
    let mut b = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for r in roads {
        for p in &r.points {
            b[0] = b[0].min(p.x);
            b[1] = b[1].min(p.y);
            b[2] = b[2].max(p.x);
            b[3] = b[3].max(p.y);
        }
    }
    let m = 100.0;
    [b[0] - m, b[1] - m, b[2] + m, b[3] + m]
}

fn segment_grid(roads: &[Road]) -> Grid<(u32, u32)> {
    let b = bounds(roads);
    let mut g = Grid::new(b[0], b[1], b[2], b[3], 12.0);
    for road in roads {
        let reach = road.reach() + GRID_MARGIN;
        for i in 0..road.points.len() - 1 {
            let (a, c) = (road.points[i], road.points[i + 1]);
            g.insert_box(
                a.x.min(c.x) - reach,
                a.y.min(c.y) - reach,
                a.x.max(c.x) + reach,
                a.y.max(c.y) + reach,
                (road.id as u32, i as u32),
            );
        }
    }
    g
}

fn prop_grid(props: &[Prop], b: &[f64; 4]) -> Grid<u32> {
    let mut g = Grid::new(b[0] - 100.0, b[1] - 100.0, b[2] + 100.0, b[3] + 100.0, 16.0);
    for (i, p) in props.iter().enumerate() {
        let (x, y, r) = match p.footprint {
            Footprint::Circle { x, y, r } => (x, y, r),
            Footprint::Rect { x, y, hl, hw, .. } => (x, y, (hl * hl + hw * hw).sqrt()),
        };
        g.insert_box(x - r, y - r, x + r, y + r, i as u32);
    }
    g
}

/// Random lane layout of a road.
fn lane_layout(rng: &mut ChaCha8Rng, main: bool) -> (u32, u32, f64, f64, CentreLine) {
    let lanes = if main {
        *[1u32, 1, 2, 2, 2, 3, 3, 4].get(rng.random_range(0..8)).unwrap_or(&2)
    } else {
        *[1u32, 1, 1, 2].get(rng.random_range(0..4)).unwrap_or(&1)
    };
    let width = rng.random_range(3.2..3.7);
    let shoulder = rng.random_range(0.8..2.5);
    let centre = match (lanes, rng.random_range(0..3)) {
        (1, 0) => CentreLine::DashedWhite,
        (_, 1) => CentreLine::SolidWhite,
        _ => CentreLine::DoubleYellow,
    };
    (lanes, lanes, width, shoulder, centre)
}

/// Pieces for a road of about `length` metres, keeping the heading within
/// `max_turn` of the initial one so roads wander but never loop back.
fn pieces(rng: &mut ChaCha8Rng, length: f64, min_radius: f64, max_turn: f64) -> (Vec<Piece>, Vec<(f64, f64)>) {
    let mut out = Vec::new();
    let mut straights = Vec::new(); // (start s, length) of long straights
    let (mut s, mut heading) = (0.0, 0.0f64);
    while s < length {
        if rng.random_bool(0.5) {
            let len = rng.random_range(60.0..320.0);
            straights.push((s, len));
            out.push(Piece::Straight { length: len });
            s += len;
        } else {
            let radius = rng.random_range(min_radius..min_radius * 8.0);
            let mut angle = rng.random_range(0.25..1.3f64) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            if (heading + angle).abs() > max_turn {
                angle = -angle;
            }
            heading += angle;
            out.push(Piece::Arc { radius, angle });
            s += radius * angle.abs();
        }
    }
    (out, straights)
}

fn road_network(cfg: &WorldConfig, rng: &mut ChaCha8Rng) -> (Vec<Road>, Vec<Junction>) {
    let h0 = rng.random_range(-PI..PI);
    let (main_pieces, straights) = pieces(rng, cfg.main_length, 40.0, 1.4);
    let (lf, lb, w, sh, cl) = lane_layout(rng, true);
    let main = Road {
        id: 0,
        points: trace(RoadPoint { x: 0.0, y: 0.0, heading: h0 }, &main_pieces),
        lanes_fwd: lf,
        lanes_back: lb,
        lane_width: w,
        shoulder: sh,
        centre_line: cl,
    };
    let mut roads = vec![main];
    let mut junctions = Vec::new();
    for &(s0, len) in &straights {
        if len < 140.0 || s0 < 150.0 || s0 + len > roads[0].length() - 150.0 || !rng.random_bool(cfg.junction_chance) {
            continue;
        }
        let sj = (s0 + len * rng.random_range(0.35..0.65)).round();
        let pj = roads[0].sample(sj);
        // Keep junctions apart so their arms do not tangle.
        if junctions.iter().any(|j: &Junction| (j.x - pj.x).hypot(j.y - pj.y) < 250.0) {
            continue;
        }
        let (lf, lb, w, sh, cl) = lane_layout(rng, false);
        let cross_heading = pj.heading + FRAC_PI_2 + rng.random_range(-0.15..0.15);
        let mut arms = Vec::new();
        for side in [0.0, PI] {
            let len = rng.random_range(cfg.arm_length.0..cfg.arm_length.1);
            let (p, _) = pieces(rng, len, 120.0, 0.6);
            let start = RoadPoint { x: pj.x, y: pj.y, heading: cross_heading + side };
            let pts = trace(start, &p);
            // Cut an arm where it comes close to another road, away from its own junction.
            let mut keep = pts.len();
            'pts: for (k, q) in pts.iter().enumerate().skip(60) {
                for r in &roads {
                    let step = 4;
                    for rp in r.points.iter().step_by(step) {
                        if (rp.x - q.x).hypot(rp.y - q.y) < r.reach() + 25.0 {
                            keep = k.saturating_sub(20);
                            break 'pts;
                        }
                    }
                }
            }
            arms.push(pts[..keep.max(2)].to_vec());
        }
        // Cross road = arm 2 reversed (heading flipped) + arm 1, so +s runs through J.
        let mut points: Vec<RoadPoint> = arms[1]
            .iter()
            .rev()
            .map(|p| RoadPoint { x: p.x, y: p.y, heading: p.heading + PI })
            .collect();
        let sj_cross = (points.len() - 1) as f64 * STEP;
        points.extend_from_slice(&arms[0][1..]);
        if points.len() < 150 {
            continue;
        }
        let id = roads.len();
        roads.push(Road { id, points, lanes_fwd: lf, lanes_back: lb, lane_width: w, shoulder: sh, centre_line: cl });
        junctions.push(Junction { x: pj.x, y: pj.y, roads: [(0, sj), (id, sj_cross)] });
    }
    (roads, junctions)
}
