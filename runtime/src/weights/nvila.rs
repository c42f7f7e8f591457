//! Importer for HF/NVILA-layout checkpoints: a directory with `llm/` (Qwen2 `config.json`,
//! `model*.safetensors`, `tokenizer.json`), `vision_tower/` (SigLIP vision `config.json`,
//! `model*.safetensors`) and `mm_projector/` (`model*.safetensors`), optionally a top-level
//! `config.json` with `mm_vision_select_layer`. Tensors keep their HF names under our
//! prefixes; vision layers after the selected one, and a tied `lm_head`, are dropped.

use super::{specs, Store, Stored};
use crate::config::{DecoderConfig, VitConfig, VlmConfig};
use crate::error::{Result, RuntimeError};
use crate::tokenizer::Tokenizer;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| RuntimeError::File {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

fn json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    serde_json::from_slice(&read(path)?).map_err(|e| RuntimeError::File {
        path: path.display().to_string(),
        message: format!("invalid config: {e}"),
    })
}

/// The `*.safetensors` files of a folder (sharded checkpoints included), sorted.
fn shards(dir: &Path) -> Result<Vec<PathBuf>> {
    let entries = std::fs::read_dir(dir).map_err(|e| RuntimeError::File {
        path: dir.display().to_string(),
        message: e.to_string(),
    })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(RuntimeError::File {
            path: dir.display().to_string(),
            message: "no .safetensors files".into(),
        });
    }
    Ok(files)
}

#[derive(serde::Deserialize)]
struct TopConfig {
    #[serde(default)]
    mm_vision_select_layer: Option<i32>,
}

/// An imported checkpoint: its configuration, tokenizer and tensors (under our names).
pub struct Imported {
    pub config: VlmConfig,
    pub tokenizer: Tokenizer,
    pub store: Store,
}

/// Reads an NVILA-layout directory.
pub fn import(dir: &Path) -> Result<Imported> {
    let select_layer = if dir.join("config.json").exists() {
        json::<TopConfig>(&dir.join("config.json"))?
            .mm_vision_select_layer
            .unwrap_or(-2)
    } else {
        -2
    };
    let mut vision: VitConfig = json(&dir.join("vision_tower/config.json"))?;
    vision.select_layer = select_layer;
    let mut llm: DecoderConfig = json(&dir.join("llm/config.json"))?;
    let tok_path = dir.join("llm/tokenizer.json");
    let tokenizer =
        Tokenizer::with_special_tokens(&tok_path.display().to_string(), &read(&tok_path)?)?;
    llm.vocab_size = llm.vocab_size.max(tokenizer.vocab_size());
    let config = VlmConfig {
        vision,
        llm,
        progress_head: false,
        merge: 2,
    };
    config.validate()?;
    let mut tensors: BTreeMap<String, Stored> = BTreeMap::new();
    for (folder, prefix) in [
        ("llm", "llm."),
        ("vision_tower", "vision_tower."),
        ("mm_projector", "mm_projector."),
    ] {
        for file in shards(&dir.join(folder))? {
            let bytes = read(&file)?;
            let store = super::io::deserialize(&file.display().to_string(), &bytes, false)?;
            if let Store::File { tensors: t, .. } = store {
                for (name, v) in t {
                    let name = name
                        .strip_prefix("mm_projector.")
                        .unwrap_or(&name)
                        .to_string();
                    tensors.insert(format!("{prefix}{name}"), v);
                }
            }
        }
    }
    // Pad the embedding table when special tokens were added past the checkpoint's vocabulary.
    let emb = "llm.model.embed_tokens.weight";
    if let Some(Stored::Dense(t)) = tensors.get(emb).cloned() {
        let (rows, cols) = t.dims2()?;
        if rows < config.llm.vocab_size {
            let pad = candle_core::Tensor::zeros(
                (config.llm.vocab_size - rows, cols),
                t.dtype(),
                t.device(),
            )?;
            tensors.insert(
                emb.to_string(),
                Stored::Dense(candle_core::Tensor::cat(&[&t, &pad], 0)?),
            );
        }
    }
    let wanted: std::collections::BTreeSet<String> =
        specs(&config).into_iter().map(|s| s.name).collect();
    for name in &wanted {
        if !tensors.contains_key(name) {
            return Err(RuntimeError::Tensor {
                file: dir.display().to_string(),
                tensor: name.clone(),
                message: "missing from the checkpoint".into(),
            });
        }
    }
    tensors.retain(|k, _| wanted.contains(k));
    Ok(Imported {
        config,
        tokenizer,
        store: Store::File {
            file: dir.display().to_string(),
            tensors,
            upcast: false,
        },
    })
}
