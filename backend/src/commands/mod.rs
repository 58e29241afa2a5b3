//! One module per subcommand family.

mod batches;
mod bench;
mod data;
mod eval;
mod eval_all;
mod eval_world;
mod motion;
mod generate;
mod sim;
mod tokenize;
mod train;
mod train_world;
mod weights;

use crate::cli::{CameraArgs, Cli, Command};
use dw_world::Camera;

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Sim(c) => sim::run(c),
        Command::Data(c) => data::run(c),
        Command::Train(c) => train::run(c),
        Command::Eval(c) => eval::run(c),
        Command::Bench(a) => bench::run(a),
        Command::Serve(a) => crate::server::run(a),
        Command::Generate(a) => generate::run(a),
        Command::Weights(a) => weights::run(a),
    }
}

/// The validated camera the flags describe.
pub(crate) fn camera(a: &CameraArgs) -> anyhow::Result<Camera> {
    let cam = Camera { supersample: a.supersample, ..Camera::with_size(a.height, a.width) };
    cam.validate()?;
    Ok(cam)
}

/// The checks every sampling flag gets: a temperature in 0..=10 and a top-p in (0, 1].
pub(crate) fn check_sampling(temperature: f64, top_p: f64) -> anyhow::Result<()> {
    anyhow::ensure!(temperature.is_finite() && (0.0..=10.0).contains(&temperature), "--temperature must be in 0..=10, got {temperature}");
    anyhow::ensure!(top_p.is_finite() && top_p > 0.0 && top_p <= 1.0, "--top-p must be in (0, 1], got {top_p}");
    Ok(())
}

impl crate::cli::EvalSampling {
    /// The checked sampling these flags ask for, with pose guidance `guidance`.
    pub(crate) fn with_guidance(&self, guidance: f64) -> anyhow::Result<crate::server::generator::Sampling> {
        check_sampling(self.temperature, self.top_p)?;
        Ok(crate::server::generator::Sampling { temperature: self.temperature, top_k: self.top_k, top_p: self.top_p, guidance })
    }
}

/// Print `value` as pretty JSON.
pub(crate) fn print_json<T: serde::Serialize>(value: &T) -> anyhow::Result<()> {
    println!("{}", serde_json::to_string_pretty(value)?);
    Ok(())
}
