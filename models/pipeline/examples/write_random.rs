//! Writes a checkpoint folder with random weights, for speed runs of `serve --checkpoint`
//! and `generate --checkpoint` before trained weights exist:
//! `cargo run --release -p dw-pipeline --example write_random -- DIR [tiny|small] [SEED]`.
//! `small` is the shipped architecture (tokenizer `small`: 64x128 -> 8x16 codes of 1024;
//! world model `small` with the default pose vocabularies).

use anyhow::{bail, Context, Result};
use dw_pipeline::{tiny_tokenizer_config, tiny_world_config, write_random_checkpoint, TokenizerConfig, WorldModelConfig};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(dir) = args.first() else { bail!("usage: write_random DIR [tiny|small] [SEED]") };
    let seed: u64 = args.get(2).map(|s| s.parse()).transpose().context("SEED must be an integer")?.unwrap_or(0);
    let (tok, world) = match args.get(1).map(String::as_str).unwrap_or("small") {
        "tiny" => {
            let tok = tiny_tokenizer_config();
            let world = tiny_world_config(&tok);
            (tok, world)
        }
        "small" => (TokenizerConfig::small(), WorldModelConfig::small()),
        other => bail!("unknown size {other:?} (tiny or small)"),
    };
    write_random_checkpoint(dir.as_ref(), &tok, &world, seed)?;
    let p = dw_pipeline::Pipeline::load(dir, &candle_core::Device::Cpu)?;
    println!("wrote {dir}: {} world-model parameters, checkpoint {}", p.info().world_params, p.hash());
    Ok(())
}
