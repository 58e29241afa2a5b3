//! Round trips, concurrency and every corruption the reader must name.

use std::path::Path;

use super::layout;
use super::*;
use crate::clip::{Clip, FrameSize, Pose};
use crate::error::Error;
use crate::pose_tokenizer::PoseTokenizerConfig;
use crate::testutil::synthetic_clip;

/// A dataset with train (3 clips), val (1) and an empty test split.
fn write_dataset(dir: &Path) -> (Vec<Clip>, Vec<Clip>) {
    let train: Vec<Clip> = (0..3)
        .map(|i| synthetic_clip(&format!("train-{i}"), 6 + i, 12, 20, i as u64))
        .collect();
    let val = vec![synthetic_clip("val-0", 5, 12, 20, 42)];
    let mut w = DatasetWriter::create(dir, &["train", "val", "test"]).unwrap();
    for c in &train {
        w.split("train").unwrap().write_clip(c).unwrap();
    }
    w.split("val").unwrap().write_clip(&val[0]).unwrap();
    let info = DatasetInfo {
        pose_tokenizer: Some(PoseTokenizerConfig::default()),
        description: "unit test".into(),
    };
    w.finish(info).unwrap();
    (train, val)
}

fn assert_same_clip(a: &Clip, b: &Clip) {
    assert_eq!(a.meta, b.meta);
    assert_eq!(a.poses, b.poses);
    assert_eq!(a.frames.len(), b.frames.len());
    for (j, (fa, fb)) in a.frames.iter().zip(&b.frames).enumerate() {
        assert!(fa == fb, "frame {j} differs");
    }
}

/// Offset of frame `frame` of clip `clip`, recomputed from the layout.
fn frame_offset(path: &Path, clip: usize, frame: usize) -> u64 {
    let bytes = std::fs::read(path).unwrap();
    let len = bytes.len() as u64;
    let footer: [u8; 32] = bytes[bytes.len() - 32..].try_into().unwrap();
    let footer = layout::decode_footer(path, &footer, len).unwrap();
    let index =
        &bytes[footer.index_offset as usize..(footer.index_offset + footer.index_len) as usize];
    layout::decode_index(path, index, footer.index_offset).unwrap()[clip].frames[frame].offset
}

fn flip_byte(path: &Path, at: u64) {
    let mut bytes = std::fs::read(path).unwrap();
    bytes[at as usize] ^= 0x5a;
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn dataset_round_trips_clips_windows_and_manifest() {
    let dir = tempfile::tempdir().unwrap();
    let (train, val) = write_dataset(dir.path());
    let ds = Dataset::open(dir.path()).unwrap();

    let m = ds.manifest();
    assert_eq!(
        m.frame_size,
        Some(FrameSize {
            height: 12,
            width: 20
        })
    );
    assert_eq!(m.fps, Some(10.0));
    assert_eq!(m.pose_tokenizer, Some(PoseTokenizerConfig::default()));
    let names: Vec<&str> = m.splits.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["train", "val", "test"]);
    let t = m.split("train").unwrap();
    assert_eq!(
        (t.file.as_str(), t.clips, t.frames, t.world_seeds.as_slice()),
        ("train.dwc", 3, 6 + 7 + 8, &[0, 1, 2][..])
    );
    assert_eq!(m.split("test").unwrap().clips, 0);

    let split = ds.split("train").unwrap();
    assert_eq!(split.len(), 3);
    assert_eq!(split.total_frames(), 21);
    for (i, original) in train.iter().enumerate() {
        assert_eq!(split.clip_len(i).unwrap(), original.len());
        assert_eq!(split.clip_meta(i).unwrap(), &original.meta);
        assert_eq!(split.poses(i).unwrap(), &original.poses[..]);
        assert_same_clip(&split.read_clip(i).unwrap(), original);
    }
    assert_same_clip(&ds.split("val").unwrap().read_clip(0).unwrap(), &val[0]);
    assert!(ds.split("test").unwrap().is_empty());

    let window = split.read_window(2, 3, 4).unwrap();
    assert_eq!(window.frames, train[2].frames[3..7]);
    assert_eq!(window.poses, train[2].poses[3..7]);
    assert!(
        (window.meta.start_time - (2.5 + 0.3)).abs() < 1e-12,
        "start_time {}",
        window.meta.start_time
    );
    assert_eq!(split.read_frame(1, 6).unwrap(), train[1].frames[6]);
}

#[test]
fn reads_from_many_threads_share_one_reader() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<SplitReader>();
    assert_send_sync::<Dataset>();

    let dir = tempfile::tempdir().unwrap();
    let (train, _) = write_dataset(dir.path());
    let ds = Dataset::open(dir.path()).unwrap();
    let split = ds.split("train").unwrap();
    std::thread::scope(|s| {
        for t in 0..4 {
            let train = &train;
            s.spawn(move || {
                for k in 0..30 {
                    let clip = (t + k) % 3;
                    let start = k % 3;
                    let w = split.read_window(clip, start, 3).unwrap();
                    assert_eq!(w.frames, train[clip].frames[start..start + 3]);
                }
            });
        }
    });
}

#[test]
fn bad_windows_and_clip_indices_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    write_dataset(dir.path());
    let ds = Dataset::open(dir.path()).unwrap();
    let split = ds.split("train").unwrap();
    let err = split.read_window(0, 4, 3).unwrap_err();
    assert!(
        matches!(
            err,
            Error::Window {
                clip: 0,
                start: 4,
                end: 7,
                frames: 6,
                ..
            }
        ),
        "{err}"
    );
    assert!(split.read_window(0, 0, 0).is_err());
    assert!(split.read_window(0, usize::MAX, 2).is_err());
    let err = split.clip_meta(3).unwrap_err().to_string();
    assert!(
        err.contains("train.dwc") && err.contains("clip 3 out of range (the split has 3 clips)"),
        "{err}"
    );
    let err = ds.split("holdout").unwrap_err().to_string();
    assert!(
        err.contains("no split `holdout` (the dataset has: train, val, test)"),
        "{err}"
    );
}

#[test]
fn corrupt_frame_names_file_clip_and_frame() {
    let dir = tempfile::tempdir().unwrap();
    write_dataset(dir.path());
    let path = dir.path().join("train.dwc");
    // Inside the payload of clip 1 frame 2 (past its 8-byte prefix).
    flip_byte(&path, frame_offset(&path, 1, 2) + 20);

    let ds = Dataset::open(dir.path()).unwrap();
    let split = ds.split("train").unwrap();
    assert!(
        split.read_frame(1, 1).is_ok(),
        "neighbouring frames still read"
    );
    let err = split.read_frame(1, 2).unwrap_err();
    assert!(
        matches!(&err, Error::Checksum { location, .. } if location == "clip 1 frame 2"),
        "{err}"
    );
    let msg = crate::inspect::inspect(dir.path()).unwrap_err().to_string();
    assert!(
        msg.contains("train.dwc") && msg.contains("checksum mismatch in clip 1 frame 2"),
        "{msg}"
    );
}

#[test]
fn corrupt_clip_header_is_detected_at_open() {
    let dir = tempfile::tempdir().unwrap();
    write_dataset(dir.path());
    let path = dir.path().join("val.dwc");
    // A byte of clip 0's pose table: the last pose ends 4 bytes (the CRC) before frame 0.
    flip_byte(&path, frame_offset(&path, 0, 0) - 10);
    let err = SplitReader::open(&path).unwrap_err().to_string();
    assert!(
        err.contains("val.dwc") && err.contains("checksum mismatch in clip 0 header"),
        "{err}"
    );
}

#[test]
fn truncated_file_reports_the_byte() {
    let dir = tempfile::tempdir().unwrap();
    write_dataset(dir.path());
    let path = dir.path().join("train.dwc");
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..1000]).unwrap();
    let err = SplitReader::open(&path).unwrap_err();
    assert!(matches!(err, Error::Truncated { at: 1000, .. }), "{err}");
    assert!(err.to_string().contains("truncated at byte 1000"), "{err}");

    std::fs::write(&path, &bytes[..10]).unwrap();
    let err = SplitReader::open(&path).unwrap_err().to_string();
    assert!(err.contains("truncated at byte 10"), "{err}");
}

#[test]
fn wrong_magic_and_version_are_named() {
    let dir = tempfile::tempdir().unwrap();
    write_dataset(dir.path());
    let path = dir.path().join("val.dwc");
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[..8].copy_from_slice(b"PNGFILE!");
    std::fs::write(&path, &bytes).unwrap();
    let err = SplitReader::open(&path).unwrap_err().to_string();
    assert!(
        err.contains("wrong magic \"PNGFILE!\"") && err.contains("not a .dwc split file"),
        "{err}"
    );

    bytes[..8].copy_from_slice(&FILE_MAGIC);
    bytes[8] = 9;
    std::fs::write(&path, &bytes).unwrap();
    let err = SplitReader::open(&path).unwrap_err().to_string();
    assert!(err.contains("format version 9 is not supported"), "{err}");
}

#[test]
fn manifest_must_match_the_split_files() {
    let dir = tempfile::tempdir().unwrap();
    write_dataset(dir.path());
    let path = dir.path().join(MANIFEST_FILE);
    let text = std::fs::read_to_string(&path).unwrap();
    let mut m: DatasetManifest = serde_json::from_str(&text).unwrap();
    m.splits[0].clips = 4;
    std::fs::write(&path, serde_json::to_string(&m).unwrap()).unwrap();
    let err = Dataset::open(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("dataset.json")
            && err.contains("split `train` lists 4 clips / 21 frames")
            && err.contains("holds 3 / 21"),
        "{err}"
    );

    m.splits[0].clips = 3;
    m.frame_size = Some(FrameSize {
        height: 24,
        width: 20,
    });
    std::fs::write(&path, serde_json::to_string(&m).unwrap()).unwrap();
    let err = Dataset::open(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("frame size mismatch in split `train`"),
        "{err}"
    );

    std::fs::write(&path, "{\"format\": \"dw-dataset\", \"version\": 1}").unwrap();
    let err = Dataset::open(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("dataset.json: invalid JSON: missing field `splits`"),
        "{err}"
    );

    std::fs::remove_file(&path).unwrap();
    let err = Dataset::open(dir.path()).unwrap_err().to_string();
    assert!(err.contains("missing dataset.json"), "{err}");
}

#[test]
fn writer_rejects_bad_clips_and_stays_usable() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("one.dwc");
    let mut w = SplitWriter::create(&path).unwrap();

    let mut nan = synthetic_clip("nan", 5, 8, 8, 1);
    nan.poses[3].yaw = f64::NAN;
    let err = w.write_clip(&nan).unwrap_err().to_string();
    assert!(
        err.contains("non-finite pose in clip 0 `nan` frame 3"),
        "{err}"
    );

    let mut mixed = synthetic_clip("mixed", 5, 8, 8, 1);
    mixed.frames[2] = image::RgbImage::new(9, 8);
    let err = w.write_clip(&mixed).unwrap_err().to_string();
    assert!(
        err.contains(
            "frame size mismatch in clip 0 `mixed` frame 2: expected 8x8 (HxW), found 8x9 (HxW)"
        ),
        "{err}"
    );

    let mut short = synthetic_clip("short", 5, 8, 8, 1);
    short.poses.pop();
    assert!(w
        .write_clip(&short)
        .unwrap_err()
        .to_string()
        .contains("5 frames but 4 poses"));

    let empty = Clip {
        frames: vec![],
        poses: vec![],
        ..synthetic_clip("empty", 1, 8, 8, 1)
    };
    assert!(w
        .write_clip(&empty)
        .unwrap_err()
        .to_string()
        .contains("has no frames"));

    let good = synthetic_clip("good", 4, 8, 8, 1);
    w.write_clip(&good).unwrap();
    let err = w
        .write_clip(&synthetic_clip("bigger", 4, 16, 8, 1))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("frame size mismatch in clip 1 `bigger`"),
        "{err}"
    );
    let mut slow = synthetic_clip("slow", 4, 8, 8, 1);
    slow.meta.fps = 5.0;
    assert!(w
        .write_clip(&slow)
        .unwrap_err()
        .to_string()
        .contains("fps 5 differs from the split's 10"));

    let entry = w.finish().unwrap();
    assert_eq!(
        (entry.name.as_str(), entry.clips, entry.frames),
        ("one", 1, 4)
    );
    let r = SplitReader::open(&path).unwrap();
    assert_same_clip(&r.read_clip(0).unwrap(), &good);
}

#[test]
fn splits_must_share_frame_size_and_names_must_be_plain() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = DatasetWriter::create(dir.path(), &["train", "val"]).unwrap();
    w.split("train")
        .unwrap()
        .write_clip(&synthetic_clip("a", 3, 8, 8, 0))
        .unwrap();
    w.split("val")
        .unwrap()
        .write_clip(&synthetic_clip("b", 3, 8, 16, 0))
        .unwrap();
    assert!(w
        .split("test")
        .unwrap_err()
        .to_string()
        .contains("no split `test` (created: train, val)"));
    let err = w.finish(DatasetInfo::default()).unwrap_err().to_string();
    assert!(
        err.contains("val.dwc") && err.contains("split `val`") && err.contains("found 8x16"),
        "{err}"
    );
    assert!(!dir.path().join(MANIFEST_FILE).exists());

    assert!(DatasetWriter::create(dir.path(), &["../evil"]).is_err());
    assert!(DatasetWriter::create(dir.path(), &["a", "a"])
        .unwrap_err()
        .to_string()
        .contains("given twice"));
}

#[test]
fn non_finite_pose_in_a_foreign_file_is_named() {
    let poses = [Pose::ORIGIN, Pose::new(1.0, f64::INFINITY, 0.0)];
    let meta = serde_json::to_vec(&synthetic_clip("x", 1, 2, 2, 0).meta).unwrap();
    let mut bytes = Vec::new();
    layout::encode_clip_header(
        &meta,
        FrameSize {
            height: 2,
            width: 2,
        },
        &poses,
        &mut bytes,
    );
    let err = layout::decode_clip_header(Path::new("foreign.dwc"), 4, &bytes)
        .unwrap_err()
        .to_string();
    assert!(
        err.starts_with("foreign.dwc: non-finite pose in clip 4 frame 1"),
        "{err}"
    );
}

#[test]
fn throughput_reads_at_least_the_requested_frames() {
    let dir = tempfile::tempdir().unwrap();
    write_dataset(dir.path());
    let ds = Dataset::open(dir.path()).unwrap();
    let split = ds.split("train").unwrap();
    let t = crate::bench::read_throughput(split, 50, 4, 2).unwrap();
    assert!(t.frames >= 50 && t.frames < 50 + 4, "{t:?}");
    assert_eq!(t.decoded_bytes, t.frames * 12 * 20 * 3);
    assert!(crate::bench::read_throughput(ds.split("test").unwrap(), 10, 4, 1).is_err());
}
