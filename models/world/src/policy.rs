//! The ego driving policy that records the data: a route through the road network
//! (straight on or turning at junctions), lane keeping with pure-pursuit steering,
//! speed changes, curve slow-downs, following and stopping behind traffic, lane
//! changes and overtakes, and random swerves and excursions onto the shoulder, so that
//! recorded relative poses cover the pose vocabulary, not only "straight ahead".

use crate::collision::{Obb, EGO_LENGTH};
use crate::road::STEP;
use crate::world::World;
use anyhow::{bail, Result};
use dw_data::clip::wrap_angle;
use dw_data::Pose;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// What to record.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DriveSpec {
    pub frames: usize,
    pub fps: f64,
    /// World time of frame 0, seconds.
    pub start_time: f64,
}

/// A recorded drive: one pose per frame plus what happened.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Drive {
    pub poses: Vec<Pose>,
    /// Policy events in order, e.g. `turn-left`, `overtake`, `stop`.
    pub events: Vec<String>,
}

/// A point of the planned route: centreline of the road being driven, in the travel
/// direction, with the lane layout there.
#[derive(Debug, Clone, Copy)]
struct RoutePoint {
    x: f64,
    y: f64,
    heading: f64,
    lanes: u32,
    lane_width: f64,
    /// Outer edge of the shoulder on the right, from the centreline (metres).
    right_reach: f64,
    in_junction: bool,
    /// Where on which road this is (road, direction, s); None inside a turn.
    on_road: Option<(usize, i32, f64)>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum ManeuverKind {
    LaneChange,
    Swerve,
    Excursion,
}

/// A lateral manoeuvre: an extra rightward offset profile over time.
#[derive(Debug, Clone, Copy)]
struct Maneuver {
    kind: ManeuverKind,
    t0: f64,
    dur: f64,
    /// Lane change: lane index delta; swerve / excursion: peak offset (metres, + = right).
    amount: f64,
}

impl Maneuver {
    fn done(&self, t: f64) -> bool {
        t >= self.t0 + self.dur
    }

    /// Extra rightward offset at time t, in metres; `lane_width` scales lane changes.
    fn offset(&self, t: f64, lane_width: f64) -> f64 {
        let u = ((t - self.t0) / self.dur).clamp(0.0, 1.0);
        match self.kind {
            ManeuverKind::LaneChange => self.amount * lane_width * u * u * (3.0 - 2.0 * u),
            // Out and back: a raised-cosine bump (excursion holds longer at the peak).
            ManeuverKind::Swerve => self.amount * (PI * u).sin().powi(2),
            ManeuverKind::Excursion => self.amount * (PI * u).sin().powf(0.6),
        }
    }
}

/// Plan a route from road `road` at `s` in direction `dir`, at least `length` metres.
/// Plan a route; `turns` gets (route index where the turn starts, event name).
/// With `straight_first`, the first junction is crossed without turning.
#[allow(clippy::too_many_arguments)]
fn plan_route(world: &World, mut road: usize, mut dir: i32, mut s: f64, length: f64, straight_first: bool, rng: &mut ChaCha8Rng, turns: &mut Vec<(usize, &'static str)>) -> Vec<RoutePoint> {
    let mut pts: Vec<RoutePoint> = Vec::new();
    let point = |road: usize, dir: i32, s: f64, in_junction: bool| {
        let r = &world.roads[road];
        let p = r.sample(s);
        let (re, le) = r.edges();
        RoutePoint {
            x: p.x,
            y: p.y,
            heading: wrap_angle(p.heading + if dir > 0 { 0.0 } else { PI }),
            lanes: r.lanes(dir),
            lane_width: r.lane_width,
            right_reach: if dir > 0 { -re } else { le } + r.shoulder,
            in_junction,
            on_road: Some((road, dir, s)),
        }
    };
    let mut passed: Vec<usize> = Vec::new();
    while (pts.len() as f64) * STEP < length {
        let r = &world.roads[road];
        // Nearest junction ahead on this road not yet passed.
        let ahead = world
            .junctions
            .iter()
            .enumerate()
            .filter(|(ji, _)| !passed.contains(ji))
            .filter_map(|(ji, j)| {
                let k = j.roads.iter().position(|&(rr, _)| rr == road)?;
                let sj = j.roads[k].1;
                ((sj - s) * dir as f64 > 5.0).then_some((ji, k, sj))
            })
            .min_by(|a, b| ((a.2 - s).abs()).total_cmp(&(b.2 - s).abs()));
        let Some((ji, k, sj)) = ahead else {
            // No junction: drive on to 30 m before the road end.
            let end = if dir > 0 { r.length() - 30.0 } else { 30.0 };
            while (end - s) * dir as f64 > 0.0 {
                pts.push(point(road, dir, s, false));
                s += dir as f64 * STEP;
            }
            break;
        };
        passed.push(ji);
        let j = &world.junctions[ji];
        let (other, sb) = j.roads[1 - k];
        let ob = &world.roads[other];
        let half = ob.reach().max(r.reach()) + 3.0;
        let entry = sj - dir as f64 * half;
        while (entry - s) * dir as f64 > 0.0 {
            pts.push(point(road, dir, s, false));
            s += dir as f64 * STEP;
        }
        // Which way does the other road's +s point, seen from our heading?
        let h = r.sample(sj).heading + if dir > 0 { 0.0 } else { PI };
        let cross = (ob.sample(sb).heading - h).sin();
        let choice = if straight_first && passed.len() == 1 { 9 } else { rng.random_range(0..10) };
        let turn = match choice {
            0..=3 => Some(("turn-left", if cross > 0.0 { 1 } else { -1 })),
            4..=6 => Some(("turn-right", if cross > 0.0 { -1 } else { 1 })),
            _ => None,
        };
        let room = |d: i32| if d > 0 { ob.length() - sb } else { sb };
        match turn {
            Some((name, dirb)) if room(dirb) > 120.0 => {
                turns.push((pts.len(), name));
                let exit = sb + dirb as f64 * half;
                let p0 = point(road, dir, s, true);
                let p3 = point(other, dirb, exit, true);
                let c = 0.5523 * half;
                let (h0, h3) = (p0.heading, p3.heading);
                let ctrl = [
                    (p0.x, p0.y),
                    (p0.x + c * h0.cos(), p0.y + c * h0.sin()),
                    (p3.x - c * h3.cos(), p3.y - c * h3.sin()),
                    (p3.x, p3.y),
                ];
                let n = (2.0 * half * 1.6 / STEP).ceil() as usize;
                let bez = |u: f64| {
                    let w = [(1.0 - u).powi(3), 3.0 * u * (1.0 - u).powi(2), 3.0 * u * u * (1.0 - u), u.powi(3)];
                    let x: f64 = (0..4).map(|i| w[i] * ctrl[i].0).sum();
                    let y: f64 = (0..4).map(|i| w[i] * ctrl[i].1).sum();
                    (x, y)
                };
                // Sample densely, then keep points ~STEP apart along the curve.
                let mut last = (p0.x, p0.y);
                let mut acc = 0.0;
                for m in 1..=n * 8 {
                    let q = bez(m as f64 / (n * 8) as f64);
                    acc += (q.0 - last.0).hypot(q.1 - last.1);
                    last = q;
                    if acc >= STEP {
                        acc -= STEP;
                        let lanes = p0.lanes.min(p3.lanes);
                        pts.push(RoutePoint { x: q.0, y: q.1, heading: 0.0, lanes, lane_width: p3.lane_width, right_reach: p3.right_reach, in_junction: true, on_road: None });
                    }
                }
                road = other;
                dir = dirb;
                s = exit;
            }
            _ => {
                let exit = sj + dir as f64 * half;
                while (exit - s) * dir as f64 > 0.0 {
                    pts.push(point(road, dir, s, true));
                    s += dir as f64 * STEP;
                }
            }
        }
    }
    // Headings from the polyline itself, so turns are consistent.
    for i in 0..pts.len() {
        let (a, b) = if i + 1 < pts.len() { (pts[i], pts[i + 1]) } else { (pts[i - 1], pts[i]) };
        pts[i].heading = (b.y - a.y).atan2(b.x - a.x);
    }
    pts
}

/// Curvature of the route at index i (1/m, + = left).
fn route_curvature(route: &[RoutePoint], i: usize) -> f64 {
    if i == 0 || i + 1 >= route.len() {
        return 0.0;
    }
    wrap_angle(route[i + 1].heading - route[i - 1].heading) / (2.0 * STEP)
}

/// Position `d` metres to the right of route point `p`.
fn offset_point(p: &RoutePoint, d: f64) -> (f64, f64) {
    let (s, c) = p.heading.sin_cos();
    (p.x + s * d, p.y - c * d)
}

/// Drive one clip in `world` and return its poses.
pub fn drive(world: &World, spec: &DriveSpec, rng: &mut ChaCha8Rng) -> Result<Drive> {
    if spec.frames == 0 || !(spec.fps > 0.0 && spec.fps.is_finite()) {
        bail!("a drive needs frames >= 1 and a positive fps (got {} frames at {} fps)", spec.frames, spec.fps);
    }
    let duration = spec.frames as f64 / spec.fps;
    let needed = 20.0 * duration + 80.0;
    let total: f64 = world.roads.iter().map(|r| r.length()).sum();
    for _attempt in 0..50 {
        // A start: often shortly before a junction (so turns are common), otherwise a
        // road weighted by length; then a direction, a lane and room ahead.
        let near_junction = !world.junctions.is_empty() && rng.random_bool(0.5);
        let (road, dir, s) = if near_junction {
            let j = &world.junctions[rng.random_range(0..world.junctions.len())];
            let (road, sj) = j.roads[rng.random_range(0..2)];
            let dir = if rng.random_bool(0.5) { 1 } else { -1 };
            (road, dir, sj - dir as f64 * rng.random_range(25.0..90.0))
        } else {
            let mut pick = rng.random_range(0.0..total);
            let mut road = 0;
            for r in &world.roads {
                if pick < r.length() {
                    road = r.id;
                    break;
                }
                pick -= r.length();
            }
            let r = &world.roads[road];
            let dir = if rng.random_bool(0.5) { 1 } else { -1 };
            if r.length() < needed + 80.0 {
                continue;
            }
            let s = if dir > 0 { rng.random_range(40.0..r.length() - needed) } else { rng.random_range(needed..r.length() - 40.0) };
            (road, dir, s)
        };
        let r = &world.roads[road];
        if r.lanes(dir) == 0 || s < 30.0 || s > r.length() - 30.0 {
            continue;
        }
        let lane = rng.random_range(0..r.lanes(dir));
        let mut turns = Vec::new();
        let route = plan_route(world, road, dir, s, needed, false, rng, &mut turns);
        if (route.len() as f64) * STEP < needed.min(150.0) {
            continue;
        }
        let d0 = (lane as f64 + 0.5) * route[0].lane_width;
        let (x0, y0) = offset_point(&route[0], d0);
        let start = Pose::new(x0, y0, route[0].heading);
        // Start with room to the vehicles ahead of and behind us in our lane.
        let crowded = world.vehicles_near(start.x, start.y, 20.0, spec.start_time).iter().any(|v| {
            let (_, dy, _) = start.relative(&v.pose);
            dy.abs() < 2.5
        });
        if crowded || world.collision(&start, spec.start_time).is_some() {
            continue;
        }
        return Ok(Driver::new(world, route, turns, lane, start, spec, rng).run(rng));
    }
    bail!("world {} has no road with room for a {:.0} m drive", world.seed, needed)
}

/// The ego car and its controller state during one drive.
struct Driver<'w> {
    world: &'w World,
    route: Vec<RoutePoint>,
    spec: DriveSpec,
    pose: Pose,
    v: f64,
    kappa: f64,
    idx: usize,
    lane: u32,
    /// Rightward offset actually targeted (rate-limited towards the lane centre).
    offset: f64,
    maneuver: Option<Maneuver>,
    desired: f64,
    next_speed_change: f64,
    events: Vec<String>,
    /// Planned turns (route index, event); reported once the ego gets there.
    turns: Vec<(usize, &'static str)>,
}

impl<'w> Driver<'w> {
    fn new(world: &'w World, route: Vec<RoutePoint>, turns: Vec<(usize, &'static str)>, lane: u32, start: Pose, spec: &DriveSpec, rng: &mut ChaCha8Rng) -> Self {
        let offset = (lane as f64 + 0.5) * route[0].lane_width;
        // Start at the pace of our lane's traffic when there is any near us, since it
        // does not react to us; otherwise anywhere from standstill to brisk.
        let lane_pace = world
            .vehicles_near(start.x, start.y, 80.0, spec.start_time)
            .iter()
            .filter(|v| {
                let (_, dy, dyaw) = start.relative(&v.pose);
                dy.abs() < 1.8 && dyaw.abs() < 0.6
            })
            .map(|v| v.speed)
            .next();
        let v = lane_pace.unwrap_or_else(|| rng.random_range(0.0..14.0));
        Driver {
            world,
            route,
            spec: spec.clone(),
            pose: start,
            v,
            kappa: 0.0,
            idx: 0,
            lane,
            offset,
            maneuver: None,
            desired: v,
            next_speed_change: spec.start_time,
            events: Vec::new(),
            turns,
        }
    }

    fn run(mut self, rng: &mut ChaCha8Rng) -> Drive {
        let dt = 1.0 / self.spec.fps;
        let substeps = 5;
        let mut poses = Vec::with_capacity(self.spec.frames);
        for f in 0..self.spec.frames {
            poses.push(self.pose);
            let t = self.spec.start_time + f as f64 * dt;
            self.decide(t, rng);
            for k in 0..substeps {
                self.step(t + k as f64 * dt / substeps as f64, dt / substeps as f64);
            }
        }
        Drive { poses, events: self.events }
    }

    /// Rightward target offset from the route centreline at time t.
    fn target_offset(&self, t: f64, at: usize) -> f64 {
        let p = &self.route[at.min(self.route.len() - 1)];
        let lane = self.lane.min(p.lanes.saturating_sub(1));
        let base = (lane as f64 + 0.5) * p.lane_width;
        base + self.maneuver.map_or(0.0, |m| m.offset(t, p.lane_width))
    }

    /// High-level decisions once per frame: speed changes and manoeuvres.
    fn decide(&mut self, t: f64, rng: &mut ChaCha8Rng) {
        if t >= self.next_speed_change {
            let r = rng.random_range(0.0..1.0);
            self.desired = match r {
                r if r < 0.1 && self.follower(t).is_none_or(|(gap, _)| gap > 60.0) => {
                    self.events.push("stop".into());
                    0.0
                }
                r if r < 0.35 => rng.random_range(2.0..6.0),
                r if r < 0.8 => rng.random_range(6.0..12.0),
                _ => rng.random_range(12.0..18.0),
            };
            if let Some((gap, v_f)) = self.follower(t) {
                if gap < 40.0 {
                    self.desired = self.desired.max(v_f);
                }
            }
            self.next_speed_change = t + rng.random_range(2.5..7.0);
        }
        if let Some(m) = self.maneuver {
            if m.done(t) {
                if m.kind == ManeuverKind::LaneChange {
                    self.lane = (self.lane as f64 + m.amount).max(0.0) as u32;
                }
                self.maneuver = None;
            }
            return;
        }
        self.reconsider_turn(t, rng);
        let here = self.route[self.idx];
        if here.in_junction || self.route[(self.idx + 40).min(self.route.len() - 1)].in_junction {
            return;
        }
        // Overtake a slow leader when another lane of our direction is free.
        let lead = self.lead_gap(t, self.offset);
        let slow_lead = lead.is_some_and(|g| g < 35.0) && self.v < self.desired - 2.0;
        let lanes = here.lanes;
        let lane_change = |target: u32, dur: f64| Maneuver { kind: ManeuverKind::LaneChange, t0: t, dur, amount: target as f64 - self.lane as f64 };
        let candidate = if slow_lead && lanes > 1 {
            // Pass on the inside lane (towards the centre line) when there is one.
            let target = if self.lane > 0 { self.lane - 1 } else { self.lane + 1 };
            (target < lanes).then(|| (lane_change(target, rng.random_range(2.5..4.0)), "overtake"))
        } else {
            let roll = rng.random_range(0.0..1.0);
            if roll < 0.012 && lanes > 1 {
                let target = match self.lane {
                    0 => 1,
                    l if l + 1 >= lanes => l - 1,
                    l if rng.random_bool(0.5) => l + 1,
                    l => l - 1,
                };
                Some((lane_change(target, rng.random_range(2.5..4.5)), "lane-change"))
            } else if roll < 0.02 {
                let amount = rng.random_range(0.4..1.3) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                Some((Maneuver { kind: ManeuverKind::Swerve, t0: t, dur: rng.random_range(1.5..3.0), amount }, "swerve"))
            } else if roll < 0.026 {
                // Onto the right shoulder: the car's centre ends past the carriageway edge.
                let edge = here.lanes as f64 * here.lane_width;
                let amount = edge - self.offset + rng.random_range(0.0..(here.right_reach - edge).max(0.1));
                Some((Maneuver { kind: ManeuverKind::Excursion, t0: t, dur: rng.random_range(2.0..4.0), amount }, "excursion"))
            } else {
                None
            }
        };
        if let Some((m, name)) = candidate {
            if self.maneuver_is_safe(&m, t) {
                self.events.push(name.to_string());
                self.maneuver = Some(m);
            }
        }
    }

    /// Shortly before a planned turn, check it against the traffic; when it would cut
    /// through a vehicle, go straight on instead (re-planning the rest of the route).
    fn reconsider_turn(&mut self, t: f64, rng: &mut ChaCha8Rng) {
        let Some(&(at, _)) = self.turns.first() else { return };
        let dist = at.saturating_sub(self.idx) as f64 * STEP;
        if dist > 25.0 || !self.crossing_conflict(t, self.idx) {
            return;
        }
        // Re-plan from the last point on a road before the turn.
        let Some(from) = (self.idx..at).rev().find(|&k| self.route[k].on_road.is_some()) else { return };
        let Some((road, dir, s)) = self.route[from].on_road else { return };
        let remaining = (self.route.len() - from) as f64 * STEP;
        let mut turns = Vec::new();
        let tail = plan_route(self.world, road, dir, s, remaining, true, rng, &mut turns);
        if tail.len() < 2 {
            return;
        }
        self.route.truncate(from);
        self.turns = turns.into_iter().map(|(k, e)| (k + from, e)).collect();
        self.route.extend(tail);
    }

    /// Would the manoeuvre, flown at the current speed, stay clear of everything?
    fn maneuver_is_safe(&self, m: &Maneuver, t: f64) -> bool {
        let speed = self.v.max(3.0);
        let mut tau = 0.0;
        while tau <= m.dur + 1.0 {
            let at = self.idx + (speed * tau / STEP) as usize;
            if at + 1 >= self.route.len() {
                return false;
            }
            let p = &self.route[at];
            let lane = self.lane.min(p.lanes.saturating_sub(1));
            let d = (lane as f64 + 0.5) * p.lane_width + m.offset(t + tau, p.lane_width);
            let (x, y) = offset_point(p, d);
            if self.world.collision(&Pose::new(x, y, p.heading), t + tau).is_some() || p.in_junction {
                return false;
            }
            tau += 0.25;
        }
        true
    }

    /// Free distance ahead along the route (at rightward offset `d`) before the ego
    /// footprint would overlap a vehicle or prop at time t; None if clear for 60 m.
    fn lead_gap(&self, t: f64, d: f64) -> Option<f64> {
        let near: Vec<Obb> = self
            .world
            .vehicles_near(self.pose.x, self.pose.y, 75.0, t)
            .iter()
            .map(|v| Obb { x: v.pose.x, y: v.pose.y, hl: v.length / 2.0 + 0.5, hw: v.width / 2.0 + 0.2, yaw: v.pose.yaw })
            .collect();
        if near.is_empty() {
            return None;
        }
        let mut ahead = 1.0;
        while ahead < 60.0 {
            let at = self.idx + (ahead / STEP) as usize;
            if at >= self.route.len() {
                return None;
            }
            let p = &self.route[at];
            let (x, y) = offset_point(p, d);
            let ego = Obb::ego(&Pose::new(x, y, p.heading));
            if near.iter().any(|o| o.overlaps(&ego)) {
                return Some((ahead - 1.0).max(0.0));
            }
            ahead += 1.0;
        }
        None
    }

    /// Distance to the next junction zone within braking range, if we are not in one.
    fn junction_ahead(&self, i: usize) -> Option<f64> {
        if self.route[i].in_junction {
            return None;
        }
        let reach = (self.v * self.v / 6.0 + 12.0) as usize;
        (i..(i + reach).min(self.route.len())).find(|&j| self.route[j].in_junction).map(|j| (j - i) as f64 * STEP)
    }

    /// Would driving on at the current pace through the junction hit a vehicle?
    fn crossing_conflict(&self, t: f64, i: usize) -> bool {
        let speed = self.v.max(4.0);
        (1..=20).any(|k| {
            let tau = k as f64 * 0.25;
            let at = i + (speed * tau / STEP) as usize;
            at < self.route.len() && self.route[at].in_junction && {
                let p = &self.route[at];
                let (x, y) = offset_point(p, self.offset);
                matches!(self.world.collision(&Pose::new(x, y, p.heading), t + tau), Some(crate::Collision::Vehicle { .. }))
            }
        })
    }

    /// The nearest vehicle behind us in our lane: (bumper gap in metres, its speed).
    fn follower(&self, t: f64) -> Option<(f64, f64)> {
        self.world
            .vehicles_near(self.pose.x, self.pose.y, 60.0, t)
            .iter()
            .filter_map(|v| {
                let (dx, dy, dyaw) = self.pose.relative(&v.pose);
                let same_lane = dx < 0.0 && dy.abs() < 1.8 && dyaw.abs() < 0.6;
                same_lane.then(|| (-dx - 0.5 * (v.length + EGO_LENGTH), v.speed))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
    }

    /// One integration substep of the bicycle model with pure pursuit and speed control.
    fn step(&mut self, t: f64, dt: f64) {
        // Advance the route index to the nearest point ahead.
        let n = self.route.len();
        let dist = |i: usize, p: &Pose| (self.route[i].x - p.x).hypot(self.route[i].y - p.y);
        let mut i = self.idx;
        while i + 1 < n && i < self.idx + 40 && dist(i + 1, &self.pose) <= dist(i, &self.pose) {
            i += 1;
        }
        self.idx = i;
        if let Some(k) = self.turns.iter().position(|&(at, _)| at <= i) {
            self.events.push(self.turns.remove(k).1.to_string());
        }
        let end_gap = (n - 1 - i) as f64 * STEP;

        // Lateral target, rate-limited so lane changes after turns stay smooth.
        let target = self.target_offset(t, i);
        let max_rate = 1.5 * dt;
        self.offset += (target - self.offset).clamp(-max_rate, max_rate);
        if self.maneuver.is_some() {
            self.offset = target;
        }

        // Pure pursuit towards a look-ahead point on the offset route.
        let look = (3.0 + 0.9 * self.v).clamp(5.0, 20.0);
        let li = (i + (look / STEP) as usize).min(n - 1);
        let (tx, ty) = offset_point(&self.route[li], self.target_offset(t, li).min(self.offset + 2.0).max(self.offset - 2.0));
        let (lx, ly, _) = self.pose.relative(&Pose::new(tx, ty, 0.0));
        let l2 = (lx * lx + ly * ly).max(1.0);
        let kappa_cmd = (2.0 * ly / l2).clamp(-0.2, 0.2);
        let max_dk = 0.8 * dt;
        self.kappa += (kappa_cmd - self.kappa).clamp(-max_dk, max_dk);

        // Speed: desired, curves ahead, leader, route end.
        let mut v_allow = self.desired;
        let horizon = (self.v * self.v / 6.0 + 15.0) as usize;
        for k in 0..horizon {
            let j = (i + k).min(n - 1);
            let kap = route_curvature(&self.route, j).abs().max(1e-4);
            let v_curve = (2.0 / kap).sqrt();
            v_allow = v_allow.min((v_curve * v_curve + 2.0 * 3.0 * k as f64 * STEP).sqrt());
        }
        if let Some(gap) = self.lead_gap(t, self.offset) {
            let room = (gap - 4.0).max(0.0);
            v_allow = v_allow.min((2.0 * 3.5 * room).sqrt());
            if gap < 30.0 && !self.events.last().is_some_and(|e| e == "follow") {
                self.events.push("follow".into());
            }
        }
        v_allow = v_allow.min((2.0 * 3.0 * (end_gap - 5.0).max(0.0)).sqrt());
        // Traffic does not react to us: keep ahead of a follower closing in.
        // Yield to crossing traffic before entering a junction: always on a side road
        // (its traffic leaves a gap around junctions, so nobody runs into us there),
        // on the main road only with nobody behind us.
        let follower = self.follower(t);
        let side_road = self.route[i].on_road.is_some_and(|(road, _, _)| road != 0);
        if let Some(entry) = self.junction_ahead(i) {
            if (side_road || follower.is_none()) && self.crossing_conflict(t, i) {
                v_allow = v_allow.min((2.0 * 3.0 * (entry - 3.0).max(0.0)).sqrt());
            }
        }
        // Speed up early enough that a faster follower never closes the gap: at 3 m/s^2
        // the gap shrinks by (v_f - v)^2 / 6 before the speeds match.
        if let Some((gap, v_f)) = follower {
            if v_f > self.v - 1.0 && gap - 8.0 < (v_f - self.v).max(0.0).powi(2) / 6.0 + 10.0 {
                v_allow = v_allow.max(v_f + ((10.0 - gap) / 3.0).clamp(0.0, 3.0));
            }
        }
        let accel = (2.5 * (v_allow - self.v)).clamp(-8.0, 3.5);
        self.v = (self.v + accel * dt).max(0.0);

        // Kinematic bicycle, integrated at the midpoint heading.
        let dyaw = self.v * self.kappa * dt;
        let mid = self.pose.yaw + 0.5 * dyaw;
        let ds = self.v * dt;
        self.pose = Pose::new(self.pose.x + ds * mid.cos(), self.pose.y + ds * mid.sin(), wrap_angle(self.pose.yaw + dyaw));
    }
}
