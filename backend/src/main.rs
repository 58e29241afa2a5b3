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
    match commands::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}
