//! Loader tests on fixtures written in code to the published layouts.

use std::path::Path;

use image::RgbImage;
use npyz::WriterBuilder;
use serde_json::{json, Value};

use super::*;
use crate::clip::{wrap_angle, FrameSize, Pose};
use crate::error::Error;
use crate::testutil::synthetic_clip;

fn write_npy<T: npyz::AutoSerialize + Copy>(
    path: &Path,
    shape: &[u64],
    data: &[T],
    order: npyz::Order,
) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(shape)
        .order(order)
        .writer(file)
        .begin_nd()
        .unwrap();
    w.extend(data.iter().copied()).unwrap();
    w.finish().unwrap();
}

fn write_frames(dir: &Path, frames: &[RgbImage]) {
    for (i, f) in frames.iter().enumerate() {
        f.save(dir.join(format!("{i:06}.png"))).unwrap();
    }
}

fn assert_pose_near(a: Pose, b: Pose, what: &str) {
    let ok = (a.x - b.x).abs() < 1e-9
        && (a.y - b.y).abs() < 1e-9
        && wrap_angle(a.yaw - b.yaw).abs() < 1e-9;
    assert!(ok, "{what}: {a:?} vs {b:?}");
}

/// A 5-frame folder driving a unit square: each step 1 m forward then a 90-degree left
/// turn, stored the official way (relative steps, float32, yaw in degrees, row 0 zero).
fn square_folder(dir: &Path) -> Vec<RgbImage> {
    let frames = synthetic_clip("sq", 5, 6, 10, 3).frames;
    write_frames(dir, &frames);
    let xy = [0f32, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0];
    let yaw = [0f32, 90.0, 90.0, 90.0, 90.0];
    write_npy(&dir.join("pose.npy"), &[1, 5, 2], &xy, npyz::Order::C);
    write_npy(&dir.join("yaw.npy"), &[1, 5, 1], &yaw, npyz::Order::C);
    frames
}

#[test]
fn clip_folder_relative_degrees_compose_from_the_origin() {
    let dir = tempfile::tempdir().unwrap();
    let frames = square_folder(dir.path());
    let clip = load_clip_folder(dir.path(), &ClipFolderConfig::default()).unwrap();
    assert_eq!(clip.frames, frames);
    let half_pi = std::f64::consts::FRAC_PI_2;
    let expected = [
        Pose::new(0.0, 0.0, 0.0),
        Pose::new(1.0, 0.0, half_pi),
        Pose::new(1.0, 1.0, 2.0 * half_pi),
        Pose::new(0.0, 1.0, -half_pi),
        Pose::new(0.0, 0.0, 0.0),
    ];
    for (k, (&got, &want)) in clip.poses.iter().zip(&expected).enumerate() {
        assert_pose_near(got, want, &format!("frame {k}"));
    }
    assert_eq!(clip.meta.fps, 10.0);
    assert_eq!(clip.meta.world_seed, None);
    assert_eq!(
        find_clip_folders(dir.path()).unwrap(),
        vec![dir.path().to_path_buf()]
    );
}

#[test]
fn clip_folder_global_radians_float64_and_fortran_order() {
    let dir = tempfile::tempdir().unwrap();
    let frames = synthetic_clip("g", 3, 4, 4, 9).frames;
    write_frames(dir.path(), &frames);
    // Rows (x, y): (10, 20), (11, 21.5), (12, 23). Fortran order stores column by column.
    write_npy(
        &dir.path().join("pose_x_y.npy"),
        &[3, 2],
        &[10.0f64, 11.0, 12.0, 20.0, 21.5, 23.0],
        npyz::Order::Fortran,
    );
    write_npy(
        &dir.path().join("yaw.npy"),
        &[3],
        &[0.1f64, 0.2, -3.0],
        npyz::Order::C,
    );
    let cfg = ClipFolderConfig {
        yaw_unit: YawUnit::Radians,
        poses: PoseFrame::Global,
        fps: 5.0,
        resize: None,
    };
    let clip = load_clip_folder(dir.path(), &cfg).unwrap();
    assert_eq!(
        clip.poses,
        [
            Pose::new(10.0, 20.0, 0.1),
            Pose::new(11.0, 21.5, 0.2),
            Pose::new(12.0, 23.0, -3.0)
        ]
    );
    assert_eq!(clip.meta.fps, 5.0);
    assert_eq!("rad".parse::<YawUnit>().unwrap(), YawUnit::Radians);
    assert_eq!("global".parse::<PoseFrame>().unwrap(), PoseFrame::Global);
    assert!("grad".parse::<YawUnit>().is_err());
}

#[test]
fn clip_folder_resizes_to_the_target() {
    let dir = tempfile::tempdir().unwrap();
    square_folder(dir.path());
    let cfg = ClipFolderConfig {
        resize: Some(Resize::new(4, 8)),
        ..ClipFolderConfig::default()
    };
    let clip = load_clip_folder(dir.path(), &cfg).unwrap();
    assert!(clip.frames.iter().all(|f| FrameSize::of(f)
        == FrameSize {
            height: 4,
            width: 8
        }));
}

/// Runs `breakage` on a fresh square folder and returns the load error's message.
fn folder_error(breakage: impl FnOnce(&Path)) -> String {
    let dir = tempfile::tempdir().unwrap();
    square_folder(dir.path());
    breakage(dir.path());
    load_clip_folder(dir.path(), &ClipFolderConfig::default())
        .unwrap_err()
        .to_string()
}

#[test]
fn clip_folder_bad_inputs_name_the_file_and_problem() {
    let err = folder_error(|d| std::fs::remove_file(d.join("yaw.npy")).unwrap());
    assert!(err.ends_with("missing yaw.npy"), "{err}");

    let err = folder_error(|d| std::fs::remove_file(d.join("pose.npy")).unwrap());
    assert!(
        err.contains("missing pose.npy (or pose_x_y.npy): not a clip folder"),
        "{err}"
    );

    let err =
        folder_error(|d| write_npy(&d.join("pose.npy"), &[1, 5, 3], &[0f32; 15], npyz::Order::C));
    assert!(
        err.contains("pose.npy: shape [1, 5, 3] is not [1, F, 2] or [F, 2]"),
        "{err}"
    );

    let err =
        folder_error(|d| write_npy(&d.join("pose.npy"), &[1, 4, 2], &[0f32; 8], npyz::Order::C));
    assert!(
        err.contains("pose.npy: 4 rows but the folder has 5 frames"),
        "{err}"
    );

    let err = folder_error(|d| std::fs::remove_file(d.join("000004.png")).unwrap());
    assert!(
        err.contains("pose.npy: 5 rows but the folder has 4 frames"),
        "{err}"
    );

    let err = folder_error(|d| std::fs::remove_file(d.join("000002.png")).unwrap());
    assert!(
        err.contains("frame number 2 is missing (the next file is"),
        "{err}"
    );

    let err = folder_error(|d| {
        let mut yaw = [0f32; 5];
        yaw[3] = f32::NAN;
        write_npy(&d.join("yaw.npy"), &[1, 5, 1], &yaw, npyz::Order::C);
    });
    assert!(err.contains("yaw.npy: non-finite pose in frame 3"), "{err}");

    let err =
        folder_error(|d| write_npy(&d.join("yaw.npy"), &[1, 5, 1], &[0i64; 5], npyz::Order::C));
    assert!(
        err.contains("yaw.npy: dtype '<i8' is not float32 or float64"),
        "{err}"
    );

    let err = folder_error(|d| std::fs::write(d.join("yaw.npy"), b"not numpy").unwrap());
    assert!(err.contains("yaw.npy: not a readable .npy file"), "{err}");

    let err = folder_error(|d| std::fs::write(d.join("000001.png"), b"\x89PNG garbage").unwrap());
    assert!(err.contains("000001.png: cannot decode image"), "{err}");

    let err = folder_error(|d| RgbImage::new(7, 6).save(d.join("000003.png")).unwrap());
    assert!(
        err.contains("000003.png: frame size mismatch in frame 3")
            && err.contains("found 6x7 (HxW)"),
        "{err}"
    );

    let empty = tempfile::tempdir().unwrap();
    write_npy(
        &empty.path().join("pose.npy"),
        &[1, 0, 2],
        &[0f32; 0],
        npyz::Order::C,
    );
    let err = load_clip_folder(empty.path(), &ClipFolderConfig::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("no frames: expected 000000.png"), "{err}");
}

#[test]
fn quaternion_yaw_matches_the_rotation_about_z() {
    for yaw in [-3.0, -1.2, 0.0, 0.4, 2.9] {
        let q = [(yaw / 2.0f64).cos(), 0.0, 0.0, (yaw / 2.0f64).sin()];
        assert!((quaternion_yaw(q) - yaw).abs() < 1e-12, "yaw {yaw}");
    }
}

/// A nuScenes dataroot in the devkit schema: two CAM_FRONT scenes (4 and 3 frames, key
/// frames and sweeps), with CAM_FRONT_LEFT and LIDAR_TOP records mixed in.
struct NuFixture {
    root: tempfile::TempDir,
    sample_data: Vec<Value>,
    ego_pose: Vec<Value>,
    images: Vec<Vec<RgbImage>>,
}

const STEP_US: i64 = 83_333;

impl NuFixture {
    fn new() -> Self {
        let root = tempfile::tempdir().unwrap();
        let mut sample_data = Vec::new();
        let mut ego_pose = Vec::new();
        let mut images = Vec::new();
        for (s, (frames, t0)) in [(4usize, 1_000_000i64), (3, 9_000_000)]
            .into_iter()
            .enumerate()
        {
            let clip = synthetic_clip("nu", frames, 9, 16, s as u64);
            for k in 0..frames {
                let ts = t0 + k as i64 * STEP_US;
                let key = k % 3 == 0;
                let folder = if key { "samples" } else { "sweeps" };
                let yaw = 0.1 * k as f64 + s as f64;
                ego_pose.push(json!({
                    "token": format!("ep-{s}-{k}"), "timestamp": ts,
                    "translation": [100.0 + k as f64, 50.0 + 0.5 * k as f64, 0.0],
                    "rotation": [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()],
                }));
                for (channel, cs, ext, (w, h)) in [
                    ("CAM_FRONT", "cs-front", "png", (16, 9)),
                    ("CAM_FRONT_LEFT", "cs-left", "png", (16, 9)),
                    ("LIDAR_TOP", "cs-lidar", "pcd.bin", (0, 0)),
                ] {
                    let token = |k: usize| format!("sd-{channel}-{s}-{k}");
                    let filename = format!("{folder}/{channel}/n015_{channel}__{ts}.{ext}");
                    if channel == "CAM_FRONT" {
                        let path = root.path().join(&filename);
                        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
                        clip.frames[k].save(&path).unwrap();
                    }
                    sample_data.push(json!({
                        "token": token(k),
                        "sample_token": format!("sample-{s}-{}", k / 3),
                        "ego_pose_token": format!("ep-{s}-{k}"),
                        "calibrated_sensor_token": cs,
                        "timestamp": ts,
                        "fileformat": ext,
                        "is_key_frame": key,
                        "height": h, "width": w,
                        "filename": filename,
                        "prev": if k == 0 { String::new() } else { token(k - 1) },
                        "next": if k + 1 == frames { String::new() } else { token(k + 1) },
                    }));
                }
            }
            images.push(clip.frames);
        }
        // The devkit does not promise any order; the loader must follow prev/next.
        sample_data.reverse();
        NuFixture {
            root,
            sample_data,
            ego_pose,
            images,
        }
    }

    fn tables(&self) -> std::path::PathBuf {
        self.root.path().join("v1.0-mini")
    }

    fn write(&self) {
        let t = self.tables();
        std::fs::create_dir_all(&t).unwrap();
        let put = |name: &str, v: Value| {
            std::fs::write(t.join(name), serde_json::to_vec_pretty(&v).unwrap()).unwrap()
        };
        put("sample_data.json", Value::Array(self.sample_data.clone()));
        put("ego_pose.json", Value::Array(self.ego_pose.clone()));
        put(
            "sensor.json",
            json!([
                {"token": "s-front", "channel": "CAM_FRONT", "modality": "camera"},
                {"token": "s-left", "channel": "CAM_FRONT_LEFT", "modality": "camera"},
                {"token": "s-lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
            ]),
        );
        put(
            "calibrated_sensor.json",
            json!([
                {"token": "cs-front", "sensor_token": "s-front", "translation": [1.7, 0.0, 1.5], "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": []},
                {"token": "cs-left", "sensor_token": "s-left", "translation": [1.5, 0.5, 1.5], "rotation": [1.0, 0.0, 0.0, 0.0], "camera_intrinsic": []},
                {"token": "cs-lidar", "sensor_token": "s-lidar", "translation": [0.9, 0.0, 1.8], "rotation": [1.0, 0.0, 0.0, 0.0], "camera_intrinsic": []},
            ]),
        );
        put(
            "scene.json",
            json!([{"token": "scene-a", "name": "scene-0061"}, {"token": "scene-b", "name": "scene-0103"}]),
        );
        put(
            "sample.json",
            json!([
                {"token": "sample-0-0", "scene_token": "scene-a"}, {"token": "sample-0-1", "scene_token": "scene-a"},
                {"token": "sample-1-0", "scene_token": "scene-b"},
            ]),
        );
    }

    fn open(&self, cfg: &NuScenesConfig) -> crate::error::Result<NuScenes> {
        NuScenes::open(self.root.path(), cfg)
    }
}

#[test]
fn nuscenes_front_camera_scenes_in_time_order() {
    let fx = NuFixture::new();
    fx.write();
    let nu = fx.open(&NuScenesConfig::default()).unwrap();
    let names: Vec<&str> = nu.scenes().iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["scene-0061", "scene-0103"]);
    assert_eq!(nu.scenes()[0].frames.len(), 4);
    assert_eq!(nu.scenes()[1].frames.len(), 3);

    let clip = nu.load_scene(0).unwrap();
    assert_eq!(clip.frames, fx.images[0]);
    for (k, p) in clip.poses.iter().enumerate() {
        assert_pose_near(
            *p,
            Pose::new(100.0 + k as f64, 50.0 + 0.5 * k as f64, 0.1 * k as f64),
            &format!("frame {k}"),
        );
    }
    assert!(
        (clip.meta.fps - 1e6 / STEP_US as f64).abs() < 1e-9,
        "fps {}",
        clip.meta.fps
    );
    assert_eq!(clip.meta.start_time, 1.0);
    assert_eq!(clip.meta.tags, ["nuscenes", "CAM_FRONT"]);
    assert_eq!(nu.load_scene(1).unwrap().frames, fx.images[1]);
    assert!(nu.load_scene(2).is_err());

    let keys = fx
        .open(&NuScenesConfig {
            key_frames_only: true,
            ..NuScenesConfig::default()
        })
        .unwrap();
    let tokens: Vec<&str> = keys.scenes()[0]
        .frames
        .iter()
        .map(|f| f.token.as_str())
        .collect();
    assert_eq!(tokens, ["sd-CAM_FRONT-0-0", "sd-CAM_FRONT-0-3"]);

    let small = fx
        .open(&NuScenesConfig {
            resize: Some(Resize::new(4, 8)),
            ..NuScenesConfig::default()
        })
        .unwrap();
    assert_eq!(small.load_scene(1).unwrap().frame_size(), Some((4, 8)));
}

#[test]
fn nuscenes_without_sensor_or_scene_tables_uses_file_names_and_tokens() {
    let fx = NuFixture::new();
    fx.write();
    for t in ["sensor.json", "scene.json"] {
        std::fs::remove_file(fx.tables().join(t)).unwrap();
    }
    let nu = fx.open(&NuScenesConfig::default()).unwrap();
    let names: Vec<&str> = nu.scenes().iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["sd-CAM_FRONT-0-0", "sd-CAM_FRONT-1-0"]);
    assert_eq!(nu.load_scene(0).unwrap().frames, fx.images[0]);

    let left = fx
        .open(&NuScenesConfig {
            channel: "CAM_FRONT_LEFT".into(),
            ..NuScenesConfig::default()
        })
        .unwrap();
    assert_eq!(left.scenes()[0].frames[0].token, "sd-CAM_FRONT_LEFT-0-0");
}

#[test]
fn nuscenes_bad_inputs_name_the_file_and_problem() {
    let mut fx = NuFixture::new();
    fx.ego_pose.retain(|e| e["token"] != "ep-1-2");
    fx.write();
    let err = fx.open(&NuScenesConfig::default()).unwrap_err().to_string();
    assert!(
        err.contains(
            "ego_pose.json: no ego_pose ep-1-2 (referenced by sample_data sd-CAM_FRONT-1-2)"
        ),
        "{err}"
    );

    let mut fx = NuFixture::new();
    fx.sample_data[0]
        .as_object_mut()
        .unwrap()
        .remove("timestamp");
    fx.write();
    let err = fx.open(&NuScenesConfig::default()).unwrap_err().to_string();
    assert!(
        err.contains("sample_data.json: invalid JSON: missing field `timestamp`"),
        "{err}"
    );

    let fx = NuFixture::new();
    fx.write();
    std::fs::remove_file(fx.tables().join("ego_pose.json")).unwrap();
    let err = fx.open(&NuScenesConfig::default()).unwrap_err().to_string();
    assert!(err.contains("ego_pose.json: missing table"), "{err}");

    let fx = NuFixture::new();
    fx.write();
    let nu = fx.open(&NuScenesConfig::default()).unwrap();
    let missing = nu.scenes()[1].frames[2].image.clone();
    std::fs::remove_file(&missing).unwrap();
    let err = nu.load_scene(1).unwrap_err();
    assert!(
        matches!(&err, Error::Invalid { path, .. } if *path == missing),
        "{err}"
    );
    assert!(err.to_string().ends_with("missing image file"), "{err}");

    let mut fx = NuFixture::new();
    for sd in &mut fx.sample_data {
        sd["width"] = json!(1600);
        sd["height"] = json!(900);
    }
    fx.write();
    let err = fx
        .open(&NuScenesConfig::default())
        .unwrap()
        .load_scene(0)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("frame size mismatch in sample_data sd-CAM_FRONT-0-0")
            && err.contains("expected 900x1600"),
        "{err}"
    );

    let err = fx
        .open(&NuScenesConfig {
            channel: "CAM_BACK".into(),
            ..NuScenesConfig::default()
        })
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("sensor.json: no sensor with channel CAM_BACK"),
        "{err}"
    );

    let empty = tempfile::tempdir().unwrap();
    let err = NuScenes::open(empty.path(), &NuScenesConfig::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("missing sample_data.json"), "{err}");
}

#[test]
fn nuscenes_chain_that_goes_back_in_time_is_rejected() {
    let mut fx = NuFixture::new();
    for sd in &mut fx.sample_data {
        if sd["token"] == "sd-CAM_FRONT-0-2" {
            sd["timestamp"] = json!(0);
        }
    }
    fx.write();
    let err = fx.open(&NuScenesConfig::default()).unwrap_err().to_string();
    assert!(
        err.contains(
            "CAM_FRONT chain goes back in time from token sd-CAM_FRONT-0-1 to sd-CAM_FRONT-0-2"
        ),
        "{err}"
    );
}
