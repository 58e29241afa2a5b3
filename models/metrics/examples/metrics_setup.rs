//! Runs the weight setup (download + conversion on first use) and prints the manifest.
//!
//! `cargo run --release -p dw-metrics --example metrics_setup [-- CACHE_DIR]`

fn main() -> anyhow::Result<()> {
    let dir = match std::env::args().nth(1) {
        Some(d) => std::path::PathBuf::from(d),
        None => dw_metrics::setup::default_cache_dir()?,
    };
    let t = std::time::Instant::now();
    let paths = dw_metrics::setup::ensure(&dir)?;
    println!("{}", std::fs::read_to_string(&paths.manifest)?);
    println!(
        "inception: {}\ni3d: {}\n({:.1} s)",
        paths.inception.display(),
        paths.i3d.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}
