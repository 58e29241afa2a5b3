//! The temporal-aware VQ video tokenizer of DrivingWorld (arXiv 2412.19505, sec. 3.2)
//! in candle: model, losses, one training step, checkpoints and a throughput helper.

pub mod bench;
mod checkpoint;
mod config;
mod loss;
mod model;
mod ops;
mod params;
mod train;
mod usage;
#[cfg(test)]
mod testutil;

pub use checkpoint::{expected_tensors, load, load_with_stored_config, parameter_count, read_config, save_tensors, save_varmap};
pub use config::TokenizerConfig;
pub use loss::{charbonnier, psnr, ssim, LossConfig, LossValues, TokenizerLoss};
pub use model::{Encoded, TrainOutput, VideoTokenizer};
pub use params::seeded_var_builder;
pub use train::{StepStats, TrainConfig, Trainer};
pub use usage::CodeUsage;

#[cfg(test)]
mod probe {
    use super::*;
    #[test]
    #[ignore]
    fn probe_presets() -> anyhow::Result<()> {
        for name in ["tiny", "small", "paper"] {
            println!("{name}: {}", bench::describe(&TokenizerConfig::preset(name)?)?);
        }
        let cfg = TokenizerConfig::small();
        println!("small train step 2x4: {:.0} ms", bench::train_step_ms(&cfg, 2, 4, 3)?);
        let tr = Trainer::new(&cfg, &TrainConfig::default(), &candle_core::Device::Cpu)?;
        let t = bench::throughput(tr.model(), 2, 4, 3)?;
        println!("small encode {:.1} fps, decode {:.1} fps", t.encode_fps, t.decode_fps);
        Ok(())
    }
}
