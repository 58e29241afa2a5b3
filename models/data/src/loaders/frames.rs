//! Decoding a clip's image files, checking they share one size, and resizing them.

use std::path::{Path, PathBuf};

use image::imageops::FilterType;
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::clip::FrameSize;
use crate::error::{Error, Result};

/// Resampling filter of a [`Resize`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ResizeFilter {
    /// Bilinear: fast, slightly soft.
    Triangle,
    /// Bicubic, as the official loaders (PIL `BICUBIC`) use.
    #[default]
    CatmullRom,
}

/// How a frame of another aspect ratio is fitted into the target size.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Fit {
    /// Scale until the target is covered, then crop the centre, as the official loaders
    /// do (keeps the aspect ratio; a 1600x900 nuScenes frame loses its top and bottom).
    #[default]
    Crop,
    /// Scale each axis independently (distorts when the aspect ratios differ).
    Stretch,
}

/// Target frame size for loaded images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Resize {
    /// Target rows.
    pub height: u32,
    /// Target columns.
    pub width: u32,
    /// Resampling filter.
    #[serde(default)]
    pub filter: ResizeFilter,
    /// Aspect-ratio handling.
    #[serde(default)]
    pub fit: Fit,
}

impl Resize {
    /// Resize to `height x width` with the default filter and fit.
    pub fn new(height: u32, width: u32) -> Self {
        Resize {
            height,
            width,
            filter: ResizeFilter::default(),
            fit: Fit::default(),
        }
    }

    /// The target size.
    pub fn size(&self) -> FrameSize {
        FrameSize {
            height: self.height,
            width: self.width,
        }
    }

    /// `frame` at the target size.
    pub fn apply(&self, frame: &RgbImage) -> RgbImage {
        let (w, h) = frame.dimensions();
        if (h, w) == (self.height, self.width) {
            return frame.clone();
        }
        let filter = match self.filter {
            ResizeFilter::Triangle => FilterType::Triangle,
            ResizeFilter::CatmullRom => FilterType::CatmullRom,
        };
        match self.fit {
            Fit::Stretch => image::imageops::resize(frame, self.width, self.height, filter),
            Fit::Crop => {
                let scale = (f64::from(self.width) / f64::from(w))
                    .max(f64::from(self.height) / f64::from(h));
                // Rounding may land one pixel short of the target; never go below it.
                let sw = ((f64::from(w) * scale).round() as u32).max(self.width);
                let sh = ((f64::from(h) * scale).round() as u32).max(self.height);
                let scaled = image::imageops::resize(frame, sw, sh, filter);
                let (x, y) = ((sw - self.width) / 2, (sh - self.height) / 2);
                image::imageops::crop_imm(&scaled, x, y, self.width, self.height).to_image()
            }
        }
    }

    pub(crate) fn check(&self, path: &Path) -> Result<()> {
        if self.height == 0 || self.width == 0 {
            return Err(Error::invalid(
                path,
                format!(
                    "resize target {}x{} must be non-zero",
                    self.height, self.width
                ),
            ));
        }
        Ok(())
    }
}

/// Decodes one image file as RGB8, naming the file on failure.
pub(crate) fn decode_rgb(path: &Path) -> Result<RgbImage> {
    if !path.is_file() {
        return Err(Error::invalid(path, "missing image file"));
    }
    let reader = image::ImageReader::open(path)
        .map_err(Error::io(path, "open"))?
        .with_guessed_format()
        .map_err(Error::io(path, "read"))?;
    let image = reader.decode().map_err(|source| Error::Image {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(image.into_rgb8())
}

/// Decodes every file of a clip (on all cores, in order), checks that all have the size
/// of the first, and resizes them.
pub(crate) fn load_frames(paths: &[PathBuf], resize: Option<&Resize>) -> Result<Vec<RgbImage>> {
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(paths.len().max(1));
    let chunk = paths.len().div_ceil(threads).max(1);
    let decoded: Vec<Result<Vec<RgbImage>>> = std::thread::scope(|s| {
        let handles: Vec<_> = paths
            .chunks(chunk)
            .map(|part| {
                s.spawn(move || {
                    part.iter()
                        .map(|p| decode_rgb(p))
                        .collect::<Result<Vec<_>>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("image decoding does not panic"))
            .collect()
    });
    let mut frames = Vec::with_capacity(paths.len());
    for part in decoded {
        frames.extend(part?);
    }

    if let Some(first) = frames.first() {
        let expected = FrameSize::of(first);
        for (j, frame) in frames.iter().enumerate() {
            let found = FrameSize::of(frame);
            if found != expected {
                let location = format!(
                    "frame {j} (frame 0, {}, sets the clip's size)",
                    paths[0].display()
                );
                return Err(Error::FrameSize {
                    path: paths[j].clone(),
                    location,
                    expected,
                    found,
                });
            }
        }
    }
    if let Some(resize) = resize {
        for frame in &mut frames {
            *frame = resize.apply(frame);
        }
    }
    Ok(frames)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]))
    }

    #[test]
    fn crop_fit_keeps_the_centre_and_aspect() {
        // 40x10 (W x H) into 10x10: scale 1, crop columns 15..25.
        let r = Resize {
            height: 10,
            width: 10,
            filter: ResizeFilter::Triangle,
            fit: Fit::Crop,
        };
        let out = r.apply(&gradient(40, 10));
        assert_eq!(out.dimensions(), (10, 10));
        assert_eq!(out.get_pixel(0, 0).0, [15, 0, 7]);
        assert_eq!(out.get_pixel(9, 9).0, [24, 9, 7]);
    }

    #[test]
    fn stretch_fit_hits_the_target_size() {
        let r = Resize {
            height: 8,
            width: 16,
            filter: ResizeFilter::CatmullRom,
            fit: Fit::Stretch,
        };
        assert_eq!(r.apply(&gradient(50, 30)).dimensions(), (16, 8));
        let crop = Resize {
            fit: Fit::Crop,
            ..r
        };
        assert_eq!(crop.apply(&gradient(50, 30)).dimensions(), (16, 8));
        assert_eq!(crop.apply(&gradient(16, 8)), gradient(16, 8));
    }
}
