mod common;

use pthink_runtime::config::VlmConfig;
use pthink_runtime::weights::{
    io, module_bytes, nvila, random_module_bytes, random_store, specs, Loader, Store, Stored,
};
use pthink_runtime::{Precision, RuntimeError, Vlm};
use std::collections::BTreeMap;

fn tiny() -> (pthink_runtime::Tokenizer, pthink_runtime::ModelConfig) {
    let tok = common::tokenizer();
    let cfg = common::config(&tok);
    (tok, cfg)
}

fn tensors(store: &Store) -> BTreeMap<String, Vec<f32>> {
    io::dense_tensors(store)
        .unwrap()
        .into_iter()
        .map(|(k, v)| (k, v.flatten_all().unwrap().to_vec1().unwrap()))
        .collect()
}

#[test]
fn f32_files_round_trip_exactly_and_f16_int8_are_smaller() {
    let (_, cfg) = tiny();
    let store = common::vars(&cfg, 1);
    let back = common::at_precision(&cfg, &store, Precision::F32);
    assert_eq!(tensors(&store), tensors(&back));
    let sizes: Vec<usize> = Precision::ALL
        .iter()
        .map(|&p| module_bytes(&cfg.prm, &store, p).unwrap().len())
        .collect();
    assert!(
        sizes[1] < sizes[0] * 6 / 10 && sizes[2] < sizes[1],
        "sizes {sizes:?}"
    );
}

#[test]
fn int8_files_are_plain_safetensors_with_i8_blocks_and_f16_scales() {
    let (_, cfg) = tiny();
    let bytes = random_module_bytes(&cfg.prm, 3, Precision::Int8).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let q = st
        .tensor("llm.model.layers.0.mlp.up_proj.weight.q8")
        .unwrap();
    assert_eq!(q.dtype(), safetensors::Dtype::I8);
    assert_eq!(q.shape(), &[128, 64]);
    let s = st
        .tensor("llm.model.layers.0.mlp.up_proj.weight.scale")
        .unwrap();
    assert_eq!(s.dtype(), safetensors::Dtype::F16);
    assert_eq!(s.shape(), &[128, 2]);
    // Norms stay F16, never quantised.
    assert_eq!(
        st.tensor("llm.model.norm.weight").unwrap().dtype(),
        safetensors::Dtype::F16
    );
}

#[test]
fn widths_not_divisible_by_32_stay_f16_in_int8_files() {
    // SigLIP's MLP is 4304 wide; here the same situation at a small size.
    let (tok, mut cfg) = tiny();
    cfg.prm.vision.intermediate_size = 72;
    let _ = tok;
    let bytes = random_module_bytes(&cfg.prm, 3, Precision::Int8).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let fc2 = "vision_tower.vision_model.encoder.layers.0.mlp.fc2.weight";
    assert_eq!(st.tensor(fc2).unwrap().dtype(), safetensors::Dtype::F16);
    assert!(st.tensor(&format!("{fc2}.q8")).is_err());
    let fc1 = "vision_tower.vision_model.encoder.layers.0.mlp.fc1.weight.q8";
    assert_eq!(st.tensor(fc1).unwrap().dtype(), safetensors::Dtype::I8);
    let store = io::deserialize("x", &bytes, true).unwrap();
    Vlm::load(&cfg.prm, &Loader::new(&store), 256).unwrap();
}

#[test]
fn random_stores_equal_their_files_at_every_precision() {
    // The benchmarks build random weights in memory; they must be the model the file gives.
    let (_, cfg) = tiny();
    for p in Precision::ALL {
        let bytes = random_module_bytes(&cfg.prm, 5, p).unwrap();
        let file = io::deserialize("x", &bytes, p == Precision::Int8).unwrap();
        let direct = random_store(&cfg.prm, 5, p).unwrap();
        let kinds = |s: &Store| -> Vec<(String, String)> {
            match s {
                Store::File { tensors, .. } => tensors
                    .iter()
                    .map(|(n, t)| {
                        let k = match t {
                            Stored::Dense(t) => format!("{:?}", t.dtype()),
                            Stored::Q8(q) => format!("{:?}", q.dtype()),
                        };
                        (n.clone(), k)
                    })
                    .collect(),
                Store::Vars(_) => panic!("a file store expected"),
            }
        };
        assert_eq!(kinds(&file), kinds(&direct), "{p:?}");
        assert_eq!(tensors(&file), tensors(&direct), "{p:?}");
    }
    // A different seed gives different weights.
    let other = random_store(&cfg.prm, 6, Precision::F32).unwrap();
    let same = random_store(&cfg.prm, 5, Precision::F32).unwrap();
    assert_ne!(tensors(&other), tensors(&same));
}

#[test]
fn bad_files_give_clear_errors() {
    let (_, cfg) = tiny();
    let bytes = random_module_bytes(&cfg.prm, 3, Precision::F32).unwrap();
    let err = io::deserialize("prm.f32.safetensors", &bytes[..bytes.len() / 2], false)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("prm.f32.safetensors") && err.contains("truncated or corrupt"),
        "{err}"
    );
    let err = io::deserialize("prm.f32.safetensors", b"hello", false)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("not a valid safetensors file"), "{err}");
    // A missing tensor and a wrong shape are named.
    let store = io::deserialize("m.safetensors", &bytes, false).unwrap();
    let Store::File { mut tensors, .. } = store else {
        unreachable!()
    };
    tensors.remove("llm.model.norm.weight");
    let s = Store::File {
        file: "m.safetensors".into(),
        tensors: tensors.clone(),
        upcast: false,
    };
    let err = Vlm::load(&cfg.prm, &Loader::new(&s), 64).err().unwrap();
    assert!(
        matches!(&err, RuntimeError::Tensor { tensor, .. } if tensor == "llm.model.norm.weight"),
        "{err}"
    );
    tensors.insert(
        "llm.model.norm.weight".into(),
        Stored::Dense(
            candle_core::Tensor::zeros(3, candle_core::DType::F32, &candle_core::Device::Cpu)
                .unwrap(),
        ),
    );
    let s = Store::File {
        file: "m.safetensors".into(),
        tensors,
        upcast: false,
    };
    let err = Vlm::load(&cfg.prm, &Loader::new(&s), 64)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("m.safetensors")
            && err.contains("norm.weight")
            && err.contains("expected [64]"),
        "{err}"
    );
}

fn write_st(path: &std::path::Path, tensors: &[(String, candle_core::Tensor)], bf16: bool) {
    let views: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(n, t)| {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            let bytes = if bf16 {
                v.iter()
                    .flat_map(|x| half::bf16::from_f32(*x).to_le_bytes())
                    .collect()
            } else {
                v.iter().flat_map(|x| x.to_le_bytes()).collect()
            };
            (n.clone(), bytes, t.dims().to_vec())
        })
        .collect();
    let dt = if bf16 {
        safetensors::Dtype::BF16
    } else {
        safetensors::Dtype::F32
    };
    let tv: Vec<(String, safetensors::tensor::TensorView)> = views
        .iter()
        .map(|(n, b, s)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(dt, s.clone(), b).unwrap(),
            )
        })
        .collect();
    std::fs::write(path, safetensors::serialize(tv, None).unwrap()).unwrap();
}

/// Writes `store` as an HF/NVILA-layout checkpoint.
fn write_nvila(
    dir: &std::path::Path,
    cfg: &VlmConfig,
    store: &Store,
    tok: &pthink_runtime::Tokenizer,
    bf16: bool,
) {
    let dense = io::dense_tensors(store).unwrap();
    for (folder, prefix) in [
        ("llm", "llm."),
        ("vision_tower", "vision_tower."),
        ("mm_projector", "mm_projector."),
    ] {
        std::fs::create_dir_all(dir.join(folder)).unwrap();
        let t: Vec<(String, candle_core::Tensor)> = dense
            .iter()
            .filter_map(|(k, v)| k.strip_prefix(prefix).map(|n| (n.to_string(), v.clone())))
            .collect();
        // Split the LLM into two shards, as large HF checkpoints are.
        if folder == "llm" {
            let (a, b) = t.split_at(t.len() / 2);
            write_st(
                &dir.join(folder).join("model-00001-of-00002.safetensors"),
                a,
                bf16,
            );
            write_st(
                &dir.join(folder).join("model-00002-of-00002.safetensors"),
                b,
                bf16,
            );
        } else {
            write_st(&dir.join(folder).join("model.safetensors"), &t, bf16);
        }
    }
    let mut llm = serde_json::to_value(&cfg.llm).unwrap();
    llm["architectures"] = serde_json::json!(["Qwen2ForCausalLM"]);
    llm.as_object_mut().unwrap().remove("qkv_bias");
    std::fs::write(dir.join("llm/config.json"), llm.to_string()).unwrap();
    std::fs::write(dir.join("llm/tokenizer.json"), tok.to_json()).unwrap();
    let mut v = serde_json::to_value(&cfg.vision).unwrap();
    v.as_object_mut().unwrap().remove("select_layer");
    v["model_type"] = serde_json::json!("siglip_vision_model");
    std::fs::write(dir.join("vision_tower/config.json"), v.to_string()).unwrap();
    std::fs::write(dir.join("config.json"), serde_json::json!({"mm_vision_select_layer": cfg.vision.select_layer, "architectures": ["NVILAForCausalLM"]}).to_string()).unwrap();
}

#[test]
fn hf_nvila_layout_import_round_trips() {
    let (tok, cfg) = tiny();
    let store = common::vars(&cfg, 5);
    let dir = tempfile::tempdir().unwrap();
    write_nvila(dir.path(), &cfg.prm, &store, &tok, false);
    let imported = nvila::import(dir.path()).unwrap();
    assert_eq!(imported.config, cfg.prm);
    assert_eq!(imported.tokenizer.special, tok.special);
    assert_eq!(tensors(&imported.store), tensors(&store));
    assert_eq!(specs(&imported.config).len(), tensors(&store).len());
}

#[test]
fn bf16_checkpoints_load() {
    let (tok, cfg) = tiny();
    let store = common::vars(&cfg, 6);
    let dir = tempfile::tempdir().unwrap();
    write_nvila(dir.path(), &cfg.prm, &store, &tok, true);
    let imported = nvila::import(dir.path()).unwrap();
    let a = tensors(&imported.store);
    for (k, v) in tensors(&store) {
        for (x, y) in a[&k].iter().zip(&v) {
            assert!((x - y).abs() <= y.abs() / 128.0 + 1e-30, "{k}: {x} vs {y}");
        }
    }
    // A checkpoint missing a tensor is named.
    std::fs::remove_file(dir.path().join("mm_projector/model.safetensors")).unwrap();
    let err = nvila::import(dir.path()).err().unwrap().to_string();
    assert!(err.contains("mm_projector"), "{err}");
}

#[test]
fn nvila_2b_preset_has_about_2b_parameters_per_module() {
    let cfg = pthink_runtime::preset("nvila-2b", 151_936).unwrap();
    let n = pthink_runtime::weights::parameter_count(&cfg.prm);
    assert!((1.9e9..2.1e9).contains(&(n as f64)), "{n}");
    let tiny = pthink_runtime::preset("tiny", 300).unwrap();
    assert!(pthink_runtime::weights::parameter_count(&tiny.prm) < 1_000_000);
}
