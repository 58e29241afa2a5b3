//! The data pipeline end to end: a recorded world clip survives the dataset format
//! byte for byte, and its poses survive the pose tokenizer within the quantisation bound.

use dw_data::{Dataset, DatasetInfo, DatasetWriter, PoseTokenizer, PoseTokenizerConfig};
use dw_world::{record_clip, Camera, World};

#[test]
fn recorded_clip_round_trips_through_the_dataset_format() {
    let cam = Camera { supersample: 1, ..Camera::with_size(32, 64) };
    let clips: Vec<_> = (0..3).map(|c| record_clip(&World::generate(21), c, 10, &cam).unwrap()).collect();
    let dir = tempfile::tempdir().unwrap();
    let mut w = DatasetWriter::create(dir.path(), &["train"]).unwrap();
    for c in &clips {
        w.split("train").unwrap().write_clip(c).unwrap();
    }
    w.finish(DatasetInfo::default()).unwrap();
    let ds = Dataset::open(dir.path()).unwrap();
    let split = ds.split("train").unwrap();
    assert_eq!(split.len(), 3);
    for (i, c) in clips.iter().enumerate() {
        let back = split.read_clip(i).unwrap();
        assert_eq!(back.meta, c.meta);
        assert_eq!(back.poses, c.poses);
        for (a, b) in back.frames.iter().zip(&c.frames) {
            assert_eq!(a.as_raw(), b.as_raw());
        }
        let win = split.read_window(i, 3, 4).unwrap();
        assert_eq!(win.poses, c.poses[3..7].to_vec());
        assert_eq!(win.frames[0].as_raw(), c.frames[3].as_raw());
    }
}

#[test]
fn pose_tokens_reproduce_recorded_trajectories_within_the_quantisation_bound() {
    let tok = PoseTokenizer::new(PoseTokenizerConfig::default()).unwrap();
    let e = tok.max_error();
    for seed in [3u64, 8, 13] {
        let world = World::generate(seed);
        let drive = dw_world::policy::drive(
            &world,
            &dw_world::DriveSpec { frames: 80, fps: 10.0, start_time: 0.0 },
            &mut <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed),
        )
        .unwrap();
        let enc = tok.encode_clip(&drive.poses).unwrap();
        assert_eq!(enc.clamped.clamped_steps, 0, "the default bins must cover the world's steps");
        let back = tok.decode_to_global(drive.poses[0], &enc.tokens).unwrap();
        // Bound: the heading error grows by at most e.yaw a step; each step's position
        // error is at most its own bin error plus the heading error times its length.
        let (mut yaw_err, mut pos_bound) = (0.0f64, 0.0f64);
        for k in 1..drive.poses.len() {
            let (dx, dy, _) = drive.poses[k - 1].relative(&drive.poses[k]);
            pos_bound += e.dx.hypot(e.dy) + yaw_err * dx.hypot(dy);
            yaw_err += e.dyaw_rad;
            let (p, q) = (drive.poses[k], back[k]);
            let err = (p.x - q.x).hypot(p.y - q.y);
            assert!(err <= pos_bound + 1e-9, "seed {seed} step {k}: error {err:.4} m > bound {pos_bound:.4} m");
            assert!(dw_data::clip::wrap_angle(p.yaw - q.yaw).abs() <= yaw_err + 1e-9);
        }
        assert!(pos_bound < 3.0, "bound over 8 s should stay small, got {pos_bound}");
    }
}
