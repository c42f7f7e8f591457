//! The one description of a model directory (docs/METHOD.md, "Files"):
//!
//! ```text
//! config.json                   the ModelConfig
//! tokenizer.json                the word-level tokenizer
//! {prm,pgvla}.{f32,f16,int8}.safetensors   each module's weights, at one or more precisions
//! ```
//!
//! Every crate reads and writes model directories through [`ModelDir`]; writes are atomic
//! (a temporary file in the same directory, then a rename), so a reader never sees half a file.
//! The trainer's checkpoint files are named here too ([`safetensors_name`]).

use crate::config::ModelConfig;
use crate::error::{Result, RuntimeError};
use crate::tokenizer::Tokenizer;
use crate::weights::Precision;
use std::path::{Path, PathBuf};

/// The two modules of Progress-Think.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Module {
    /// The Progress Reasoning Module.
    Prm,
    /// The Progress-Guided VLA.
    PgVla,
}

impl Module {
    pub const ALL: [Module; 2] = [Module::Prm, Module::PgVla];

    /// The name in file names and messages: `prm`, `pgvla`.
    pub fn name(self) -> &'static str {
        match self {
            Module::Prm => "prm",
            Module::PgVla => "pgvla",
        }
    }
}

impl std::fmt::Display for Module {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// `stem.safetensors`: the name of any safetensors file pthink writes (model weights,
/// checkpoints, optimiser state).
pub fn safetensors_name(stem: &str) -> String {
    format!("{stem}.safetensors")
}

/// Writes `bytes` to `path` atomically: a temporary file next to it, then a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let file_err = |p: &Path, e: std::io::Error| RuntimeError::File {
        path: p.display().to_string(),
        message: e.to_string(),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.tmp.{}", std::process::id()));
    std::fs::write(&tmp, bytes).map_err(|e| file_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        file_err(path, e)
    })
}

/// A model directory (it need not exist yet: [`ModelDir::create`] makes it).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ModelDir {
    path: PathBuf,
}

impl ModelDir {
    pub const CONFIG: &'static str = "config.json";
    pub const TOKENIZER: &'static str = "tokenizer.json";

    /// The directory at `path`, unchecked.
    pub fn at(path: impl Into<PathBuf>) -> ModelDir {
        ModelDir { path: path.into() }
    }

    /// The directory at `path`, which must hold a `config.json`.
    pub fn open(path: impl Into<PathBuf>) -> Result<ModelDir> {
        let d = ModelDir::at(path);
        if !d.config_path().is_file() {
            return Err(RuntimeError::File {
                path: d.path.display().to_string(),
                message: format!("not a model directory (no {})", ModelDir::CONFIG),
            });
        }
        Ok(d)
    }

    /// Creates the directory (and its parents) if needed.
    pub fn create(path: impl Into<PathBuf>) -> Result<ModelDir> {
        let d = ModelDir::at(path);
        std::fs::create_dir_all(&d.path).map_err(|e| RuntimeError::File {
            path: d.path.display().to_string(),
            message: format!("cannot create the directory: {e}"),
        })?;
        Ok(d)
    }

    /// Whether `path` is a model directory with both modules' weights at `precision`.
    pub fn has(path: &Path, precision: Precision) -> bool {
        let d = ModelDir::at(path);
        d.config_path().is_file() && Module::ALL.iter().all(|&m| d.has_weights(m, precision))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn config_path(&self) -> PathBuf {
        self.path.join(ModelDir::CONFIG)
    }

    pub fn tokenizer_path(&self) -> PathBuf {
        self.path.join(ModelDir::TOKENIZER)
    }

    /// `prm.int8.safetensors` and the like.
    pub fn weights_name(module: Module, precision: Precision) -> String {
        safetensors_name(&format!("{}.{}", module.name(), precision.name()))
    }

    pub fn weights_path(&self, module: Module, precision: Precision) -> PathBuf {
        self.path.join(ModelDir::weights_name(module, precision))
    }

    fn has_weights(&self, module: Module, precision: Precision) -> bool {
        self.weights_path(module, precision).is_file()
    }

    /// The precisions at which `module`'s weights are present, most precise first.
    pub fn precisions(&self, module: Module) -> Vec<Precision> {
        Precision::ALL
            .into_iter()
            .filter(|&p| self.has_weights(module, p))
            .collect()
    }

    /// The most precise weights of `module` present (the source to quantize or fine-tune).
    pub fn most_precise(&self, module: Module) -> Result<Precision> {
        self.precisions(module)
            .first()
            .copied()
            .ok_or_else(|| RuntimeError::File {
                path: self.path.display().to_string(),
                message: format!(
                    "no {module} weights at any precision ({module}.{{f32,f16,int8}}.safetensors)"
                ),
            })
    }

    /// Reads a file of the directory, naming it in the error; a missing weights file says at
    /// which precisions its module is there.
    pub fn read(&self, name: &str) -> Result<Vec<u8>> {
        let p = self.path.join(name);
        std::fs::read(&p).map_err(|e| {
            let mut message = e.to_string();
            if e.kind() == std::io::ErrorKind::NotFound {
                message.push_str(&self.missing_weights_hint(name));
            }
            RuntimeError::File {
                path: p.display().to_string(),
                message,
            }
        })
    }

    pub fn read_weights(&self, module: Module, precision: Precision) -> Result<Vec<u8>> {
        self.read(&ModelDir::weights_name(module, precision))
    }

    /// `config.json`, parsed and validated.
    pub fn config(&self) -> Result<ModelConfig> {
        let bytes = self.read(ModelDir::CONFIG)?;
        let cfg: ModelConfig = serde_json::from_slice(&bytes).map_err(|e| RuntimeError::File {
            path: self.config_path().display().to_string(),
            message: format!("invalid model config: {e}"),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn tokenizer(&self) -> Result<Tokenizer> {
        let bytes = self.read(ModelDir::TOKENIZER)?;
        Tokenizer::from_bytes(&self.tokenizer_path().display().to_string(), &bytes)
    }

    pub fn write_config(&self, cfg: &ModelConfig) -> Result<()> {
        let s = serde_json::to_string_pretty(cfg)
            .map_err(|e| RuntimeError::Invalid(format!("serialising the model config: {e}")))?;
        write_atomic(&self.config_path(), s.as_bytes())
    }

    pub fn write_tokenizer(&self, tok: &Tokenizer) -> Result<()> {
        write_atomic(&self.tokenizer_path(), tok.to_json().as_bytes())
    }

    /// Writes `config.json` and `tokenizer.json` from bytes already read (a copy).
    pub fn write_raw(&self, name: &str, bytes: &[u8]) -> Result<()> {
        if name != ModelDir::CONFIG && name != ModelDir::TOKENIZER {
            return Err(RuntimeError::Invalid(format!(
                "{name} is not a model directory's config or tokenizer"
            )));
        }
        write_atomic(&self.path.join(name), bytes)
    }

    pub fn write_weights(&self, module: Module, precision: Precision, bytes: &[u8]) -> Result<()> {
        write_atomic(&self.weights_path(module, precision), bytes)
    }

    fn missing_weights_hint(&self, name: &str) -> String {
        let Some((module, precision)) = Module::ALL
            .into_iter()
            .flat_map(|m| Precision::ALL.into_iter().map(move |p| (m, p)))
            .find(|&(m, p)| name == ModelDir::weights_name(m, p))
        else {
            return String::new();
        };
        let present: Vec<&str> = self
            .precisions(module)
            .into_iter()
            .filter(|&p| p != precision)
            .map(Precision::name)
            .collect();
        if present.is_empty() {
            format!(" (no {module} weights at any precision in this directory)")
        } else {
            format!(
                " (this directory has {module} weights at {} only; load that precision, or export {})",
                present.join(", "),
                precision.name()
            )
        }
    }
}
