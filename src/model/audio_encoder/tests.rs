use super::*;
use crate::tensor_util::rel_l2;
use candle_nn::VarMap;

fn tiny_cfg(n_window: usize) -> AudioConfig {
    AudioConfig {
        num_mel_bins: 16,
        encoder_layers: 2,
        encoder_attention_heads: 4,
        encoder_ffn_dim: 48,
        d_model: 32,
        n_window,
        output_dim: 24,
        ..AudioConfig::default()
    }
}

/// An encoder with random weights (the VarMap's init hints) plus the map, to read weights back.
fn random_encoder(cfg: &AudioConfig) -> (AudioEncoder, VarMap) {
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    (AudioEncoder::new(cfg, vb).unwrap(), map)
}

fn features(n_mels: usize, frames: usize, seed: u64) -> Tensor {
    let mut state = seed;
    let data: Vec<f32> = (0..n_mels * frames)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(data, (n_mels, frames), &Device::Cpu).unwrap()
}

/// The reference's structure written out naively: every chunk through the stem alone, then the
/// layers over all rows with a block-diagonal mask, then pooling over all rows.
fn naive(enc: &AudioEncoder, map: &VarMap, cfg: &AudioConfig, x: &Tensor) -> Tensor {
    let w = |name: &str| map.data().lock().unwrap()[name].as_tensor().clone();
    let frames = x.dim(1).unwrap();
    let cl = 2 * cfg.n_window;
    let mut rows = Vec::new();
    let mut chunk_of_row = Vec::new();
    for (c, start) in (0..frames).step_by(cl).enumerate() {
        let len = cl.min(frames - start);
        let h = enc
            .stem(&x.narrow(1, start, len).unwrap().unsqueeze(0).unwrap())
            .unwrap();
        let h = h.squeeze(0).unwrap();
        chunk_of_row.extend(std::iter::repeat_n(c, h.dim(0).unwrap()));
        rows.push(h);
    }
    let mut h = Tensor::cat(&rows, 0).unwrap();
    let n = h.dim(0).unwrap();
    let mask: Vec<f32> = (0..n * n)
        .map(|i| {
            if chunk_of_row[i / n] == chunk_of_row[i % n] {
                0.0
            } else {
                f32::NEG_INFINITY
            }
        })
        .collect();
    let mask = Tensor::from_vec(mask, (n, n), &Device::Cpu).unwrap();
    let (heads, hd) = (cfg.encoder_attention_heads, cfg.head_dim());
    let lin = |x: &Tensor, p: &str, bias: bool| {
        let y = x.matmul(&w(&format!("{p}.weight")).t().unwrap()).unwrap();
        if bias {
            y.broadcast_add(&w(&format!("{p}.bias"))).unwrap()
        } else {
            y
        }
    };
    let ln = |x: &Tensor, p: &str| {
        candle_nn::ops::layer_norm(
            x,
            &w(&format!("{p}.weight")),
            &w(&format!("{p}.bias")),
            1e-5,
        )
        .unwrap()
    };
    for l in 0..cfg.encoder_layers {
        let p = format!("layers.{l}");
        let a = ln(&h, &format!("{p}.self_attn_layer_norm"));
        let split = |t: Tensor| {
            t.reshape((n, heads, hd))
                .unwrap()
                .transpose(0, 1)
                .unwrap()
                .contiguous()
                .unwrap()
        };
        let q = split(lin(&a, &format!("{p}.self_attn.q_proj"), true));
        let k = split(lin(&a, &format!("{p}.self_attn.k_proj"), false));
        let v = split(lin(&a, &format!("{p}.self_attn.v_proj"), true));
        let s = (q.matmul(&k.t().unwrap()).unwrap() / (hd as f64).sqrt()).unwrap();
        let s = s.broadcast_add(&mask).unwrap();
        let o = candle_nn::ops::softmax_last_dim(&s)
            .unwrap()
            .matmul(&v)
            .unwrap();
        let o = o
            .transpose(0, 1)
            .unwrap()
            .reshape((n, cfg.d_model))
            .unwrap();
        h = (h + lin(&o, &format!("{p}.self_attn.out_proj"), true)).unwrap();
        let f = ln(&h, &format!("{p}.final_layer_norm"));
        let f = lin(
            &lin(&f, &format!("{p}.fc1"), true).gelu_erf().unwrap(),
            &format!("{p}.fc2"),
            true,
        );
        h = (h + f).unwrap();
    }
    let pairs = n / 2;
    let idx: Vec<u32> = (0..pairs as u32).map(|i| 2 * i).collect();
    let even = h
        .index_select(&Tensor::new(idx.as_slice(), &Device::Cpu).unwrap(), 0)
        .unwrap();
    let idx: Vec<u32> = (0..pairs as u32).map(|i| 2 * i + 1).collect();
    let odd = h
        .index_select(&Tensor::new(idx.as_slice(), &Device::Cpu).unwrap(), 0)
        .unwrap();
    let pooled = ((even + odd).unwrap() / 2.0).unwrap();
    lin(&ln(&pooled, "ln_post"), "proj", true)
}

#[test]
fn batched_chunks_equal_the_naive_block_diagonal_encoder() {
    // Even and odd n_window (odd: pooling pairs straddle chunks), full-only and partial tails,
    // a tail of one frame, and a single short chunk.
    for (n_window, frames) in [
        (4usize, 8usize),
        (4, 21),
        (4, 17),
        (5, 33),
        (5, 7),
        (3, 1),
        (3, 2),
    ] {
        let cfg = tiny_cfg(n_window);
        let (enc, map) = random_encoder(&cfg);
        let x = features(cfg.num_mel_bins, frames, frames as u64);
        let got = enc.forward(&x).unwrap();
        assert_eq!(
            got.dims(),
            &[output_len(frames), cfg.output_dim],
            "n_window {n_window}, F {frames}"
        );
        if output_len(frames) == 0 {
            continue;
        }
        let want = naive(&enc, &map, &cfg, &x);
        let err = rel_l2(&got, &want).unwrap();
        assert!(err < 1e-5, "n_window {n_window}, F {frames}: rel L2 {err}");
    }
}

#[test]
fn attention_does_not_leak_across_chunks() {
    let cfg = tiny_cfg(4);
    let (enc, _) = random_encoder(&cfg);
    let a = features(16, 8, 1);
    let b = features(16, 8, 2);
    let b2 = features(16, 8, 3);
    let ab = enc.forward(&Tensor::cat(&[&a, &b], 1).unwrap()).unwrap();
    let ab2 = enc.forward(&Tensor::cat(&[&a, &b2], 1).unwrap()).unwrap();
    // The first chunk's 2 output rows do not depend on the second chunk.
    let err = rel_l2(&ab.narrow(0, 0, 2).unwrap(), &ab2.narrow(0, 0, 2).unwrap()).unwrap();
    assert!(err < 1e-6, "{err}");
    assert!(rel_l2(&ab.narrow(0, 2, 2).unwrap(), &ab2.narrow(0, 2, 2).unwrap()).unwrap() > 1e-3);
}

#[test]
fn a_batch_equals_audios_one_by_one() {
    let cfg = tiny_cfg(5);
    let (enc, _) = random_encoder(&cfg);
    let clips = [features(16, 23, 7), features(16, 10, 8), features(16, 3, 9)];
    let batch = enc.forward_batch(&clips).unwrap();
    for (clip, got) in clips.iter().zip(&batch) {
        let want = enc.forward(clip).unwrap();
        assert!(rel_l2(got, &want).unwrap() < 1e-6);
    }
}

#[test]
fn chunk_api_composes_to_the_whole() {
    let cfg = tiny_cfg(4);
    let (enc, _) = random_encoder(&cfg);
    let x = features(16, 19, 4);
    let hidden: Vec<Tensor> = [(0, 8), (8, 8), (16, 3)]
        .iter()
        .map(|&(s, n)| enc.encode_chunk(&x.narrow(1, s, n).unwrap()).unwrap())
        .collect();
    let got = enc.project(&Tensor::cat(&hidden, 0).unwrap()).unwrap();
    assert!(rel_l2(&got, &enc.forward(&x).unwrap()).unwrap() < 1e-6);
    let err = enc
        .encode_chunk(&features(16, 9, 1))
        .expect_err("9 > 2·n_window frames")
        .to_string();
    assert!(err.contains("at most 8 frames"), "{err}");
}

#[test]
fn output_lengths_match_the_reference_formula() {
    // _get_feat_extract_output_lengths with Python floor division.
    let reference = |f: i64| {
        let a = (f - 1).div_euclid(2) + 1;
        ((a - 2).div_euclid(2) + 1) as usize
    };
    for f in 0..2_000usize {
        assert_eq!(output_len(f), reference(f as i64), "F = {f}");
    }
    assert_eq!(output_len(531), 133);
    assert_eq!(output_len(6008), 1502);
    assert_eq!(output_len(30_000), 7_500);
}

#[test]
fn bad_inputs_and_configs_are_named() {
    let cfg = tiny_cfg(4);
    let (enc, _) = random_encoder(&cfg);
    let err = enc.forward(&features(80, 10, 1)).unwrap_err().to_string();
    assert!(err.contains("[16, frames"), "{err}");
    let err = enc.forward(&features(16, 0, 1)).unwrap_err().to_string();
    assert!(err.contains("frames ≥ 1"), "{err}");
    let vb = VarBuilder::zeros(DType::F32, &Device::Cpu);
    let heads = AudioConfig {
        encoder_attention_heads: 5,
        ..tiny_cfg(4)
    };
    let err = AudioEncoder::new(&heads, vb.clone())
        .err()
        .expect("5 heads do not divide 32")
        .to_string();
    assert!(err.contains("encoder_attention_heads"), "{err}");
    let window = AudioConfig {
        n_window: 2000,
        ..tiny_cfg(4)
    };
    let err = AudioEncoder::new(&window, vb.clone())
        .err()
        .expect("n_window too large")
        .to_string();
    assert!(err.contains("max_source_positions"), "{err}");
    let act = AudioConfig {
        activation_function: "snake".into(),
        ..tiny_cfg(4)
    };
    let err = AudioEncoder::new(&act, vb)
        .err()
        .expect("unknown activation")
        .to_string();
    assert!(err.contains("snake"), "{err}");
}

/// Issue 13: the tower's parser took candle's serde names (`swiglu`, `hardswish`, `newgelu`, …) that
/// the config check refuses, so a config built past that check failed only at the first forward.
#[test]
fn the_tower_accepts_exactly_the_names_the_config_check_accepts() {
    let vb = VarBuilder::zeros(DType::F32, &Device::Cpu);
    for name in [
        "swiglu",
        "hardswish",
        "hardsigmoid",
        "newgelu",
        "gelupytorchtanh",
    ] {
        assert!(crate::config::parse_activation(name).is_err(), "{name}");
        let cfg = AudioConfig {
            activation_function: name.into(),
            ..tiny_cfg(4)
        };
        let err = AudioEncoder::new(&cfg, vb.clone())
            .err()
            .map(|e| e.to_string())
            .unwrap_or_else(|| panic!("{name:?} must be refused when the tower is built"));
        assert!(
            err.contains("audio_config.activation_function") && err.contains(name),
            "{err}"
        );
    }
    // The names both accept mean the same function: "gelu" is the exact erf form (transformers'
    // ACT2FN["gelu"] = GELUActivation), the tanh forms are the tanh approximation.
    for (name, expected) in [
        ("gelu", Activation::Gelu),
        ("gelu_new", Activation::NewGelu),
        ("gelu_pytorch_tanh", Activation::NewGelu),
        ("relu", Activation::Relu),
        ("silu", Activation::Silu),
    ] {
        assert_eq!(parse_activation(name).ok(), Some(expected), "{name}");
        assert_eq!(crate::config::parse_activation(name).ok(), Some(expected));
    }
}

#[test]
fn missing_weights_name_the_tensor() {
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
    AudioEncoder::new(&tiny_cfg(4), vb).unwrap();
    let mut tensors: std::collections::HashMap<String, Tensor> = map
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    assert!(tensors.contains_key("layers.1.self_attn.k_proj.weight"));
    assert!(!tensors.contains_key("layers.0.self_attn.k_proj.bias"));
    tensors.remove("layers.1.fc2.bias");
    let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
    let err = AudioEncoder::new(&tiny_cfg(4), vb)
        .err()
        .expect("a weight is missing")
        .to_string();
    assert!(err.contains("layers.1.fc2.bias"), "{err}");
}

#[test]
fn sinusoids_match_the_reference_layout() {
    let t = sinusoids(3, 8, &Device::Cpu)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    // Row 0: sin(0) = 0 in the first half, cos(0) = 1 in the second.
    assert_eq!(t[0], vec![0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]);
    // Channel pair k uses inv = 10000^(−k/(d/2−1)): k = 3 is 1e-4.
    assert!((t[2][3] - (2e-4f64).sin() as f32).abs() < 1e-7);
    assert!((t[2][1] - (2.0 * 10000f64.powf(-1.0 / 3.0)).sin() as f32).abs() < 1e-6);
}
