//! `drivingworld weights FILE...`: what a weights file is and the hashes that pair it
//! with others (a world model names the codes it learned; a decoder fine-tune makes its
//! parent's codes), so scripts need not re-implement them.

use crate::cli::WeightsArgs;
use anyhow::{bail, Context, Result};
use dw_tokenizer::CONFIG_KEY as TOKENIZER_KEY;
use dw_worldmodel::checkpoint::META_KEY as WORLD_KEY;
use dw_motion::META_KEY as MOTION_KEY;
use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(Debug, Serialize)]
struct WeightsInfo {
    file: PathBuf,
    /// `tokenizer`, `world` (the DrivingWorld model), `gpt2` (its baseline) or `motion`.
    kind: String,
    sha256: String,
    /// Tokenizers: whose codes it makes (its own hash, or a decoder fine-tune's parent's).
    #[serde(skip_serializing_if = "Option::is_none")]
    codes_sha256: Option<String>,
    /// Tokenizers: whether it has the temporal layers.
    #[serde(skip_serializing_if = "Option::is_none")]
    temporal: Option<bool>,
    /// World models: the codes it was trained on (a tokenizer's `codes_sha256`).
    #[serde(skip_serializing_if = "Option::is_none")]
    tokenizer_sha256: Option<String>,
    /// World models: training steps behind the weights.
    #[serde(skip_serializing_if = "Option::is_none")]
    step: Option<usize>,
    /// Tokenizers: computed GFLOP to encode and to decode one 64x128 frame.
    #[serde(skip_serializing_if = "Option::is_none")]
    tokenizer_gflop: Option<dw_tokenizer::TokenizerCost>,
    /// World models: computed GFLOP per generated frame at the full context.
    #[serde(skip_serializing_if = "Option::is_none")]
    world_gflop_per_frame: Option<f64>,
    parameters: usize,
    /// Tensor dtypes, e.g. `F16`.
    dtypes: Vec<String>,
    bytes: u64,
}

/// The fields `--field` can print.
const FIELDS: [&str; 7] = ["kind", "sha256", "codes_sha256", "temporal", "tokenizer_sha256", "step", "parameters"];

pub fn run(a: WeightsArgs) -> Result<()> {
    if let Some(f) = &a.field {
        anyhow::ensure!(FIELDS.contains(&f.as_str()), "--field: unknown field `{f}` (known: {})", FIELDS.join(", "));
    }
    let infos = a.files.iter().map(|f| describe(f)).collect::<Result<Vec<_>>>()?;
    match (&a.field, a.json) {
        (Some(field), _) => {
            for info in &infos {
                let v = serde_json::to_value(info)?;
                match v.get(field) {
                    Some(serde_json::Value::String(s)) => println!("{s}"),
                    Some(other) => println!("{other}"),
                    None => bail!("{}: a {} file has no {field}", info.file.display(), info.kind),
                }
            }
        }
        (None, true) => super::print_json(&infos)?,
        (None, false) => infos.iter().for_each(print_info),
    }
    Ok(())
}

fn print_info(i: &WeightsInfo) {
    println!("{}", i.file.display());
    let kind = match i.temporal {
        Some(true) => format!("{} (temporal-aware)", i.kind),
        Some(false) => format!("{} (per-frame)", i.kind),
        None => i.kind.clone(),
    };
    println!("  kind        {kind}");
    println!("  sha256      {}", i.sha256);
    if let Some(c) = &i.codes_sha256 {
        let whose = if c == &i.sha256 { "its own" } else { "its parent's: a decoder fine-tune" };
        println!("  codes       {c} ({whose})");
    }
    if let Some(t) = &i.tokenizer_sha256 {
        println!("  trained on  the codes of tokenizer {t}");
    }
    if let Some(s) = i.step {
        println!("  steps       {s}");
    }
    if let Some(c) = &i.tokenizer_gflop {
        println!("  compute     {:.2} GFLOP to encode a frame, {:.2} to decode one", c.encode_gflop, c.decode_gflop);
    }
    if let Some(g) = i.world_gflop_per_frame {
        println!("  compute     {g:.2} GFLOP per generated frame (full context)");
    }
    println!("  parameters  {:.2} M ({}, {:.1} MB)", i.parameters as f64 / 1e6, i.dtypes.join("/"), i.bytes as f64 / 1e6);
}

/// Reads `file`'s header (checking the whole file is there) and its kind's own metadata.
fn describe(file: &Path) -> Result<WeightsInfo> {
    let bytes = std::fs::read(file).with_context(|| format!("cannot read {}", file.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| anyhow::anyhow!("{} is not a valid safetensors file ({} bytes; truncated or corrupt?): {e}", file.display(), bytes.len()))?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| anyhow::anyhow!("{}: unreadable safetensors header: {e}", file.display()))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let parameters = st.tensors().iter().map(|(_, t)| t.shape().iter().product::<usize>()).sum();
    let mut dtypes: Vec<String> = st.tensors().iter().map(|(_, t)| format!("{:?}", t.dtype())).collect();
    dtypes.sort();
    dtypes.dedup();
    let sha256 = dw_pipeline::sha256_hex(&bytes);
    let mut info = WeightsInfo { file: file.to_path_buf(), kind: String::new(), sha256, codes_sha256: None, temporal: None, tokenizer_sha256: None, step: None, tokenizer_gflop: None, world_gflop_per_frame: None, parameters, dtypes, bytes: bytes.len() as u64 };
    if meta.contains_key(TOKENIZER_KEY) {
        let cfg = dw_tokenizer::read_config(file)?.with_context(|| format!("{}: no tokenizer config", file.display()))?;
        info.kind = "tokenizer".into();
        info.temporal = Some(cfg.temporal);
        info.tokenizer_gflop = Some(dw_tokenizer::TokenizerCost::of(&cfg));
        info.codes_sha256 = Some(dw_pipeline::codes_owner(file, || Ok(info.sha256.clone()))?);
    } else if meta.contains_key(WORLD_KEY) {
        let m = dw_worldmodel::read_meta(file)?;
        info.kind = if m.arch == "gpt2" { "gpt2".into() } else { "world".into() };
        info.tokenizer_sha256 = m.tokenizer_sha256;
        info.step = Some(m.step);
        if m.arch != "gpt2" {
            info.world_gflop_per_frame = Some(dw_worldmodel::cost::drivingworld(&m.model, m.model.context_frames).flops / 1e9);
        }
    } else if meta.contains_key(MOTION_KEY) {
        info.kind = "motion".into();
    } else {
        bail!("{}: not a drivingworld weights file (its metadata names none of {TOKENIZER_KEY}, {WORLD_KEY}, {MOTION_KEY})", file.display());
    }
    Ok(info)
}
