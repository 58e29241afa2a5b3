//! `drivingworld`: the one binary. It parses arguments and dispatches; the work lives
//! in the `dw-*` crates and in `commands/`.

mod cli;
mod commands;
mod plot;
mod progress;

// The explorer server is the package's library; the binary uses it from there.
use drivingworld as server;

use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    // The explorer overlaps decoding with sampling (dw_pipeline::stage_threads); before any
    // thread pool starts, size candle's matmuls to one stage unless the user chose.
    if matches!(args.command, cli::Command::Serve(_)) && std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", dw_pipeline::stage_threads().to_string());
    }
    match commands::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}
