//! The GPT-2 baseline: cached generation reproduces the uncached forward, its attention is
//! causal over the flattened frames, and its KV cache grows with the context (Fig. 6).

mod common;

use candle_core::Tensor;
use dw_worldmodel::{AttentionKind, AttentionRequest, FrameTokens, Head, PoseTokens};

#[test]
fn cached_generation_matches_uncached_logits() {
    let (cfg, model) = common::tiny_gpt2();
    let tokens = common::tokens(&cfg, 2, 4, 5);
    let reference = model.logits(&tokens).unwrap();
    for follow in [false, true] {
        let mut stream = model.start(&tokens.narrow(1, 0, 2).unwrap(), 4).unwrap();
        for k in 2..4 {
            let rows: Vec<Vec<u32>> = tokens.get_on_dim(1, k).unwrap().to_vec2::<u32>().unwrap();
            let poses: Vec<PoseTokens> = rows.iter().map(|r| PoseTokens { phi: r[0], v: r[1] }).collect();
            let mut worst = 0f32;
            let mut choose = |slot: usize, logits: &Tensor| {
                let want = match slot {
                    0 => reference.phi.get_on_dim(1, k - 1).unwrap(),
                    1 => reference.v.get_on_dim(1, k - 1).unwrap(),
                    j => reference.image.get_on_dim(1, k - 1).unwrap().get_on_dim(1, j - 2).unwrap(),
                };
                worst = worst.max(common::max_diff(logits, &want));
                Ok(rows.iter().map(|r| r[slot]).collect())
            };
            let frames: Vec<FrameTokens> = model.next_frame(&mut stream, follow.then_some(poses.as_slice()), &mut choose).unwrap();
            assert_eq!(frames[1].to_row(), rows[1]);
            assert!(worst < 1e-4, "GPT-2 cached vs uncached logits differ by {worst}");
        }
    }
}

#[test]
fn full_attention_matrix_is_causal_and_cache_grows_with_context() {
    let (cfg, model) = common::tiny_gpt2();
    let s = cfg.frame_tokens();
    let tokens = common::tokens(&cfg, 1, 3, 2);
    let w = model.attention(&tokens, AttentionRequest { kind: AttentionKind::Gpt2, layer: 2, head: Head::Index(1) }).unwrap();
    assert_eq!(w.dims(), &[1, 3 * s, 3 * s]);
    let w = w.get(0).unwrap().to_vec2::<f32>().unwrap();
    for (i, row) in w.iter().enumerate() {
        assert!(row[i + 1..].iter().all(|&x| x == 0.0));
        assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-4);
    }
    assert!(model.attention(&tokens, AttentionRequest { kind: AttentionKind::Fusion, layer: 0, head: Head::Index(0) }).is_err());
    let bytes: Vec<usize> = (1..4)
        .map(|c| model.start(&common::tokens(&cfg, 1, c, 1), c + 1).unwrap().cache().used_bytes())
        .collect();
    assert!(bytes[0] > 0 && bytes[1] == 2 * bytes[0] && bytes[2] == 3 * bytes[0], "{bytes:?}");
}
