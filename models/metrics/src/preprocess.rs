//! Input preprocessing shared by FID and FVD: TF1's bilinear resize, which both standard
//! implementations use (the TF FID graph's `ResizeBilinear`, replicated by fid-helper's
//! `nv_bilinear`; the TF FVD code's `tf.image.resize_bilinear`), and the value scalings.

use image::RgbImage;

/// How 0..255 values map to network inputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scale {
    /// `(x - 128) / 128`, in [-1, 0.9921875]: the TF FID Inception graph (fid-helper's
    /// `INPUT_RANGE_TF`, its default).
    Fid,
    /// `2 x / 255 - 1`, in [-1, 1]: the FVD I3D input.
    Fvd,
}

impl Scale {
    #[inline]
    fn apply(self, v: f32) -> f32 {
        match self {
            Scale::Fid => v / 128.0 - 1.0,
            Scale::Fvd => v * (2.0 / 255.0) - 1.0,
        }
    }
}

/// Source coordinate and weight of TF1 "legacy" bilinear sampling (`align_corners=False`,
/// `half_pixel_centers=False`): output pixel `i` reads input `i * in / out`, clamped to
/// the last pixel.
fn taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f32)> {
    let scale = n_in as f32 / n_out as f32;
    (0..n_out)
        .map(|i| {
            let src = i as f32 * scale;
            let i0 = (src.floor() as usize).min(n_in - 1);
            let i1 = (i0 + 1).min(n_in - 1);
            (i0, i1, src - i0 as f32)
        })
        .collect()
}

/// Resizes an RGB image to `out_h` x `out_w` (TF1 bilinear, no rounding) and scales it,
/// appending CHW planes to `out`. Same size: no resampling.
pub fn resize_into(img: &RgbImage, out_h: usize, out_w: usize, scale: Scale, out: &mut Vec<f32>) {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let px = img.as_raw();
    let base = out.len();
    out.resize(base + 3 * out_h * out_w, 0.0);
    let dst = &mut out[base..];
    if w == out_w && h == out_h {
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    dst[(c * h + y) * w + x] = scale.apply(px[(y * w + x) * 3 + c] as f32);
                }
            }
        }
        return;
    }
    let ty = taps(h, out_h);
    let tx = taps(w, out_w);
    for (oy, &(y0, y1, fy)) in ty.iter().enumerate() {
        for (ox, &(x0, x1, fx)) in tx.iter().enumerate() {
            for c in 0..3 {
                let p = |y: usize, x: usize| px[(y * w + x) * 3 + c] as f32;
                let top = p(y0, x0) + (p(y0, x1) - p(y0, x0)) * fx;
                let bot = p(y1, x0) + (p(y1, x1) - p(y1, x0)) * fx;
                dst[(c * out_h + oy) * out_w + ox] = scale.apply(top + (bot - top) * fy);
            }
        }
    }
}

/// [`resize_into`] into a fresh CHW buffer.
pub fn resize(img: &RgbImage, out_h: usize, out_w: usize, scale: Scale) -> Vec<f32> {
    let mut v = Vec::with_capacity(3 * out_h * out_w);
    resize_into(img, out_h, out_w, scale, &mut v);
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn legacy_taps() {
        // 2 -> 4: sources 0, 0.5, 1, 1.5 (clamped to the last pixel)
        let t = taps(2, 4);
        assert_eq!(t[1], (0, 1, 0.5));
        assert_eq!(t[3], (1, 1, 0.5));
        // identity size
        assert!(taps(5, 5).iter().all(|&(a, _, f)| f == 0.0 && a < 5));
    }

    #[test]
    fn scales_and_resizes() {
        let img = RgbImage::from_fn(2, 1, |x, _| image::Rgb([if x == 0 { 0 } else { 255 }, 128, 0]));
        let v = resize(&img, 1, 4, Scale::Fvd);
        // red plane: 0, 127.5, 255, 255 -> -1, 0, 1, 1
        assert!(
            (v[0] + 1.0).abs() < 1e-6 && v[1].abs() < 1e-6 && (v[2] - 1.0).abs() < 1e-6 && (v[3] - 1.0).abs() < 1e-6
        );
        let v = resize(&img, 1, 2, Scale::Fid);
        assert_eq!(v[2], 0.0); // green 128 -> 0
        assert_eq!(v[0], -1.0);
    }
}
