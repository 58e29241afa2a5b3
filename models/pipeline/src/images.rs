//! RGB frames <-> the tokenizer's tensors: (T, 3, H, W) f32 in [-1, 1], channels first.

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};
use image::RgbImage;

/// Frames of one clip as a (1, T, 3, H, W) f32 tensor in [-1, 1]; every frame must be H x W.
pub(crate) fn frames_to_tensor(frames: &[RgbImage], height: u32, width: u32, device: &Device) -> Result<Tensor> {
    let (h, w) = (height as usize, width as usize);
    let mut data = Vec::with_capacity(frames.len() * 3 * h * w);
    for (i, f) in frames.iter().enumerate() {
        if f.dimensions() != (width, height) {
            bail!("frame {i} is {}x{} (HxW); the tokenizer takes {height}x{width} frames", f.height(), f.width());
        }
        let raw = f.as_raw(); // (H, W, 3) interleaved
        for c in 0..3 {
            data.extend(raw.iter().skip(c).step_by(3).map(|&v| v as f32 / 127.5 - 1.0));
        }
    }
    Ok(Tensor::from_vec(data, (1, frames.len(), 3, h, w), device)?)
}

/// (B, 3, H, W) values in [-1, 1] (clamped) -> B RGB frames.
pub fn tensor_to_frames(t: &Tensor) -> Result<Vec<RgbImage>> {
    let (b, c, h, w) = t.dims4()?;
    if c != 3 {
        bail!("decoded frames must have 3 channels, got shape {:?}", t.shape());
    }
    let values = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let plane = h * w;
    let to_u8 = |v: f32| ((v.clamp(-1.0, 1.0) + 1.0) * 127.5).round() as u8;
    (0..b)
        .map(|i| {
            let base = i * 3 * plane;
            let mut raw = Vec::with_capacity(3 * plane);
            for p in 0..plane {
                raw.extend([to_u8(values[base + p]), to_u8(values[base + plane + p]), to_u8(values[base + 2 * plane + p])]);
            }
            RgbImage::from_raw(w as u32, h as u32, raw).ok_or_else(|| anyhow::anyhow!("decoded frame {i}: bad buffer size"))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_through_tensors() {
        let mut img = RgbImage::new(5, 3);
        for (x, y, p) in img.enumerate_pixels_mut() {
            *p = image::Rgb([(x * 50) as u8, (y * 100) as u8, 255 - (x * 10) as u8]);
        }
        let t = frames_to_tensor(&[img.clone(), img.clone()], 3, 5, &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[1, 2, 3, 3, 5]);
        let back = tensor_to_frames(&t.squeeze(0).unwrap()).unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!(back[1].as_raw(), img.as_raw());
        let e = frames_to_tensor(&[RgbImage::new(4, 4)], 3, 5, &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("frame 0 is 4x4") && e.contains("3x5"), "{e}");
    }
}
