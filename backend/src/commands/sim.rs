//! `drivingworld sim`: render clips and bird's-eye maps of the bundled world.

use crate::cli::{BevArgs, RenderArgs, SimCommand};
use anyhow::{bail, Context, Result};
use dw_data::Pose;
use dw_world::{record_clip, render_bev, render_path, BevView, World, FPS};
use serde::Serialize;
use std::path::Path;
use std::time::Instant;

pub fn run(cmd: SimCommand) -> Result<()> {
    match cmd {
        SimCommand::Render(a) => render(a),
        SimCommand::Bev(a) => bev(a),
    }
}

/// What `poses.json` holds: enough to re-render the clip exactly.
#[derive(Serialize)]
struct PosesFile<'a> {
    world_seed: u64,
    fps: f64,
    start_time: f64,
    camera: &'a dw_world::Camera,
    tags: &'a [String],
    /// Global poses, one per frame.
    poses: &'a [Pose],
    /// Relative poses (dx m, dy m, dyaw rad) in the previous frame's ego frame.
    relative: Vec<(f64, f64, f64)>,
}

/// Read a JSON list of poses, naming the file and the bad entry on error.
pub(crate) fn read_path_file(path: &Path) -> Result<Vec<Pose>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read path file {}", path.display()))?;
    let poses: Vec<Pose> = serde_json::from_str(&text)
        .with_context(|| format!("{}: expected a JSON list of {{\"x\", \"y\", \"yaw\"}} poses", path.display()))?;
    if poses.is_empty() {
        bail!("{}: the path has no poses", path.display());
    }
    if let Some(k) = poses.iter().position(|p| !p.is_finite()) {
        bail!("{}: pose {k} is not finite ({:?})", path.display(), poses[k]);
    }
    Ok(poses)
}

fn render(a: RenderArgs) -> Result<()> {
    let camera = super::camera(&a.camera)?;
    if a.frames == 0 || a.frames > 100_000 {
        bail!("--frames must be in 1..=100000, got {}", a.frames);
    }
    let t0 = Instant::now();
    let world = World::generate(a.seed);
    let t_world = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let clip = match &a.path {
        Some(p) => {
            let poses = read_path_file(p)?;
            let frames = render_path(&world, &camera, &poses, a.start_time, FPS)?;
            dw_data::Clip {
                meta: dw_data::ClipMeta { name: format!("w{:08}-path", a.seed), fps: FPS, world_seed: Some(a.seed), start_time: a.start_time, tags: vec!["counterfactual".into()] },
                frames,
                poses,
            }
        }
        None => record_clip(&world, a.clip, a.frames, &camera)?,
    };
    let t_render = t1.elapsed().as_secs_f64();
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    for (k, f) in clip.frames.iter().enumerate() {
        let p = a.out.join(format!("{k:06}.png"));
        f.save(&p).with_context(|| format!("cannot write {}", p.display()))?;
    }
    let file = PosesFile {
        world_seed: a.seed,
        fps: FPS,
        start_time: clip.meta.start_time,
        camera: &camera,
        tags: &clip.meta.tags,
        poses: &clip.poses,
        relative: clip.relative_poses(),
    };
    std::fs::write(a.out.join("poses.json"), serde_json::to_string_pretty(&file)?)?;
    if let Some(n) = a.sheet {
        let p = a.out.join("sheet.png");
        contact_sheet(&clip.frames, n)?.save(&p).with_context(|| format!("cannot write {}", p.display()))?;
    }
    let fps = clip.len() as f64 / t_render;
    if a.json {
        super::print_json(&serde_json::json!({
            "out": a.out, "frames": clip.len(), "world_seconds": t_world,
            "render_seconds": t_render, "render_frames_per_s": fps, "tags": clip.meta.tags,
        }))
    } else {
        println!(
            "wrote {} frames ({}x{}) and poses.json to {} in {:.2}s ({:.0} frames/s; world built in {:.2}s); events: {}",
            clip.len(), camera.height, camera.width, a.out.display(), t_render, fps, t_world, clip.meta.tags.join(", ")
        );
        Ok(())
    }
}

/// `n` frames, evenly spaced over the clip, in one row with 2-pixel gaps.
fn contact_sheet(frames: &[image::RgbImage], n: usize) -> Result<image::RgbImage> {
    if n == 0 || n > frames.len() {
        bail!("--sheet must be in 1..={} (the number of frames), got {n}", frames.len());
    }
    let (w, h) = frames[0].dimensions();
    let mut sheet = image::RgbImage::from_pixel(n as u32 * (w + 2) - 2, h, image::Rgb([255, 255, 255]));
    for i in 0..n {
        let k = if n == 1 { 0 } else { i * (frames.len() - 1) / (n - 1) };
        image::imageops::replace(&mut sheet, &frames[k], i as i64 * (w as i64 + 2), 0);
    }
    Ok(sheet)
}

fn bev(a: BevArgs) -> Result<()> {
    if !(a.scale > 0.0 && a.scale.is_finite()) || a.size == 0 || a.size > 8192 {
        bail!("--scale must be positive and --size in 1..=8192 (got {} and {})", a.scale, a.size);
    }
    let world = World::generate(a.seed);
    let cam = dw_world::Camera::with_size(16, 16);
    let drive = if a.with_path || a.x.is_none() {
        Some(record_clip(&world, a.clip, a.frames, &cam)?)
    } else {
        None
    };
    let (cx, cy, yaw, time) = match (a.x, a.y, &drive) {
        (Some(x), Some(y), _) => (x, y, std::f64::consts::FRAC_PI_2, a.time),
        (_, _, Some(d)) => (d.poses[0].x, d.poses[0].y, d.poses[0].yaw, d.meta.start_time),
        _ => unreachable!("clap requires --x and --y together"),
    };
    let rotation = if a.north_up { std::f64::consts::FRAC_PI_2 } else { yaw };
    let view = BevView { centre_x: cx, centre_y: cy, rotation, metres_per_px: a.scale, width: a.size, height: a.size };
    let mut img = render_bev(&world, &view, time);
    if let (true, Some(d)) = (a.with_path, &drive) {
        for p in &d.poses {
            dw_world::bev::fill_obb(&mut img, &view, &dw_world::collision::Obb { x: p.x, y: p.y, hl: 0.4, hw: 0.4, yaw: p.yaw }, [255, 40, 200]);
        }
    }
    img.save(&a.out).with_context(|| format!("cannot write {}", a.out.display()))?;
    let meta = a.out.with_extension("json");
    std::fs::write(&meta, serde_json::to_string_pretty(&serde_json::json!({ "world_seed": a.seed, "time": time, "view": view }))?)?;
    println!("wrote {} and {}", a.out.display(), meta.display());
    Ok(())
}
