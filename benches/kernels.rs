//! The kernels that dominate an agent step: int8 (Q8_0) and f32 matmuls at the shapes of
//! `small` and `nvila-2b` (one row: a decode step; 256 rows: a frame's prefill), attention of
//! one query over a KV cache, one ViT frame encode at `small`, and nvila-2b's SigLIP layers
//! over one 448-px frame (1,024 patches) as int8 weights take them: as stored (input width
//! 1152), padded to 1280 for candle's tiled kernel, and f32.

use candle_core::quantized::{GgmlDType, QMatMul, QTensor};
use candle_core::{Device, Module, Tensor};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use pthink_runtime::cache::KvCache;
use pthink_runtime::weights::{Loader, Store};
use pthink_runtime::{preset, Mode, Piece, Vlm};
use std::hint::black_box;
use std::time::Duration;

fn matmuls(c: &mut Criterion) {
    let dev = Device::Cpu;
    // (label, out, in): small's FFN up projection, nvila-2b's FFN up and attention q.
    let shapes = [
        ("small_ffn_384x128", 384, 128),
        ("nvila_ffn_8960x1536", 8960, 1536),
        ("nvila_q_1536x1536", 1536, 1536),
    ];
    let mut g = c.benchmark_group("matmul");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));
    for (label, out, inp) in shapes {
        let w = Tensor::randn(0f32, 0.02, (out, inp), &dev).expect("w");
        let q = QMatMul::from_qtensor(QTensor::quantize(&w, GgmlDType::Q8_0).expect("quantize"))
            .expect("qmatmul");
        let f = QMatMul::Tensor(w.clone());
        for rows in [1usize, 256] {
            let x = Tensor::randn(0f32, 1.0, (rows, inp), &dev).expect("x");
            g.throughput(Throughput::Elements((2 * rows * out * inp) as u64));
            g.bench_function(format!("{label}/rows{rows}/int8"), |b| {
                b.iter(|| black_box(q.forward(&x).expect("mm")))
            });
            g.bench_function(format!("{label}/rows{rows}/f32"), |b| {
                b.iter(|| black_box(f.forward(&x).expect("mm")))
            });
        }
    }
    g.finish();
}

fn small_vlm() -> (Vlm, pthink_runtime::ModelConfig) {
    let cfg = preset("small", 256).expect("preset");
    let store = Store::vars(&cfg.prm, 1).expect("vars");
    let vlm = Vlm::load(&cfg.prm, &Loader::new(&store), 2048).expect("vlm");
    (vlm, cfg)
}

fn attention(c: &mut Criterion) {
    let (vlm, cfg) = small_vlm();
    let mut g = c.benchmark_group("decode_over_cache");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));
    for ctx in [64usize, 512, 1536] {
        let mut cache = KvCache::new(&cfg.prm.llm, ctx + 8).expect("cache");
        let ids: Vec<u32> = (0..ctx as u32).map(|i| i % 200).collect();
        vlm.forward(&[Piece::Tokens(&ids)], Some(&mut cache), Mode::Infer)
            .expect("prefill");
        g.bench_function(format!("small/one_token/ctx{ctx}"), |b| {
            b.iter(|| {
                let h = vlm
                    .forward(&[Piece::Tokens(&[5])], Some(&mut cache), Mode::Infer)
                    .expect("step");
                cache.truncate(ctx);
                black_box(h)
            })
        });
    }
    g.finish();
}

fn vit(c: &mut Criterion) {
    let (vlm, cfg) = small_vlm();
    let s = cfg.prm.vision.image_size;
    let px = Tensor::randn(0f32, 0.5, (1, 3, s, s), &Device::Cpu).expect("px");
    let mut g = c.benchmark_group("vit");
    g.sample_size(20);
    g.bench_function("small/frame_encode_64px", |b| {
        b.iter(|| black_box(vlm.encode_frames(&px, Mode::Infer).expect("vit")))
    });
    g.finish();
}

/// tanh-GELU on one `small` frame's FFN activations (64 patches x 384) and on nvila-2b's
/// (1,024 x 4,304): candle's `gelu` (libm's `tanhf` per element) against ours
/// (`layers::gelu`, a rational tanh).
fn gelu(c: &mut Criterion) {
    let mut g = c.benchmark_group("gelu");
    g.sample_size(20);
    for (label, rows, width) in [
        ("small_frame", 64usize, 384usize),
        ("nvila_frame", 1024, 4304),
    ] {
        let x = Tensor::randn(0f32, 1.5, (rows, width), &Device::Cpu).expect("x");
        g.throughput(Throughput::Elements((rows * width) as u64));
        g.bench_function(format!("{label}/candle"), |b| {
            b.iter(|| black_box(x.gelu().expect("gelu")))
        });
        g.bench_function(format!("{label}/ours"), |b| {
            b.iter(|| black_box(pthink_runtime::model::layers::gelu(&x).expect("gelu")))
        });
    }
    g.finish();
}

fn siglip_linear(c: &mut Criterion) {
    use pthink_runtime::model::layers::{Linear, Weight};
    use pthink_runtime::weights::io;
    use std::sync::Arc;
    let dev = Device::Cpu;
    let (rows, inp, width) = (1024usize, 1152usize, 1280usize);
    let mut g = c.benchmark_group("siglip_linear");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(3));
    // (label, out): the attention projections and the FFN's up projection.
    for (label, out) in [("q_1152x1152", 1152usize), ("fc1_4304x1152", 4304)] {
        let w = Tensor::randn(0f32, 0.02, (out, inp), &dev).expect("w");
        let q = QTensor::quantize(&w, GgmlDType::Q8_0).expect("quantize");
        let p = io::q8_pad_cols(&q, width).expect("pad");
        let layers = [
            (
                "int8",
                Weight::Q8(Arc::new(QMatMul::from_qtensor(q).expect("q"))),
            ),
            (
                "int8_padded",
                Weight::Q8Padded(Arc::new(QMatMul::from_qtensor(p).expect("q")), width - inp),
            ),
            ("f32", Weight::Dense(w)),
        ];
        let x = Tensor::randn(0f32, 1.0, (rows, inp), &dev).expect("x");
        g.throughput(Throughput::Elements((2 * rows * out * inp) as u64));
        for (kind, weight) in layers {
            let layer = Linear::from_weight(weight, None);
            g.bench_function(format!("{label}/rows{rows}/{kind}"), |b| {
                b.iter(|| black_box(layer.forward(&x).expect("mm")))
            });
        }
    }
    g.finish();
}

criterion_group!(benches, matmuls, attention, vit, gelu, siglip_linear);
criterion_main!(benches);
