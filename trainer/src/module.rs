//! A trainable module (the PRM or the PG-VLA): the runtime's `Vlm` over trainable variables,
//! saved and loaded as the runtime's f32 safetensors, and frozen into plain tensors (a
//! snapshot) for rollouts through the runtime's own agent loop.

use crate::error::{file_err, Result};
use candle_core::Var;
use pthink_runtime::weights::{io, module_bytes, Loader, Store, Stored};
use pthink_runtime::{Agent, ModelConfig, Precision, Tokenizer, Vlm, VlmConfig};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

pub struct TrainModule {
    pub cfg: VlmConfig,
    pub store: Store,
    /// The model over the variables: optimiser updates are visible to it without a reload.
    pub vlm: Vlm,
    max_positions: usize,
}

impl TrainModule {
    pub fn new(cfg: &VlmConfig, seed: u64, max_positions: usize) -> Result<TrainModule> {
        let store = Store::vars(cfg, seed)?;
        let vlm = Vlm::load(cfg, &Loader::new(&store), max_positions)?;
        Ok(TrainModule {
            cfg: cfg.clone(),
            store,
            vlm,
            max_positions,
        })
    }

    pub fn vars(&self) -> Vec<(String, Var)> {
        self.store.variables()
    }

    /// The module's f32 safetensors bytes (the runtime's format).
    pub fn to_bytes(&self, precision: Precision) -> Result<Vec<u8>> {
        Ok(module_bytes(&self.cfg, &self.store, precision)?)
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        write_atomic(path, &self.to_bytes(Precision::F32)?)
    }

    /// Overwrites the variables with a saved module (f32, f16 or int8 file of this shape).
    pub fn load(&self, path: &Path) -> Result<()> {
        self.load_matching(path, &[])
    }

    /// Overwrites the variables with those of a saved module of the same shapes, leaving the
    /// ones whose names start with one of `optional` where the file lacks them (a base has no
    /// numeric-progress head). Any other missing or mis-shaped tensor is an error.
    pub fn load_matching(&self, path: &Path, optional: &[&str]) -> Result<()> {
        self.set_from(path, &read_tensors(path)?, optional)
    }

    /// [`Self::load_matching`] from `tensors`, already read from `path` (named in errors).
    fn set_from(
        &self,
        path: &Path,
        tensors: &BTreeMap<String, candle_core::Tensor>,
        optional: &[&str],
    ) -> Result<()> {
        for (n, var) in self.vars() {
            let Some(t) = tensors.get(&n) else {
                if optional.iter().any(|o| n.starts_with(o)) {
                    continue;
                }
                return Err(file_err(path, format!("tensor `{n}` is missing")));
            };
            let upscaled = upscale_patch_kernel(&n, t, var.as_tensor().dims())?;
            let t = upscaled.as_ref().unwrap_or(t);
            if t.dims() != var.as_tensor().dims() {
                return Err(file_err(
                    path,
                    format!(
                        "tensor `{n}` has shape {:?}, this model needs {:?}",
                        t.dims(),
                        var.as_tensor().dims()
                    ),
                ));
            }
            var.set(&t.to_dtype(candle_core::DType::F32)?)?;
        }
        Ok(())
    }

    /// [`Self::load_matching`] into a decoder that may be deeper than the file's: the file's
    /// `n` decoder layers fill layers `0..n`, and each layer after them starts as the identity
    /// (its attention output and MLP down projections zero, so the residual stream passes
    /// through it unchanged; the rest keeps its seeded init). Returns how many layers grew.
    /// A file with more layers than this decoder is an error naming both counts.
    pub fn load_grown(&self, path: &Path, optional: &[&str]) -> Result<usize> {
        const LAYER: &str = "llm.model.layers.";
        let tensors = read_tensors(path)?;
        let theirs = tensors
            .keys()
            .filter_map(|n| {
                n.strip_prefix(LAYER)?
                    .split('.')
                    .next()?
                    .parse::<usize>()
                    .ok()
            })
            .map(|i| i + 1)
            .max()
            .unwrap_or(0);
        let ours = self.cfg.llm.num_hidden_layers;
        if theirs > ours {
            return Err(file_err(
                path,
                format!("its decoder has {theirs} layers, this model's {ours}"),
            ));
        }
        let grown: Vec<String> = (theirs..ours).map(|i| format!("{LAYER}{i}.")).collect();
        let mut skip: Vec<&str> = optional.to_vec();
        skip.extend(grown.iter().map(|g| g.as_str()));
        self.set_from(path, &tensors, &skip)?;
        for (n, var) in self.vars() {
            let out = n.ends_with("self_attn.o_proj.weight") || n.ends_with("mlp.down_proj.weight");
            if out && grown.iter().any(|g| n.starts_with(g)) {
                var.set(&var.as_tensor().zeros_like()?)?;
            }
        }
        Ok(ours - theirs)
    }

    /// Sets this module's vision tower to `other`'s (the frozen tower both modules share).
    pub fn copy_vision_from(&self, other: &TrainModule) -> Result<()> {
        let theirs: BTreeMap<String, Var> = other.vars().into_iter().collect();
        for (n, v) in self.vars() {
            if n.starts_with("vision_tower.") {
                if let Some(o) = theirs.get(&n) {
                    v.set(&o.as_tensor().detach().copy()?)?;
                }
            }
        }
        Ok(())
    }

    /// A frozen copy (no gradient tracking) for inference.
    pub fn snapshot(&self) -> Result<Vlm> {
        let mut tensors = BTreeMap::new();
        for (n, v) in self.vars() {
            tensors.insert(n, Stored::Dense(v.as_tensor().detach().copy()?));
        }
        let store = Store::File {
            file: "(trainer snapshot)".into(),
            tensors,
            upcast: false,
        };
        Ok(Vlm::load(
            &self.cfg,
            &Loader::new(&store),
            self.max_positions,
        )?)
    }
}

/// The runtime's agent over snapshots of both modules (f32): what the exported model runs.
pub fn agent(
    cfg: &ModelConfig,
    tok: &Tokenizer,
    prm: &TrainModule,
    pgvla: &TrainModule,
) -> Result<Arc<Agent>> {
    agent_of(cfg, tok, prm.snapshot()?, pgvla.snapshot()?)
}

/// The runtime's agent over frozen modules (f32).
pub fn agent_of(cfg: &ModelConfig, tok: &Tokenizer, prm: Vlm, pgvla: Vlm) -> Result<Arc<Agent>> {
    Ok(Arc::new(Agent::new(
        cfg.clone(),
        tok.clone(),
        prm,
        pgvla,
        Precision::F32,
    )?))
}

/// A patch embedding of `p`-pixel patches (`[hidden, 3 p p]`) as one of `s p`-pixel patches,
/// where this model reads frames `s` times larger with the same patch grid: each weight
/// spreads over the `s x s` pixels its pixel became, divided by `s^2`. The tower then computes
/// on a frame exactly what the old one computed on the frame's `s x s` average pooling
/// (docs/METHOD.md, "Frame resolution"). `None` for any other tensor or shape pair.
fn upscale_patch_kernel(
    name: &str,
    t: &candle_core::Tensor,
    ours: &[usize],
) -> Result<Option<candle_core::Tensor>> {
    let (&[rows, theirs], &[our_rows, wanted]) = (t.dims(), ours) else {
        return Ok(None);
    };
    if !name.ends_with("embeddings.patch_embedding.weight") || rows != our_rows || theirs >= wanted
    {
        return Ok(None);
    }
    let side = |n: usize| {
        let p = ((n / 3) as f64).sqrt().round() as usize;
        (p * p * 3 == n).then_some(p)
    };
    let (Some(p), Some(big)) = (side(theirs), side(wanted)) else {
        return Ok(None);
    };
    if !big.is_multiple_of(p) {
        return Ok(None);
    }
    let s = big / p;
    let up = t
        .to_dtype(candle_core::DType::F32)?
        .reshape((rows, 3, p, 1, p, 1))?
        .broadcast_as((rows, 3, p, s, p, s))?
        .reshape((rows, 3 * big * big))?
        .affine(1.0 / (s * s) as f64, 0.0)?;
    Ok(Some(up))
}

/// A saved module's tensors by name, each dense (the file may be f32, f16 or int8).
fn read_tensors(path: &Path) -> Result<BTreeMap<String, candle_core::Tensor>> {
    let bytes = std::fs::read(path).map_err(|e| file_err(path, e))?;
    let store = io::deserialize(&path.display().to_string(), &bytes, true)?;
    Ok(io::dense_tensors(&store)?)
}

/// The runtime's atomic write, creating the parent directory first.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(|e| file_err(d, e))?;
    }
    Ok(pthink_runtime::model_dir::write_atomic(path, bytes)?)
}
