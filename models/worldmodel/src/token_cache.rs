//! The pre-tokenized dataset the world model trains on (paper sec. 4.1: the tokenizer is
//! frozen, so every clip is encoded once). One folder per dataset:
//!
//! - `tokens.json`: [`CacheManifest`]: grid, vocabularies, the tokenizer's content hash,
//!   and per split its file, clip lengths and a CRC-32 of the payload.
//! - `<split>.tok`: the magic `DWTOK001`, then every frame of every clip, in order, as
//!   `n + 2` little-endian u16 ids `[phi, v, q^1 .. q^n]` (the row layout of [`crate::tokens`]).
//!
//! The first frame of a clip carries the zero pose step (dw-data's `encode_clip`), so a
//! clip's pose tokens are the motion that led to each frame. A split is loaded whole:
//! 48k frames of 8x16 tokens are 12.5 MB.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::WorldModelConfig;
use crate::tokens::{FrameTokens, PoseTokens};

const MAGIC: &[u8; 8] = b"DWTOK001";
/// Manifest file name inside a cache folder.
pub const MANIFEST: &str = "tokens.json";

/// What a token cache holds and how it was made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheManifest {
    /// Layout version (1).
    pub format: u32,
    /// Latent grid height h.
    pub image_h: usize,
    /// Latent grid width w.
    pub image_w: usize,
    pub codebook_size: usize,
    pub phi_vocab: usize,
    pub v_vocab: usize,
    /// Hex SHA-256 of the tokenizer weights file that made the image tokens.
    pub tokenizer_sha256: String,
    /// Where the frames came from (dataset folder as given), for the record.
    pub source: String,
    /// The pose tokens of the zero step. Training windows start with it, as a rollout's
    /// context does (its first frame has no known predecessor).
    #[serde(default)]
    pub zero_pose: Option<PoseTokens>,
    /// The clips were mirrored left-right before encoding (`data tokenize --mirror`).
    #[serde(default)]
    pub mirrored: bool,
    pub splits: Vec<CacheSplit>,
}

/// One split of a cache.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheSplit {
    pub name: String,
    /// File name inside the cache folder.
    pub file: String,
    /// Frames of each clip, in file order.
    pub clip_frames: Vec<usize>,
    /// CRC-32 (IEEE) of everything after the magic.
    pub crc32: u32,
}

impl CacheManifest {
    /// Ids per frame (n + 2).
    pub fn frame_tokens(&self) -> usize {
        self.image_h * self.image_w + 2
    }

    /// The grid and vocabularies that give the ids their meaning, by name.
    fn id_layout(&self) -> [(&'static str, usize); 5] {
        [
            ("image grid height", self.image_h),
            ("image grid width", self.image_w),
            ("codebook size", self.codebook_size),
            ("phi vocabulary", self.phi_vocab),
            ("v vocabulary", self.v_vocab),
        ]
    }

    /// Checks that `cfg` can train on these tokens: same grid and vocabularies.
    pub fn check_model(&self, cfg: &WorldModelConfig) -> Result<()> {
        let model = [cfg.image_h, cfg.image_w, cfg.codebook_size, cfg.phi_vocab, cfg.v_vocab];
        for ((what, cache), model) in self.id_layout().into_iter().zip(model) {
            ensure!(cache == model, "the token cache has {what} {cache} but the world model config expects {model}");
        }
        Ok(())
    }

    /// Checks that `other`'s ids mean what this cache's do (same tokenizer, grid,
    /// vocabularies and zero step), so their clips can be trained on together.
    pub fn check_same_codes(&self, other: &CacheManifest) -> Result<()> {
        ensure!(
            self.tokenizer_sha256 == other.tokenizer_sha256,
            "made by tokenizer {}, but the main cache by tokenizer {}",
            other.tokenizer_sha256,
            self.tokenizer_sha256
        );
        for ((what, mine), (_, theirs)) in self.id_layout().into_iter().zip(other.id_layout()) {
            ensure!(mine == theirs, "{what} {theirs} differs from the main cache's {mine}");
        }
        ensure!(self.zero_pose == other.zero_pose, "zero pose step {:?} differs from the main cache's {:?}", other.zero_pose, self.zero_pose);
        Ok(())
    }
}

/// Writes the splits of a cache one clip at a time.
pub struct CacheWriter {
    dir: PathBuf,
    manifest: CacheManifest,
    open: Option<(CacheSplit, std::io::BufWriter<std::fs::File>, crc32fast::Hasher)>,
}

impl CacheWriter {
    /// Starts a cache in `dir` (created); `manifest.splits` is filled as splits are written.
    pub fn create(dir: impl AsRef<Path>, mut manifest: CacheManifest) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        ensure!(manifest.image_h * manifest.image_w > 0, "token cache: empty image grid");
        let largest = manifest.codebook_size.max(manifest.phi_vocab).max(manifest.v_vocab);
        ensure!(largest <= 1 << 16, "token cache stores u16 ids; vocabulary {largest} is too large");
        manifest.format = 1;
        manifest.splits.clear();
        Ok(Self { dir, manifest, open: None })
    }

    /// Starts split `name` (finishing the previous one).
    pub fn begin_split(&mut self, name: &str) -> Result<()> {
        self.end_split()?;
        ensure!(!self.manifest.splits.iter().any(|s| s.name == name), "token cache: split `{name}` written twice");
        let file = format!("{name}.tok");
        let path = self.dir.join(&file);
        let f = std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        let mut w = std::io::BufWriter::new(f);
        w.write_all(MAGIC)?;
        let split = CacheSplit { name: name.to_string(), file, clip_frames: Vec::new(), crc32: 0 };
        self.open = Some((split, w, crc32fast::Hasher::new()));
        Ok(())
    }

    /// Appends one clip to the open split, checking every id against its vocabulary.
    pub fn write_clip(&mut self, frames: &[FrameTokens]) -> Result<()> {
        let m = &self.manifest;
        let n = m.image_h * m.image_w;
        let (split, w, crc) = self.open.as_mut().context("token cache: write_clip before begin_split")?;
        ensure!(!frames.is_empty(), "token cache: empty clip");
        let mut bytes = Vec::with_capacity(frames.len() * (n + 2) * 2);
        for (t, f) in frames.iter().enumerate() {
            ensure!(f.image.len() == n, "clip frame {t}: {} image tokens, expected {n}", f.image.len());
            ensure!((f.pose.phi as usize) < m.phi_vocab, "clip frame {t}: phi {} >= vocabulary {}", f.pose.phi, m.phi_vocab);
            ensure!((f.pose.v as usize) < m.v_vocab, "clip frame {t}: v {} >= vocabulary {}", f.pose.v, m.v_vocab);
            if let Some(q) = f.image.iter().find(|&&q| q as usize >= m.codebook_size) {
                bail!("clip frame {t}: image token {q} >= codebook size {}", m.codebook_size);
            }
            for id in f.to_row() {
                bytes.extend_from_slice(&(id as u16).to_le_bytes());
            }
        }
        crc.update(&bytes);
        w.write_all(&bytes)?;
        split.clip_frames.push(frames.len());
        Ok(())
    }

    fn end_split(&mut self) -> Result<()> {
        if let Some((mut split, mut w, crc)) = self.open.take() {
            w.flush()?;
            w.get_ref().sync_all()?;
            split.crc32 = crc.finalize();
            self.manifest.splits.push(split);
        }
        Ok(())
    }

    /// Finishes the last split and writes the manifest (last, so a cache without one is
    /// visibly incomplete).
    pub fn finish(mut self) -> Result<CacheManifest> {
        self.end_split()?;
        let path = self.dir.join(MANIFEST);
        std::fs::write(&path, serde_json::to_string_pretty(&self.manifest)?).with_context(|| format!("writing {}", path.display()))?;
        Ok(self.manifest)
    }
}

/// A token cache opened for reading.
#[derive(Debug, Clone)]
pub struct TokenCache {
    dir: PathBuf,
    manifest: CacheManifest,
}

impl TokenCache {
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("{}: not a token cache (no {MANIFEST}; make one with `drivingworld data tokenize`)", dir.display()))?;
        let manifest: CacheManifest = serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        ensure!(manifest.format == 1, "{}: token cache format {} is not supported (expected 1)", path.display(), manifest.format);
        Ok(Self { dir, manifest })
    }

    pub fn manifest(&self) -> &CacheManifest {
        &self.manifest
    }

    /// Loads split `name` whole, checking its size and CRC.
    pub fn split(&self, name: &str) -> Result<TokenSplit> {
        let entry = self.manifest.splits.iter().find(|s| s.name == name).with_context(|| {
            let names: Vec<&str> = self.manifest.splits.iter().map(|s| s.name.as_str()).collect();
            format!("{}: no split `{name}` (it has {names:?})", self.dir.display())
        })?;
        let path = self.dir.join(&entry.file);
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let s = self.manifest.frame_tokens();
        let frames: usize = entry.clip_frames.iter().sum();
        let expected = MAGIC.len() + frames * s * 2;
        ensure!(bytes.len() >= MAGIC.len() && &bytes[..MAGIC.len()] == MAGIC, "{}: not a token split file (bad magic)", path.display());
        ensure!(bytes.len() == expected, "{}: {} bytes, expected {expected} for {frames} frames of {s} ids (truncated?)", path.display(), bytes.len());
        let crc = crc32fast::hash(&bytes[MAGIC.len()..]);
        ensure!(crc == entry.crc32, "{}: CRC {crc:08x} does not match the manifest's {:08x} (corrupted)", path.display(), entry.crc32);
        let ids: Vec<u16> = bytes[MAGIC.len()..].chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
        let mut starts = Vec::with_capacity(entry.clip_frames.len());
        let mut at = 0;
        for &n in &entry.clip_frames {
            starts.push(at);
            at += n;
        }
        Ok(TokenSplit { name: name.to_string(), frame_tokens: s, ids, starts, lens: entry.clip_frames.clone(), first_pose: self.manifest.zero_pose })
    }
}

/// One split in memory.
#[derive(Debug, Clone)]
pub struct TokenSplit {
    pub name: String,
    frame_tokens: usize,
    ids: Vec<u16>,
    /// First frame of each clip (in frames).
    starts: Vec<usize>,
    lens: Vec<usize>,
    /// Pose tokens written over frame 0 of every window (`batch`, `windows_tensor`).
    first_pose: Option<PoseTokens>,
}

impl TokenSplit {
    /// Number of clips.
    pub fn len(&self) -> usize {
        self.lens.len()
    }

    pub fn is_empty(&self) -> bool {
        self.lens.is_empty()
    }

    pub fn clip_len(&self, clip: usize) -> usize {
        self.lens[clip]
    }

    pub fn total_frames(&self) -> usize {
        self.lens.iter().sum()
    }

    /// Appends the clips of `other` after this split's (e.g. the mirrored clips of an
    /// augmentation cache, checked with [`CacheManifest::check_same_codes`]), so windows
    /// are drawn from both; clip `len() + i` is `other`'s clip `i`.
    pub fn extend(&mut self, other: &TokenSplit) -> Result<()> {
        ensure!(other.frame_tokens == self.frame_tokens, "split {}: {} ids per frame, split {} has {}", other.name, other.frame_tokens, self.name, self.frame_tokens);
        ensure!(other.first_pose == self.first_pose, "split {}: zero pose step {:?}, split {} has {:?}", other.name, other.first_pose, self.name, self.first_pose);
        let base = self.total_frames();
        self.ids.extend_from_slice(&other.ids);
        self.starts.extend(other.starts.iter().map(|s| s + base));
        self.lens.extend_from_slice(&other.lens);
        Ok(())
    }

    /// Frames `start..start + len` of `clip` as rows of n + 2 ids.
    pub fn window(&self, clip: usize, start: usize, len: usize) -> Result<Vec<u32>> {
        ensure!(clip < self.len(), "split {}: clip {clip} of {}", self.name, self.len());
        ensure!(start + len <= self.lens[clip], "split {}: clip {clip} has {} frames, asked {start}..{}", self.name, self.lens[clip], start + len);
        let s = self.frame_tokens;
        let from = (self.starts[clip] + start) * s;
        Ok(self.ids[from..from + len * s].iter().map(|&x| x as u32).collect())
    }

    /// One frame of a clip as [`FrameTokens`].
    pub fn frame(&self, clip: usize, t: usize) -> Result<FrameTokens> {
        FrameTokens::from_row(&self.window(clip, t, 1)?)
    }

    /// The (clip, start) windows of batch `step` under `seed`: uniform over all windows of
    /// `frames` frames, and a pure function of (seed, step) so a resumed run replays.
    pub fn batch_windows(&self, seed: u64, step: u64, batch: usize, frames: usize) -> Result<Vec<(usize, usize)>> {
        Ok(self.window_sampler(frames, 0.0)?.draw(seed, step, batch))
    }

    /// Batch `step` as a (B, T, n + 2) u32 tensor, uniform over windows.
    pub fn batch(&self, seed: u64, step: u64, batch: usize, frames: usize, device: &Device) -> Result<Tensor> {
        self.windows_tensor(&self.batch_windows(seed, step, batch, frames)?, frames, device)
    }

    /// A sampler over the windows of `frames` frames. With `turn_weight` K > 0 a window is
    /// drawn in proportion to `1 + K * turn / mean_turn`, where `turn` is its mean |yaw step|
    /// (in yaw bins from the zero step) and `mean_turn` the average over all windows: turns
    /// are rare in driving logs, and a model that seldom sees one learns to under-steer.
    pub fn window_sampler(&self, frames: usize, turn_weight: f64) -> Result<WindowSampler> {
        ensure!(turn_weight.is_finite() && turn_weight >= 0.0, "turn weight {turn_weight} must be finite and >= 0");
        let long: Vec<usize> = (0..self.len()).filter(|&c| self.lens[c] >= frames).collect();
        ensure!(!long.is_empty(), "split {}: no clip has {frames} frames", self.name);
        let counts: Vec<usize> = long.iter().map(|&c| self.lens[c] - frames + 1).collect();
        let weighted = if turn_weight > 0.0 {
            let zero = self.first_pose.with_context(|| format!("split {}: a turn weight needs the cache's zero pose step", self.name))?.phi;
            let mut turns = Vec::with_capacity(counts.iter().sum());
            for &c in &long {
                // Yaw steps of the clip; a window's frame 0 carries the zero step, so
                // window (c, s) moves by the steps of frames s+1 .. s+frames-1.
                let yaw: Vec<f64> = (0..self.lens[c]).map(|t| (self.ids[(self.starts[c] + t) * self.frame_tokens] as f64 - zero as f64).abs()).collect();
                for s in 0..=self.lens[c] - frames {
                    turns.push(yaw[s + 1..s + frames].iter().sum::<f64>() / (frames - 1).max(1) as f64);
                }
            }
            let mean = turns.iter().sum::<f64>() / turns.len() as f64;
            let mut total = 0.0;
            let cumulative: Vec<f64> = turns
                .iter()
                .map(|t| {
                    total += 1.0 + if mean > 0.0 { turn_weight * t / mean } else { 0.0 };
                    total
                })
                .collect();
            Some(TurnWeights { cumulative, turns })
        } else {
            None
        };
        Ok(WindowSampler { long, counts, weighted })
    }

    /// A window as a model input: frame 0 carries the zero step when the cache names one.
    fn sample(&self, clip: usize, start: usize, len: usize) -> Result<Vec<u32>> {
        let mut ids = self.window(clip, start, len)?;
        if let Some(p) = self.first_pose {
            ids[0] = p.phi;
            ids[1] = p.v;
        }
        Ok(ids)
    }

    /// Non-overlapping windows covering the split in order (for validation).
    pub fn tiled_windows(&self, frames: usize) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for c in 0..self.len() {
            let mut s = 0;
            while s + frames <= self.lens[c] {
                out.push((c, s));
                s += frames;
            }
        }
        out
    }

    /// Windows as one (B, T, n + 2) tensor.
    pub fn windows_tensor(&self, windows: &[(usize, usize)], frames: usize, device: &Device) -> Result<Tensor> {
        let mut ids = Vec::with_capacity(windows.len() * frames * self.frame_tokens);
        for &(c, s) in windows {
            ids.extend(self.sample(c, s, frames)?);
        }
        Ok(Tensor::from_vec(ids, (windows.len(), frames, self.frame_tokens), device)?)
    }
}

/// Draws training windows of one split (see [`TokenSplit::window_sampler`]); every batch
/// is a pure function of (seed, step), so a resumed run replays it.
#[derive(Debug, Clone)]
pub struct WindowSampler {
    /// Clips long enough for a window, and their numbers of windows.
    long: Vec<usize>,
    counts: Vec<usize>,
    /// The windows' weights with a turn weight (None: uniform).
    weighted: Option<TurnWeights>,
}

/// Per window, in (clip, start) order.
#[derive(Debug, Clone)]
struct TurnWeights {
    /// Running sum of the window weights.
    cumulative: Vec<f64>,
    /// Mean |yaw step|, in yaw bins.
    turns: Vec<f64>,
}

impl WindowSampler {
    /// The (clip, start) windows of batch `step` under `seed`.
    pub fn draw(&self, seed: u64, step: u64, batch: usize) -> Vec<(usize, usize)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        (0..batch)
            .map(|_| {
                let mut k = match &self.weighted {
                    None => rng.random_range(0..self.counts.iter().sum::<usize>()),
                    Some(TurnWeights { cumulative: cum, .. }) => {
                        let u = rng.random::<f64>() * cum[cum.len() - 1];
                        cum.partition_point(|&c| c <= u).min(cum.len() - 1)
                    }
                };
                let mut i = 0;
                while k >= self.counts[i] {
                    k -= self.counts[i];
                    i += 1;
                }
                (self.long[i], k)
            })
            .collect()
    }

    /// With a turn weight: the share of draws, and the share of windows, that turn more
    /// than the average window (how much the weighting shifts the data).
    pub fn turning_share(&self) -> Option<(f64, f64)> {
        let TurnWeights { cumulative: cum, turns } = self.weighted.as_ref()?;
        let mean = turns.iter().sum::<f64>() / turns.len() as f64;
        let (mut drawn, mut windows, mut prev) = (0.0, 0usize, 0.0);
        for (&c, &t) in cum.iter().zip(turns) {
            if t > mean {
                drawn += c - prev;
                windows += 1;
            }
            prev = c;
        }
        Some((drawn / prev, windows as f64 / turns.len() as f64))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    
    fn manifest() -> CacheManifest {
        CacheManifest {
            format: 1,
            image_h: 2,
            image_w: 3,
            codebook_size: 17,
            phi_vocab: 11,
            v_vocab: 13,
            tokenizer_sha256: "00".into(),
            source: "test".into(),
            zero_pose: Some(PoseTokens { phi: 5, v: 6 }),
            mirrored: false,
            splits: vec![],
        }
    }

    fn clip(len: usize, salt: u32) -> Vec<FrameTokens> {
        (0..len as u32)
            .map(|t| FrameTokens { pose: PoseTokens { phi: (t + salt) % 11, v: (2 * t + salt) % 13 }, image: (0..6).map(|i| (i + t * 6 + salt) % 17).collect() })
            .collect()
    }

    fn write(dir: &Path) -> Result<CacheManifest> {
        let mut w = CacheWriter::create(dir, manifest())?;
        w.begin_split("train")?;
        w.write_clip(&clip(5, 0))?;
        w.write_clip(&clip(3, 1))?;
        w.begin_split("val")?;
        w.write_clip(&clip(4, 2))?;
        w.finish()
    }

    #[test]
    fn round_trip_and_batches() -> Result<()> {
        let dir = tempfile::tempdir()?;
        let m = write(dir.path())?;
        assert_eq!(m.splits.len(), 2);
        let cache = TokenCache::open(dir.path())?;
        let train = cache.split("train")?;
        assert_eq!((train.len(), train.total_frames()), (2, 8));
        assert_eq!(train.frame(1, 2)?, clip(3, 1)[2]);
        assert_eq!(train.window(0, 1, 2)?, [clip(5, 0)[1].to_row(), clip(5, 0)[2].to_row()].concat());
        // Windows of 3: clip 0 has 3 starts, clip 1 has 1; every draw is a valid window.
        let ws = train.batch_windows(7, 3, 64, 3)?;
        assert_eq!(ws, train.batch_windows(7, 3, 64, 3)?);
        assert!(ws.iter().all(|&(c, s)| s + 3 <= train.clip_len(c)));
        assert!(ws.contains(&(1, 0)) && ws.contains(&(0, 2)));
        let b = train.batch(7, 3, 4, 3, &Device::Cpu)?;
        assert_eq!(b.dims(), &[4, 3, 8]);
        // Every window starts with the zero step; later frames keep their own.
        let (c, s) = train.batch_windows(7, 3, 4, 3)?[0];
        let row = b.get(0)?.to_vec2::<u32>()?;
        assert_eq!((row[0][0], row[0][1]), (5, 6));
        assert_eq!(row[1], train.frame(c, s + 1)?.to_row());
        assert_eq!(row[0][2..], train.frame(c, s)?.image[..]);
        assert_eq!(train.tiled_windows(2), vec![(0, 0), (0, 2), (1, 0)]);
        let err = cache.split("test").unwrap_err().to_string();
        assert!(err.contains("no split `test`"), "{err}");
        Ok(())
    }

    #[test]
    fn turn_weight_draws_turning_windows_in_proportion() -> Result<()> {
        // A straight clip (yaw bin = the zero step's 5) and one turning by 4 bins a step.
        let dir = tempfile::tempdir()?;
        let mut w = CacheWriter::create(dir.path(), manifest())?;
        w.begin_split("train")?;
        let frames = |phi: u32| -> Vec<FrameTokens> { (0..6).map(|t| FrameTokens { pose: PoseTokens { phi, v: 6 }, image: vec![t; 6] }).collect() };
        w.write_clip(&frames(5))?;
        w.write_clip(&frames(9))?;
        w.finish()?;
        let train = TokenCache::open(dir.path())?.split("train")?;
        let share = |k: f64| -> Result<f64> {
            let sampler = train.window_sampler(3, k)?;
            let draws: Vec<(usize, usize)> = (0..400).flat_map(|step| sampler.draw(1, step, 10)).collect();
            assert!(draws.iter().all(|&(c, s)| c < 2 && s + 3 <= 6));
            Ok(draws.iter().filter(|d| d.0 == 1).count() as f64 / draws.len() as f64)
        };
        // Uniform: half the windows turn. K = 3: mean turn 2 bins, so a turning window
        // weighs 1 + 3 * 4 / 2 = 7 against 1, i.e. 7/8 of the draws.
        assert!((share(0.0)? - 0.5).abs() < 0.04, "{}", share(0.0)?);
        assert!((share(3.0)? - 0.875).abs() < 0.03, "{}", share(3.0)?);
        assert_eq!(train.window_sampler(3, 3.0)?.turning_share(), Some((0.875, 0.5)));
        assert_eq!(train.window_sampler(3, 0.0)?.draw(4, 2, 8), train.batch_windows(4, 2, 8, 3)?);
        let err = train.window_sampler(3, -1.0).unwrap_err().to_string();
        assert!(err.contains("turn weight -1"), "{err}");
        Ok(())
    }

    #[test]
    fn extending_a_split_appends_the_other_caches_clips() -> Result<()> {
        let (a, b) = (tempfile::tempdir()?, tempfile::tempdir()?);
        write(a.path())?;
        let mut w = CacheWriter::create(b.path(), CacheManifest { mirrored: true, ..manifest() })?;
        w.begin_split("train")?;
        w.write_clip(&clip(4, 3))?;
        w.finish()?;
        let (main, extra) = (TokenCache::open(a.path())?, TokenCache::open(b.path())?);
        main.manifest().check_same_codes(extra.manifest())?;
        let mut train = main.split("train")?;
        train.extend(&extra.split("train")?)?;
        assert_eq!((train.len(), train.total_frames()), (3, 12));
        assert_eq!(train.window(2, 1, 3)?, [1, 2, 3].map(|t| clip(4, 3)[t].to_row()).concat());
        assert_eq!(train.window(1, 0, 3)?, [0, 1, 2].map(|t| clip(3, 1)[t].to_row()).concat());
        // Windows of 4 exist in clips 0 (2 starts) and 2 (1 start).
        let ws = train.batch_windows(3, 0, 200, 4)?;
        assert!(ws.contains(&(2, 0)) && ws.iter().all(|&(c, s)| c != 1 && s + 4 <= train.clip_len(c)));

        let other = CacheManifest { tokenizer_sha256: "11".into(), ..manifest() };
        let err = main.manifest().check_same_codes(&other).unwrap_err().to_string();
        assert!(err.contains("tokenizer 11"), "{err}");
        let other = CacheManifest { zero_pose: Some(PoseTokens { phi: 4, v: 6 }), ..manifest() };
        let err = main.manifest().check_same_codes(&other).unwrap_err().to_string();
        assert!(err.contains("zero pose step"), "{err}");
        let other = CacheManifest { image_w: 4, ..manifest() };
        let err = main.manifest().check_same_codes(&other).unwrap_err().to_string();
        assert!(err.contains("image grid width 4 differs from the main cache's 3"), "{err}");
        let other = CacheManifest { codebook_size: 16, ..manifest() };
        let err = main.manifest().check_same_codes(&other).unwrap_err().to_string();
        assert!(err.contains("codebook size 16 differs from the main cache's 17"), "{err}");
        Ok(())
    }

    #[test]
    fn rejects_bad_ids_corruption_and_mismatched_models() -> Result<()> {
        let dir = tempfile::tempdir()?;
        let mut w = CacheWriter::create(dir.path(), manifest())?;
        w.begin_split("train")?;
        let mut bad = clip(2, 0);
        bad[1].image[0] = 17;
        let err = w.write_clip(&bad).unwrap_err().to_string();
        assert!(err.contains("image token 17 >= codebook size 17"), "{err}");
        drop(w);

        let dir = tempfile::tempdir()?;
        write(dir.path())?;
        let path = dir.path().join("train.tok");
        let mut bytes = std::fs::read(&path)?;
        bytes[10] ^= 1;
        std::fs::write(&path, &bytes)?;
        let err = TokenCache::open(dir.path())?.split("train").unwrap_err().to_string();
        assert!(err.contains("CRC"), "{err}");
        std::fs::write(&path, &bytes[..bytes.len() - 2])?;
        let err = TokenCache::open(dir.path())?.split("train").unwrap_err().to_string();
        assert!(err.contains("truncated"), "{err}");

        let cfg = WorldModelConfig::tiny();
        manifest().check_model(&cfg)?;
        let err = manifest().check_model(&WorldModelConfig::small()).unwrap_err().to_string();
        assert!(err.contains("image grid height 2") && err.contains("expects 8"), "{err}");
        let err = TokenCache::open(dir.path().join("nope")).unwrap_err().to_string();
        assert!(err.contains("not a token cache"), "{err}");
        Ok(())
    }
}
