//! MP4 (H.264) encoding through the system's `ffmpeg`: no pure-Rust H.264 encoder is
//! well kept, and ffmpeg is one package away (`apt install ffmpeg`). GIF export needs none
//! of this; without ffmpeg, MP4 requests fail with an error that says how to get it.

use anyhow::{bail, ensure, Context, Result};
use image::RgbImage;
use std::io::Write;
use std::process::{Command, Stdio};

/// The encoder binary: `$DW_FFMPEG`, else `ffmpeg` on the PATH.
fn ffmpeg() -> String {
    std::env::var("DW_FFMPEG").unwrap_or_else(|_| "ffmpeg".into())
}

/// Whether MP4 encoding can work here (ffmpeg runs and has libx264); probed once per process.
pub fn mp4_available() -> bool {
    static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVAILABLE.get_or_init(|| {
        let out = Command::new(ffmpeg()).args(["-hide_banner", "-encoders"]).stdin(Stdio::null()).stderr(Stdio::null()).output();
        out.is_ok_and(|o| o.status.success() && String::from_utf8_lossy(&o.stdout).contains("libx264"))
    })
}

/// Encodes equally sized frames as an H.264 MP4 at `fps` (yuv420p, `+faststart`, so
/// browsers and players start it at once). Odd sizes are padded to even by one pixel.
pub fn mp4_bytes(frames: &[RgbImage], fps: f64) -> Result<Vec<u8>> {
    ensure!(!frames.is_empty(), "no frames to encode");
    ensure!(fps.is_finite() && fps > 0.0, "fps must be positive, got {fps}");
    let (w, h) = frames[0].dimensions();
    ensure!(frames.iter().all(|f| f.dimensions() == (w, h)), "all frames must be {w}x{h}");
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("out.mp4");
    let mut child = Command::new(ffmpeg())
        .args(["-loglevel", "error", "-nostdin", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24"])
        .args(["-s", &format!("{w}x{h}"), "-r", &format!("{fps}"), "-i", "pipe:0"])
        .args(["-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-c:v", "libx264", "-preset", "veryfast", "-crf", "18"])
        .args(["-pix_fmt", "yuv420p", "-movflags", "+faststart"])
        .arg(&out)
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| anyhow::anyhow!("MP4 needs ffmpeg (apt install ffmpeg, or DW_FFMPEG=/path/to/ffmpeg): cannot run `{}`: {e}", ffmpeg()))?;
    // Feed stdin from a thread so a chatty stderr cannot deadlock the pipe.
    let mut stdin = child.stdin.take().expect("stdin is piped");
    let raw: Vec<u8> = frames.iter().flat_map(|f| f.as_raw().iter().copied()).collect();
    let feeder = std::thread::spawn(move || stdin.write_all(&raw));
    let done = child.wait_with_output().context("waiting for ffmpeg")?;
    let fed = feeder.join().map_err(|_| anyhow::anyhow!("the ffmpeg feeder panicked"))?;
    if !done.status.success() {
        bail!("ffmpeg failed ({}): {}", done.status, String::from_utf8_lossy(&done.stderr).trim());
    }
    fed.context("writing frames to ffmpeg")?;
    std::fs::read(&out).with_context(|| format!("reading {}", out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_input_is_refused_before_ffmpeg_runs() {
        assert!(mp4_bytes(&[], 10.0).is_err());
        let a = RgbImage::new(4, 4);
        assert!(mp4_bytes(&[a.clone()], 0.0).unwrap_err().to_string().contains("fps"));
        assert!(mp4_bytes(&[a, RgbImage::new(4, 6)], 10.0).unwrap_err().to_string().contains("4x4"));
    }

    #[test]
    fn frames_become_an_mp4_that_ffmpeg_reads_back() {
        if !mp4_available() {
            assert!(std::env::var_os("DW_REQUIRE_FFMPEG").is_none(), "DW_REQUIRE_FFMPEG is set but ffmpeg does not run");
            eprintln!("skipped: no ffmpeg");
            return;
        }
        // 12 frames of 33x18 (odd width: padded), a bright square moving right.
        let frames: Vec<RgbImage> = (0..12)
            .map(|t| RgbImage::from_fn(33, 18, |x, y| if (x as i32 - 2 * t).abs() < 3 && y < 6 { image::Rgb([250, 240, 30]) } else { image::Rgb([20, 30, 60]) }))
            .collect();
        let mp4 = mp4_bytes(&frames, 10.0).unwrap();
        assert_eq!(&mp4[4..8], b"ftyp", "an MP4 starts with its ftyp box");
        // Decode it again: 12 frames of 34x18.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.mp4");
        std::fs::write(&p, &mp4).unwrap();
        let out = Command::new(ffmpeg()).args(["-loglevel", "error", "-i"]).arg(&p).args(["-f", "rawvideo", "-pix_fmt", "rgb24", "pipe:1"]).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        assert_eq!(out.stdout.len(), 12 * 34 * 18 * 3);
        // The square survives compression: frame 5's pixel (10, 2) is bright, (30, 15) dark.
        let px = |f: usize, x: usize, y: usize| out.stdout[((f * 18 + y) * 34 + x) * 3];
        assert!(px(5, 10, 2) > 180 && px(5, 30, 15) < 80, "{} {}", px(5, 10, 2), px(5, 30, 15));
    }
}
