//! The world-model generator: the DrivingWorld pipeline (`dw-pipeline`: video tokenizer +
//! pose tokenizer + world model) behind the [`Generator`] seam. Paths become pose tokens,
//! drive-itself branches sample their own, and every frame is decoded as it is made.
//!
//! Attention maps are returned as one `h x w` map over the image-token grid per frame and
//! branch (so the UI can lay it over the frame):
//! - temporal: how far back in time each token position looks, the attention-weighted mean
//!   age (in frames) of the window frames it attends to;
//! - fusion: the attention each image token receives from all tokens of its frame (mean);
//! - internal: how much each new image token's prediction attends to the new pose tokens
//!   (phi and v), i.e. how strongly the pose steers that part of the frame.

use super::generator::{
    AttentionInfo, AttentionKind, AttentionMap, AttentionSelect, BranchFrame, BranchSpec, Context, ContextLimits, Generator,
    GeneratorInfo, Gpt2Attention, Head, PoseShareReport, PoseShareRow, PoseSource, RolloutRequest, RolloutStream, Sampling,
};
use dw_worldmodel::dilution::drivingworld_pose_share;
use dw_worldmodel::Gpt2Baseline;
use std::collections::VecDeque;
use std::hash::{Hash, Hasher};
use std::sync::{Mutex, OnceLock};
use anyhow::{Context as _, Result};
use dw_pipeline::{AttentionRequest, AttentionWeights, BranchPlan, FrameTokens, Pipeline, PipelineRollout, PipelineSource, Prefilled, RolloutSettings, SamplerConfig};

/// The most branches one rollout may ask for (they are batched in one forward pass).
const MAX_BRANCHES: usize = 8;
/// Context frames the UI starts with (the paper's 15 at most; the ground truth's 10).
const DEFAULT_CONTEXT: usize = 10;

/// A world model served as a generator.
pub struct ModelGenerator {
    id: String,
    name: String,
    description: String,
    pipeline: Pipeline,
    max_frames: usize,
    /// The GPT-2 baseline for its attention matrix: given, or a random one made on first use.
    gpt2: OnceLock<Baseline>,
    /// The latest contexts, newest first: people generate again and again from one scene
    /// (other paths, seeds, sampling), and encoding and prefilling the context are most of
    /// the first frame's wait.
    contexts: Mutex<VecDeque<Prepared>>,
}

/// Encoded contexts kept per generator (each with its prefill: the temporal cache of the
/// whole window, ~12 MB for the shipped model).
const CONTEXT_CACHE: usize = 8;

/// A context the generator met lately: its tokens and, once a rollout or the scene's
/// opening asked for it, the world model's prefill of them.
struct Prepared {
    key: u64,
    tokens: Vec<FrameTokens>,
    prefill: Option<Prefilled>,
}

/// A key naming a context's frames and poses (what its tokens depend on).
fn context_key(ctx: &Context) -> u64 {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    for f in &ctx.frames {
        f.dimensions().hash(&mut h);
        f.as_raw().hash(&mut h);
    }
    for p in &ctx.poses {
        [p.x, p.y, p.yaw].map(f64::to_bits).hash(&mut h);
    }
    h.finish()
}

/// A GPT-2 baseline on the pipeline's tokens.
struct Baseline {
    model: Gpt2Baseline,
    trained: bool,
    source: String,
}

/// Seed of the random baseline shown when no trained one is given.
const RANDOM_GPT2_SEED: u64 = 0;

impl ModelGenerator {
    /// The id of a trained checkpoint (`models/weights/` or `--checkpoint DIR`).
    pub const ID: &'static str = "drivingworld";
    /// The id of the tiny random model (no weights needed).
    pub const TINY_ID: &'static str = "tiny";

    /// The tiny random pipeline of `seed` as the `tiny` generator.
    pub fn tiny(seed: u64, max_frames: usize) -> Result<Self> {
        Ok(Self::new(Self::TINY_ID, Pipeline::tiny_random(seed).context("cannot build the tiny random model")?, max_frames))
    }

    /// Any pipeline under `id`.
    pub fn new(id: &str, pipeline: Pipeline, max_frames: usize) -> Self {
        let info = pipeline.info();
        let w = &info.world;
        let size = format!(
            "{:.2}M-parameter world model ({}+{} blocks, width {}), {}x{} tokens a frame",
            info.world_params as f64 / 1e6,
            w.n_next_frame_layers,
            w.n_internal_layers,
            w.n_embd,
            w.image_h,
            w.image_w
        );
        let (name, description) = match &info.source {
            PipelineSource::TinyRandom { seed } => (
                "Tiny random model".to_string(),
                format!("Untrained DrivingWorld pipeline with random weights (seed {seed}): shows the machinery, not a learned world. {size}."),
            ),
            PipelineSource::Folder { dir } => {
                let shown = info.manifest.as_ref().and_then(|m| m.get("description")).and_then(|d| d.as_str()).map(|d| format!("{d} "));
                let step = info.world_step.map_or(String::new(), |s| format!(", {s} training steps"));
                ("DrivingWorld".to_string(), format!("{}Trained world model from {}: {size}{step}.", shown.unwrap_or_default(), dir.display()))
            }
            PipelineSource::Files { tokenizer, world } => {
                let step = info.world_step.map_or(String::new(), |s| format!(", {s} training steps"));
                ("DrivingWorld".to_string(), format!("Trained world model {} with the tokenizer {}: {size}{step}.", world.display(), tokenizer.display()))
            }
        };
        // Variants share the architecture's name; their id tells them apart in the UI.
        let name = if id == Self::ID || id == Self::TINY_ID { name } else { format!("{name} · {id}") };
        ModelGenerator { id: id.to_string(), name, description, pipeline, max_frames: max_frames.max(1), gpt2: OnceLock::new(), contexts: Mutex::new(VecDeque::new()) }
    }

    /// Shows this trained GPT-2 baseline's attention (it must share the world model's
    /// token grid and vocabularies); on an error the generator is unchanged.
    pub fn attach_gpt2(&mut self, path: &std::path::Path) -> Result<()> {
        let model: Gpt2Baseline = dw_worldmodel::load_model(path, &candle_core::Device::Cpu).with_context(|| format!("GPT-2 baseline {}", path.display()))?;
        let (a, b) = (model.config(), self.pipeline.world_config());
        anyhow::ensure!(
            (a.image_h, a.image_w, a.codebook_size, a.phi_vocab, a.v_vocab) == (b.image_h, b.image_w, b.codebook_size, b.phi_vocab, b.v_vocab),
            "GPT-2 baseline {}: trained on other tokens ({}x{} of {} codes) than the world model ({}x{} of {})",
            path.display(), a.image_h, a.image_w, a.codebook_size, b.image_h, b.image_w, b.codebook_size
        );
        let source = format!("trained baseline {}", path.file_name().map_or_else(|| "(unnamed)".into(), |n| n.to_string_lossy().into_owned()));
        self.gpt2 = OnceLock::from(Baseline { model, trained: true, source });
        Ok(())
    }

    fn baseline(&self) -> Result<&Baseline> {
        if let Some(b) = self.gpt2.get() {
            return Ok(b);
        }
        let cfg = self.pipeline.world_config();
        let model = dw_worldmodel::bench::random_model::<Gpt2Baseline>(cfg, RANDOM_GPT2_SEED, &candle_core::Device::Cpu)?;
        let _ = self.gpt2.set(Baseline { model, trained: false, source: format!("random initialisation, seed {RANDOM_GPT2_SEED} (no trained baseline given)") });
        Ok(self.gpt2.get().expect("just set"))
    }

    /// The context's tokens, from the cache when it was encoded lately (encoding is
    /// deterministic, so a cached encoding is the encoding).
    fn encode_context(&self, ctx: &Context) -> Result<Vec<FrameTokens>> {
        self.encode_keyed(ctx, context_key(ctx), true)
    }

    /// [`Self::encode_context`] of a context whose key is known; `keep` puts a new encoding
    /// into the cache.
    fn encode_keyed(&self, ctx: &Context, key: u64, keep: bool) -> Result<Vec<FrameTokens>> {
        let cached = |q: &VecDeque<Prepared>| q.iter().find(|p| p.key == key).map(|p| p.tokens.clone());
        if let Some(t) = cached(&self.contexts.lock().expect("context cache")) {
            return Ok(t);
        }
        // Nothing overlaps a context's encoding (its rollout waits for it), so it gets every
        // core, not the one stage's share `serve` sizes candle's threads to.
        let tokens = dw_pipeline::with_all_cores(|| self.pipeline.tokenize_context(&ctx.frames, &ctx.poses))?;
        let mut q = self.contexts.lock().expect("context cache");
        if keep && cached(&q).is_none() {
            q.push_front(Prepared { key, tokens: tokens.clone(), prefill: None });
            q.truncate(CONTEXT_CACHE);
        }
        Ok(tokens)
    }

    /// The context's tokens and the world model's prefill of them, both from the cache when
    /// they were made lately (a prefill is a function of the tokens, so a kept one is exact);
    /// `keep` as in [`Self::encode_keyed`].
    fn prepared_context(&self, ctx: &Context, keep: bool) -> Result<(Vec<FrameTokens>, Prefilled)> {
        let key = context_key(ctx);
        let tokens = self.encode_keyed(ctx, key, keep)?;
        let kept = |q: &VecDeque<Prepared>| q.iter().find(|p| p.key == key).and_then(|p| p.prefill.clone());
        if let Some(p) = kept(&self.contexts.lock().expect("context cache")) {
            return Ok((tokens, p));
        }
        // Like the encoding, nothing overlaps the prefill: every core (the world model's
        // large matmuls split their rows over them).
        let prefill = dw_pipeline::with_all_cores(|| self.pipeline.prefill(&tokens))?;
        if let Some(entry) = self.contexts.lock().expect("context cache").iter_mut().find(|p| p.key == key) {
            entry.prefill = Some(prefill.clone());
        }
        Ok((tokens, prefill))
    }

    /// A context as one (1, K, S) token tensor for the attention probes.
    fn context_tokens(&self, ctx: &Context) -> Result<candle_core::Tensor> {
        let tokens = self.encode_context(ctx)?;
        dw_worldmodel::tokens::tokens_from_frames(self.pipeline.world_config(), &[tokens], &candle_core::Device::Cpu)
    }

    /// A rollout for `req`; with `keep`, its context's tokens and prefill come from (and go
    /// into) the context cache.
    fn begin(&self, req: &RolloutRequest, keep: bool) -> Result<Box<dyn RolloutStream>> {
        let ctx = &req.context;
        let last = ctx.last_pose();
        let select = if req.attention { req.attention_map.or_else(|| self.info().attention.map(|a| a.default_select())) } else { None };
        let mut plans = Vec::with_capacity(req.branches.len());
        for b in &req.branches {
            plans.push(match b {
                BranchSpec::Path { name, poses } => {
                    anyhow::ensure!(poses.len() >= req.frames, "branch `{name}` has {} poses for {} frames", poses.len(), req.frames);
                    let poses = poses[..req.frames].to_vec();
                    let planned = self.pipeline.path_tokens(last, &poses).with_context(|| format!("branch `{name}`"))?;
                    if !planned.clamped.is_empty() {
                        tracing::warn!(branch = %name, steps = planned.clamped.len(), first = planned.clamped[0], "path steps outside the pose bins were clamped");
                    }
                    BranchPlan::follow(poses, &planned)
                }
                BranchSpec::DriveItself { .. } => BranchPlan::DriveItself,
            });
        }
        // A capturing rollout needs the prefill's attention weights, so it prefills itself.
        let (context, prefill) = match select {
            Some(_) => (self.encode_keyed(ctx, context_key(ctx), keep)?, None),
            None => self.prepared_context(ctx, keep).map(|(t, p)| (t, Some(p)))?,
        };
        let settings = RolloutSettings { sampler: sampler_config(&req.sampling, req.seed), capture: select.map(attention_request), guidance: req.sampling.guidance, ..RolloutSettings::default() };
        anyhow::ensure!(!req.cancel.is_cancelled(), "cancelled");
        let rollout = self.pipeline.rollout_prefilled(&context, prefill.as_ref(), last, plans, req.frames, settings)?;
        let w = self.pipeline.world_config();
        Ok(Box::new(ModelStream { rollout, select, grid: (w.image_h, w.image_w) }))
    }

    /// The pipeline it runs.
    pub fn pipeline(&self) -> &Pipeline {
        &self.pipeline
    }
}

/// The world model's sampler for the protocol's settings (top-k 0 and top-p 1 mean off).
pub fn sampler_config(s: &Sampling, seed: u64) -> SamplerConfig {
    SamplerConfig {
        temperature: s.temperature,
        top_k: (s.top_k > 0).then_some(s.top_k as usize),
        top_p: (s.top_p < 1.0).then_some(s.top_p),
        seed,
        ..SamplerConfig::default()
    }
}

/// The capture request for a protocol attention selection.
pub fn attention_request(sel: AttentionSelect) -> AttentionRequest {
    let kind = match sel.kind {
        AttentionKind::Temporal => dw_pipeline::AttentionKind::Temporal,
        AttentionKind::Fusion => dw_pipeline::AttentionKind::Fusion,
        AttentionKind::Internal => dw_pipeline::AttentionKind::Internal,
    };
    AttentionRequest { kind, layer: sel.layer as usize, head: sel.head }
}

/// One branch's captured weights as an `h x w` map over the image grid (see the module docs).
pub fn grid_map(sel: AttentionSelect, a: &AttentionWeights, h: usize, w: usize) -> Result<AttentionMap> {
    let n = h * w;
    let s = n + 2;
    anyhow::ensure!(a.rows == s && a.values.len() == a.rows * a.cols, "attention weights {}x{} do not fit a frame of {s} tokens", a.rows, a.cols);
    let row = |q: usize| &a.values[q * a.cols..(q + 1) * a.cols];
    let values: Vec<f32> = match sel.kind {
        // Divided by the row sum: 1 for a head or the mean, not for the max over heads.
        AttentionKind::Temporal => (0..n)
            .map(|i| {
                let r = row(2 + i);
                r.iter().enumerate().map(|(l, &p)| p * (a.cols - 1 - l) as f32).sum::<f32>() / r.iter().sum::<f32>().max(1e-12)
            })
            .collect(),
        AttentionKind::Fusion => {
            anyhow::ensure!(a.cols == s, "fusion weights must be {s}x{s}, got {}x{}", a.rows, a.cols);
            (0..n).map(|i| (0..s).map(|q| row(q)[2 + i]).sum::<f32>() / s as f32).collect()
        }
        AttentionKind::Internal => {
            anyhow::ensure!(a.cols == s, "internal weights must be {s}x{s}, got {}x{}", a.rows, a.cols);
            (0..n).map(|i| row(2 + i)[1] + row(2 + i)[2]).collect()
        }
    };
    Ok(AttentionMap { kind: sel.kind, layer: sel.layer, head: sel.head, rows: h as u32, cols: w as u32, values })
}

impl Generator for ModelGenerator {
    fn info(&self) -> GeneratorInfo {
        let w = self.pipeline.world_config();
        GeneratorInfo {
            id: self.id.clone(),
            name: self.name.clone(),
            description: self.description.clone(),
            checkpoint: Some(self.pipeline.hash().to_string()),
            frame_size: self.pipeline.frame_size(),
            context: ContextLimits { min: 1, max: w.context_frames, default: DEFAULT_CONTEXT.min(w.context_frames) },
            max_frames: self.max_frames,
            max_branches: MAX_BRANCHES,
            stochastic: true,
            needs_world: false,
            supports_drive_itself: true,
            attention: Some(AttentionInfo {
                kinds: vec![AttentionKind::Temporal, AttentionKind::Fusion, AttentionKind::Internal],
                layers: w.n_next_frame_layers as u32,
                internal_layers: w.n_internal_layers as u32,
                heads: w.n_head as u32,
            }),
        }
    }

    fn prepare(&self, context: &Context) -> Result<()> {
        self.prepared_context(context, true).map(|_| ())
    }

    fn warm_up(&self) -> Result<()> {
        // A grey road at 8 m/s rolled two frames along a straight path, through `start`'s own
        // steps but past the context cache: it holds scenes people opened.
        let size = self.pipeline.frame_size();
        let k = self.info().context.default.max(1);
        let pose = |i: usize| dw_data::Pose { x: 0.8 * i as f64, y: 0.0, yaw: 0.0 };
        let context = Context {
            frames: vec![image::RgbImage::from_pixel(size.width, size.height, image::Rgb([110, 110, 110])); k],
            poses: (0..k).map(pose).collect(),
            fps: 10.0,
            start_time: 0.0,
            world: None,
            recorded_future: None,
        };
        let req = RolloutRequest {
            context: std::sync::Arc::new(context),
            branches: vec![BranchSpec::Path { name: "warm-up".into(), poses: (k..k + 2).map(pose).collect() }],
            frames: 2,
            sampling: Sampling::default(),
            seed: 0,
            attention: false,
            attention_map: None,
            cancel: super::generator::CancelToken::new(),
        };
        let mut stream = self.begin(&req, false)?;
        while stream.next_frame()?.is_some() {}
        Ok(())
    }

    fn start(&self, req: &RolloutRequest) -> Result<Box<dyn RolloutStream>> {
        self.begin(req, true)
    }

    fn pose_share(&self, ctx: &Context) -> Result<Option<PoseShareReport>> {
        anyhow::ensure!(ctx.frames.len() >= 2, "the pose share needs at least 2 context frames, got {}", ctx.frames.len());
        let cfg = self.pipeline.world_config();
        let tokens = self.context_tokens(ctx)?;
        let model = self.pipeline.world();
        let trained = cfg.balanced_attention;
        let as_trained = drivingworld_pose_share(model, &tokens)?;
        let switched = drivingworld_pose_share(&model.with_balanced_attention(!trained)?, &tokens)?;
        let layers = as_trained
            .iter()
            .zip(&switched)
            .map(|(a, b)| {
                let kind = match a.kind {
                    dw_pipeline::AttentionKind::Internal => AttentionKind::Internal,
                    _ => AttentionKind::Fusion,
                };
                let (with_ba, without_ba) = if trained { (a.share, b.share) } else { (b.share, a.share) };
                PoseShareRow { kind, layer: a.layer as u32, with_ba, without_ba, uniform: a.uniform }
            })
            .collect();
        Ok(Some(PoseShareReport { trained_with_ba: trained, frames: ctx.frames.len(), layers }))
    }

    fn gpt2_attention(&self, ctx: &Context, layer: u32, head: Head) -> Result<Option<Gpt2Attention>> {
        let b = self.baseline()?;
        let cfg = b.model.config();
        let tokens = self.context_tokens(ctx)?;
        let request = AttentionRequest { kind: dw_pipeline::AttentionKind::Gpt2, layer: layer as usize, head };
        let w = b.model.attention(&tokens, request)?.squeeze(0)?.to_dtype(candle_core::DType::F32)?; // (L, L)
        Ok(Some(Gpt2Attention {
            trained: b.trained,
            source: b.source.clone(),
            layers: cfg.depth() as u32,
            heads: cfg.n_head as u32,
            frames: ctx.frames.len(),
            frame_tokens: cfg.frame_tokens(),
            weights: w.flatten_all()?.to_vec1::<f32>()?,
        }))
    }
}

struct ModelStream {
    rollout: PipelineRollout,
    select: Option<AttentionSelect>,
    grid: (usize, usize),
}

impl RolloutStream for ModelStream {
    fn next_frame(&mut self) -> Result<Option<Vec<BranchFrame>>> {
        let Some(step) = self.rollout.next_frame()? else { return Ok(None) };
        let (h, w) = self.grid;
        step.branches
            .into_iter()
            .map(|b| {
                let (attention, matrices) = match (self.select, b.attention) {
                    (Some(sel), Some(a)) => {
                        let map = grid_map(sel, &a, h, w)?;
                        let full = AttentionMap { kind: sel.kind, layer: sel.layer, head: sel.head, rows: a.rows as u32, cols: a.cols as u32, values: a.values };
                        (vec![map], vec![full])
                    }
                    _ => (Vec::new(), Vec::new()),
                };
                let pose_source = if b.predicted { PoseSource::Predicted } else { PoseSource::Given };
                Ok(BranchFrame { image: b.image, pose: b.pose, pose_source, attention, matrices })
            })
            .collect::<Result<Vec<_>>>()
            .map(Some)
    }

    fn stages(&self) -> Option<dw_pipeline::StreamStages> {
        Some(self.rollout.stages())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_maps_reduce_the_captured_weights_as_documented() {
        let (h, w) = (1, 2);
        let s = h * w + 2;
        let sel = |kind| AttentionSelect { kind, layer: 1, head: Head::Index(2) };
        // Temporal: 3 window frames; image token 0 looks only at the oldest (age 2), token 1
        // half at the newest and half at the middle one (mean age 0.5).
        let mut t = vec![0f32; s * 3];
        t[2 * 3] = 1.0;
        t[3 * 3 + 1] = 0.5;
        t[3 * 3 + 2] = 0.5;
        let a = AttentionWeights { request: attention_request(sel(AttentionKind::Temporal)), rows: s, cols: 3, values: t };
        let m = grid_map(sel(AttentionKind::Temporal), &a, h, w).unwrap();
        assert_eq!((m.rows, m.cols, m.layer, m.head, m.values.clone()), (1, 2, 1, Head::Index(2), vec![2.0, 0.5]));
        // Internal: image token 1's query puts 0.25 + 0.5 on the pose keys.
        let mut i = vec![0f32; s * s];
        i[3 * s + 1] = 0.25;
        i[3 * s + 2] = 0.5;
        i[3 * s + 3] = 0.25;
        i[2 * s] = 1.0;
        let a = AttentionWeights { request: attention_request(sel(AttentionKind::Internal)), rows: s, cols: s, values: i.clone() };
        assert_eq!(grid_map(sel(AttentionKind::Internal), &a, h, w).unwrap().values, vec![0.0, 0.75]);
        // Fusion: mean attention received by each image key (keys 2 and 3 here).
        let a = AttentionWeights { request: attention_request(sel(AttentionKind::Fusion)), rows: s, cols: s, values: i };
        assert_eq!(grid_map(sel(AttentionKind::Fusion), &a, h, w).unwrap().values, vec![0.5 / 4.0, 0.25 / 4.0]);
    }

    #[test]
    fn the_tiny_generator_describes_itself() {
        let g = ModelGenerator::tiny(0, 640).unwrap();
        let i = g.info();
        assert_eq!((i.id.as_str(), i.frame_size.height, i.frame_size.width), ("tiny", 64, 128));
        assert!(i.stochastic && i.supports_drive_itself && !i.needs_world);
        let a = i.attention.unwrap();
        assert_eq!((a.layers, a.internal_layers, a.heads), (2, 1, 4));
        assert_eq!(i.checkpoint.unwrap().len(), 64);
        assert_eq!(i.context.max, 15);
    }

    #[test]
    fn an_opened_scene_keeps_its_prefill_and_streams_what_a_fresh_generator_streams() {
        use super::super::generator::CancelToken;
        let size = ModelGenerator::tiny(0, 640).unwrap().info().frame_size;
        let frames: Vec<_> = (0..4u8).map(|k| image::RgbImage::from_pixel(size.width, size.height, image::Rgb([30 * k, 80, 190 - 20 * k]))).collect();
        let poses: Vec<_> = (0..4).map(|k| dw_data::Pose { x: k as f64, y: 0.0, yaw: 0.0 }).collect();
        let ctx = Context { frames, poses, fps: 10.0, start_time: 0.0, world: None, recorded_future: None };
        let path = |dy: f64| (1..=3).map(|k| dw_data::Pose { x: 3.0 + k as f64, y: dy * k as f64, yaw: 0.0 }).collect::<Vec<_>>();
        let frames_of = |g: &ModelGenerator, guidance: f64, attention: bool| {
            let req = RolloutRequest {
                context: std::sync::Arc::new(ctx.clone()),
                branches: vec![BranchSpec::Path { name: "a".into(), poses: path(0.0) }, BranchSpec::Path { name: "b".into(), poses: path(0.2) }],
                frames: 3,
                sampling: Sampling { guidance, ..Sampling::default() },
                seed: 4,
                attention,
                attention_map: None,
                cancel: CancelToken::new(),
            };
            let mut stream = g.start(&req).unwrap();
            let mut out = Vec::new();
            while let Some(f) = stream.next_frame().unwrap() {
                out.extend(f.into_iter().map(|b| b.image.into_raw()));
            }
            out
        };
        for guidance in [1.0, 2.0] {
            let opened = ModelGenerator::tiny(0, 640).unwrap();
            opened.prepare(&ctx).unwrap();
            assert!(opened.contexts.lock().unwrap()[0].prefill.is_some(), "opening a scene prefills its context");
            let fresh = ModelGenerator::tiny(0, 640).unwrap();
            let expect = frames_of(&fresh, guidance, false);
            assert_eq!(frames_of(&opened, guidance, false), expect, "guidance {guidance}");
            assert_eq!(frames_of(&opened, guidance, false), expect, "the kept prefill is unchanged by a rollout");
            // Capturing attention prefills anew (the kept prefill has no weights): same frames.
            assert_eq!(frames_of(&opened, guidance, true), expect);
        }
        // Warming up leaves no scene behind and changes nothing a rollout streams.
        let warmed = ModelGenerator::tiny(0, 640).unwrap();
        warmed.warm_up().unwrap();
        assert!(warmed.contexts.lock().unwrap().is_empty(), "the warm-up's made-up context is not kept");
        assert_eq!(frames_of(&warmed, 1.0, false), frames_of(&ModelGenerator::tiny(0, 640).unwrap(), 1.0, false));
    }

    #[test]
    fn a_context_is_encoded_once_and_its_tokens_are_the_encoding() {
        let g = ModelGenerator::tiny(0, 640).unwrap();
        let size = g.info().frame_size;
        let frames: Vec<_> = (0..3u8).map(|k| image::RgbImage::from_pixel(size.width, size.height, image::Rgb([40 * k, 90, 200 - 30 * k]))).collect();
        let poses: Vec<_> = (0..3).map(|k| dw_data::Pose { x: k as f64, y: 0.0, yaw: 0.0 }).collect();
        let ctx = Context { frames, poses, fps: 10.0, start_time: 0.0, world: None, recorded_future: None };
        let direct = g.pipeline().tokenize_context(&ctx.frames, &ctx.poses).unwrap();
        assert_eq!(g.encode_context(&ctx).unwrap(), direct);
        assert_eq!(g.contexts.lock().unwrap().len(), 1);
        assert_eq!(g.encode_context(&ctx).unwrap(), direct, "from the cache");
        assert_eq!(g.contexts.lock().unwrap().len(), 1, "not encoded twice");
        // Another pose is another context (its pose tokens differ).
        let mut moved = ctx.clone();
        moved.poses[2].x += 1.0;
        assert_eq!(g.encode_context(&moved).unwrap(), g.pipeline().tokenize_context(&moved.frames, &moved.poses).unwrap());
        assert_eq!(g.contexts.lock().unwrap().len(), 2);
        // The cache stays small.
        for k in 0..2 * CONTEXT_CACHE {
            let mut c = ctx.clone();
            c.poses[0].y = k as f64;
            g.encode_context(&c).unwrap();
        }
        assert_eq!(g.contexts.lock().unwrap().len(), CONTEXT_CACHE);
    }
}
