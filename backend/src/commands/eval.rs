//! `drivingworld eval tokenizer`: reconstruction quality of tokenizer checkpoints on a
//! held-out split: PSNR, SSIM, temporal flicker and codebook usage, per variant.

use super::batches::frames_tensor;
use super::train::open_split;
use crate::cli::{EvalCommand, EvalTokenizerArgs};
use crate::progress::Progress;
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use dw_tokenizer::{load_with_stored_config, psnr, ssim, CodeUsage, VideoTokenizer};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;

pub fn run(cmd: EvalCommand) -> Result<()> {
    match cmd {
        EvalCommand::Tokenizer(a) => tokenizer(a),
        EvalCommand::Motion(a) => super::motion::eval(a),
        EvalCommand::World(a) => super::eval_world::run(a),
        EvalCommand::All(a) => super::eval_all::run(a),
        EvalCommand::Setup(a) => {
            let dir = match a.cache {
                Some(d) => d,
                None => dw_metrics::setup::default_cache_dir()?,
            };
            let paths = dw_metrics::setup::ensure(&dir)?;
            println!("FID Inception-v3: {}\nFVD I3D: {}\nmanifest: {}", paths.inception.display(), paths.i3d.display(), paths.manifest.display());
            Ok(())
        }
    }
}

/// The quality of one tokenizer on the evaluated windows.
#[derive(Debug, Serialize)]
pub struct TokenizerQuality {
    pub checkpoint: PathBuf,
    pub temporal: bool,
    /// Mean per-frame PSNR, dB.
    pub psnr: f64,
    /// The same decoded from the encoder's latents before the codebook: the gap to `psnr`
    /// is what quantization costs, the rest is the autoencoder's.
    pub psnr_unquantized: f64,
    /// Mean SSIM (11x11 Gaussian window, sigma 1.5).
    pub ssim: f64,
    /// Mean |(r_t - r_{t-1}) - (x_t - x_{t-1})| in 8-bit levels: how much the
    /// reconstruction's frame-to-frame change departs from the original's.
    pub flicker: f64,
    /// Share of the codebook used at least once over all evaluated frames (0..1).
    pub code_usage: f64,
    pub perplexity: f64,
    /// FID of all reconstructed frames against the originals (TF Inception-v3).
    pub fid: Option<f64>,
    /// FVD of the reconstructed clips against the originals (Kinetics-400 I3D; clips of
    /// at least 9 frames).
    pub fvd: Option<f64>,
}

#[derive(Debug, Serialize)]
struct Report {
    split: String,
    clips: usize,
    frames_per_clip: usize,
    variants: BTreeMap<String, TokenizerQuality>,
}

/// Frame-difference mismatch of a reconstruction, in 8-bit levels.
fn flicker(recon: &Tensor, orig: &Tensor) -> Result<f64> {
    let t = recon.dim(1)?;
    if t < 2 {
        return Ok(0.0);
    }
    let dr = (recon.narrow(1, 1, t - 1)? - recon.narrow(1, 0, t - 1)?)?;
    let dx = (orig.narrow(1, 1, t - 1)? - orig.narrow(1, 0, t - 1)?)?;
    // Frames are in [-1, 1]: one 8-bit level is 2 / 255.
    Ok((dr - dx)?.abs()?.mean_all()?.to_scalar::<f32>()? as f64 * 127.5)
}

/// Evaluate `model` on the first `clips` clips of a split, `frames` frames each.
/// With `distribution`, also FID / FVD of the reconstructions against the originals.
pub fn quality(model: &VideoTokenizer, checkpoint: PathBuf, split: &dw_data::SplitReader, clips: usize, frames: usize, distribution: bool, device: &Device, bar: &Progress) -> Result<TokenizerQuality> {
    let mut usage = CodeUsage::new(model.config().codebook_size);
    let (mut p, mut pu, mut s, mut f) = (0.0, 0.0, 0.0, 0.0);
    let (mut originals, mut recons) = (Vec::new(), Vec::new());
    for c in 0..clips {
        let clip = split.read_window(c, 0, frames)?;
        let x = frames_tensor(std::slice::from_ref(&clip), device)?;
        let enc = model.encode(&x)?;
        let recon = model.decode_codes(&enc.codes)?.clamp(-1.0, 1.0)?;
        usage.add(&enc.codes)?;
        p += psnr(&recon, &x)?;
        pu += psnr(&model.decode_vectors(&enc.latents)?.clamp(-1.0, 1.0)?, &x)?;
        s += ssim(&recon, &x, 11, 1.5)?.to_scalar::<f32>()? as f64;
        f += flicker(&recon, &x)?;
        if distribution {
            recons.push(dw_pipeline::tensor_to_frames(&recon.squeeze(0)?)?);
            originals.push(clip.frames);
        }
        bar.inc(1);
    }
    let (fid, fvd) = match distribution && clips >= 2 {
        true => {
            let (fid, fvd) = super::eval_world::fid_fvd(&recons, &originals)?;
            (Some(fid), fvd)
        }
        false => (None, None),
    };
    let n = clips as f64;
    Ok(TokenizerQuality {
        fid,
        fvd,
        checkpoint,
        temporal: model.config().temporal,
        psnr: p / n,
        psnr_unquantized: pu / n,
        ssim: s / n,
        flicker: f / n,
        code_usage: usage.usage_fraction(),
        perplexity: usage.perplexity(),
    })
}

fn tokenizer(a: EvalTokenizerArgs) -> Result<()> {
    let device = Device::Cpu;
    let split = open_split(&a.data, &a.split)?;
    if split.is_empty() {
        bail!("{}: split `{}` has no clips", a.data.display(), a.split);
    }
    let clips = a.clips.min(split.len());
    let frames = (0..clips).map(|c| split.clip_len(c)).collect::<Result<Vec<_>, _>>()?.into_iter().min().unwrap_or(0).min(a.frames);
    if frames < 2 {
        bail!("--frames must be >= 2 and the clips at least that long (got {frames})");
    }
    let mut variants = BTreeMap::new();
    let bar = Progress::new((clips * a.checkpoint.len()) as u64, "clips");
    for spec in &a.checkpoint {
        let (name, path) = match spec.split_once('=') {
            Some((n, p)) => (Some(n.to_string()), PathBuf::from(p)),
            None => (None, PathBuf::from(spec)),
        };
        let model = load_with_stored_config(&path, &device).with_context(|| format!("loading tokenizer {}", path.display()))?;
        let name = name.unwrap_or_else(|| if model.config().temporal { "temporal".into() } else { "per_frame".into() });
        let q = quality(&model, path, &split, clips, frames, a.distribution, &device, &bar)?;
        variants.insert(name, q);
    }
    bar.finish();
    let report = Report { split: a.split.clone(), clips, frames_per_clip: frames, variants };
    if a.json {
        super::print_json(&report)
    } else {
        println!("tokenizer quality on {} clips x {} frames of `{}`:", clips, frames, a.split);
        for (name, q) in &report.variants {
            println!(
                "  {name:<10} PSNR {:.2} dB (unquantized {:.2})  SSIM {:.4}  flicker {:.2} levels  code usage {:.1}%  perplexity {:.0}  FID {}  FVD {}",
                q.psnr, q.psnr_unquantized, q.ssim, q.flicker, q.code_usage * 100.0, q.perplexity,
                q.fid.map_or("-".into(), |v| format!("{v:.1}")), q.fvd.map_or("-".into(), |v| format!("{v:.1}"))
            );
        }
        Ok(())
    }
}
