//! Bird's-eye maps: a top-down image of a region (roads, lines, props, traffic at
//! time t) with a known metres-to-pixels transform, for the explorer's path canvas.

use crate::collision::Obb;
use crate::world::{Footprint, PropKind, Surface, World};
use image::RgbImage;
use serde::{Deserialize, Serialize};

/// A top-down view: `centre` is at the image centre, `rotation` is the world heading
/// that points up in the image (radians; 0 = +x up, pi/2 = +y up: north-up).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BevView {
    pub centre_x: f64,
    pub centre_y: f64,
    pub rotation: f64,
    pub metres_per_px: f64,
    pub width: u32,
    pub height: u32,
}

impl BevView {
    /// World (x, y) to pixel (column, row), both continuous.
    pub fn world_to_px(&self, x: f64, y: f64) -> (f64, f64) {
        let (s, c) = self.rotation.sin_cos();
        let (dx, dy) = (x - self.centre_x, y - self.centre_y);
        let up = c * dx + s * dy; // along the up heading
        let right = s * dx - c * dy; // 90 degrees clockwise of it
        (self.width as f64 * 0.5 + right / self.metres_per_px, self.height as f64 * 0.5 - up / self.metres_per_px)
    }

    /// Pixel (column, row) to world (x, y): the inverse of [`BevView::world_to_px`].
    pub fn px_to_world(&self, col: f64, row: f64) -> (f64, f64) {
        let (s, c) = self.rotation.sin_cos();
        let right = (col - self.width as f64 * 0.5) * self.metres_per_px;
        let up = (self.height as f64 * 0.5 - row) * self.metres_per_px;
        (self.centre_x + c * up + s * right, self.centre_y + s * up - c * right)
    }
}

const ROAD: [u8; 3] = [70, 70, 76];
const LINE: [u8; 3] = [235, 235, 235];
const YELLOW: [u8; 3] = [235, 200, 60];
const SHOULDER: [u8; 3] = [120, 112, 100];
const CURB: [u8; 3] = [190, 190, 185];
const GROUND: [u8; 3] = [96, 128, 80];

/// Render the map of `view` at time `t` (vehicles move; everything else is static).
pub fn render_bev(world: &World, view: &BevView, t: f64) -> RgbImage {
    let mut img = RgbImage::new(view.width, view.height);
    for (col, row, px) in img.enumerate_pixels_mut() {
        let (x, y) = view.px_to_world(col as f64 + 0.5, row as f64 + 0.5);
        let c = match world.surface(x, y) {
            // Lines are thinner than a pixel at map scale: only paint them when zoomed in.
            Surface::Marking { yellow } if view.metres_per_px <= 0.3 => {
                if yellow {
                    YELLOW
                } else {
                    LINE
                }
            }
            Surface::Marking { .. } | Surface::Asphalt => ROAD,
            Surface::Shoulder => SHOULDER,
            Surface::Curb => CURB,
            Surface::Offroad => GROUND,
        };
        *px = image::Rgb(c);
    }
    let half_diag = 0.5 * (view.width as f64).hypot(view.height as f64) * view.metres_per_px;
    let (cx, cy) = (view.centre_x, view.centre_y);
    for id in world.props_in_box(cx - half_diag, cy - half_diag, cx + half_diag, cy + half_diag) {
        let p = &world.props[id];
        let colour = match p.kind {
            PropKind::Tree => [40, 90, 40],
            PropKind::Pole => [200, 200, 200],
            PropKind::Building => [150, 120, 110],
            PropKind::Wall => [130, 130, 130],
        };
        match p.footprint {
            Footprint::Circle { x, y, r } => {
                let r = if p.kind == PropKind::Tree { 2.0 } else { r.max(view.metres_per_px) };
                fill_circle(&mut img, view, x, y, r, colour);
            }
            Footprint::Rect { x, y, hl, hw, yaw } => fill_obb(&mut img, view, &Obb { x, y, hl, hw, yaw }, colour),
        }
    }
    for v in world.vehicles_near(cx, cy, half_diag + 10.0, t) {
        let ob = Obb { x: v.pose.x, y: v.pose.y, hl: v.length / 2.0, hw: v.width / 2.0, yaw: v.pose.yaw };
        fill_obb(&mut img, view, &ob, [(v.colour[0] * 255.0) as u8, (v.colour[1] * 255.0) as u8, (v.colour[2] * 255.0) as u8]);
    }
    img
}

/// Fill every pixel whose centre is inside the rectangle.
pub fn fill_obb(img: &mut RgbImage, view: &BevView, ob: &Obb, colour: [u8; 3]) {
    let pts = ob.corners().map(|(x, y)| view.world_to_px(x, y));
    let (x0, x1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| (a.0.min(p.0), a.1.max(p.0)));
    let (y0, y1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| (a.0.min(p.1), a.1.max(p.1)));
    let (w, h) = (img.width() as f64, img.height() as f64);
    if x1 < 0.0 || y1 < 0.0 || x0 >= w || y0 >= h {
        return;
    }
    for row in y0.max(0.0).floor() as u32..(y1.ceil().min(h) as u32) {
        for col in x0.max(0.0).floor() as u32..(x1.ceil().min(w) as u32) {
            let (x, y) = view.px_to_world(col as f64 + 0.5, row as f64 + 0.5);
            if ob.overlaps_circle(x, y, 0.0) {
                img.put_pixel(col, row, image::Rgb(colour));
            }
        }
    }
}

fn fill_circle(img: &mut RgbImage, view: &BevView, x: f64, y: f64, r: f64, colour: [u8; 3]) {
    let (cx, cy) = view.world_to_px(x, y);
    let rp = (r / view.metres_per_px).max(0.5);
    let (w, h) = (img.width() as i64, img.height() as i64);
    for row in (cy - rp).floor() as i64..=(cy + rp).ceil() as i64 {
        for col in (cx - rp).floor() as i64..=(cx + rp).ceil() as i64 {
            if row < 0 || col < 0 || row >= h || col >= w {
                continue;
            }
            if (col as f64 + 0.5 - cx).hypot(row as f64 + 0.5 - cy) <= rp {
                img.put_pixel(col as u32, row as u32, image::Rgb(colour));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transform_round_trips_and_points_up() {
        let v = BevView { centre_x: 10.0, centre_y: -5.0, rotation: 0.7, metres_per_px: 0.25, width: 200, height: 100 };
        let (c, r) = v.world_to_px(13.0, 2.0);
        let (x, y) = v.px_to_world(c, r);
        assert!((x - 13.0).abs() < 1e-9 && (y - 2.0).abs() < 1e-9);
        // A point ahead along the up heading lies straight above the centre.
        let (c, r) = v.world_to_px(10.0 + 5.0 * 0.7f64.cos(), -5.0 + 5.0 * 0.7f64.sin());
        assert!((c - 100.0).abs() < 1e-9 && (r - 30.0).abs() < 1e-9);
    }
}
