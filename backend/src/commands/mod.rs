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

/// Print `value` as pretty JSON.
pub(crate) fn print_json<T: serde::Serialize>(value: &T) -> anyhow::Result<()> {
    println!("{}", serde_json::to_string_pretty(value)?);
    Ok(())
}
