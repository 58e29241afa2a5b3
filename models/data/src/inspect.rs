//! `inspect`: a checked summary of a dataset directory, a single `.dwc` file or a clip
//! folder, or an error saying exactly what is wrong with it.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::clip::{steps_of, FrameSize, Pose};
use crate::error::{Error, Result};
use crate::format::{Dataset, SplitReader, MANIFEST_FILE};
use crate::loaders::{is_clip_folder, ClipFolder, ClipFolderConfig};
use crate::pose_tokenizer::{ClampCounts, PoseTokenizer, PoseTokenizerConfig};

/// Frames decoded per read while verifying a split, bounding memory.
const VERIFY_WINDOW: usize = 64;

/// What `inspect` looked at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum SourceKind {
    /// A directory with `dataset.json`.
    Dataset,
    /// One `.dwc` split file.
    SplitFile,
    /// A clip folder of numbered frames with `pose.npy` / `yaw.npy`.
    ClipFolder,
}

/// Options of [`inspect_with`].
#[derive(Debug, Clone, PartialEq)]
pub struct InspectOptions {
    /// Decode every frame, checking its checksum and size (otherwise only headers and
    /// poses are checked).
    pub verify_frames: bool,
    /// Bins per pose histogram.
    pub histogram_bins: usize,
    /// Bins to count clamped steps against; `None`: the manifest's, else the default.
    pub tokenizer: Option<PoseTokenizerConfig>,
    /// How to read a clip folder.
    pub clip_folder: ClipFolderConfig,
}

impl Default for InspectOptions {
    fn default() -> Self {
        InspectOptions {
            verify_frames: true,
            histogram_bins: 16,
            tokenizer: None,
            clip_folder: ClipFolderConfig::default(),
        }
    }
}

/// Counts of `values` in equal-width bins over `[lo, hi]` (the last bin includes `hi`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Histogram {
    /// Lower edge of the first bin.
    pub lo: f64,
    /// Upper edge of the last bin.
    pub hi: f64,
    /// Count per bin.
    pub counts: Vec<u64>,
}

/// Statistics of one pose axis over all steps.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AxisStats {
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
    /// Mean.
    pub mean: f64,
    /// Population standard deviation.
    pub std: f64,
    /// Histogram over `[min, max]`.
    pub histogram: Histogram,
}

/// Statistics of the relative steps between consecutive frames (the first, zero step of
/// every clip is left out, so F - 1 steps per clip).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PoseStats {
    /// Steps counted.
    pub steps: u64,
    /// Forward step, metres.
    pub dx_m: AxisStats,
    /// Leftward step, metres.
    pub dy_m: AxisStats,
    /// Heading change, degrees.
    pub dyaw_deg: AxisStats,
    /// Shares of the steps turning left and right faster than [`TURN_THRESHOLDS_DEG`]:
    /// driving logs are seldom symmetric (a right-hand-traffic world has its tight curves
    /// on the right), and a model learns the turns it sees.
    pub turning: Vec<TurnShare>,
    /// Steps outside the bins of [`PoseStats::tokenizer`].
    pub clamped: ClampCounts,
    /// The bins the clamped steps were counted against.
    pub tokenizer: PoseTokenizerConfig,
}

/// Thresholds on |dyaw| per step, degrees, of [`PoseStats::turning`]. At 10 fps and 10 m/s
/// 1.5 degrees a step is a curve of about 38 m radius.
pub const TURN_THRESHOLDS_DEG: [f64; 3] = [0.5, 1.0, 1.5];

/// The share of steps turning each way faster than a threshold.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TurnShare {
    /// Threshold on |dyaw|, degrees per step.
    pub above_deg: f64,
    /// Share of steps with dyaw > threshold (counter-clockwise: left).
    pub left: f64,
    /// Share of steps with dyaw < -threshold (right).
    pub right: f64,
}

/// One split's share of a summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SplitSummary {
    /// Split name.
    pub name: String,
    /// Clips.
    pub clips: usize,
    /// Frames.
    pub frames: u64,
    /// Bytes on disk.
    pub bytes: u64,
    /// Distinct procedural world seeds.
    pub world_seeds: usize,
}

/// A checked summary of a dataset, split file or clip folder.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DatasetSummary {
    /// What was inspected.
    pub path: PathBuf,
    /// Which kind of source it is.
    pub kind: SourceKind,
    /// Clips over all splits.
    pub clips: usize,
    /// Frames over all splits.
    pub frames: u64,
    /// Size of every frame (`None` when there are none).
    pub frame_size: Option<FrameSize>,
    /// Frame rate (`None` when there are no clips).
    pub fps: Option<f64>,
    /// Bytes on disk.
    pub bytes_on_disk: u64,
    /// Megabytes (10^6 bytes) on disk.
    pub mb_on_disk: f64,
    /// Megabytes on disk per 1000 frames (`None` without frames).
    pub mb_per_1000_frames: Option<f64>,
    /// Uncompressed RGB bytes over bytes on disk (`None` without frames).
    pub compression_ratio: Option<f64>,
    /// Whether every frame was decoded and checked.
    pub frames_verified: bool,
    /// Per split (a clip folder or a single file is one split).
    pub splits: Vec<SplitSummary>,
    /// Relative-step statistics (`None` when no clip has two frames).
    pub pose_stats: Option<PoseStats>,
}

/// [`inspect_with`] with default options (frames verified, 16 histogram bins).
pub fn inspect(path: impl AsRef<Path>) -> Result<DatasetSummary> {
    inspect_with(path, &InspectOptions::default())
}

/// Summarises `path`, a dataset directory, a `.dwc` file or a clip folder, checking it
/// on the way; the first problem found is returned as the error.
pub fn inspect_with(path: impl AsRef<Path>, opts: &InspectOptions) -> Result<DatasetSummary> {
    let path = path.as_ref();
    if !path.exists() {
        return Err(Error::invalid(path, "does not exist"));
    }
    let mut acc = Accumulator::default();
    let (kind, fps, tokenizer) = if path.is_file() {
        let split = SplitReader::open(path)?;
        acc.add_split(&split, 0, opts.verify_frames)?;
        (SourceKind::SplitFile, split.fps(), opts.tokenizer)
    } else if path.join(MANIFEST_FILE).is_file() {
        let dataset = Dataset::open(path)?;
        let manifest = dataset.manifest();
        for (split, entry) in dataset.splits().iter().zip(&manifest.splits) {
            acc.add_split(split, entry.world_seeds.len(), opts.verify_frames)?;
        }
        let extra = std::fs::metadata(path.join(MANIFEST_FILE))
            .map_err(Error::io(path, "stat"))?
            .len();
        acc.bytes += extra;
        (
            SourceKind::Dataset,
            manifest.fps,
            opts.tokenizer.or(manifest.pose_tokenizer),
        )
    } else if is_clip_folder(path) {
        let folder = ClipFolder::open(path, &opts.clip_folder)?;
        acc.add_clip_folder(&folder, opts.verify_frames)?;
        (
            SourceKind::ClipFolder,
            Some(opts.clip_folder.fps),
            opts.tokenizer,
        )
    } else {
        return Err(Error::invalid(
            path,
            format!("missing {MANIFEST_FILE} (not a dataset directory) and no pose.npy (not a clip folder)"),
        ));
    };
    let tokenizer = PoseTokenizer::new(tokenizer.unwrap_or_default())?;
    acc.finish(path, kind, fps, &tokenizer, opts)
}

/// Running totals while walking the splits.
#[derive(Default)]
struct Accumulator {
    splits: Vec<SplitSummary>,
    frame_size: Option<FrameSize>,
    bytes: u64,
    /// Steps as (dx m, dy m, dyaw degrees).
    dx: Vec<f64>,
    dy: Vec<f64>,
    dyaw_deg: Vec<f64>,
    verified: bool,
}

impl Accumulator {
    fn add_split(&mut self, split: &SplitReader, world_seeds: usize, verify: bool) -> Result<()> {
        for clip in 0..split.len() {
            self.add_poses(split.poses(clip)?);
            if verify {
                let len = split.clip_len(clip)?;
                for start in (0..len).step_by(VERIFY_WINDOW) {
                    split.read_window(clip, start, VERIFY_WINDOW.min(len - start))?;
                }
            }
        }
        self.frame_size = self.frame_size.or(split.frame_size());
        self.verified = verify;
        self.bytes += split.file_bytes();
        self.splits.push(SplitSummary {
            name: split.name().to_string(),
            clips: split.len(),
            frames: split.total_frames(),
            bytes: split.file_bytes(),
            world_seeds,
        });
        Ok(())
    }

    fn add_clip_folder(&mut self, folder: &ClipFolder, verify: bool) -> Result<()> {
        self.add_poses(&folder.poses);
        if verify {
            let clip = folder.load()?;
            self.frame_size = clip.frames.first().map(FrameSize::of);
        } else if let Some(first) = folder.frames.first() {
            let (w, h) = image::image_dimensions(first).map_err(|source| Error::Image {
                path: first.clone(),
                source,
            })?;
            self.frame_size = Some(FrameSize {
                height: h,
                width: w,
            });
        }
        self.verified = verify;
        let mut bytes = 0;
        for entry in std::fs::read_dir(&folder.dir).map_err(Error::io(&folder.dir, "list"))? {
            let meta = entry
                .and_then(|e| e.metadata())
                .map_err(Error::io(&folder.dir, "stat"))?;
            if meta.is_file() {
                bytes += meta.len();
            }
        }
        self.bytes += bytes;
        let name = folder
            .dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        self.splits.push(SplitSummary {
            name,
            clips: 1,
            frames: folder.frames.len() as u64,
            bytes,
            world_seeds: 0,
        });
        Ok(())
    }

    fn add_poses(&mut self, poses: &[Pose]) {
        for step in steps_of(poses).into_iter().skip(1) {
            self.dx.push(step.dx);
            self.dy.push(step.dy);
            self.dyaw_deg.push(step.dyaw_rad.to_degrees());
        }
    }

    fn finish(
        self,
        path: &Path,
        kind: SourceKind,
        fps: Option<f64>,
        tokenizer: &PoseTokenizer,
        opts: &InspectOptions,
    ) -> Result<DatasetSummary> {
        let clips = self.splits.iter().map(|s| s.clips).sum();
        let frames: u64 = self.splits.iter().map(|s| s.frames).sum();
        let mb_on_disk = self.bytes as f64 / 1e6;
        let (mb_per_1000_frames, compression_ratio) = match (frames, self.frame_size) {
            (0, _) | (_, None) => (None, None),
            (n, Some(size)) => (
                Some(mb_on_disk * 1000.0 / n as f64),
                Some((n * size.rgb_bytes()) as f64 / self.bytes.max(1) as f64),
            ),
        };
        let pose_stats = if self.dx.is_empty() {
            None
        } else {
            let mut clamped = ClampCounts::default();
            for ((&dx, &dy), &dyaw) in self.dx.iter().zip(&self.dy).zip(&self.dyaw_deg) {
                let step = crate::clip::RelPose {
                    dx,
                    dy,
                    dyaw_rad: dyaw.to_radians(),
                };
                clamped.add(tokenizer.encode(step)?.clamped);
            }
            let bins = opts.histogram_bins.max(1);
            Some(PoseStats {
                steps: self.dx.len() as u64,
                dx_m: axis_stats(&self.dx, bins),
                dy_m: axis_stats(&self.dy, bins),
                dyaw_deg: axis_stats(&self.dyaw_deg, bins),
                turning: turn_shares(&self.dyaw_deg),
                clamped,
                tokenizer: *tokenizer.config(),
            })
        };
        Ok(DatasetSummary {
            path: path.to_path_buf(),
            kind,
            clips,
            frames,
            frame_size: self.frame_size,
            fps,
            bytes_on_disk: self.bytes,
            mb_on_disk,
            mb_per_1000_frames,
            compression_ratio,
            frames_verified: self.verified,
            splits: self.splits,
            pose_stats,
        })
    }
}

/// [`TurnShare`]s of non-empty yaw steps (degrees) at [`TURN_THRESHOLDS_DEG`].
fn turn_shares(dyaw_deg: &[f64]) -> Vec<TurnShare> {
    let n = dyaw_deg.len() as f64;
    let share = |keep: &dyn Fn(f64) -> bool| dyaw_deg.iter().filter(|&&d| keep(d)).count() as f64 / n;
    TURN_THRESHOLDS_DEG
        .iter()
        .map(|&t| TurnShare { above_deg: t, left: share(&|d| d > t), right: share(&|d| d < -t) })
        .collect()
}

/// Min, max, mean, std and histogram of a non-empty slice.
fn axis_stats(values: &[f64], bins: usize) -> AxisStats {
    let n = values.len() as f64;
    let min = values.iter().copied().fold(f64::INFINITY, f64::min);
    let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let mean = values.iter().sum::<f64>() / n;
    let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    let mut counts = vec![0u64; bins];
    // A constant axis (up to rounding noise) goes in one bin instead of spreading noise.
    let span = max - min;
    let constant = span <= 1e-12 * (1.0 + min.abs().max(max.abs()));
    for &v in values {
        let b = if constant {
            0
        } else {
            ((v - min) / span * bins as f64) as usize
        };
        counts[b.min(bins - 1)] += 1;
    }
    AxisStats {
        min,
        max,
        mean,
        std,
        histogram: Histogram {
            lo: min,
            hi: max,
            counts,
        },
    }
}

impl fmt::Display for DatasetSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let size = self.frame_size.map_or("-".to_string(), |s| s.to_string());
        let fps = self.fps.map_or("-".to_string(), |v| format!("{v}"));
        writeln!(f, "{} ({:?})", self.path.display(), self.kind)?;
        writeln!(
            f,
            "  {} clips, {} frames of {size} at {fps} fps",
            self.clips, self.frames
        )?;
        write!(f, "  {:.2} MB on disk", self.mb_on_disk)?;
        if let (Some(per), Some(ratio)) = (self.mb_per_1000_frames, self.compression_ratio) {
            write!(f, ", {per:.2} MB per 1000 frames, compression {ratio:.2}x")?;
        }
        writeln!(
            f,
            "{}",
            if self.frames_verified {
                ", every frame verified"
            } else {
                ""
            }
        )?;
        for s in &self.splits {
            writeln!(
                f,
                "  split {}: {} clips, {} frames, {:.2} MB, {} world seeds",
                s.name,
                s.clips,
                s.frames,
                s.bytes as f64 / 1e6,
                s.world_seeds
            )?;
        }
        if let Some(p) = &self.pose_stats {
            writeln!(
                f,
                "  {} steps; clamped by the pose bins: {} (dx {}, dy {}, dyaw {})",
                p.steps, p.clamped.clamped_steps, p.clamped.dx, p.clamped.dy, p.clamped.dyaw
            )?;
            for (name, a) in [
                ("dx m", &p.dx_m),
                ("dy m", &p.dy_m),
                ("dyaw deg", &p.dyaw_deg),
            ] {
                writeln!(
                    f,
                    "    {name:>8}: min {:+.4} max {:+.4} mean {:+.4} std {:.4} hist {:?}",
                    a.min, a.max, a.mean, a.std, a.histogram.counts
                )?;
            }
            writeln!(f, "    {}", turning_line(&p.turning))?;
        }
        Ok(())
    }
}

/// One line naming the left and right turning shares, e.g. `turning steps (|dyaw| > 0.5 /
/// 1.0 / 1.5 deg): left 4.5% / 2.0% / 1.2%, right 4.8% / 2.5% / 1.8%`.
pub fn turning_line(turning: &[TurnShare]) -> String {
    let join = |f: &dyn Fn(&TurnShare) -> String| turning.iter().map(f).collect::<Vec<_>>().join(" / ");
    format!(
        "turning steps (|dyaw| > {} deg): left {}, right {}",
        join(&|t| format!("{:.1}", t.above_deg)),
        join(&|t| format!("{:.1}%", t.left * 100.0)),
        join(&|t| format!("{:.1}%", t.right * 100.0))
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::format::{DatasetInfo, DatasetWriter, SplitWriter};
    use crate::testutil::synthetic_clip;

    /// train: clips of 6, 7, 8 frames; val: one of 5. Returns every clip.
    fn write_dataset(dir: &Path) -> Vec<crate::Clip> {
        let clips: Vec<_> = [6, 7, 8, 5]
            .iter()
            .enumerate()
            .map(|(i, &n)| synthetic_clip(&format!("c{i}"), n, 10, 14, i as u64))
            .collect();
        let mut w = DatasetWriter::create(dir, &["train", "val"]).unwrap();
        for c in &clips[..3] {
            w.split("train").unwrap().write_clip(c).unwrap();
        }
        w.split("val").unwrap().write_clip(&clips[3]).unwrap();
        w.finish(DatasetInfo::default()).unwrap();
        clips
    }

    #[test]
    fn dataset_summary_counts_sizes_and_pose_statistics() {
        let dir = tempfile::tempdir().unwrap();
        let clips = write_dataset(dir.path());
        let s = inspect(dir.path()).unwrap();
        assert_eq!(s.kind, SourceKind::Dataset);
        assert_eq!((s.clips, s.frames), (4, 26));
        assert_eq!(
            s.frame_size,
            Some(FrameSize {
                height: 10,
                width: 14
            })
        );
        assert_eq!(s.fps, Some(10.0));
        assert!(s.frames_verified);
        let on_disk: u64 = ["train.dwc", "val.dwc", "dataset.json"]
            .iter()
            .map(|f| std::fs::metadata(dir.path().join(f)).unwrap().len())
            .sum();
        assert_eq!(s.bytes_on_disk, on_disk);
        assert!(
            (s.mb_per_1000_frames.unwrap() - on_disk as f64 / 1e6 * 1000.0 / 26.0).abs() < 1e-12
        );
        let per_split: Vec<_> = s
            .splits
            .iter()
            .map(|p| (p.name.as_str(), p.clips, p.frames, p.world_seeds))
            .collect();
        assert_eq!(per_split, [("train", 3, 21, 3), ("val", 1, 5, 1)]);

        let p = s.pose_stats.as_ref().unwrap();
        assert_eq!(p.steps, 22, "F - 1 steps per clip");
        let dx: Vec<f64> = clips
            .iter()
            .flat_map(|c| c.steps().into_iter().skip(1).map(|r| r.dx))
            .collect();
        assert_eq!(p.dx_m.min, dx.iter().copied().fold(f64::INFINITY, f64::min));
        assert_eq!(
            p.dx_m.max,
            dx.iter().copied().fold(f64::NEG_INFINITY, f64::max)
        );
        assert!((p.dx_m.mean - dx.iter().sum::<f64>() / 22.0).abs() < 1e-12);
        for a in [&p.dx_m, &p.dy_m, &p.dyaw_deg] {
            assert_eq!(a.histogram.counts.len(), 16);
            assert_eq!(a.histogram.counts.iter().sum::<u64>(), 22);
        }
        assert_eq!(p.clamped.clamped_steps, 0);
        let yaw: Vec<f64> = clips
            .iter()
            .flat_map(|c| c.steps().into_iter().skip(1).map(|r| r.dyaw_rad.to_degrees()))
            .collect();
        for t in &p.turning {
            let left = yaw.iter().filter(|&&d| d > t.above_deg).count() as f64 / 22.0;
            let right = yaw.iter().filter(|&&d| d < -t.above_deg).count() as f64 / 22.0;
            assert_eq!((t.left, t.right), (left, right), "{t:?}");
        }
        let json = serde_json::to_value(&s).unwrap();
        assert_eq!(json["pose_stats"]["steps"], 22);
        assert!(s
            .to_string()
            .contains("4 clips, 26 frames of 10x14 (HxW) at 10 fps"));
    }

    #[test]
    fn single_split_file_and_unverified_mode() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("solo.dwc");
        let mut w = SplitWriter::create(&path).unwrap();
        w.write_clip(&synthetic_clip("a", 4, 6, 6, 5)).unwrap();
        w.finish().unwrap();
        let s = inspect_with(
            &path,
            &InspectOptions {
                verify_frames: false,
                histogram_bins: 4,
                ..InspectOptions::default()
            },
        )
        .unwrap();
        assert_eq!(
            (s.kind, s.clips, s.frames, s.frames_verified),
            (SourceKind::SplitFile, 1, 4, false)
        );
        assert_eq!(s.splits[0].name, "solo");
        assert_eq!(s.pose_stats.unwrap().dy_m.histogram.counts.len(), 4);
    }

    #[test]
    fn clip_folder_summary_counts_clamped_steps() {
        let dir = tempfile::tempdir().unwrap();
        let clip = synthetic_clip("f", 3, 5, 7, 1);
        for (i, f) in clip.frames.iter().enumerate() {
            f.save(dir.path().join(format!("{i:06}.png"))).unwrap();
        }
        let write = |name: &str, shape: &[u64], data: &[f64]| {
            use npyz::WriterBuilder;
            let file = std::fs::File::create(dir.path().join(name)).unwrap();
            let mut w = npyz::WriteOptions::new()
                .default_dtype()
                .shape(shape)
                .writer(file)
                .begin_nd()
                .unwrap();
            w.extend(data.iter().copied()).unwrap();
            w.finish().unwrap();
        };
        // Relative steps: 1 m forward turning 2 then 12 degrees; 12 is past the +-8 bins.
        write("pose.npy", &[1, 3, 2], &[0.0, 0.0, 1.0, 0.0, 1.0, 0.0]);
        write("yaw.npy", &[1, 3, 1], &[0.0, 2.0, 12.0]);
        let s = inspect(dir.path()).unwrap();
        assert_eq!((s.kind, s.clips, s.frames), (SourceKind::ClipFolder, 1, 3));
        assert_eq!(
            s.frame_size,
            Some(FrameSize {
                height: 5,
                width: 7
            })
        );
        let p = s.pose_stats.unwrap();
        assert!((p.dyaw_deg.min - 2.0).abs() < 1e-9 && (p.dyaw_deg.max - 12.0).abs() < 1e-9);
        assert!((p.dx_m.mean - 1.0).abs() < 1e-12);
        // Both steps turn left, faster than every threshold.
        let turning: Vec<(f64, f64, f64)> = p.turning.iter().map(|t| (t.above_deg, t.left, t.right)).collect();
        assert_eq!(turning, [(0.5, 1.0, 0.0), (1.0, 1.0, 0.0), (1.5, 1.0, 0.0)]);
        assert_eq!(
            (p.clamped.steps, p.clamped.clamped_steps, p.clamped.dyaw),
            (2, 1, 1)
        );
    }

    #[test]
    fn unrecognised_paths_say_what_is_missing() {
        let dir = tempfile::tempdir().unwrap();
        let err = inspect(dir.path()).unwrap_err().to_string();
        assert!(err.contains("missing dataset.json (not a dataset directory) and no pose.npy (not a clip folder)"), "{err}");
        let err = inspect(dir.path().join("nope")).unwrap_err().to_string();
        assert!(err.ends_with("nope: does not exist"), "{err}");
        let junk = dir.path().join("junk.dwc");
        std::fs::write(&junk, [7u8; 100]).unwrap();
        assert!(inspect(&junk)
            .unwrap_err()
            .to_string()
            .contains("wrong magic"));
    }
}
