//! The bench helpers run end to end on the tiny config (no timing is asserted).

use candle_core::Device;
use dw_worldmodel::bench::{run_bench, BenchOptions};
use dw_worldmodel::WorldModelConfig;

#[test]
fn run_bench_reports_every_section() {
    let cfg = WorldModelConfig::tiny();
    let opts = BenchOptions { train_batch: 1, train_steps: 1, rollout_frames: 3, threads: vec![1], contexts: vec![1, 3], gpt2_train: true };
    let report = run_bench(&cfg, &opts, None, &Device::Cpu).unwrap();
    assert_eq!(report.train.params, cfg.param_count().total);
    assert!(report.gpt2_train.is_some());
    assert_eq!(report.rollouts.len(), 2);
    assert_eq!((report.rollouts[0].branches, report.rollouts[1].branches), (1, 2));
    assert_eq!(report.sweep.iter().map(|p| p.context).collect::<Vec<_>>(), vec![1, 3]);
    // The temporal ring grows with the window; the GPT-2 cache with every context token.
    assert!(report.sweep[1].ours_cache_bytes > report.sweep[0].ours_cache_bytes);
    assert!(report.sweep[1].gpt2_cache_bytes > report.sweep[0].gpt2_cache_bytes);
    assert!(serde_json::to_string(&report).unwrap().contains("sweep"));
    // One stream's arithmetic rate against the matmul peak, at each thread count measured.
    assert_eq!(report.compute.len(), 1);
    let c = report.compute[0];
    assert_eq!((c.threads, c.frames_per_s), (report.rollouts[0].threads, report.rollouts[0].frames_per_s));
    assert_eq!(c.gflop_per_frame, dw_worldmodel::cost::drivingworld(&cfg, cfg.context_frames).flops / 1e9);
    assert!(c.peak_gflops > 0.0 && c.gflops > 0.0, "{c:?}");
    assert!((c.gflops - c.gflop_per_frame * c.frames_per_s).abs() < 1e-9 && (c.share_of_peak - c.gflops / c.peak_gflops).abs() < 1e-12);
}
