//! Behaviour of the bundled world: determinism, counterfactual rendering, and a data
//! policy that drives safely while covering the pose space.

use dw_data::Pose;
use dw_world::policy::{drive, DriveSpec};
use dw_world::{record_clip, render_path, Camera, World};
use rand::SeedableRng;

fn small_camera() -> Camera {
    Camera { supersample: 1, ..Camera::with_size(32, 64) }
}

#[test]
fn same_seed_gives_identical_frame_bytes() {
    let cam = small_camera();
    let a = record_clip(&World::generate(11), 2, 12, &cam).unwrap();
    let b = record_clip(&World::generate(11), 2, 12, &cam).unwrap();
    assert_eq!(a.poses, b.poses);
    for (fa, fb) in a.frames.iter().zip(&b.frames) {
        assert_eq!(fa.as_raw(), fb.as_raw());
    }
    let c = record_clip(&World::generate(12), 2, 12, &cam).unwrap();
    assert_ne!(a.frames[0].as_raw(), c.frames[0].as_raw(), "another seed must give another world");
}

#[test]
fn counterfactual_render_of_recorded_path_equals_recorded_frames() {
    let cam = small_camera();
    let world = World::generate(5);
    let clip = record_clip(&world, 1, 10, &cam).unwrap();
    // A fresh world object and a fresh renderer: no state may leak from the recording.
    let again = render_path(&World::generate(5), &cam, &clip.poses, clip.meta.start_time, clip.meta.fps).unwrap();
    for (k, (a, b)) in clip.frames.iter().zip(&again).enumerate() {
        assert_eq!(a.as_raw(), b.as_raw(), "frame {k} differs");
    }
    // And a different path gives different frames.
    let shifted: Vec<Pose> = clip.poses.iter().map(|p| p.compose(0.0, 1.5, 0.1)).collect();
    let other = render_path(&world, &cam, &shifted, clip.meta.start_time, clip.meta.fps).unwrap();
    assert_ne!(other[5].as_raw(), clip.frames[5].as_raw());
}

#[test]
fn render_rejects_non_finite_poses() {
    let world = World::generate(1);
    let err = render_path(&world, &small_camera(), &[Pose::new(0.0, f64::NAN, 0.0)], 0.0, 10.0).unwrap_err();
    assert!(err.to_string().contains("pose 0 is not finite"), "{err}");
}

#[test]
fn policy_stays_clear_of_obstacles_and_covers_manoeuvres() {
    let mut collisions = 0;
    let mut frames = 0;
    let mut off_road = 0;
    let mut events = std::collections::BTreeMap::<String, usize>::new();
    let mut max_dyaw: f64 = 0.0;
    let mut max_dx: f64 = 0.0;
    for seed in 0..12u64 {
        let world = World::generate(seed);
        for clip in 0..3u64 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed * 100 + clip);
            let spec = DriveSpec { frames: 100, fps: 10.0, start_time: clip as f64 * 37.0 };
            let d = drive(&world, &spec, &mut rng).unwrap();
            for (k, p) in d.poses.iter().enumerate() {
                let t = spec.start_time + k as f64 / spec.fps;
                if world.collision(p, t).is_some() {
                    collisions += 1;
                }
                if !world.on_road(p) {
                    off_road += 1;
                }
                if k > 0 {
                    let (dx, _, dyaw) = d.poses[k - 1].relative(p);
                    max_dyaw = max_dyaw.max(dyaw.abs());
                    max_dx = max_dx.max(dx);
                    assert!(dx > -0.05, "the policy never reverses (dx {dx})");
                }
                frames += 1;
            }
            for e in d.events {
                *events.entry(e).or_default() += 1;
            }
        }
    }
    eprintln!("frames {frames} collisions {collisions} off-road {off_road} max dx {max_dx:.2} max dyaw {:.2} deg events {events:?}", max_dyaw.to_degrees());
    // Traffic follows the clock and never reacts to the ego (so any path can be
    // rendered as ground truth); the policy yields and keeps ahead of followers, which
    // leaves about 1% of frames touching a vehicle, mostly crossing traffic in junctions.
    assert!((collisions as f64) < 0.02 * frames as f64, "{collisions} colliding frames of {frames}");
    assert!(off_road > 0, "excursions must leave the carriageway sometimes");
    for e in ["turn-left", "turn-right", "lane-change", "swerve", "excursion", "follow", "stop"] {
        assert!(events.contains_key(e), "no `{e}` in 36 drives: {events:?}");
    }
}
