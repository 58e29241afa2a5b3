//! Analytic solids the camera ray-casts against: boxes turned about z, upright
//! cylinders and ellipsoids. Every prop and vehicle is made of these.

use serde::{Deserialize, Serialize};

pub type V3 = [f64; 3];

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Shape {
    /// Box centred at `c` with half extents `half` in its own frame, turned by `yaw`.
    Box { c: V3, half: V3, yaw: f64 },
    /// Upright cylinder with its axis at (x, y), from z0 to z1.
    Cylinder { x: f64, y: f64, r: f64, z0: f64, z1: f64 },
    /// Ellipsoid centred at `c`, horizontal radius `r`, vertical radius `rz`.
    Ellipsoid { c: V3, r: f64, rz: f64 },
}

/// A ray hit: distance along the (unit) ray and the outward surface normal, plus the
/// hit point in the shape's local frame (used for window patterns).
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f64,
    pub normal: V3,
    pub local: V3,
}

impl Shape {
    /// Centre and radius of a sphere enclosing the shape (for culling).
    pub fn bounds(&self) -> (V3, f64) {
        match *self {
            Shape::Box { c, half, .. } => (c, (half[0] * half[0] + half[1] * half[1] + half[2] * half[2]).sqrt()),
            Shape::Cylinder { x, y, r, z0, z1 } => {
                let h = 0.5 * (z1 - z0);
                ([x, y, z0 + h], (r * r + h * h).sqrt())
            }
            Shape::Ellipsoid { c, r, rz } => (c, r.max(rz)),
        }
    }

    /// First intersection with t in (t_min, t_max).
    pub fn intersect(&self, o: V3, d: V3, t_min: f64, t_max: f64) -> Option<Hit> {
        match *self {
            Shape::Box { c, half, yaw } => {
                let (s, co) = yaw.sin_cos();
                let (ox, oy) = (o[0] - c[0], o[1] - c[1]);
                let lo = [co * ox + s * oy, -s * ox + co * oy, o[2] - c[2]];
                let ld = [co * d[0] + s * d[1], -s * d[0] + co * d[1], d[2]];
                let (mut t0, mut t1) = (t_min, t_max);
                let mut axis = usize::MAX;
                let mut sign = 0.0;
                for k in 0..3 {
                    if ld[k].abs() < 1e-12 {
                        if lo[k].abs() > half[k] {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / ld[k];
                    let mut ta = (-half[k] - lo[k]) * inv;
                    let mut tb = (half[k] - lo[k]) * inv;
                    let mut sg = -1.0;
                    if ta > tb {
                        std::mem::swap(&mut ta, &mut tb);
                        sg = 1.0;
                    }
                    if ta > t0 {
                        t0 = ta;
                        axis = k;
                        sign = sg;
                    }
                    t1 = t1.min(tb);
                    if t0 > t1 {
                        return None;
                    }
                }
                if axis == usize::MAX {
                    return None; // origin inside the box
                }
                let mut ln = [0.0; 3];
                ln[axis] = sign;
                let normal = [co * ln[0] - s * ln[1], s * ln[0] + co * ln[1], ln[2]];
                let local = [lo[0] + ld[0] * t0, lo[1] + ld[1] * t0, lo[2] + ld[2] * t0];
                Some(Hit { t: t0, normal, local })
            }
            Shape::Cylinder { x, y, r, z0, z1 } => {
                let (ox, oy) = (o[0] - x, o[1] - y);
                let a = d[0] * d[0] + d[1] * d[1];
                if a < 1e-12 {
                    return None;
                }
                let b = ox * d[0] + oy * d[1];
                let cc = ox * ox + oy * oy - r * r;
                let disc = b * b - a * cc;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                if t <= t_min || t >= t_max {
                    return None;
                }
                let z = o[2] + d[2] * t;
                if z < z0 || z > z1 {
                    return None;
                }
                let (hx, hy) = (ox + d[0] * t, oy + d[1] * t);
                Some(Hit { t, normal: [hx / r, hy / r, 0.0], local: [hx, hy, z - z0] })
            }
            Shape::Ellipsoid { c, r, rz } => {
                // Scale z so the ellipsoid becomes a sphere of radius r.
                let k = r / rz;
                let lo = [o[0] - c[0], o[1] - c[1], (o[2] - c[2]) * k];
                let ld = [d[0], d[1], d[2] * k];
                let a = ld[0] * ld[0] + ld[1] * ld[1] + ld[2] * ld[2];
                let b = lo[0] * ld[0] + lo[1] * ld[1] + lo[2] * ld[2];
                let cc = lo[0] * lo[0] + lo[1] * lo[1] + lo[2] * lo[2] - r * r;
                let disc = b * b - a * cc;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                if t <= t_min || t >= t_max {
                    return None;
                }
                let p = [lo[0] + ld[0] * t, lo[1] + ld[1] * t, lo[2] + ld[2] * t];
                let n = [p[0], p[1], p[2] * k];
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                Some(Hit { t, normal: [n[0] / len, n[1] / len, n[2] / len], local: p })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_hit_from_front() {
        let b = Shape::Box { c: [10.0, 0.0, 1.0], half: [1.0, 1.0, 1.0], yaw: 0.0 };
        let h = b.intersect([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], 0.0, 100.0).unwrap();
        assert!((h.t - 9.0).abs() < 1e-9);
        assert_eq!(h.normal, [-1.0, 0.0, 0.0]);
    }

    #[test]
    fn turned_box_and_cylinder_and_ellipsoid() {
        let b = Shape::Box { c: [10.0, 0.0, 1.0], half: [2.0, 0.5, 1.0], yaw: std::f64::consts::FRAC_PI_2 };
        let h = b.intersect([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], 0.0, 100.0).unwrap();
        assert!((h.t - 9.5).abs() < 1e-9, "{}", h.t);
        let c = Shape::Cylinder { x: 5.0, y: 0.0, r: 0.5, z0: 0.0, z1: 3.0 };
        assert!((c.intersect([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], 0.0, 100.0).unwrap().t - 4.5).abs() < 1e-9);
        assert!(c.intersect([0.0, 0.0, 4.0], [1.0, 0.0, 0.0], 0.0, 100.0).is_none());
        let e = Shape::Ellipsoid { c: [0.0, 0.0, 5.0], r: 1.0, rz: 2.0 };
        let h = e.intersect([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.0, 100.0).unwrap();
        assert!((h.t - 3.0).abs() < 1e-9);
    }
}
