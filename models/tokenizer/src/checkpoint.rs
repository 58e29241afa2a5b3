//! Tokenizer weights on disk: one safetensors file whose metadata holds the config JSON.
//! Loading validates the file, the config and every tensor shape before building.

use crate::config::TokenizerConfig;
use crate::model::VideoTokenizer;
use crate::params::ShapeRecorder;
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::{VarBuilder, VarMap};
use std::collections::HashMap;
use std::path::Path;

/// Metadata key of the config JSON.
pub const CONFIG_KEY: &str = "dw_tokenizer_config";
/// Metadata key of a decoder fine-tune's parent: the hex SHA-256 of the tokenizer whose
/// encoder and codebook it kept, so whose codes it reads and writes.
const CODES_OF_KEY: &str = "dw_tokenizer_codes_of";

/// Names and shapes of every tensor of a model with this config, sorted by name,
/// without allocating any weights.
pub fn expected_tensors(cfg: &TokenizerConfig) -> Result<Vec<(String, Shape)>> {
    let rec = ShapeRecorder::default();
    VideoTokenizer::new(cfg, rec.var_builder())?;
    Ok(rec.take())
}

/// Total number of parameters of a model with this config.
pub fn parameter_count(cfg: &TokenizerConfig) -> Result<usize> {
    Ok(expected_tensors(cfg)?.iter().map(|(_, s)| s.elem_count()).sum())
}

/// Saves `tensors` with the config in the metadata, converted to `dtype` (F16 halves the
/// size of a shipped model; training checkpoints stay F32). `codes_of` names the tokenizer
/// whose codes these weights share (a decoder fine-tune's parent), see [`read_codes_of`].
pub fn save_tensors(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
    cfg: &TokenizerConfig,
    dtype: DType,
    codes_of: Option<&str>,
) -> Result<()> {
    let mut converted = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        converted.push((name.clone(), t.to_dtype(dtype)?));
    }
    converted.sort_by(|a, b| a.0.cmp(&b.0));
    let mut meta = HashMap::from([(CONFIG_KEY.to_string(), serde_json::to_string(cfg)?)]);
    if let Some(parent) = codes_of {
        meta.insert(CODES_OF_KEY.to_string(), parent.to_string());
    }
    safetensors::serialize_to_file(converted, Some(meta), path)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Saves the variables of a `VarMap` (what a trainer holds), see `save_tensors`.
pub fn save_varmap(path: &Path, varmap: &VarMap, cfg: &TokenizerConfig, dtype: DType, codes_of: Option<&str>) -> Result<()> {
    let data = varmap.data().lock().map_err(|_| anyhow::anyhow!("varmap lock poisoned"))?;
    let tensors: HashMap<String, Tensor> = data.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
    drop(data);
    save_tensors(path, &tensors, cfg, dtype, codes_of)
}

/// A checkpoint's bytes, parsed: the tensors and the stored config (if any).
struct Checkpoint {
    tensors: HashMap<String, Tensor>,
    config: Option<TokenizerConfig>,
    codes_of: Option<String>,
}

fn read_checkpoint(path: &Path, device: &Device) -> Result<Checkpoint> {
    let bytes = std::fs::read(path).with_context(|| format!("reading tokenizer checkpoint {}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| {
        anyhow::anyhow!(
            "{} is not a valid safetensors file ({} bytes; truncated or corrupt?): {e}",
            path.display(),
            bytes.len()
        )
    })?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: unreadable safetensors header: {e}", path.display()))?;
    drop(st);
    let codes_of = meta.metadata().as_ref().and_then(|m| m.get(CODES_OF_KEY)).cloned();
    if let Some(c) = codes_of.as_deref().filter(|c| c.len() != 64 || !c.bytes().all(|b| b.is_ascii_hexdigit())) {
        bail!("{}: {CODES_OF_KEY} should be a hex SHA-256, got {c:?}", path.display());
    }
    let config = match meta.metadata().as_ref().and_then(|m| m.get(CONFIG_KEY)) {
        Some(json) => Some(
            serde_json::from_str(json).with_context(|| format!("{}: the stored tokenizer config is invalid", path.display()))?,
        ),
        None => None,
    };
    let tensors = candle_core::safetensors::load_buffer(&bytes, device)
        .with_context(|| format!("{}: could not read the tensors", path.display()))?;
    Ok(Checkpoint { tensors, config, codes_of })
}

/// The config stored in a checkpoint, if it has one.
pub fn read_config(path: &Path) -> Result<Option<TokenizerConfig>> {
    Ok(read_checkpoint(path, &Device::Cpu)?.config)
}

/// The tokenizer whose codes a checkpoint shares, when it is a decoder fine-tune (its
/// encoder and codebook are that tokenizer's, bit for bit): a world model trained on the
/// parent's codes reads this one's. `None` for a tokenizer trained whole.
pub fn read_codes_of(path: &Path) -> Result<Option<String>> {
    Ok(read_checkpoint(path, &Device::Cpu)?.codes_of)
}

/// Lists every way `tensors` fails to fit `cfg`: missing, unexpected, wrong shape.
fn validate_tensors(tensors: &HashMap<String, Tensor>, cfg: &TokenizerConfig) -> Result<Vec<String>> {
    let expected = expected_tensors(cfg)?;
    let mut problems = Vec::new();
    for (name, shape) in &expected {
        match tensors.get(name) {
            None => problems.push(format!("missing tensor {name} {:?}", shape.dims())),
            Some(t) if t.shape() != shape => {
                problems.push(format!("tensor {name} has shape {:?}, the config needs {:?}", t.dims(), shape.dims()))
            }
            Some(_) => {}
        }
    }
    let known: std::collections::HashSet<&str> = expected.iter().map(|(n, _)| n.as_str()).collect();
    let mut extra: Vec<&String> = tensors.keys().filter(|k| !known.contains(k.as_str())).collect();
    extra.sort();
    problems.extend(extra.into_iter().map(|n| format!("unexpected tensor {n}")));
    Ok(problems)
}

/// Loads a tokenizer for `cfg` from `path`, computing in f32 (weights saved in f16 are
/// widened). Fails, naming the problem, on a file that is not valid safetensors, a stored
/// config that differs from `cfg`, or tensors that do not fit `cfg`.
pub fn load(path: &Path, cfg: &TokenizerConfig, device: &Device) -> Result<VideoTokenizer> {
    let tensors = load_tensors(path, cfg, device)?;
    VideoTokenizer::new(cfg, VarBuilder::from_tensors(tensors, DType::F32, device))
}

/// The tensors of a checkpoint, validated against `cfg` (see `load`).
pub(crate) fn load_tensors(path: &Path, cfg: &TokenizerConfig, device: &Device) -> Result<HashMap<String, Tensor>> {
    cfg.validate()?;
    let ckpt = read_checkpoint(path, device)?;
    if let Some(stored) = &ckpt.config {
        let diff = stored.differences(cfg);
        if !diff.is_empty() {
            bail!("{}: checkpoint config does not match: {}", path.display(), diff.join("; "));
        }
    }
    let problems = validate_tensors(&ckpt.tensors, cfg)?;
    if !problems.is_empty() {
        let n = problems.len();
        let shown: Vec<_> = problems.into_iter().take(8).collect();
        bail!("{}: {n} tensor(s) do not fit the config: {}", path.display(), shown.join("; "));
    }
    Ok(ckpt.tensors)
}

/// Loads a tokenizer with the config stored in the checkpoint.
pub fn load_with_stored_config(path: &Path, device: &Device) -> Result<VideoTokenizer> {
    match read_config(path)? {
        Some(cfg) => load(path, &cfg, device),
        None => bail!("{} has no stored tokenizer config; pass one to `load`", path.display()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic;
    use crate::train::{TrainConfig, Trainer};

    fn err_of<T>(r: Result<T>) -> String {
        match r {
            Ok(_) => "no error".into(),
            Err(e) => format!("{e:#}"),
        }
    }

    fn tmp(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("dw-tokenizer-test-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn preset_parameter_counts() -> Result<()> {
        let paper = parameter_count(&TokenizerConfig::paper())?;
        println!("paper {paper}, small {}, wide {}", parameter_count(&TokenizerConfig::small())?, parameter_count(&TokenizerConfig::wide())?);
        // The paper reports a 70M-parameter tokenizer.
        assert!((65_000_000..75_000_000).contains(&paper), "{paper}");
        let small = TokenizerConfig::small();
        assert_eq!((small.latent_hw(), small.num_tokens_per_frame(), small.downsample()), ((8, 16), 128, 8));
        assert!(parameter_count(&small.clone().per_frame())? < parameter_count(&small)?);
        // `wide` widens the convs only: the same tokens, codebook and temporal layers.
        let wide = TokenizerConfig::wide();
        assert_eq!((wide.num_tokens_per_frame(), wide.codebook_size, wide.z_channels), (128, small.codebook_size, small.z_channels));
        let (s, w) = (parameter_count(&small)? as f64, parameter_count(&wide)? as f64);
        assert!(w > 1.8 * s && w < 2.4 * s, "wide {w} against small {s}");
        assert!(TokenizerConfig::preset("huge").is_err());
        Ok(())
    }

    #[test]
    fn roundtrip_in_f32_and_f16() -> Result<()> {
        let cfg = TokenizerConfig::tiny();
        let tr = Trainer::new(&cfg, &TrainConfig::default(), &Device::Cpu)?;
        let x = synthetic::clips(0, 1, 2, 0, (16, 32), &Device::Cpu)?;
        let reference = tr.model().decode_codes(&tr.model().encode(&x)?.codes)?;
        let dir = tmp("roundtrip");
        for (dtype, tol) in [(DType::F32, 0.0), (DType::F16, 5e-2)] {
            let path = dir.join(format!("{dtype:?}.safetensors"));
            tr.export(&path, dtype)?;
            let m = load(&path, &cfg, &Device::Cpu)?;
            let enc = m.encode(&x)?;
            let d = (m.decode_codes(&enc.codes)? - &reference)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            assert!(d <= tol, "{dtype:?}: max difference {d}");
            assert_eq!(read_config(&path)?, Some(cfg.clone()));
            assert!(load_with_stored_config(&path, &Device::Cpu).is_ok());
        }
        Ok(())
    }

    #[test]
    fn bad_checkpoints_are_named() -> Result<()> {
        let cfg = TokenizerConfig::tiny();
        let tr = Trainer::new(&cfg, &TrainConfig::default(), &Device::Cpu)?;
        let dir = tmp("bad");
        let path = dir.join("model.safetensors");
        tr.export(&path, DType::F32)?;

        let other = TokenizerConfig { codebook_size: 32, ..cfg.clone() };
        let e = err_of(load(&path, &other, &Device::Cpu));
        assert!(e.contains("config does not match") && e.contains("codebook_size: checkpoint 64, requested 32"), "{e}");

        // Without stored config, the tensor shapes still catch it.
        let tensors = candle_core::safetensors::load(&path, &Device::Cpu)?;
        let bare = dir.join("bare.safetensors");
        candle_core::safetensors::save(&tensors, &bare)?;
        let e = err_of(load(&bare, &other, &Device::Cpu));
        assert!(e.contains("tensor quantizer.embedding has shape [64, 8], the config needs [32, 8]"), "{e}");
        let e = err_of(load(&bare, &cfg.clone().per_frame(), &Device::Cpu));
        assert!(e.contains("unexpected tensor post_temporal."), "{e}");
        let mut partial = tensors.clone();
        partial.remove("decoder.conv_out.weight");
        candle_core::safetensors::save(&partial, &bare)?;
        let e = err_of(load(&bare, &cfg, &Device::Cpu));
        assert!(e.contains("missing tensor decoder.conv_out.weight [3, 8, 3, 3]"), "{e}");
        assert!(err_of(load_with_stored_config(&bare, &Device::Cpu)).contains("no stored tokenizer config"));

        // A parent named by anything but a SHA-256 is refused, not trusted.
        let odd = dir.join("odd-parent.safetensors");
        save_tensors(&odd, &tensors, &cfg, DType::F32, Some("my-tokenizer"))?;
        let e = err_of(load(&odd, &cfg, &Device::Cpu));
        assert!(e.contains("dw_tokenizer_codes_of should be a hex SHA-256") && e.contains("my-tokenizer"), "{e}");

        let bytes = std::fs::read(&path)?;
        let cut = dir.join("truncated.safetensors");
        std::fs::write(&cut, &bytes[..bytes.len() / 2])?;
        let e = err_of(load(&cut, &cfg, &Device::Cpu));
        assert!(e.contains("truncated.safetensors is not a valid safetensors file") && e.contains("truncated"), "{e}");
        std::fs::write(&cut, b"not a checkpoint")?;
        assert!(err_of(load(&cut, &cfg, &Device::Cpu)).contains("not a valid safetensors file"));
        let e = err_of(load(&dir.join("missing.safetensors"), &cfg, &Device::Cpu));
        assert!(e.contains("reading tokenizer checkpoint") && e.contains("missing.safetensors"), "{e}");
        Ok(())
    }
}
