//! KV caches for inference: along time for the next-frame module, inside the frame for the
//! internal-frame module (the official release has neither and re-runs the whole prefix).
//!
//! Temporal cache: each next-frame layer keeps the keys/values of the last `window` frames
//! at every token position, (B*S, H, window, D), in a ring: frame i lives in slot
//! i % window, so a new frame overwrites the oldest one and memory never grows. Time
//! enters the temporal attention only as a learned bias of the frame distance (see
//! next_frame.rs), so cached keys stay valid when the window slides.

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};

use crate::config::WorldModelConfig;

/// Keys and values of one layer.
#[derive(Debug, Clone)]
pub(crate) struct LayerKv {
    pub k: Tensor,
    pub v: Tensor,
}

/// `t` with its first dimension (one row) repeated `rows` times, always in new storage:
/// caches are written in place, and the one copied from must stay as it was (candle's
/// `repeat` by 1 returns the same storage).
pub(crate) fn repeat_rows(t: &Tensor, rows: usize) -> candle_core::Result<Tensor> {
    match rows {
        1 => t.copy(),
        _ => {
            let mut times = vec![1; t.rank()];
            times[0] = rows;
            t.repeat(times)
        }
    }
}

/// The temporal KV ring of all next-frame layers.
#[derive(Debug, Clone)]
pub struct TemporalCache {
    layers: Vec<LayerKv>,
    /// Frames held per layer at most.
    window: usize,
    /// Frames written so far (the absolute index of the next frame).
    frames: usize,
    /// Batch (branches) the cache was built for.
    batch: usize,
}

impl TemporalCache {
    /// Allocates a ring of `window` frames for `batch` streams.
    pub fn new(cfg: &WorldModelConfig, batch: usize, window: usize, dtype: DType, device: &Device) -> Result<Self> {
        if window == 0 || window > cfg.context_frames {
            bail!("temporal window {window} must be in 1..={} (context_frames)", cfg.context_frames);
        }
        let n = batch * cfg.frame_tokens();
        let shape = (n, cfg.n_head, window, cfg.head_dim());
        let layers = (0..cfg.n_next_frame_layers)
            .map(|_| Ok(LayerKv { k: Tensor::zeros(shape, dtype, device)?, v: Tensor::zeros(shape, dtype, device)? }))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { layers, window, frames: 0, batch })
    }

    /// Frames currently held (at most `window`).
    pub fn len(&self) -> usize {
        self.frames.min(self.window)
    }

    /// True before the first frame.
    pub fn is_empty(&self) -> bool {
        self.frames == 0
    }

    /// The window size.
    pub fn window(&self) -> usize {
        self.window
    }

    /// Branches.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Frames written since the last clear.
    pub fn frames_seen(&self) -> usize {
        self.frames
    }

    /// Bytes held by keys and values; constant for a given window (the ring is preallocated).
    pub fn bytes(&self) -> usize {
        self.layers.iter().map(|l| (l.k.elem_count() + l.v.elem_count()) * l.k.dtype().size_in_bytes()).sum()
    }

    /// This one-stream cache copied to `batch` streams (each row then evolves on its own).
    pub(crate) fn repeat_rows(&self, batch: usize) -> Result<Self> {
        if self.batch != 1 {
            bail!("only a one-stream temporal cache can be repeated, this one holds {}", self.batch);
        }
        let layers = self
            .layers
            .iter()
            .map(|l| Ok(LayerKv { k: repeat_rows(&l.k, batch)?, v: repeat_rows(&l.v, batch)? }))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { layers, window: self.window, frames: self.frames, batch })
    }

    /// Forgets every frame (the buffers are kept).
    pub fn clear(&mut self) {
        self.frames = 0;
    }

    /// Ring slot of absolute frame `i`.
    pub(crate) fn slot(&self, frame: usize) -> usize {
        frame % self.window
    }

    /// Writes `t` consecutive frames' keys/values (N, H, t, D) of `layer`, starting at frame
    /// `self.frames`. Needs t <= window and a ring that does not wrap inside the write
    /// (prefill of an empty cache, or single frames).
    pub(crate) fn write(&mut self, layer: usize, k: &Tensor, v: &Tensor) -> Result<()> {
        let t = k.dim(2)?;
        let slot = self.slot(self.frames);
        if slot + t > self.window {
            bail!("temporal cache write of {t} frames at slot {slot} overflows the window {}", self.window);
        }
        let kv = &self.layers[layer];
        kv.k.slice_set(&k.contiguous()?, 2, slot)?;
        kv.v.slice_set(&v.contiguous()?, 2, slot)?;
        Ok(())
    }

    /// Marks `t` frames as written (after every layer wrote them).
    pub(crate) fn advance(&mut self, t: usize) {
        self.frames += t;
    }

    /// Slots occupied once absolute frame `frame` is written.
    fn occupied(&self, frame: usize) -> usize {
        (frame + 1).min(self.window)
    }

    /// Keys/values of `layer` over the slots occupied once frame `frame` is written,
    /// (N, H, len, D), in slot order.
    pub(crate) fn kv(&self, layer: usize, frame: usize) -> Result<LayerKv> {
        let kv = &self.layers[layer];
        let len = self.occupied(frame);
        Ok(LayerKv { k: kv.k.narrow(2, 0, len)?, v: kv.v.narrow(2, 0, len)? })
    }

    /// For a query at absolute frame `frame` (already written): the frame distance to each
    /// occupied slot, in slot order (the index into the relative-time bias table).
    pub(crate) fn distances(&self, frame: usize) -> Vec<u32> {
        // Slot p holds the newest frame f <= `frame` with f % window == p.
        (0..self.occupied(frame)).map(|p| ((self.slot(frame) + self.window - p) % self.window) as u32).collect()
    }
}

/// The in-frame KV cache of all internal-frame layers: (B, H, S, D) per layer, filled
/// position by position while one frame is decoded, then reset.
#[derive(Debug, Clone)]
pub struct FrameCache {
    layers: Vec<LayerKv>,
    /// Positions written.
    len: usize,
    capacity: usize,
}

impl FrameCache {
    /// Allocates room for one frame of `batch` streams.
    pub fn new(cfg: &WorldModelConfig, batch: usize, dtype: DType, device: &Device) -> Result<Self> {
        let s = cfg.frame_tokens();
        let shape = (batch, cfg.n_head, s, cfg.head_dim());
        let layers = (0..cfg.n_internal_layers)
            .map(|_| Ok(LayerKv { k: Tensor::zeros(shape, dtype, device)?, v: Tensor::zeros(shape, dtype, device)? }))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { layers, len: 0, capacity: s })
    }

    /// Positions written so far.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True before the first position of a frame.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.layers.iter().map(|l| (l.k.elem_count() + l.v.elem_count()) * l.k.dtype().size_in_bytes()).sum()
    }

    /// Starts a new frame.
    pub fn reset(&mut self) {
        self.len = 0;
    }

    /// Appends `l` positions (B, H, l, D) to `layer` and returns all keys/values so far.
    pub(crate) fn append(&mut self, layer: usize, k: &Tensor, v: &Tensor) -> Result<LayerKv> {
        let l = k.dim(2)?;
        if self.len + l > self.capacity {
            bail!("frame cache: {} + {l} positions exceed the frame length {}", self.len, self.capacity);
        }
        let kv = &self.layers[layer];
        kv.k.slice_set(&k.contiguous()?, 2, self.len)?;
        kv.v.slice_set(&v.contiguous()?, 2, self.len)?;
        let end = self.len + l;
        Ok(LayerKv { k: kv.k.narrow(2, 0, end)?, v: kv.v.narrow(2, 0, end)? })
    }

    /// Marks `l` positions as written (after every layer appended them).
    pub(crate) fn advance(&mut self, l: usize) {
        self.len += l;
    }
}
