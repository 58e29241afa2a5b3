//! `drivingworld eval tokenizer`: reconstruction quality of tokenizer checkpoints on a
//! held-out split: PSNR, SSIM, temporal flicker and codebook usage, per variant.

use super::batches::frames_tensor;
use super::train::open_split;
use crate::cli::{EvalCommand, EvalTokenizerArgs};
use crate::progress::Progress;
use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor, D};
use image::{Rgb, RgbImage};
use dw_tokenizer::{load_with_stored_config, psnr, psnr_per_frame, ssim, CodeUsage, VideoTokenizer};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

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
#[derive(Debug, Serialize, Deserialize)]
pub struct TokenizerQuality {
    pub checkpoint: PathBuf,
    pub temporal: bool,
    /// Mean per-frame PSNR, dB.
    pub psnr: f64,
    /// The same decoded from the encoder's latents before the codebook: the gap to `psnr`
    /// is what quantization costs, the rest is the autoencoder's.
    pub psnr_unquantized: f64,
    /// Mean PSNR of the top, middle and bottom third of each frame (sky and horizon, the
    /// middle distance, the road near the car): where the error lies.
    pub psnr_bands: [f64; 3],
    /// Mean PSNR at each position in the clip: frame 0 is encoded and decoded with no
    /// history, frames from the temporal window's last on with the whole window.
    #[serde(default)]
    pub psnr_by_frame: Vec<f64>,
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
    /// The first clip: its frames and their reconstructions (for `--save`).
    #[serde(skip)]
    pub first_clip: Option<(Vec<RgbImage>, Vec<RgbImage>)>,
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
    let mut bands = [0.0; 3];
    let mut by_frame = vec![0.0; frames];
    let mut first_clip = None;
    let (mut originals, mut recons) = (Vec::new(), Vec::new());
    for c in 0..clips {
        let clip = split.read_window(c, 0, frames)?;
        let x = frames_tensor(std::slice::from_ref(&clip), device)?;
        let enc = model.encode(&x)?;
        let recon = model.decode_codes(&enc.codes)?.clamp(-1.0, 1.0)?;
        usage.add(&enc.codes)?;
        // Per frame of the one clip (batch 1); their mean is the clip's PSNR.
        let frame_psnr = psnr_per_frame(&recon, &x)?;
        p += frame_psnr.iter().sum::<f64>() / frame_psnr.len() as f64;
        by_frame.iter_mut().zip(&frame_psnr).for_each(|(sum, v)| *sum += v);
        let h = x.dim(D::Minus2)?;
        for (k, band) in bands.iter_mut().enumerate() {
            let (from, to) = (k * h / 3, (k + 1) * h / 3);
            let part = |t: &Tensor| t.narrow(D::Minus2, from, to - from)?.contiguous();
            *band += psnr(&part(&recon)?, &part(&x)?)?;
        }
        if c == 0 {
            first_clip = Some((clip.frames.clone(), dw_pipeline::tensor_to_frames(&recon.squeeze(0)?)?));
        }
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
        psnr_bands: bands.map(|b| b / n),
        psnr_by_frame: by_frame.iter().map(|b| b / n).collect(),
        first_clip,
        ssim: s / n,
        flicker: f / n,
        code_usage: usage.usage_fraction(),
        perplexity: usage.perplexity(),
    })
}

/// Frames of the montage `--save` writes: enough to see flicker, few enough to look at.
const MONTAGE_FRAMES: usize = 8;

/// Original frames over their reconstructions over the error (|difference| x 4, grey),
/// one column per frame.
fn montage(originals: &[RgbImage], recons: &[RgbImage]) -> RgbImage {
    let n = originals.len().min(recons.len()).min(MONTAGE_FRAMES);
    let (w, h) = originals.first().map_or((0, 0), |f| f.dimensions());
    let mut out = RgbImage::new(w * n as u32, h * 3);
    for (k, (o, r)) in originals.iter().zip(recons).take(n).enumerate() {
        let x0 = k as u32 * w;
        for (x, y, po) in o.enumerate_pixels() {
            let pr = r.get_pixel(x, y);
            let err = (0..3).map(|c| (po[c] as i32 - pr[c] as i32).unsigned_abs()).max().unwrap_or(0);
            out.put_pixel(x0 + x, y, *po);
            out.put_pixel(x0 + x, h + y, *pr);
            let e = (err * 4).min(255) as u8;
            out.put_pixel(x0 + x, 2 * h + y, Rgb([e, e, e]));
        }
    }
    out
}

/// Writes `DIR/PREFIXNAME.png`, the first clip's [`montage`] per variant; returns the file names.
pub fn save_montages(dir: &Path, prefix: &str, variants: &BTreeMap<String, TokenizerQuality>) -> Result<Vec<String>> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut written = Vec::new();
    for (name, q) in variants {
        if let Some((o, r)) = &q.first_clip {
            let file = format!("{prefix}{name}.png");
            let path = dir.join(&file);
            montage(o, r).save(&path).with_context(|| format!("cannot write {}", path.display()))?;
            eprintln!("wrote {} (originals, reconstructions, error x 4)", path.display());
            written.push(file);
        }
    }
    Ok(written)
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
    // Every model is loaded and named before any is measured: two under one name would
    // leave one report, so that is refused before the work starts.
    let mut models = Vec::with_capacity(a.checkpoint.len());
    for spec in &a.checkpoint {
        let (name, path) = match spec.split_once('=') {
            Some((n, p)) => (Some(n.to_string()), PathBuf::from(p)),
            None => (None, PathBuf::from(spec)),
        };
        let model = load_with_stored_config(&path, &device).with_context(|| format!("loading tokenizer {}", path.display()))?;
        let name = name.unwrap_or_else(|| if model.config().temporal { "temporal".into() } else { "per_frame".into() });
        if models.iter().any(|(n, _, _)| *n == name) {
            bail!("two --checkpoint tokenizers are named `{name}`: name each, as --checkpoint NAME=PATH (e.g. --checkpoint new={})", path.display());
        }
        models.push((name, path, model));
    }
    let mut variants = BTreeMap::new();
    let bar = Progress::new((clips * models.len()) as u64, "clips");
    for (name, path, model) in models {
        let q = quality(&model, path, &split, clips, frames, a.distribution, &device, &bar)?;
        variants.insert(name, q);
    }
    bar.finish();
    if let Some(dir) = &a.save {
        save_montages(dir, "", &variants).context("--save")?;
    }
    let report = Report { split: a.split.clone(), clips, frames_per_clip: frames, variants };
    if a.json {
        super::print_json(&report)
    } else {
        println!("tokenizer quality on {} clips x {} frames of `{}`:", clips, frames, a.split);
        for (name, q) in &report.variants {
            println!(
                "  {name:<10} PSNR {:.2} dB (unquantized {:.2}; top / middle / bottom third {:.2} / {:.2} / {:.2})  SSIM {:.4}  flicker {:.2} levels  code usage {:.1}%  perplexity {:.0}  FID {}  FVD {}",
                q.psnr, q.psnr_unquantized, q.psnr_bands[0], q.psnr_bands[1], q.psnr_bands[2], q.ssim, q.flicker, q.code_usage * 100.0, q.perplexity,
                q.fid.map_or("-".into(), |v| format!("{v:.1}")), q.fvd.map_or("-".into(), |v| format!("{v:.1}"))
            );
            let by_frame: Vec<String> = q.psnr_by_frame.iter().map(|p| format!("{p:.2}")).collect();
            println!("  {:<10} PSNR by frame of the clip (frame 0 has no history): {}", "", by_frame.join(" "));
        }
        Ok(())
    }
}
