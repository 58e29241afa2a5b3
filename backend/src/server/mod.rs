//! The explorer server (`drivingworld serve`).

use anyhow::Result;
use clap::Args;

/// Arguments of `drivingworld serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub addr: String,
}

pub fn run(_a: ServeArgs) -> Result<()> {
    anyhow::bail!("the explorer server is not built yet")
}
