//! Collision and on-road queries for an ego pose at time t (planning metrics and
//! path validation).

use crate::world::{Footprint, PropKind, World};
use dw_data::Pose;
use serde::{Deserialize, Serialize};

/// Ego car size (metres): the pose is the centre of this rectangle.
pub const EGO_LENGTH: f64 = 4.5;
pub const EGO_WIDTH: f64 = 1.9;

/// An oriented rectangle on the ground.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Obb {
    pub x: f64,
    pub y: f64,
    pub hl: f64,
    pub hw: f64,
    pub yaw: f64,
}

impl Obb {
    pub fn ego(p: &Pose) -> Obb {
        Obb { x: p.x, y: p.y, hl: EGO_LENGTH / 2.0, hw: EGO_WIDTH / 2.0, yaw: p.yaw }
    }

    pub fn corners(&self) -> [(f64, f64); 4] {
        let (s, c) = self.yaw.sin_cos();
        [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)].map(|(a, b)| {
            let (lx, ly) = (a * self.hl, b * self.hw);
            (self.x + c * lx - s * ly, self.y + s * lx + c * ly)
        })
    }

    /// Separating-axis test between two rectangles.
    pub fn overlaps(&self, o: &Obb) -> bool {
        let axes = [self.yaw, self.yaw + std::f64::consts::FRAC_PI_2, o.yaw, o.yaw + std::f64::consts::FRAC_PI_2];
        let (ca, cb) = (self.corners(), o.corners());
        axes.iter().all(|&a| {
            let (s, c) = a.sin_cos();
            let proj = |pts: &[(f64, f64); 4]| {
                pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &(x, y)| {
                    let v = x * c + y * s;
                    (lo.min(v), hi.max(v))
                })
            };
            let (a0, a1) = proj(&ca);
            let (b0, b1) = proj(&cb);
            a1 >= b0 && b1 >= a0
        })
    }

    /// Does a disc overlap this rectangle?
    pub fn overlaps_circle(&self, x: f64, y: f64, r: f64) -> bool {
        let (s, c) = self.yaw.sin_cos();
        let (dx, dy) = (x - self.x, y - self.y);
        let lx = (c * dx + s * dy).clamp(-self.hl, self.hl);
        let ly = (-s * dx + c * dy).clamp(-self.hw, self.hw);
        let (px, py) = (self.x + c * lx - s * ly, self.y + s * lx + c * ly);
        (px - x).hypot(py - y) <= r
    }
}

/// What the ego hit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Collision {
    Vehicle { id: usize },
    Prop { id: usize, prop: PropKind },
}

impl World {
    /// The first obstacle or vehicle the ego footprint at `pose` overlaps at time `t`.
    pub fn collision(&self, pose: &Pose, t: f64) -> Option<Collision> {
        let ego = Obb::ego(pose);
        let r = 12.0;
        for v in self.vehicles_near(pose.x, pose.y, r, t) {
            let ob = Obb { x: v.pose.x, y: v.pose.y, hl: v.length / 2.0, hw: v.width / 2.0, yaw: v.pose.yaw };
            if ego.overlaps(&ob) {
                return Some(Collision::Vehicle { id: v.id });
            }
        }
        for id in self.props_in_box(pose.x - 4.0, pose.y - 4.0, pose.x + 4.0, pose.y + 4.0) {
            let p = &self.props[id];
            let hit = match p.footprint {
                Footprint::Circle { x, y, r } => ego.overlaps_circle(x, y, r),
                Footprint::Rect { x, y, hl, hw, yaw } => ego.overlaps(&Obb { x, y, hl, hw, yaw }),
            };
            if hit {
                return Some(Collision::Prop { id, prop: p.kind });
            }
        }
        None
    }

    /// Are all four corners of the ego footprint on a carriageway?
    pub fn on_road(&self, pose: &Pose) -> bool {
        Obb::ego(pose).corners().iter().all(|&(x, y)| self.surface(x, y).is_road())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rectangles_and_circles() {
        let a = Obb { x: 0.0, y: 0.0, hl: 2.0, hw: 1.0, yaw: 0.0 };
        assert!(a.overlaps(&Obb { x: 3.5, y: 0.0, hl: 2.0, hw: 1.0, yaw: 0.0 }));
        assert!(!a.overlaps(&Obb { x: 4.5, y: 0.0, hl: 2.0, hw: 1.0, yaw: 0.0 }));
        let diamond = |x| Obb { x, y: 0.0, hl: 1.0, hw: 1.0, yaw: std::f64::consts::FRAC_PI_4 };
        assert!(a.overlaps(&diamond(3.2)), "corner at x = 1.79 reaches into a");
        assert!(!a.overlaps(&diamond(3.6)), "corner at x = 2.19 stays clear");
        assert!(a.overlaps_circle(2.3, 0.0, 0.4));
        assert!(!a.overlaps_circle(2.5, 1.5, 0.4));
    }
}
