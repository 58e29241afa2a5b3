//! Unit checks of paper formulas and small pieces.

use candle_core::{DType, Device};

use crate::attention::{balanced_bias, fusion_bias, fusion_key_modalities, internal_bias, internal_key_modalities};
use crate::config::WorldModelConfig;

#[test]
fn balanced_bias_follows_eq6() {
    let cfg = WorldModelConfig::small();
    let n = cfg.image_tokens() as f32;
    let fusion = balanced_bias(&fusion_key_modalities(&cfg));
    // m = 3 modalities (phi, v, image) with 1, 1 and n keys.
    assert!((fusion[0] - 1.0 / 3.0).abs() < 1e-7 && (fusion[1] - 1.0 / 3.0).abs() < 1e-7);
    assert!(fusion[2..].iter().all(|&b| (b - 1.0 / (3.0 * n)).abs() < 1e-9));
    // Internal frame: key j carries token j-1; [sos] has no modality, n-1 image keys.
    let internal = balanced_bias(&internal_key_modalities(&cfg));
    assert_eq!(internal[0], 0.0);
    assert!((internal[1] - 1.0 / 3.0).abs() < 1e-7 && (internal[2] - 1.0 / 3.0).abs() < 1e-7);
    assert!(internal[3..].iter().all(|&b| (b - 1.0 / (3.0 * (n - 1.0))).abs() < 1e-9));
}

#[test]
fn bias_tensors_are_switchable() {
    let on = WorldModelConfig::tiny();
    let off = WorldModelConfig { balanced_attention: false, ..on.clone() };
    let f_on = fusion_bias(&on, DType::F32, &Device::Cpu).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let f_off = fusion_bias(&off, DType::F32, &Device::Cpu).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(f_on[0] > 0.0 && f_off.iter().all(|&b| b == 0.0));
    // The internal bias is causal either way.
    let s = on.frame_tokens();
    let i_off = internal_bias(&off, DType::F32, &Device::Cpu).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for q in 0..s {
        for k in 0..s {
            let v = i_off[q * s + k];
            assert_eq!(v == f32::NEG_INFINITY, k > q, "mask at ({q}, {k})");
        }
    }
}

#[test]
fn temporal_ring_distances() {
    let cfg = WorldModelConfig::tiny();
    let mut cache = crate::cache::TemporalCache::new(&cfg, 1, 3, DType::F32, &Device::Cpu).unwrap();
    // Frames 0, 1 held: the query frame 1 sits in slot 1.
    cache.advance(1);
    assert_eq!(cache.distances(1), vec![1, 0]);
    cache.advance(1);
    assert_eq!(cache.distances(2), vec![2, 1, 0]);
    cache.advance(1);
    // Frame 3 overwrites slot 0 (frame 0): slots hold 3, 1, 2.
    assert_eq!(cache.distances(3), vec![0, 2, 1]);
    cache.advance(1);
    assert_eq!(cache.distances(4), vec![1, 0, 2]);
    assert_eq!(cache.len(), 3);
}
