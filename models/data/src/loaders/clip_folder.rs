//! The official release's clip folder: `000000.png 000001.png ...` with `pose.npy`
//! `[1, F, 2]` (x, y) and `yaw.npy` `[1, F, 1]`, float32 or float64.
//!
//! What the numbers mean is not written down in the release; its loaders say:
//! `get_meta_data` stores `rel_poses` (x, y of each frame in the previous frame,
//! the first row zero) and `rel_yaws` converted with `radians_to_degrees`, and the demo
//! overwrites the first step with zero and repeats the last one to keep driving. So the
//! defaults are relative steps with yaw in degrees; both are options, for folders that
//! store global poses or radians. Relative x is taken as forward and y as left.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::clip::{Clip, ClipMeta, Pose, RelPose};
use crate::error::{Error, Result};
use crate::loaders::frames::{load_frames, Resize};

/// Pose file names, the first existing one is used (`pose_x_y.npy` is the demo's name).
const POSE_FILES: [&str; 2] = ["pose.npy", "pose_x_y.npy"];
const YAW_FILE: &str = "yaw.npy";
const FRAME_EXTENSIONS: [&str; 3] = ["png", "jpg", "jpeg"];

/// Unit of the yaw values in `yaw.npy`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum YawUnit {
    /// Degrees, as the official release stores them.
    #[default]
    Degrees,
    /// Radians.
    Radians,
}

impl FromStr for YawUnit {
    type Err = String;

    /// Parses `deg`/`degrees` or `rad`/`radians` (for a `--yaw-unit` flag).
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "deg" | "degree" | "degrees" => Ok(YawUnit::Degrees),
            "rad" | "radian" | "radians" => Ok(YawUnit::Radians),
            _ => Err(format!("yaw unit {s:?}: expected `deg` or `rad`")),
        }
    }
}

/// What the rows of `pose.npy` / `yaw.npy` are.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PoseFrame {
    /// Step from the previous frame, in its ego frame (official); row 0 is ignored and
    /// the clip starts at the origin.
    #[default]
    Relative,
    /// World poses: x, y in metres and the absolute yaw.
    Global,
}

impl FromStr for PoseFrame {
    type Err = String;

    /// Parses `relative` or `global` (for a `--poses` flag).
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "relative" | "rel" => Ok(PoseFrame::Relative),
            "global" | "absolute" | "abs" => Ok(PoseFrame::Global),
            _ => Err(format!("pose frame {s:?}: expected `relative` or `global`")),
        }
    }
}

/// How to read a clip folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClipFolderConfig {
    /// Unit of `yaw.npy`.
    #[serde(default)]
    pub yaw_unit: YawUnit,
    /// Whether the npy rows are relative steps or world poses.
    #[serde(default)]
    pub poses: PoseFrame,
    /// Frame rate; the folder does not record it (the official model runs at 5 Hz,
    /// the bundled world at 10 Hz).
    #[serde(default = "default_fps")]
    pub fps: f64,
    /// Target frame size, if the frames should be resized.
    #[serde(default)]
    pub resize: Option<Resize>,
}

fn default_fps() -> f64 {
    10.0
}

impl Default for ClipFolderConfig {
    fn default() -> Self {
        ClipFolderConfig {
            yaw_unit: YawUnit::default(),
            poses: PoseFrame::default(),
            fps: default_fps(),
            resize: None,
        }
    }
}

/// A clip folder whose poses are read and whose frames are listed, not yet decoded.
#[derive(Debug, Clone)]
pub struct ClipFolder {
    /// The folder.
    pub dir: PathBuf,
    /// Frame files in order.
    pub frames: Vec<PathBuf>,
    /// One global pose per frame.
    pub poses: Vec<Pose>,
    cfg: ClipFolderConfig,
}

impl ClipFolder {
    /// Lists the frames of `dir` and reads its poses, checking names, shapes and counts.
    pub fn open(dir: impl AsRef<Path>, cfg: &ClipFolderConfig) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        if !dir.is_dir() {
            return Err(Error::invalid(&dir, "not a directory"));
        }
        if !(cfg.fps.is_finite() && cfg.fps > 0.0) {
            return Err(Error::invalid(
                &dir,
                format!("fps must be finite and positive, got {}", cfg.fps),
            ));
        }
        if let Some(r) = &cfg.resize {
            r.check(&dir)?;
        }
        let frames = list_frames(&dir)?;
        let pose_path = POSE_FILES
            .iter()
            .map(|f| dir.join(f))
            .find(|p| p.is_file())
            .ok_or_else(|| {
                Error::invalid(
                    &dir,
                    format!(
                        "missing {} (or {}): not a clip folder",
                        POSE_FILES[0], POSE_FILES[1]
                    ),
                )
            })?;
        let yaw_path = dir.join(YAW_FILE);
        if !yaw_path.is_file() {
            return Err(Error::invalid(&dir, format!("missing {YAW_FILE}")));
        }
        let xy = read_npy_table(&pose_path, 2)?;
        let yaw = read_npy_table(&yaw_path, 1)?;
        for (path, rows) in [(&pose_path, xy.len() / 2), (&yaw_path, yaw.len())] {
            if rows != frames.len() {
                return Err(Error::invalid(
                    path,
                    format!("{rows} rows but the folder has {} frames", frames.len()),
                ));
            }
        }
        for (path, values, cols) in [(&pose_path, &xy, 2), (&yaw_path, &yaw, 1)] {
            if let Some(k) = values.iter().position(|v| !v.is_finite()) {
                let location = format!("frame {} (value {})", k / cols, values[k]);
                return Err(Error::NonFinitePose {
                    path: path.clone(),
                    location,
                });
            }
        }

        let to_rad = |v: f64| match cfg.yaw_unit {
            YawUnit::Degrees => v.to_radians(),
            YawUnit::Radians => v,
        };
        let poses = match cfg.poses {
            PoseFrame::Global => (0..frames.len())
                .map(|f| Pose::new(xy[2 * f], xy[2 * f + 1], to_rad(yaw[f])))
                .collect(),
            PoseFrame::Relative => {
                let mut poses = Vec::with_capacity(frames.len());
                let mut pose = Pose::ORIGIN;
                for f in 0..frames.len() {
                    if f > 0 {
                        pose = pose.then(RelPose {
                            dx: xy[2 * f],
                            dy: xy[2 * f + 1],
                            dyaw_rad: to_rad(yaw[f]),
                        });
                    }
                    poses.push(pose);
                }
                poses
            }
        };
        Ok(ClipFolder {
            dir,
            frames,
            poses,
            cfg: cfg.clone(),
        })
    }

    /// Decodes (and resizes) the frames into a clip named after the folder.
    pub fn load(&self) -> Result<Clip> {
        let frames = load_frames(&self.frames, self.cfg.resize.as_ref())?;
        let name = self
            .dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "clip".into());
        let meta = ClipMeta {
            name,
            fps: self.cfg.fps,
            world_seed: None,
            start_time: 0.0,
            tags: vec!["clip-folder".into()],
        };
        Ok(Clip {
            meta,
            frames,
            poses: self.poses.clone(),
        })
    }
}

/// Loads the clip folder `dir`.
pub fn load_clip_folder(dir: impl AsRef<Path>, cfg: &ClipFolderConfig) -> Result<Clip> {
    ClipFolder::open(dir, cfg)?.load()
}

/// True when `dir` holds a pose file (`pose.npy` or `pose_x_y.npy`).
pub fn is_clip_folder(dir: &Path) -> bool {
    POSE_FILES.iter().any(|f| dir.join(f).is_file())
}

/// `root` itself if it is a clip folder, else its clip-folder children in name order
/// (the release's data root holds one folder per clip).
pub fn find_clip_folders(root: impl AsRef<Path>) -> Result<Vec<PathBuf>> {
    let root = root.as_ref();
    if is_clip_folder(root) {
        return Ok(vec![root.to_path_buf()]);
    }
    let mut out = Vec::new();
    for entry in std::fs::read_dir(root).map_err(Error::io(root, "list"))? {
        let path = entry.map_err(Error::io(root, "list"))?.path();
        if path.is_dir() && is_clip_folder(&path) {
            out.push(path);
        }
    }
    out.sort();
    Ok(out)
}

/// Numbered frame files of `dir` in numeric order; the numbers must be consecutive.
fn list_frames(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut numbered: Vec<(u64, PathBuf)> = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(Error::io(dir, "list"))? {
        let path = entry.map_err(Error::io(dir, "list"))?.path();
        let (Some(stem), Some(ext)) = (
            path.file_stem().and_then(|s| s.to_str()),
            path.extension().and_then(|s| s.to_str()),
        ) else {
            continue;
        };
        if !FRAME_EXTENSIONS.contains(&ext.to_ascii_lowercase().as_str())
            || !stem.bytes().all(|b| b.is_ascii_digit())
        {
            continue;
        }
        let Ok(n) = stem.parse::<u64>() else { continue };
        numbered.push((n, path));
    }
    if numbered.is_empty() {
        return Err(Error::invalid(
            dir,
            "no frames: expected 000000.png, 000001.png, ...",
        ));
    }
    numbered.sort();
    let first = numbered[0].0;
    for (k, (n, path)) in numbered.iter().enumerate() {
        let expected = first + k as u64;
        if *n != expected {
            let problem = if *n < expected {
                format!(
                    "frame number {n} appears twice ({} and {})",
                    numbered[k - 1].1.display(),
                    path.display()
                )
            } else {
                format!(
                    "frame number {expected} is missing (the next file is {})",
                    path.display()
                )
            };
            return Err(Error::invalid(dir, problem));
        }
    }
    Ok(numbered.into_iter().map(|(_, p)| p).collect())
}

/// A float npy array as `F x cols` values in row order. Accepts `[1, F, cols]`,
/// `[F, cols]` and, for one column, `[F]`; float32 or float64 in either byte order.
fn read_npy_table(path: &Path, cols: u64) -> Result<Vec<f64>> {
    let bytes = std::fs::read(path).map_err(Error::io(path, "read"))?;
    let npy = npyz::NpyFile::new(&bytes[..])
        .map_err(|e| Error::invalid(path, format!("not a readable .npy file: {e}")))?;
    let shape = npy.shape().to_vec();
    let strides = npy.strides().to_vec();
    let dtype = npy.dtype().descr();
    let (rows, row_stride, col_stride) = match shape.as_slice() {
        [1, f, c] if *c == cols => (*f, strides[1], strides[2]),
        [f, c] if *c == cols => (*f, strides[0], strides[1]),
        [f] if cols == 1 => (*f, strides[0], 0),
        _ => {
            return Err(Error::invalid(
                path,
                format!(
                    "shape {shape:?} is not [1, F, {cols}] or [F, {cols}]{}",
                    if cols == 1 { " or [F]" } else { "" }
                ),
            ))
        }
    };
    let flat: Vec<f64> = match npy.try_data::<f64>() {
        Ok(data) => data.collect::<std::io::Result<_>>(),
        Err(npy) => match npy.try_data::<f32>() {
            Ok(data) => data
                .map(|v| v.map(f64::from))
                .collect::<std::io::Result<_>>(),
            Err(_) => {
                return Err(Error::invalid(
                    path,
                    format!("dtype {dtype} is not float32 or float64"),
                ))
            }
        },
    }
    .map_err(|e| Error::invalid(path, format!("truncated or unreadable data: {e}")))?;

    let mut out = Vec::with_capacity((rows * cols) as usize);
    for r in 0..rows {
        for c in 0..cols {
            // Strides follow the file's C or Fortran order.
            let k = (r * row_stride + c * col_stride) as usize;
            out.push(
                *flat
                    .get(k)
                    .ok_or_else(|| Error::invalid(path, format!("data ends before element {k}")))?,
            );
        }
    }
    Ok(out)
}
