//! int8 and f16 against f32. Bounds (measured on these tiny random models, then given ~3x
//! headroom): Q8_0 rounds each weight to 1/254 of its block's largest magnitude, a relative
//! weight error of at most 0.4% and ~0.2% RMS; through two decoder layers, two ViT layers and
//! the projector the logits' relative L2 error stays near 1%, so the bound is 3%. f16 keeps
//! 11 significant bits (relative error 2^-11 ~ 0.05%): bound 0.5%.

mod common;

use candle_core::{Device, Tensor};
use pthink_runtime::weights::io::{dequantize_row, quantize_row};
use pthink_runtime::{Mode, Piece, Precision};

fn logits(p: Precision, seed: u64) -> Vec<Tensor> {
    let tok = common::tokenizer();
    let cfg = common::config(&tok);
    let store = common::at_precision(&cfg, &common::vars(&cfg, seed), p);
    let vlm = common::vlm(&cfg, &store);
    let size = cfg.prm.vision.image_size;
    let mut out = Vec::new();
    for k in 0..4 {
        let px: Vec<f32> = common::frame(size, 50 + k)
            .iter()
            .map(|&b| b as f32 / 127.5 - 1.0)
            .collect();
        let px = Tensor::from_vec(px, (1, 3, size, size), &Device::Cpu).unwrap();
        let f = vlm
            .encode_frames(&px, Mode::Infer)
            .unwrap()
            .squeeze(0)
            .unwrap();
        let ids = tok.encode(common::TEXTS[(k % 3) as usize]).unwrap();
        let h = vlm
            .forward(
                &[
                    Piece::Tokens(&ids),
                    Piece::Frame(&f),
                    Piece::Tokens(&ids[..3]),
                ],
                None,
                Mode::Infer,
            )
            .unwrap();
        out.push(vlm.logits(&h).unwrap());
    }
    out
}

#[test]
fn int8_and_f16_logits_stay_close_to_f32() {
    for seed in [1, 2] {
        let f32s = logits(Precision::F32, seed);
        for (p, bound) in [(Precision::F16, 5e-3), (Precision::Int8, 3e-2)] {
            let other = logits(p, seed);
            for (a, b) in other.iter().zip(&f32s) {
                let e = common::rel_err(a, b);
                eprintln!("{p} seed {seed}: relative logit error {e:.5}");
                assert!(e < bound, "{p}: relative logit error {e} >= {bound}");
            }
        }
    }
}

#[test]
fn q8_round_trip_error_is_within_half_a_step() {
    let row: Vec<f32> = (0..256)
        .map(|i| ((i * 37 % 101) as f32 - 50.0) / 13.0)
        .collect();
    let (mut qs, mut sc) = (Vec::new(), Vec::new());
    quantize_row(&row, &mut qs, &mut sc);
    let mut blocks = Vec::new();
    for (b, s) in sc.iter().enumerate() {
        blocks.extend_from_slice(&s.to_le_bytes());
        blocks.extend(qs[b * 32..(b + 1) * 32].iter().map(|&q| q as u8));
    }
    let mut back = Vec::new();
    dequantize_row(&blocks, &mut back);
    for (b, chunk) in row.chunks(32).enumerate() {
        let amax = chunk.iter().fold(0f32, |m, v| m.max(v.abs()));
        for (i, v) in chunk.iter().enumerate() {
            let err = (back[b * 32 + i] - v).abs();
            assert!(
                err <= amax / 254.0 + amax * 1e-3,
                "block {b}: {err} > step/2"
            );
        }
    }
}

#[test]
fn greedy_action_chunks_agree_across_precisions() {
    let mut total = 0;
    let mut agree = [0usize; 2];
    for seed in 0..4u64 {
        let reference = common::agent(Precision::F32, 20 + 2 * seed);
        let others = [
            common::agent(Precision::F16, 20 + 2 * seed),
            common::agent(Precision::Int8, 20 + 2 * seed),
        ];
        let size = reference.image_size();
        for (e, text) in common::TEXTS.iter().enumerate() {
            let mut r = reference.start(text).unwrap();
            let mut o: Vec<_> = others.iter().map(|a| a.start(text).unwrap()).collect();
            for step in 0..10 {
                let f = common::frame(size, seed * 1000 + e as u64 * 100 + step);
                let want: Vec<usize> = r
                    .step(&f, size, size)
                    .unwrap()
                    .chunk
                    .iter()
                    .map(|c| c.index)
                    .collect();
                total += 1;
                for (k, ep) in o.iter_mut().enumerate() {
                    let got: Vec<usize> = ep
                        .step(&f, size, size)
                        .unwrap()
                        .chunk
                        .iter()
                        .map(|c| c.index)
                        .collect();
                    agree[k] += (got == want) as usize;
                }
            }
        }
    }
    for (k, name) in ["f16", "int8"].iter().enumerate() {
        let rate = agree[k] as f64 / total as f64;
        eprintln!("{name}: {}/{total} chunks agree", agree[k]);
        assert!(
            rate >= 0.99,
            "{name}: {:.1}% of greedy chunks agree with f32",
            100.0 * rate
        );
    }
}

/// Deterministic values in [-scale, scale] (no RNG needed).
fn wave(n: usize, phase: f32, scale: f32) -> Vec<f32> {
    (0..n)
        .map(|i| scale * (i as f32 * 0.7361 + phase).sin())
        .collect()
}

#[test]
fn int8_layers_padded_for_the_tiled_kernel_match_unpadded() {
    use candle_core::quantized::{GgmlDType, QMatMul, QTensor};
    use pthink_runtime::model::layers::{tile_width, Linear, Weight};
    use pthink_runtime::weights::io;
    use std::sync::Arc;
    // SigLIP's width: 36 blocks of 32, not a multiple of 256.
    let (out, inp, width) = (64, 1152, 1280);
    let w = Tensor::from_vec(wave(out * inp, 0.3, 0.05), (out, inp), &Device::Cpu).unwrap();
    let q = QTensor::quantize(&w, GgmlDType::Q8_0).unwrap();
    let p = io::q8_pad_cols(&q, width).unwrap();
    assert_eq!(p.shape().dims(), &[out, width]);
    let dequant = p.dequantize(&Device::Cpu).unwrap();
    let kept = dequant.narrow(1, 0, inp).unwrap().flatten_all().unwrap();
    let orig = q.dequantize(&Device::Cpu).unwrap().flatten_all().unwrap();
    assert_eq!(
        kept.to_vec1::<f32>().unwrap(),
        orig.to_vec1::<f32>().unwrap()
    );
    let pad: Vec<f32> = dequant
        .narrow(1, inp, width - inp)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!(pad.iter().all(|&v| v == 0.0));
    // Candle's own kernel on the unpadded weight (`Weight::Q8` multiplies many rows in f32 on
    // CPUs without the tiled kernel, `layers::untiled_dense`).
    let plain = QMatMul::from_arc(Arc::new(q)).unwrap();
    let padded = Linear::from_weight(
        Weight::Q8Padded(Arc::new(QMatMul::from_qtensor(p).unwrap()), width - inp),
        None,
    );
    for rows in [1, 5, 40] {
        let x = Tensor::from_vec(wave(rows * inp, 1.1, 1.0), (rows, inp), &Device::Cpu).unwrap();
        let reference = x
            .matmul(&orig.reshape((out, inp)).unwrap().t().unwrap())
            .unwrap();
        let err = |y: &Tensor| {
            let d = (y - &reference).unwrap().sqr().unwrap().sum_all().unwrap();
            let r = reference.sqr().unwrap().sum_all().unwrap();
            (d.to_scalar::<f32>().unwrap() / r.to_scalar::<f32>().unwrap()).sqrt()
        };
        let (a, b) = (
            candle_core::Module::forward(&plain, &x).unwrap(),
            padded.forward(&x).unwrap(),
        );
        let (ea, eb) = (err(&a), err(&b));
        eprintln!("{rows} rows: relative L2 error against f32, plain {ea:.2e}, padded {eb:.2e}");
        // Both quantise the activations to 8 bits (the tiled kernel in its own way) against
        // the same weights: the padded layer must be as close to f32 as the plain one.
        assert!(
            eb <= 2.0 * ea + 1e-4 && eb < 0.01,
            "{rows} rows: {eb} vs {ea}"
        );
    }
    // Layers the tiled kernel takes as they are, or could not take, are never padded.
    assert_eq!(tile_width(1536, 1536), None);
    assert_eq!(tile_width(384, 128), None);
    assert_eq!(tile_width(1150, 1152), None);
    assert!(matches!(tile_width(1152, 1152), None | Some(1280)));
}

#[test]
fn wide_int8_layers_without_tiles_multiply_many_rows_in_f32() {
    use candle_core::quantized::{GgmlDType, QMatMul, QTensor};
    use pthink_runtime::model::layers::{tile_width, untiled_dense, Linear, Weight};
    use pthink_runtime::weights::io;
    use std::sync::Arc;
    let (out, inp) = (96, 1024);
    let w = Tensor::from_vec(wave(out * inp, 0.9, 0.05), (out, inp), &Device::Cpu).unwrap();
    let q = QTensor::quantize(&w, GgmlDType::Q8_0).unwrap();
    // The parallel dequantiser gives candle's own values, bit for bit.
    let ours: Vec<f32> = io::q8_to_f32(&q)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let dequant = q.dequantize(&Device::Cpu).unwrap();
    assert_eq!(
        ours,
        dequant.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    );
    let qm = Arc::new(QMatMul::from_arc(Arc::new(q)).unwrap());
    let layer = Linear::from_weight(Weight::Q8(qm.clone()), None);
    // Where candle has its tiled kernel, a layer as wide as SigLIP's is padded for it.
    let tiles = tile_width(1152, 1152).is_some();
    for rows in [1, 15, 16, 40] {
        let x = Tensor::from_vec(wave(rows * inp, 0.4, 1.0), (rows, inp), &Device::Cpu).unwrap();
        let reference = x.matmul(&dequant.t().unwrap()).unwrap();
        let rel = |y: &Tensor| {
            let d = (y - &reference).unwrap().sqr().unwrap().sum_all().unwrap();
            let r = reference.sqr().unwrap().sum_all().unwrap();
            (d.to_scalar::<f32>().unwrap() / r.to_scalar::<f32>().unwrap()).sqrt()
        };
        let dense = untiled_dense(&qm, &x).unwrap();
        assert_eq!(
            dense.is_some(),
            rows >= 16 && !tiles,
            "{rows} rows, tiles {tiles}"
        );
        let e = rel(&layer.forward(&x).unwrap());
        eprintln!("{rows} rows: relative L2 error against the dequantised weight {e:.2e}");
        if dense.is_some() {
            // f32 against f32: only the summation order differs.
            assert!(e < 1e-5, "{rows} rows: {e}");
        } else {
            // Candle's kernel also rounds the activations to 8 bits.
            assert!(e < 0.01, "{rows} rows: {e}");
        }
    }
}

#[test]
fn int8_vit_with_padded_widths_stays_close_to_f32() {
    use pthink_runtime::model::layers::tile_width;
    let tok = common::tokenizer();
    let mut cfg = common::config(&tok);
    // Widths like SigLIP's: wider than the narrow-layer limit, not multiples of 256, so on
    // CPUs with candle's tiled kernel every ViT matmul is padded at load.
    cfg.prm.vision.hidden_size = 576;
    cfg.prm.vision.intermediate_size = 1152;
    cfg.prm.vision.num_attention_heads = 8;
    cfg.validate().unwrap();
    eprintln!("padded to {:?}", tile_width(576, 576));
    let size = cfg.prm.vision.image_size;
    let px: Vec<f32> = common::frame(size, 7)
        .iter()
        .map(|&b| b as f32 / 127.5 - 1.0)
        .collect();
    let px = Tensor::from_vec(px, (1, 3, size, size), &Device::Cpu).unwrap();
    let vars = common::vars(&cfg, 3);
    let encode = |p: Precision| {
        let vlm = common::vlm(&cfg, &common::at_precision(&cfg, &vars, p));
        vlm.encode_frames(&px, Mode::Infer).unwrap()
    };
    // Measured on the AVX-512 VNNI VM: 1.9% padded, 1.5% with MISTRALRS_FORCE_AVX2=1 (no
    // tiles, no padding): the tiled kernel quantises activations per 256 values (Q8_K), not
    // per 32. Same bound as the logits above.
    let e = common::rel_err(&encode(Precision::Int8), &encode(Precision::F32));
    eprintln!("int8 ViT (width 576) relative error {e:.5}");
    assert!(e < 3e-2, "int8 frame features: relative error {e}");
}
