//! Roads: a sampled centreline plus a lane layout. Right-hand traffic: lanes driving
//! along +s lie to the right of the centreline (negative lateral offset `d`).

use serde::{Deserialize, Serialize};

/// Spacing of centreline samples in metres.
pub const STEP: f64 = 1.0;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RoadPoint {
    pub x: f64,
    pub y: f64,
    /// Heading of +s, radians CCW from +x.
    pub heading: f64,
}

/// Kind of line painted between the two travel directions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum CentreLine {
    DoubleYellow,
    SolidWhite,
    DashedWhite,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Road {
    pub id: usize,
    /// Centreline samples `STEP` metres apart: sample i is at s = i * STEP.
    pub points: Vec<RoadPoint>,
    /// Lanes driving along +s (on the right) and along -s (on the left).
    pub lanes_fwd: u32,
    pub lanes_back: u32,
    pub lane_width: f64,
    /// Paved shoulder beyond each edge line, metres.
    pub shoulder: f64,
    pub centre_line: CentreLine,
}

/// A point expressed in a road's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoadCoord {
    pub road: usize,
    /// Arc length along the centreline.
    pub s: f64,
    /// Signed lateral offset, positive to the left of +s.
    pub d: f64,
}

impl Road {
    pub fn length(&self) -> f64 {
        (self.points.len().saturating_sub(1)) as f64 * STEP
    }

    /// Offset of the right edge line (negative) and of the left edge line (positive).
    pub fn edges(&self) -> (f64, f64) {
        (-(self.lanes_fwd as f64) * self.lane_width, self.lanes_back as f64 * self.lane_width)
    }

    /// Distance from the centreline to the outer border of the shoulder, on the wider side.
    pub fn reach(&self) -> f64 {
        self.lanes_fwd.max(self.lanes_back) as f64 * self.lane_width + self.shoulder
    }

    /// Number of lanes driving in `dir` (+1 along +s, -1 against).
    pub fn lanes(&self, dir: i32) -> u32 {
        if dir > 0 {
            self.lanes_fwd
        } else {
            self.lanes_back
        }
    }

    /// Centreline point at arc length `s` (clamped to the road), linearly interpolated.
    pub fn sample(&self, s: f64) -> RoadPoint {
        let n = self.points.len();
        let f = (s / STEP).clamp(0.0, (n - 1) as f64);
        let i = (f.floor() as usize).min(n.saturating_sub(2));
        let u = f - i as f64;
        let (a, b) = (self.points[i], self.points[(i + 1).min(n - 1)]);
        let dh = dw_data::clip::wrap_angle(b.heading - a.heading);
        RoadPoint { x: a.x + (b.x - a.x) * u, y: a.y + (b.y - a.y) * u, heading: a.heading + dh * u }
    }

    /// World position at (s, d).
    pub fn point_at(&self, s: f64, d: f64) -> (f64, f64) {
        let p = self.sample(s);
        let (sn, cs) = p.heading.sin_cos();
        (p.x - sn * d, p.y + cs * d)
    }

    /// Squared distance from a world point to segment `i` (cheap: no square root).
    pub fn dist2_segment(&self, i: usize, x: f64, y: f64) -> f64 {
        let a = self.points[i];
        let b = self.points[i + 1];
        let (ex, ey) = (b.x - a.x, b.y - a.y);
        let u = (((x - a.x) * ex + (y - a.y) * ey) / (ex * ex + ey * ey)).clamp(0.0, 1.0);
        let (dx, dy) = (x - a.x - ex * u, y - a.y - ey * u);
        dx * dx + dy * dy
    }

    /// Project a world point onto segment `i` (from sample i to i+1).
    pub fn project_segment(&self, i: usize, x: f64, y: f64) -> RoadCoord {
        let a = self.points[i];
        let b = self.points[i + 1];
        let (ex, ey) = (b.x - a.x, b.y - a.y);
        let len2 = ex * ex + ey * ey;
        let u = (((x - a.x) * ex + (y - a.y) * ey) / len2).clamp(0.0, 1.0);
        let (px, py) = (a.x + ex * u, a.y + ey * u);
        let len = len2.sqrt();
        let cross = (ex * (y - a.y) - ey * (x - a.x)) / len;
        let dist = ((x - px).powi(2) + (y - py).powi(2)).sqrt();
        RoadCoord { road: self.id, s: (i as f64 + u) * STEP, d: dist.copysign(cross) }
    }

    /// Signed lateral offset of the centre of `lane` (0 = next to the centre line)
    /// for traffic driving in `dir`.
    pub fn lane_centre(&self, dir: i32, lane: u32) -> f64 {
        let d = (lane as f64 + 0.5) * self.lane_width;
        if dir > 0 {
            -d
        } else {
            d
        }
    }
}

/// One piece of a road under construction.
#[derive(Debug, Clone, Copy)]
pub enum Piece {
    Straight { length: f64 },
    /// Arc of `radius` metres turning by `angle` radians (positive = left).
    Arc { radius: f64, angle: f64 },
}

/// Trace pieces from a start point into samples spaced `STEP` apart.
pub fn trace(start: RoadPoint, pieces: &[Piece]) -> Vec<RoadPoint> {
    let mut pts = vec![start];
    let mut cur = start;
    for piece in pieces {
        let (length, curvature) = match *piece {
            Piece::Straight { length } => (length, 0.0),
            Piece::Arc { radius, angle } => (radius * angle.abs(), angle.signum() / radius),
        };
        let steps = (length / STEP).round() as usize;
        for _ in 0..steps {
            // Midpoint heading keeps arcs on their circle to second order.
            let mid = cur.heading + 0.5 * curvature * STEP;
            cur = RoadPoint {
                x: cur.x + STEP * mid.cos(),
                y: cur.y + STEP * mid.sin(),
                heading: cur.heading + curvature * STEP,
            };
            pts.push(cur);
        }
    }
    pts
}
