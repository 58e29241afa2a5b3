//! Read throughput of a split, for the CLI's `bench` (no timing in tests).

use std::time::Instant;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::format::SplitReader;

/// What a throughput run read and how fast.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ReadThroughput {
    /// Frames decoded.
    pub frames: u64,
    /// Uncompressed RGB bytes produced.
    pub decoded_bytes: u64,
    /// Wall-clock seconds of all reads.
    pub wall_seconds: f64,
    /// Frames per window read.
    pub window: usize,
    /// Reader threads sharing the one [`SplitReader`].
    pub threads: usize,
}

impl ReadThroughput {
    /// Decoded frames per second.
    pub fn frames_per_s(&self) -> f64 {
        self.frames as f64 / self.wall_seconds.max(f64::MIN_POSITIVE)
    }

    /// Decoded megabytes (10^6 bytes) per second.
    pub fn mb_per_s(&self) -> f64 {
        self.decoded_bytes as f64 / 1e6 / self.wall_seconds.max(f64::MIN_POSITIVE)
    }
}

/// Reads at least `frames` frames from `split` as windows of `window` consecutive frames
/// (walking the clips in order and wrapping around), spread over `threads` threads that
/// share the reader. Clips shorter than `window` are read whole.
pub fn read_throughput(
    split: &SplitReader,
    frames: usize,
    window: usize,
    threads: usize,
) -> Result<ReadThroughput> {
    if split.total_frames() == 0 {
        return Err(Error::invalid(split.path(), "split has no frames to read"));
    }
    if window == 0 || threads == 0 || frames == 0 {
        return Err(Error::invalid(
            split.path(),
            format!(
                "frames ({frames}), window ({window}) and threads ({threads}) must be positive"
            ),
        ));
    }

    // The work list: (clip, start, len) windows until `frames` are covered.
    let mut windows = Vec::new();
    let mut planned = 0;
    'plan: loop {
        for clip in 0..split.len() {
            let len = split.clip_len(clip)?;
            let w = window.min(len);
            if w == 0 {
                continue;
            }
            for start in (0..=len - w).step_by(w) {
                windows.push((clip, start, w));
                planned += w;
                if planned >= frames {
                    break 'plan;
                }
            }
        }
    }

    let started = Instant::now();
    let per_thread: Vec<Result<u64>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let windows = &windows;
                s.spawn(move || {
                    let mut read = 0u64;
                    for &(clip, start, len) in windows.iter().skip(t).step_by(threads) {
                        read += split.read_window(clip, start, len)?.len() as u64;
                    }
                    Ok(read)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("reader threads do not panic"))
            .collect()
    });
    let wall_seconds = started.elapsed().as_secs_f64();
    let mut total = 0;
    for read in per_thread {
        total += read?;
    }
    let frame_bytes = split.frame_size().map_or(0, |s| s.rgb_bytes());
    Ok(ReadThroughput {
        frames: total,
        decoded_bytes: total * frame_bytes,
        wall_seconds,
        window,
        threads,
    })
}
