//! Our decoder and vision tower against an independent implementation: candle-transformers'
//! `qwen2::Model`, `llama::Llama` and `siglip::VisionModel`, on the same random weights in
//! the HF layout (our tensor names are HF's under a prefix). The shapes keep the structure of
//! NVILA-2B's parts (Qwen2-1.5B: grouped-query attention with 6 query heads per KV head, qkv
//! bias, tied embeddings, rope theta 1e6; SigLIP-so400m: the patch-14 tower with its
//! pre-norm blocks and tanh GELU, select layer -2) at a width a test can afford.
//!
//! Weights are random everywhere, norms and biases included (the runtime's own initialiser
//! sets those to 1 and 0, which would leave the bias and norm paths untested).
//! Bounds: f32 within 1e-4 relative (max |ours - oracle| / max |oracle|); f16 and int8 within
//! the bounds of tests/precision_tests.rs (0.5% and 3% relative L2), against the f32 oracle.

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::VarBuilder;
use candle_transformers::models::{llama, qwen2, siglip};
use pthink_runtime::weights::{io, module_bytes, specs, Kind, Loader, Store};
use pthink_runtime::{Mode, Piece, Precision, Vlm, VlmConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::{BTreeMap, HashMap};
use std::sync::Mutex;

/// A module of Qwen2-1.5B's and SigLIP-so400m's structure, scaled down in width.
fn config(qkv_bias: bool, select_layer: i32) -> VlmConfig {
    serde_json::from_value(serde_json::json!({
        "vision": {
            "hidden_size": 48, "intermediate_size": 184, "num_hidden_layers": 3,
            "num_attention_heads": 4, "patch_size": 14, "image_size": 56,
            "layer_norm_eps": 1e-6, "select_layer": select_layer
        },
        "llm": {
            "hidden_size": 96, "intermediate_size": 224, "num_hidden_layers": 3,
            "num_attention_heads": 12, "num_key_value_heads": 2, "vocab_size": 160,
            "rms_norm_eps": 1e-6, "rope_theta": 1_000_000.0, "max_position_embeddings": 256,
            "tie_word_embeddings": qkv_bias, "qkv_bias": qkv_bias
        }
    }))
    .unwrap()
}

/// Random tensors for every spec: matmuls ~ U(+-sqrt(3/in)) (unit-variance outputs), norm
/// scales in 0.5..1.5, biases and embeddings in +-0.5.
fn weights(cfg: &VlmConfig, seed: u64) -> BTreeMap<String, Tensor> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    specs(cfg)
        .into_iter()
        .map(|s| {
            let n = s.numel();
            let data: Vec<f32> = match s.kind {
                Kind::Scale => (0..n).map(|_| rng.random_range(0.5..1.5)).collect(),
                Kind::Matmul => {
                    let a = (3.0 / *s.shape.last().unwrap() as f32).sqrt();
                    (0..n).map(|_| rng.random_range(-a..a)).collect()
                }
                _ => (0..n).map(|_| rng.random_range(-0.5..0.5)).collect(),
            };
            let t = Tensor::from_vec(data, s.shape.as_slice(), &Device::Cpu).unwrap();
            (s.name, t)
        })
        .collect()
}

/// Our module from those weights, through a file at `precision`.
fn ours(cfg: &VlmConfig, w: &BTreeMap<String, Tensor>, precision: Precision) -> Vlm {
    let vars = w
        .iter()
        .map(|(k, t)| (k.clone(), Var::from_tensor(t).unwrap()))
        .collect();
    let store = Store::Vars(Mutex::new(vars));
    let bytes = module_bytes(cfg, &store, precision).unwrap();
    let store =
        io::deserialize("oracle.safetensors", &bytes, precision == Precision::Int8).unwrap();
    Vlm::load(cfg, &Loader::new(&store), 256).unwrap()
}

/// The tensors under `prefix`, renamed without it, as a VarBuilder.
fn builder(w: &BTreeMap<String, Tensor>, prefix: &str) -> VarBuilder<'static> {
    let map: HashMap<String, Tensor> = w
        .iter()
        .filter_map(|(k, t)| k.strip_prefix(prefix).map(|n| (n.to_string(), t.clone())))
        .collect();
    VarBuilder::from_tensors(map, DType::F32, &Device::Cpu)
}

fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
    let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
    let m = b.abs().unwrap().max_all().unwrap();
    d.to_scalar::<f32>().unwrap() / m.to_scalar::<f32>().unwrap()
}

fn rel_l2(a: &Tensor, b: &Tensor) -> f32 {
    let d = (a - b).unwrap().sqr().unwrap().sum_all().unwrap();
    let n = b.sqr().unwrap().sum_all().unwrap();
    (d.to_scalar::<f32>().unwrap() / n.to_scalar::<f32>().unwrap()).sqrt()
}

fn ids(cfg: &VlmConfig, n: usize, seed: u64) -> Vec<u32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| rng.random_range(0..cfg.llm.vocab_size as u32))
        .collect()
}

/// Our logits `[n, vocab]` at every position of a token-only prompt.
fn our_logits(vlm: &Vlm, ids: &[u32]) -> Tensor {
    let h = vlm
        .forward(&[Piece::Tokens(ids)], None, Mode::Infer)
        .unwrap();
    vlm.logits(&h.squeeze(0).unwrap()).unwrap()
}

fn qwen2_config(cfg: &VlmConfig) -> qwen2::Config {
    let l = &cfg.llm;
    serde_json::from_value(serde_json::json!({
        "vocab_size": l.vocab_size, "hidden_size": l.hidden_size,
        "intermediate_size": l.intermediate_size, "num_hidden_layers": l.num_hidden_layers,
        "num_attention_heads": l.num_attention_heads,
        "num_key_value_heads": l.num_key_value_heads,
        "max_position_embeddings": l.max_position_embeddings, "sliding_window": 4096,
        "max_window_layers": 0, "tie_word_embeddings": l.tie_word_embeddings,
        "rope_theta": l.rope_theta, "rms_norm_eps": l.rms_norm_eps,
        "use_sliding_window": false, "hidden_act": "silu"
    }))
    .unwrap()
}

#[test]
fn our_decoder_equals_qwen2() {
    let cfg = config(true, -2);
    let w = weights(&cfg, 1);
    let mut oracle = qwen2::Model::new(&qwen2_config(&cfg), builder(&w, "llm.")).unwrap();
    let tokens = ids(&cfg, 40, 2);
    let input = Tensor::new(tokens.as_slice(), &Device::Cpu)
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    let hidden = oracle.forward(&input, 0, None).unwrap().squeeze(0).unwrap();
    let embed = &w["llm.model.embed_tokens.weight"];
    let want = hidden.matmul(&embed.t().unwrap()).unwrap();
    let got = our_logits(&ours(&cfg, &w, Precision::F32), &tokens);
    let e = max_rel(&got, &want);
    eprintln!("qwen2: f32 max relative error {e:.2e}");
    assert!(e < 1e-4, "f32 logits differ from qwen2's by {e} (relative)");
    for (p, bound) in [(Precision::F16, 5e-3), (Precision::Int8, 3e-2)] {
        let e = rel_l2(&our_logits(&ours(&cfg, &w, p), &tokens), &want);
        eprintln!("qwen2: {} relative L2 {e:.2e}", p.name());
        assert!(
            e < bound,
            "{} logits: relative L2 {e} from qwen2's f32",
            p.name()
        );
    }
}

#[test]
fn our_decoder_without_qkv_bias_equals_llama() {
    // Llama: no qkv bias, its own lm_head.
    let cfg = config(false, -2);
    let w = weights(&cfg, 3);
    let l = &cfg.llm;
    let lc: llama::LlamaConfig = serde_json::from_value(serde_json::json!({
        "hidden_size": l.hidden_size, "intermediate_size": l.intermediate_size,
        "vocab_size": l.vocab_size, "num_hidden_layers": l.num_hidden_layers,
        "num_attention_heads": l.num_attention_heads,
        "num_key_value_heads": l.num_key_value_heads, "rms_norm_eps": l.rms_norm_eps,
        "rope_theta": l.rope_theta, "max_position_embeddings": l.max_position_embeddings,
        "tie_word_embeddings": false
    }))
    .unwrap();
    let lc = lc.into_config(false);
    let oracle = llama::Llama::load(builder(&w, "llm."), &lc).unwrap();
    let vlm = ours(&cfg, &w, Precision::F32);
    let tokens = ids(&cfg, 32, 4);
    let got = our_logits(&vlm, &tokens);
    // Llama answers the last position's logits: compare at several prompt lengths.
    for n in [1, 7, 32] {
        let mut cache = llama::Cache::new(false, DType::F32, &lc, &Device::Cpu).unwrap();
        let input = Tensor::new(&tokens[..n], &Device::Cpu)
            .unwrap()
            .unsqueeze(0)
            .unwrap();
        let want = oracle
            .forward(&input, 0, &mut cache)
            .unwrap()
            .squeeze(0)
            .unwrap();
        let e = max_rel(&got.get(n - 1).unwrap(), &want);
        eprintln!("llama, length {n}: f32 max relative error {e:.2e}");
        assert!(
            e < 1e-4,
            "length {n}: f32 logits differ from llama's by {e}"
        );
    }
}

fn siglip_config(cfg: &VlmConfig, layers: usize) -> siglip::VisionConfig {
    let v = &cfg.vision;
    serde_json::from_value(serde_json::json!({
        "hidden_size": v.hidden_size, "intermediate_size": v.intermediate_size,
        "num_hidden_layers": layers, "num_attention_heads": v.num_attention_heads,
        "num_channels": 3, "image_size": v.image_size, "patch_size": v.patch_size,
        "hidden_act": "gelu_pytorch_tanh", "layer_norm_eps": v.layer_norm_eps
    }))
    .unwrap()
}

/// The oracle's weights: ours with the patch embedding as HF's conv kernel `[w, 3, p, p]`
/// (ours is its `[w, 3 * p * p]` flattening); with `unit_ln`, a post-layernorm of unit scale
/// and zero shift in place of any other.
fn siglip_weights(
    cfg: &VlmConfig,
    w: &BTreeMap<String, Tensor>,
    unit_ln: bool,
) -> BTreeMap<String, Tensor> {
    let v = &cfg.vision;
    let (wd, p) = (v.hidden_size, v.patch_size);
    let mut w = w.clone();
    let k = "vision_tower.vision_model.embeddings.patch_embedding.weight";
    let conv = w[k].reshape((wd, 3, p, p)).unwrap();
    w.insert(k.into(), conv);
    if unit_ln {
        for (n, val) in [("weight", 1f32), ("bias", 0f32)] {
            w.insert(
                format!("vision_tower.vision_model.post_layernorm.{n}"),
                Tensor::full(val, wd, &Device::Cpu).unwrap(),
            );
        }
    }
    w
}

/// candle-transformers' SigLIP tower of `layers` layers on our weights (`siglip_weights`).
fn siglip_oracle(
    cfg: &VlmConfig,
    w: &BTreeMap<String, Tensor>,
    layers: usize,
    unit_ln: bool,
) -> siglip::VisionModel {
    siglip::VisionModel::new(
        &siglip_config(cfg, layers),
        false,
        builder(&siglip_weights(cfg, w, unit_ln), "vision_tower.").pp("vision_model"),
    )
    .unwrap()
}

fn pixels(cfg: &VlmConfig, frames: usize, seed: u64) -> Tensor {
    let s = cfg.vision.image_size;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let data: Vec<f32> = (0..frames * 3 * s * s)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    Tensor::from_vec(data, (frames, 3, s, s), &Device::Cpu).unwrap()
}

#[test]
fn our_vision_tower_equals_siglip() {
    // Every layer and the post-layernorm (select layer -1): the whole tower, exactly.
    let cfg = config(true, -1);
    let w = weights(&cfg, 5);
    let oracle = siglip_oracle(&cfg, &w, cfg.vision.num_hidden_layers, false);
    let px = pixels(&cfg, 2, 6);
    let want = oracle.forward(&px).unwrap();
    for (p, bound) in [
        (Precision::F32, 1e-4),
        (Precision::F16, 5e-3),
        (Precision::Int8, 3e-2),
    ] {
        let got = ours(&cfg, &w, p).vision_features(&px, Mode::Infer).unwrap();
        assert_eq!(got.dims(), want.dims());
        let e = if p == Precision::F32 {
            max_rel(&got, &want)
        } else {
            rel_l2(&got, &want)
        };
        eprintln!("siglip: {} error {e:.2e}", p.name());
        assert!(
            e < bound,
            "{} features differ from siglip's by {e}",
            p.name()
        );
    }
}

#[test]
fn our_select_layer_is_the_penultimate_layers_output() {
    // NVILA reads layer -2 without the post-layernorm, which the oracle always applies: the
    // oracle runs the first L-1 layers, and our features get the same final LayerNorm
    // (unit scale, zero shift) before the comparison.
    // Weights of the whole tower; our select-layer module reads the ones it uses.
    let cfg = config(true, -2);
    let w = weights(&config(true, -1), 7);
    let oracle = siglip_oracle(&cfg, &w, cfg.vision.num_hidden_layers - 1, true);
    let px = pixels(&cfg, 2, 8);
    let want = oracle.forward(&px).unwrap();
    let got = ours(&cfg, &w, Precision::F32)
        .vision_features(&px, Mode::Infer)
        .unwrap();
    let ln = candle_nn::LayerNorm::new(
        Tensor::ones(cfg.vision.hidden_size, DType::F32, &Device::Cpu).unwrap(),
        Tensor::zeros(cfg.vision.hidden_size, DType::F32, &Device::Cpu).unwrap(),
        cfg.vision.layer_norm_eps,
    );
    let e = max_rel(&ln.forward(&got).unwrap(), &want);
    eprintln!("siglip layer -2: f32 max relative error {e:.2e}");
    assert!(
        e < 1e-4,
        "select-layer features differ from siglip's layer -2 by {e}"
    );
    // And they are not the last layer's: dropping the layer changed them.
    let last = siglip_oracle(&cfg, &w, cfg.vision.num_hidden_layers, true)
        .forward(&px)
        .unwrap();
    assert!(max_rel(&ln.forward(&got).unwrap(), &last) > 1e-2);
}
