//! nuScenes devkit JSON tables: one clip per scene of a camera channel (CAM_FRONT).
//!
//! Reads only what is needed: `sample_data.json` (the camera frames and their prev/next
//! chain), `ego_pose.json` (global x, y and the rotation quaternion), and, when present,
//! `calibrated_sensor.json` + `sensor.json` to pick the channel (otherwise the channel is
//! recognised by the `.../CAM_FRONT/...` folder in the file name) and `sample.json` +
//! `scene.json` for scene names. Images are decoded per scene, on demand.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Deserialize;

use crate::clip::{Clip, ClipMeta, FrameSize, Pose};
use crate::error::{Error, Result};
use crate::loaders::frames::{decode_rgb, load_frames, Resize};

const SAMPLE_DATA: &str = "sample_data.json";
const EGO_POSE: &str = "ego_pose.json";
const CALIBRATED_SENSOR: &str = "calibrated_sensor.json";
const SENSOR: &str = "sensor.json";
const SAMPLE: &str = "sample.json";
const SCENE: &str = "scene.json";

/// Which frames of a nuScenes dataroot to read.
#[derive(Debug, Clone, PartialEq)]
pub struct NuScenesConfig {
    /// Folder of the JSON tables; `None` looks in the dataroot, then in its one `v1.0-*`.
    pub tables: Option<PathBuf>,
    /// Camera channel.
    pub channel: String,
    /// Keep only the annotated 2 Hz key frames instead of every ~12 Hz camera frame.
    pub key_frames_only: bool,
    /// Target frame size, if the frames should be resized.
    pub resize: Option<Resize>,
}

impl Default for NuScenesConfig {
    fn default() -> Self {
        NuScenesConfig {
            tables: None,
            channel: "CAM_FRONT".into(),
            key_frames_only: false,
            resize: None,
        }
    }
}

/// One camera frame of a scene.
#[derive(Debug, Clone, PartialEq)]
pub struct NuScenesFrame {
    /// `sample_data` token.
    pub token: String,
    /// Image file (dataroot joined with the record's `filename`).
    pub image: PathBuf,
    /// Capture time, microseconds.
    pub timestamp_us: i64,
    /// Ego pose at capture: global x, y and yaw from the quaternion.
    pub pose: Pose,
    /// Whether the frame is an annotated key frame.
    pub is_key_frame: bool,
    /// Size the record declares, when it declares one.
    pub declared_size: Option<FrameSize>,
}

/// The frames of one scene in time order.
#[derive(Debug, Clone, PartialEq)]
pub struct NuScenesScene {
    /// Scene name (`scene-0061`), or the first frame's token when `scene.json` is absent.
    pub name: String,
    /// Frames in time order.
    pub frames: Vec<NuScenesFrame>,
}

impl NuScenesScene {
    /// Mean frame rate from the timestamps (nominal 12 Hz / 2 Hz for a single frame).
    pub fn fps(&self, key_frames_only: bool) -> f64 {
        match (self.frames.first(), self.frames.last()) {
            (Some(a), Some(b)) if b.timestamp_us > a.timestamp_us => {
                (self.frames.len() - 1) as f64 * 1e6 / (b.timestamp_us - a.timestamp_us) as f64
            }
            _ if key_frames_only => 2.0,
            _ => 12.0,
        }
    }
}

/// The scenes of a nuScenes dataroot, with poses read and images not yet decoded.
#[derive(Debug, Clone)]
pub struct NuScenes {
    cfg: NuScenesConfig,
    scenes: Vec<NuScenesScene>,
}

#[derive(Deserialize)]
struct SampleData {
    token: String,
    sample_token: String,
    ego_pose_token: String,
    calibrated_sensor_token: String,
    filename: String,
    timestamp: i64,
    is_key_frame: bool,
    prev: String,
    next: String,
    #[serde(default)]
    width: u32,
    #[serde(default)]
    height: u32,
}

#[derive(Deserialize)]
struct EgoPose {
    token: String,
    translation: [f64; 3],
    /// Quaternion `[w, x, y, z]`.
    rotation: [f64; 4],
}

#[derive(Deserialize)]
struct CalibratedSensor {
    token: String,
    sensor_token: String,
}

#[derive(Deserialize)]
struct Sensor {
    token: String,
    channel: String,
}

#[derive(Deserialize)]
struct Sample {
    token: String,
    scene_token: String,
}

#[derive(Deserialize)]
struct Scene {
    token: String,
    name: String,
}

impl NuScenes {
    /// Reads the tables under `dataroot` and builds every scene's frame sequence.
    pub fn open(dataroot: impl AsRef<Path>, cfg: &NuScenesConfig) -> Result<Self> {
        let dataroot = dataroot.as_ref();
        if let Some(r) = &cfg.resize {
            r.check(dataroot)?;
        }
        let tables = match &cfg.tables {
            Some(t) => t.clone(),
            None => find_tables(dataroot)?,
        };
        let sample_data_path = tables.join(SAMPLE_DATA);
        let sample_data: Vec<SampleData> = read_table(&sample_data_path)?;
        let ego_path = tables.join(EGO_POSE);
        let ego: HashMap<String, EgoPose> = read_table::<EgoPose>(&ego_path)?
            .into_iter()
            .map(|e| (e.token.clone(), e))
            .collect();

        let channel = ChannelSelector::new(&tables, &cfg.channel)?;
        let selected: Vec<&SampleData> = sample_data
            .iter()
            .filter(|sd| channel.matches(sd))
            .collect();
        if selected.is_empty() {
            return Err(Error::invalid(
                &sample_data_path,
                format!("no {} frames", cfg.channel),
            ));
        }
        let scene_names = scene_names(&tables)?;

        let by_token: HashMap<&str, &SampleData> =
            selected.iter().map(|sd| (sd.token.as_str(), *sd)).collect();
        // A chain starts where `prev` is empty or leads outside the channel.
        let mut starts: Vec<&SampleData> = selected
            .iter()
            .copied()
            .filter(|sd| sd.prev.is_empty() || !by_token.contains_key(sd.prev.as_str()))
            .collect();
        starts.sort_by_key(|sd| sd.timestamp);

        let mut seen: HashSet<&str> = HashSet::new();
        let mut scenes = Vec::with_capacity(starts.len());
        for start in starts {
            let mut chain: Vec<&SampleData> = Vec::new();
            let mut cur = Some(start);
            while let Some(sd) = cur {
                if !seen.insert(sd.token.as_str()) {
                    return Err(Error::invalid(
                        &sample_data_path,
                        format!(
                            "{} prev/next chain loops at token {}",
                            cfg.channel, sd.token
                        ),
                    ));
                }
                if let Some(prev) = chain.last() {
                    if sd.timestamp <= prev.timestamp {
                        return Err(Error::invalid(
                            &sample_data_path,
                            format!(
                                "{} chain goes back in time from token {} to {}",
                                cfg.channel, prev.token, sd.token
                            ),
                        ));
                    }
                }
                chain.push(sd);
                cur = by_token.get(sd.next.as_str()).copied();
            }
            let mut frames = Vec::with_capacity(chain.len());
            for sd in chain
                .into_iter()
                .filter(|sd| sd.is_key_frame || !cfg.key_frames_only)
            {
                frames.push(frame_of(sd, dataroot, &ego, &ego_path)?);
            }
            if frames.is_empty() {
                continue;
            }
            let name = scene_names
                .get(start.sample_token.as_str())
                .cloned()
                .unwrap_or_else(|| start.token.clone());
            scenes.push(NuScenesScene { name, frames });
        }
        if seen.len() != selected.len() {
            return Err(Error::invalid(
                &sample_data_path,
                format!(
                    "{} of {} {} frames are on prev/next loops without a start",
                    selected.len() - seen.len(),
                    selected.len(),
                    cfg.channel
                ),
            ));
        }
        Ok(NuScenes {
            cfg: cfg.clone(),
            scenes,
        })
    }

    /// The scenes, ordered by start time.
    pub fn scenes(&self) -> &[NuScenesScene] {
        &self.scenes
    }

    /// Decodes (and resizes) scene `index` into a clip.
    pub fn load_scene(&self, index: usize) -> Result<Clip> {
        let scene = self.scenes.get(index).ok_or_else(|| {
            Error::invalid(
                Path::new("nuScenes"),
                format!("scene {index} out of range ({} scenes)", self.scenes.len()),
            )
        })?;
        // A declared size that disagrees with the file is a broken table or image.
        if let Some(f) = scene.frames.iter().find(|f| f.declared_size.is_some()) {
            let found = FrameSize::of(&decode_rgb(&f.image)?);
            let expected = f.declared_size.expect("filtered on is_some");
            if found != expected {
                let location = format!("sample_data {} (its declared width/height)", f.token);
                return Err(Error::FrameSize {
                    path: f.image.clone(),
                    location,
                    expected,
                    found,
                });
            }
        }
        let paths: Vec<PathBuf> = scene.frames.iter().map(|f| f.image.clone()).collect();
        let frames = load_frames(&paths, self.cfg.resize.as_ref())?;
        let meta = ClipMeta {
            name: scene.name.clone(),
            fps: scene.fps(self.cfg.key_frames_only),
            world_seed: None,
            start_time: scene.frames[0].timestamp_us as f64 * 1e-6,
            tags: vec!["nuscenes".into(), self.cfg.channel.clone()],
        };
        Ok(Clip {
            meta,
            frames,
            poses: scene.frames.iter().map(|f| f.pose).collect(),
        })
    }
}

/// Yaw (radians, counter-clockwise about +z) of the unit quaternion `[w, x, y, z]`.
pub fn quaternion_yaw(q: [f64; 4]) -> f64 {
    let [w, x, y, z] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

fn frame_of(
    sd: &SampleData,
    dataroot: &Path,
    ego: &HashMap<String, EgoPose>,
    ego_path: &Path,
) -> Result<NuScenesFrame> {
    let e = ego.get(&sd.ego_pose_token).ok_or_else(|| {
        Error::invalid(
            ego_path,
            format!(
                "no ego_pose {} (referenced by sample_data {})",
                sd.ego_pose_token, sd.token
            ),
        )
    })?;
    let pose = Pose::new(
        e.translation[0],
        e.translation[1],
        quaternion_yaw(e.rotation),
    );
    if !pose.is_finite() {
        return Err(Error::NonFinitePose {
            path: ego_path.to_path_buf(),
            location: format!("ego_pose {}", e.token),
        });
    }
    let declared_size = (sd.width > 0 && sd.height > 0).then_some(FrameSize {
        height: sd.height,
        width: sd.width,
    });
    Ok(NuScenesFrame {
        token: sd.token.clone(),
        image: dataroot.join(&sd.filename),
        timestamp_us: sd.timestamp,
        pose,
        is_key_frame: sd.is_key_frame,
        declared_size,
    })
}

/// The table folder: `dataroot` itself, or its single `v1.0-*` child with the tables.
fn find_tables(dataroot: &Path) -> Result<PathBuf> {
    if dataroot.join(SAMPLE_DATA).is_file() {
        return Ok(dataroot.to_path_buf());
    }
    let mut found = Vec::new();
    if let Ok(entries) = std::fs::read_dir(dataroot) {
        for entry in entries.flatten() {
            let path = entry.path();
            let versioned = path
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("v1.0-"));
            if versioned && path.join(SAMPLE_DATA).is_file() {
                found.push(path);
            }
        }
    }
    found.sort();
    match found.len() {
        1 => Ok(found.remove(0)),
        0 => Err(Error::invalid(
            dataroot,
            format!("missing {SAMPLE_DATA} (looked in the folder and its v1.0-* children)"),
        )),
        _ => Err(Error::invalid(
            dataroot,
            format!(
                "several table folders ({}); choose one",
                found
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )),
    }
}

/// How the channel's records are recognised.
enum ChannelSelector {
    /// By calibrated-sensor token (from `calibrated_sensor.json` + `sensor.json`).
    Calibrated(HashSet<String>),
    /// By a `<channel>` folder in the file name (`samples/CAM_FRONT/...`).
    Folder(String),
}

impl ChannelSelector {
    /// By sensor tables when both exist, else by folder name.
    fn new(tables: &Path, channel: &str) -> Result<Self> {
        let (cs_path, sensor_path) = (tables.join(CALIBRATED_SENSOR), tables.join(SENSOR));
        if !(cs_path.is_file() && sensor_path.is_file()) {
            return Ok(ChannelSelector::Folder(channel.to_string()));
        }
        let sensors: HashSet<String> = read_table::<Sensor>(&sensor_path)?
            .into_iter()
            .filter(|s| s.channel == channel)
            .map(|s| s.token)
            .collect();
        if sensors.is_empty() {
            return Err(Error::invalid(
                &sensor_path,
                format!("no sensor with channel {channel}"),
            ));
        }
        let calibrated = read_table::<CalibratedSensor>(&cs_path)?
            .into_iter()
            .filter(|c| sensors.contains(&c.sensor_token))
            .map(|c| c.token)
            .collect();
        Ok(ChannelSelector::Calibrated(calibrated))
    }

    fn matches(&self, sd: &SampleData) -> bool {
        match self {
            ChannelSelector::Calibrated(tokens) => tokens.contains(&sd.calibrated_sensor_token),
            ChannelSelector::Folder(channel) => sd.filename.split('/').any(|part| part == channel),
        }
    }
}

/// `sample token -> scene name`, empty when `sample.json` or `scene.json` is absent.
fn scene_names(tables: &Path) -> Result<HashMap<String, String>> {
    let (sample_path, scene_path) = (tables.join(SAMPLE), tables.join(SCENE));
    if !(sample_path.is_file() && scene_path.is_file()) {
        return Ok(HashMap::new());
    }
    let scenes: HashMap<String, String> = read_table::<Scene>(&scene_path)?
        .into_iter()
        .map(|s| (s.token, s.name))
        .collect();
    Ok(read_table::<Sample>(&sample_path)?
        .into_iter()
        .filter_map(|s| {
            scenes
                .get(&s.scene_token)
                .map(|name| (s.token, name.clone()))
        })
        .collect())
}

fn read_table<T: DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    if !path.is_file() {
        return Err(Error::invalid(path, "missing table"));
    }
    let bytes = std::fs::read(path).map_err(Error::io(path, "read"))?;
    serde_json::from_slice(&bytes).map_err(|source| Error::Json {
        path: path.to_path_buf(),
        source,
    })
}
