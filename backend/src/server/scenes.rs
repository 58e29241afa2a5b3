//! Scenes the explorer can start from: the bundled world by seed (any seed, any drive)
//! and the clips of a dataset folder. A scene gives a context (its first K frames and
//! poses), a bird's-eye map around the ego, and path checks against the world.

use super::generator::Context;
use anyhow::{bail, ensure, Context as _, Result};
use dw_data::{ClipMeta, Dataset, FrameSize, Pose};
use dw_world::{record_clip, render_bev, render_path, BevView, Camera, World, FPS};
use serde::Serialize;
use std::fmt;
use std::path::Path;
use std::sync::{Arc, Mutex};

/// Length of a bundled-world scene's drive, frames: `w{seed}-c{clip}` is
/// `record_clip(World::generate(seed), clip, SCENE_FRAMES, camera)`; the context is its
/// first K frames and the rest is the recorded future (what the data policy did).
pub const SCENE_FRAMES: usize = 200;

/// Bird's-eye map: pixels per side, metres per pixel, and how far ahead of the ego its
/// centre lies (so most of the map is in front of the car).
pub const MAP_SIZE: u32 = 640;
pub const MAP_METRES_PER_PX: f64 = 0.25;
pub const MAP_AHEAD_M: f64 = 40.0;

/// A scene id as it appears in URLs and requests.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum SceneId {
    /// `w{seed}-c{clip}`: drive `clip` of the bundled world `seed`.
    World { seed: u64, clip: u64 },
    /// `d-{split}-{index}`: clip `index` of split `split` of the `--data` folder.
    Data { split: String, index: usize },
}

impl SceneId {
    /// Parse `w12-c0` or `d-val-3`, saying what the forms are on error.
    pub fn parse(s: &str) -> Result<SceneId> {
        let bad = || anyhow::anyhow!("scene `{}` is not of the form w<seed>-c<clip> or d-<split>-<index>", truncate(s, 40));
        if let Some(rest) = s.strip_prefix('w') {
            let (seed, clip) = rest.split_once("-c").ok_or_else(bad)?;
            let seed = seed.parse().map_err(|_| bad())?;
            let clip: u64 = clip.parse().map_err(|_| bad())?;
            ensure!(clip < 1_000_000, "scene `{s}`: the drive index must be below 1000000");
            Ok(SceneId::World { seed, clip })
        } else if let Some(rest) = s.strip_prefix("d-") {
            let (split, index) = rest.rsplit_once('-').ok_or_else(bad)?;
            let ok = !split.is_empty() && split.len() <= 32 && split.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_');
            if !ok {
                return Err(bad());
            }
            Ok(SceneId::Data { split: split.into(), index: index.parse().map_err(|_| bad())? })
        } else {
            Err(bad())
        }
    }
}

impl fmt::Display for SceneId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SceneId::World { seed, clip } => write!(f, "w{seed}-c{clip}"),
            SceneId::Data { split, index } => write!(f, "d-{split}-{index}"),
        }
    }
}

fn truncate(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        format!("{}...", s.chars().take(n).collect::<String>())
    }
}

/// What the gallery shows of a scene.
#[derive(Debug, Clone, Serialize)]
pub struct SceneSummary {
    pub id: String,
    pub kind: &'static str,
    pub title: String,
    pub subtitle: String,
    pub tags: Vec<String>,
    pub has_world: bool,
}

/// The poses of a scene (cheap: no full-size rendering).
#[derive(Debug, Clone)]
pub struct ScenePoses {
    pub meta: ClipMeta,
    /// Every pose of the drive or clip (the context is a prefix).
    pub poses: Vec<Pose>,
    pub world: Option<Arc<World>>,
}

impl ScenePoses {
    /// The largest context the scene allows (a data clip keeps one frame of future).
    pub fn max_context(&self) -> usize {
        self.poses.len().saturating_sub(1).max(1)
    }
}

/// A tiny least-recently-used cache (linear scan: capacities are small).
struct Lru<K, V> {
    cap: usize,
    items: Vec<(K, V)>,
}

impl<K: PartialEq, V: Clone> Lru<K, V> {
    fn new(cap: usize) -> Self {
        Lru { cap, items: Vec::new() }
    }

    fn get(&mut self, k: &K) -> Option<V> {
        let i = self.items.iter().position(|(a, _)| a == k)?;
        let item = self.items.remove(i);
        let v = item.1.clone();
        self.items.push(item);
        Some(v)
    }

    fn put(&mut self, k: K, v: V) {
        self.items.retain(|(a, _)| a != &k);
        if self.items.len() >= self.cap {
            self.items.remove(0);
        }
        self.items.push((k, v));
    }
}

#[derive(Debug, Clone, PartialEq)]
struct ContextKey {
    scene: SceneId,
    frames: usize,
    size: FrameSize,
}

/// Every scene source, with caches for worlds, drives, contexts and rendered images.
pub struct SceneCatalog {
    dataset: Option<Dataset>,
    /// Camera of bundled-world renders (its size is replaced by the generator's).
    camera: Camera,
    worlds: Mutex<Lru<u64, Arc<World>>>,
    poses: Mutex<Lru<SceneId, Arc<ScenePoses>>>,
    contexts: Mutex<Lru<ContextKey, Arc<Context>>>,
    /// Encoded images (maps, thumbnails, filmstrips) by URL-like key.
    images: Mutex<Lru<String, bytes::Bytes>>,
}

impl SceneCatalog {
    /// A catalogue of the bundled world plus, when given, the dataset in `data`.
    pub fn new(data: Option<&Path>, camera: Camera) -> Result<Self> {
        let dataset = match data {
            Some(d) => Some(Dataset::open(d).with_context(|| format!("cannot open the dataset {}", d.display()))?),
            None => None,
        };
        Ok(SceneCatalog {
            dataset,
            camera,
            worlds: Mutex::new(Lru::new(16)),
            poses: Mutex::new(Lru::new(64)),
            contexts: Mutex::new(Lru::new(32)),
            images: Mutex::new(Lru::new(128)),
        })
    }

    /// The camera bundled-world frames are rendered with, at `size`.
    pub fn camera_for(&self, size: FrameSize) -> Camera {
        Camera { width: size.width, height: size.height, ..self.camera.clone() }
    }

    /// The bundled world of `seed` (cached).
    pub fn world(&self, seed: u64) -> Arc<World> {
        if let Some(w) = self.worlds.lock().unwrap().get(&seed) {
            return w;
        }
        let w = Arc::new(World::generate(seed));
        self.worlds.lock().unwrap().put(seed, w.clone());
        w
    }

    /// The gallery's scenes: a few bundled-world drives, then dataset clips (`page` of them).
    pub fn featured(&self, worlds: usize, data_page: usize, per_page: usize) -> Vec<SceneSummary> {
        let mut out: Vec<SceneSummary> = (0..worlds as u64)
            .map(|seed| SceneSummary {
                id: SceneId::World { seed, clip: 0 }.to_string(),
                kind: "world",
                title: format!("World {seed}"),
                subtitle: "Bundled world, drive 0".into(),
                tags: vec!["ground truth".into()],
                has_world: true,
            })
            .collect();
        out.extend(self.data_scenes(data_page, per_page));
        out
    }

    /// Number of dataset clips over all splits (0 without `--data`).
    pub fn data_len(&self) -> usize {
        self.dataset.as_ref().map_or(0, |d| d.splits().iter().map(|s| s.len()).sum())
    }

    /// Dataset clips, held-out splits first.
    pub fn data_scenes(&self, page: usize, per_page: usize) -> Vec<SceneSummary> {
        let Some(ds) = &self.dataset else { return Vec::new() };
        let mut splits: Vec<_> = ds.splits().iter().collect();
        splits.sort_by_key(|s| match s.name() {
            "val" => 0,
            "test" => 1,
            _ => 2,
        });
        let all = splits.into_iter().flat_map(|s| (0..s.len()).map(move |i| (s, i)));
        all.skip(page * per_page)
            .take(per_page)
            .filter_map(|(s, i)| {
                let meta = s.clip_meta(i).ok()?;
                let id = SceneId::Data { split: s.name().into(), index: i };
                Some(SceneSummary {
                    id: id.to_string(),
                    kind: "data",
                    title: meta.name.clone(),
                    subtitle: format!("{} split, clip {i}, {} frames", s.name(), s.clip_len(i).unwrap_or(0)),
                    tags: meta.tags.iter().take(4).cloned().collect(),
                    has_world: meta.world_seed.is_some(),
                })
            })
            .collect()
    }

    /// The poses of a scene (for a bundled-world drive: its policy drive, without
    /// rendering full-size frames).
    pub fn poses(&self, id: &SceneId) -> Result<Arc<ScenePoses>> {
        if let Some(p) = self.poses.lock().unwrap().get(id) {
            return Ok(p);
        }
        let p = Arc::new(match id {
            SceneId::World { seed, clip } => {
                let world = self.world(*seed);
                // The drive does not depend on the camera: a tiny one makes this cheap.
                let tiny = Camera { supersample: 1, ..Camera::with_size(8, 8) };
                let c = record_clip(&world, *clip, SCENE_FRAMES, &tiny)?;
                ScenePoses { meta: c.meta, poses: c.poses, world: Some(world) }
            }
            SceneId::Data { split, index } => {
                let (reader, meta) = self.data_clip(split, *index)?;
                let world = meta.world_seed.map(|s| self.world(s));
                ScenePoses { meta: meta.clone(), poses: reader.poses(*index)?.to_vec(), world }
            }
        });
        self.poses.lock().unwrap().put(id.clone(), p.clone());
        Ok(p)
    }

    fn data_clip(&self, split: &str, index: usize) -> Result<(&dw_data::SplitReader, &ClipMeta)> {
        let Some(ds) = &self.dataset else {
            bail!("no dataset is loaded (start the server with --data DIR for d-* scenes)");
        };
        let reader = ds.split(split)?;
        ensure!(index < reader.len(), "split `{split}` has {} clips; there is no clip {index}", reader.len());
        Ok((reader, reader.clip_meta(index)?))
    }

    /// The first `k` frames of the scene at `size`, with their poses and the recorded future.
    pub fn context(&self, id: &SceneId, k: usize, size: FrameSize) -> Result<Arc<Context>> {
        let key = ContextKey { scene: id.clone(), frames: k, size };
        if let Some(c) = self.contexts.lock().unwrap().get(&key) {
            return Ok(c);
        }
        let sp = self.poses(id)?;
        ensure!(k >= 1 && k <= sp.max_context(), "scene {id} allows 1..={} context frames, {k} asked", sp.max_context());
        let frames = match id {
            SceneId::World { .. } => {
                let world = sp.world.as_ref().expect("bundled-world scenes have a world");
                render_path(world, &self.camera_for(size), &sp.poses[..k], sp.meta.start_time, sp.meta.fps)?
            }
            SceneId::Data { split, index } => {
                let (reader, _) = self.data_clip(split, *index)?;
                let clip = reader.read_window(*index, 0, k)?;
                clip.frames
                    .into_iter()
                    .map(|f| {
                        if FrameSize::of(&f) == size {
                            f
                        } else {
                            image::imageops::resize(&f, size.width, size.height, image::imageops::FilterType::Triangle)
                        }
                    })
                    .collect()
            }
        };
        let ctx = Arc::new(Context {
            frames,
            poses: sp.poses[..k].to_vec(),
            fps: sp.meta.fps,
            start_time: sp.meta.start_time,
            world: sp.world.clone(),
            recorded_future: Some(sp.poses[k..].to_vec()),
        });
        self.contexts.lock().unwrap().put(key, ctx.clone());
        Ok(ctx)
    }

    /// The bird's-eye view around the last context pose (ego heading up).
    pub fn map_view(last: &Pose) -> BevView {
        let c = last.compose(MAP_AHEAD_M, 0.0, 0.0);
        BevView { centre_x: c.x, centre_y: c.y, rotation: last.yaw, metres_per_px: MAP_METRES_PER_PX, width: MAP_SIZE, height: MAP_SIZE }
    }

    /// The map PNG around the ego at the end of a `k`-frame context (None without a world).
    pub fn map_png(&self, id: &SceneId, k: usize) -> Result<Option<bytes::Bytes>> {
        let sp = self.poses(id)?;
        ensure!(k >= 1 && k <= sp.max_context(), "scene {id} allows 1..={} context frames, {k} asked", sp.max_context());
        let Some(world) = &sp.world else { return Ok(None) };
        self.cached_image(format!("map/{id}/{k}"), || {
            let t = sp.meta.start_time + (k - 1) as f64 / sp.meta.fps;
            Ok(render_bev(world, &Self::map_view(&sp.poses[k - 1]), t))
        })
        .map(Some)
    }

    /// The context frames stacked top to bottom in one PNG.
    pub fn filmstrip_png(&self, id: &SceneId, k: usize, size: FrameSize) -> Result<bytes::Bytes> {
        self.cached_image(format!("strip/{id}/{k}/{}x{}", size.height, size.width), || {
            let ctx = self.context(id, k, size)?;
            let mut strip = image::RgbImage::new(size.width, size.height * k as u32);
            for (i, f) in ctx.frames.iter().enumerate() {
                image::imageops::replace(&mut strip, f, 0, (i as u32 * size.height) as i64);
            }
            Ok(strip)
        })
    }

    /// The last context frame, for the gallery.
    pub fn thumbnail_png(&self, id: &SceneId, k: usize, size: FrameSize) -> Result<bytes::Bytes> {
        self.cached_image(format!("thumb/{id}/{k}/{}x{}", size.height, size.width), || {
            let sp = self.poses(id)?;
            let k = k.min(sp.max_context());
            match (id, &sp.world) {
                // One render, not the whole context.
                (SceneId::World { .. }, Some(world)) => {
                    let r = dw_world::Renderer::new(world, self.camera_for(size))?;
                    Ok(r.render(&sp.poses[k - 1], sp.meta.start_time + (k - 1) as f64 / FPS))
                }
                _ => Ok(self.context(id, k, size)?.frames[k - 1].clone()),
            }
        })
    }

    fn cached_image(&self, key: String, make: impl FnOnce() -> Result<image::RgbImage>) -> Result<bytes::Bytes> {
        if let Some(b) = self.images.lock().unwrap().get(&key) {
            return Ok(b);
        }
        let png = bytes::Bytes::from(super::encode_png(&make()?)?);
        self.images.lock().unwrap().put(key, png.clone());
        Ok(png)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_ids_round_trip_and_reject_junk() {
        for s in ["w0-c0", "w18446744073709551615-c3", "d-val-0", "d-my_split-12"] {
            assert_eq!(SceneId::parse(s).unwrap().to_string(), s);
        }
        for s in ["", "w", "w1", "w-1-c0", "wx-c0", "w1-c", "d-val", "d--3", "d-a/b-1", "x1-c0", "w1-c99999999"] {
            assert!(SceneId::parse(s).is_err(), "{s}");
        }
    }
}
