//! FID / FVD behave as distances on real network features: a set against itself gives 0
//! (within 1e-6 of the covariance traces), and adding noise of growing amplitude to a set
//! moves it monotonically further away (3 levels).

mod common;

use candle_core::Device;
use dw_metrics::{frechet_distance, frechet_terms, i3d::I3d, inception::InceptionV3, EvalOptions, Stats};
use image::RgbImage;

const NOISE: [f32; 3] = [10.0, 30.0, 90.0];

fn trace(s: &Stats) -> f64 {
    (0..s.dim).map(|i| s.cov[i * s.dim + i]).sum()
}

#[test]
fn fid_is_zero_on_itself_and_grows_with_noise() {
    let Some(paths) = common::weights() else { return };
    let net = InceptionV3::load(&paths.inception, &Device::Cpu).expect("load inception");
    let base: Vec<RgbImage> = (0..8).map(|i| common::pattern(64, 128, i, 5 * i)).collect();
    let fa = net.features(&base, 8, &mut |_, _| {}).expect("features");
    let sa = Stats::from_features(&fa).expect("stats");
    let scale = 2.0 * trace(&sa);
    let self_d = frechet_terms(&sa, &sa).expect("fid").distance(); // unclamped
                                                                   // the public entry point, features computed again
    let opts = EvalOptions { batch: 4, ..EvalOptions::default() };
    let mut calls = 0;
    let public_d = dw_metrics::fid(&base, &base, &opts, &mut |_| calls += 1).expect("fid");
    println!("FID self: {self_d:.3e} (public fid(): {public_d:.3e}), 2 tr(S) = {scale:.3}");
    assert!(self_d.abs() <= 1e-6 * scale && public_d <= 1e-6 * scale);
    assert_eq!(calls, 4, "one progress call per batch of 4, two sets of 8");

    let mut prev = 0.0;
    for (k, amp) in NOISE.iter().enumerate() {
        let noisy: Vec<RgbImage> =
            base.iter().enumerate().map(|(i, f)| common::noisy(f, *amp, (k * 100 + i) as u64)).collect();
        let sb = Stats::from_features(&net.features(&noisy, 8, &mut |_, _| {}).expect("features")).expect("stats");
        let d = frechet_distance(&sa, &sb).expect("fid");
        println!("FID at noise amplitude {amp}: {d:.3}");
        assert!(d > prev, "FID {d} at amplitude {amp} is not above {prev}");
        prev = d;
    }
}

#[test]
fn fvd_is_zero_on_itself_and_grows_with_noise() {
    let Some(paths) = common::weights() else { return };
    let net = I3d::load(&paths.i3d, &Device::Cpu).expect("load i3d");
    let base: Vec<Vec<RgbImage>> = (0..5).map(|i| common::clip(16, 64, 128, 7 * i)).collect();
    let fa = net.features(&base, 2, &mut |_, _| {}).expect("features");
    let sa = Stats::from_features(&fa).expect("stats");
    let scale = 2.0 * trace(&sa);
    let self_d = frechet_terms(&sa, &sa).expect("fvd").distance(); // unclamped
    let opts = EvalOptions { batch: 2, ..EvalOptions::default() };
    let public_d = dw_metrics::fvd(&base[..3], &base[..3], &opts, &mut |_| {}).expect("fvd");
    let s3 = Stats::from_features(&dw_metrics::Features { n: 3, dim: fa.dim, data: fa.data[..3 * fa.dim].to_vec() })
        .expect("stats");
    println!("FVD self: {self_d:.3e} (public fvd() on 3 clips: {public_d:.3e}), 2 tr(S) = {scale:.3}");
    assert!(self_d.abs() <= 1e-6 * scale);
    assert!(public_d <= 1e-6 * 2.0 * trace(&s3));

    let mut prev = 0.0;
    for (k, amp) in NOISE.iter().enumerate() {
        let noisy: Vec<Vec<RgbImage>> = base
            .iter()
            .enumerate()
            .map(|(i, c)| {
                c.iter().enumerate().map(|(t, f)| common::noisy(f, *amp, (k * 1000 + i * 20 + t) as u64)).collect()
            })
            .collect();
        let sb = Stats::from_features(&net.features(&noisy, 2, &mut |_, _| {}).expect("features")).expect("stats");
        let d = frechet_distance(&sa, &sb).expect("fvd");
        println!("FVD at noise amplitude {amp}: {d:.3}");
        assert!(d > prev, "FVD {d} at amplitude {amp} is not above {prev}");
        prev = d;
    }
}
