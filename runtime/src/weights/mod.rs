//! Weights: the tensor names and shapes of a module (HF/NVILA names under `vision_tower.`,
//! `mm_projector.` and `llm.`), seeded random initialisation, and the loader the model parts
//! read from (a safetensors file at f32/f16/bf16/int8, or the trainer's variables).

pub mod io;
pub mod nvila;

use crate::config::VlmConfig;
use crate::error::{Result, RuntimeError};
use crate::model::layers::Weight;
use candle_core::quantized::{QMatMul, QTensor};
use candle_core::{DType, Device, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};

/// Storage precision of a model file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    F32,
    F16,
    /// Q8_0: I8 blocks of 32 with an F16 scale each; matmul weights whose input width is not a
    /// multiple of 32 (SigLIP's 4304) and the patch embedding stay F16.
    Int8,
}

impl Precision {
    pub const ALL: [Precision; 3] = [Precision::F32, Precision::F16, Precision::Int8];

    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
            Precision::Int8 => "int8",
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = RuntimeError;
    fn from_str(s: &str) -> Result<Precision> {
        Precision::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| RuntimeError::UnknownPrecision(s.to_string()))
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What a tensor is, which decides its initialisation and whether int8 applies.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// `[out, in]` weight of a matmul.
    Matmul,
    /// Token embedding table (also the tied LM head).
    Embedding,
    /// Learned position embeddings.
    Position,
    /// Norm scale (initialised to 1).
    Scale,
    /// Bias or norm shift (initialised to 0).
    Bias,
}

#[derive(Clone, Debug)]
pub struct Spec {
    pub name: String,
    pub shape: Vec<usize>,
    pub kind: Kind,
}

impl Spec {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether this tensor is stored as Q8_0 in an int8 file.
    pub fn quantizable(&self) -> bool {
        matches!(self.kind, Kind::Matmul | Kind::Embedding)
            && self.shape.len() == 2
            && self.shape[1].is_multiple_of(32)
    }
}

/// A module's parameter counts by part (the tensors under `vision_tower.`, `mm_projector.`
/// and `llm.`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ParamCounts {
    pub vision: usize,
    pub projector: usize,
    pub llm: usize,
}

impl ParamCounts {
    pub fn of(cfg: &VlmConfig) -> ParamCounts {
        let specs = specs(cfg);
        let under = |p: &str| {
            specs
                .iter()
                .filter(|s| s.name.starts_with(p))
                .map(Spec::numel)
                .sum::<usize>()
        };
        ParamCounts {
            vision: under("vision_tower."),
            projector: under("mm_projector."),
            llm: under("llm."),
        }
    }

    pub fn total(&self) -> usize {
        self.vision + self.projector + self.llm
    }
}

/// Every tensor of a module, in a fixed order.
pub fn specs(cfg: &VlmConfig) -> Vec<Spec> {
    let mut out = Vec::new();
    let mut add =
        |name: String, shape: Vec<usize>, kind: Kind| out.push(Spec { name, shape, kind });
    let v = &cfg.vision;
    let w = v.hidden_size;
    let p = v.patch_size;
    let n_patches = (v.image_size / p).pow(2);
    let vt = "vision_tower.vision_model";
    add(
        format!("{vt}.embeddings.patch_embedding.weight"),
        vec![w, 3 * p * p],
        Kind::Matmul,
    );
    add(
        format!("{vt}.embeddings.patch_embedding.bias"),
        vec![w],
        Kind::Bias,
    );
    add(
        format!("{vt}.embeddings.position_embedding.weight"),
        vec![n_patches, w],
        Kind::Position,
    );
    for i in 0..crate::model::vit::used_layers(v) {
        let b = format!("{vt}.encoder.layers.{i}");
        for ln in ["layer_norm1", "layer_norm2"] {
            add(format!("{b}.{ln}.weight"), vec![w], Kind::Scale);
            add(format!("{b}.{ln}.bias"), vec![w], Kind::Bias);
        }
        for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            add(
                format!("{b}.self_attn.{proj}.weight"),
                vec![w, w],
                Kind::Matmul,
            );
            add(format!("{b}.self_attn.{proj}.bias"), vec![w], Kind::Bias);
        }
        add(
            format!("{b}.mlp.fc1.weight"),
            vec![v.intermediate_size, w],
            Kind::Matmul,
        );
        add(
            format!("{b}.mlp.fc1.bias"),
            vec![v.intermediate_size],
            Kind::Bias,
        );
        add(
            format!("{b}.mlp.fc2.weight"),
            vec![w, v.intermediate_size],
            Kind::Matmul,
        );
        add(format!("{b}.mlp.fc2.bias"), vec![w], Kind::Bias);
    }
    if v.select_layer == -1 || v.select_layer == v.num_hidden_layers as i32 {
        add(format!("{vt}.post_layernorm.weight"), vec![w], Kind::Scale);
        add(format!("{vt}.post_layernorm.bias"), vec![w], Kind::Bias);
    }
    let l = &cfg.llm;
    let h = l.hidden_size;
    let merged = cfg.merge * cfg.merge * w;
    add(
        "mm_projector.layers.1.weight".into(),
        vec![merged],
        Kind::Scale,
    );
    add(
        "mm_projector.layers.1.bias".into(),
        vec![merged],
        Kind::Bias,
    );
    add(
        "mm_projector.layers.2.weight".into(),
        vec![h, merged],
        Kind::Matmul,
    );
    add("mm_projector.layers.2.bias".into(), vec![h], Kind::Bias);
    add(
        "mm_projector.layers.4.weight".into(),
        vec![h, h],
        Kind::Matmul,
    );
    add("mm_projector.layers.4.bias".into(), vec![h], Kind::Bias);
    let kv = l.num_key_value_heads * (h / l.num_attention_heads);
    add(
        "llm.model.embed_tokens.weight".into(),
        vec![l.vocab_size, h],
        Kind::Embedding,
    );
    for i in 0..l.num_hidden_layers {
        let b = format!("llm.model.layers.{i}");
        add(format!("{b}.input_layernorm.weight"), vec![h], Kind::Scale);
        add(
            format!("{b}.post_attention_layernorm.weight"),
            vec![h],
            Kind::Scale,
        );
        for (proj, out) in [("q_proj", h), ("k_proj", kv), ("v_proj", kv)] {
            add(
                format!("{b}.self_attn.{proj}.weight"),
                vec![out, h],
                Kind::Matmul,
            );
            if l.qkv_bias {
                add(format!("{b}.self_attn.{proj}.bias"), vec![out], Kind::Bias);
            }
        }
        add(
            format!("{b}.self_attn.o_proj.weight"),
            vec![h, h],
            Kind::Matmul,
        );
        add(
            format!("{b}.mlp.gate_proj.weight"),
            vec![l.intermediate_size, h],
            Kind::Matmul,
        );
        add(
            format!("{b}.mlp.up_proj.weight"),
            vec![l.intermediate_size, h],
            Kind::Matmul,
        );
        add(
            format!("{b}.mlp.down_proj.weight"),
            vec![h, l.intermediate_size],
            Kind::Matmul,
        );
    }
    add("llm.model.norm.weight".into(), vec![h], Kind::Scale);
    if !l.tie_word_embeddings {
        add(
            "llm.lm_head.weight".into(),
            vec![l.vocab_size, h],
            Kind::Matmul,
        );
    }
    if cfg.progress_head {
        // One output row: kept dense (Position is dense in every precision).
        add("progress_head.weight".into(), vec![1, h], Kind::Position);
        add("progress_head.bias".into(), vec![1], Kind::Bias);
    }
    out
}

/// Total parameters of a module.
pub fn parameter_count(cfg: &VlmConfig) -> usize {
    specs(cfg).iter().map(Spec::numel).sum()
}

/// A seeded random value for a tensor: the stream depends on the seed and the tensor's name
/// only, so that adding a tensor never changes the others.
pub fn random_tensor(spec: &Spec, seed: u64) -> Result<Tensor> {
    use rand::Rng;
    let n = spec.numel();
    let data: Vec<f32> = match spec.kind {
        Kind::Scale => vec![1.0; n],
        Kind::Bias => vec![0.0; n],
        Kind::Matmul | Kind::Embedding | Kind::Position => {
            let mut h: u64 = 0xcbf2_9ce4_8422_2325;
            for b in spec.name.bytes() {
                h = (h ^ b as u64).wrapping_mul(0x100_0000_01b3);
            }
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ h);
            // Uniform with the variance of N(0, 0.02^2): cheap, and enough for random weights.
            let a = 0.02f32 * 3f32.sqrt();
            (0..n).map(|_| rng.random_range(-a..a)).collect()
        }
    };
    Ok(Tensor::from_vec(data, spec.shape.as_slice(), &Device::Cpu)?)
}

/// Token embeddings: dense, or Q8_0 rows dequantised on lookup (shared with the tied head).
#[derive(Clone, Debug)]
pub enum Embedding {
    Dense(Tensor),
    Q8 {
        /// On the CPU.
        table: Arc<QTensor>,
        matmul: Arc<QMatMul>,
        hidden: usize,
        /// Where looked-up rows go.
        device: Device,
    },
}

impl Embedding {
    pub fn lookup(&self, ids: &[u32]) -> candle_core::Result<Tensor> {
        match self {
            Embedding::Dense(t) => {
                let idx = Tensor::new(ids, t.device())?;
                let e = t.index_select(&idx, 0)?;
                if e.dtype() == DType::F32 {
                    Ok(e)
                } else {
                    e.to_dtype(DType::F32)
                }
            }
            Embedding::Q8 {
                table,
                hidden,
                device,
                ..
            } => {
                let raw = table.data()?;
                let vocab = table.shape().dims()[0];
                let row_bytes = hidden / 32 * io::Q8_BLOCK_BYTES;
                let mut out = Vec::with_capacity(ids.len() * hidden);
                for &id in ids {
                    let id = id as usize;
                    if id >= vocab {
                        candle_core::bail!("token id {id} is outside the vocabulary of {vocab}");
                    }
                    io::dequantize_row(&raw[id * row_bytes..(id + 1) * row_bytes], &mut out);
                }
                Tensor::from_vec(out, (ids.len(), *hidden), &Device::Cpu)?.to_device(device)
            }
        }
    }
}

/// A stored tensor.
#[derive(Clone, Debug)]
pub enum Stored {
    Dense(Tensor),
    Q8(Arc<QTensor>),
}

/// Where tensors come from.
pub enum Store {
    /// A loaded model file (`file` names it in errors).
    File {
        file: String,
        tensors: BTreeMap<String, Stored>,
        /// Convert dense matmul weights to f32 at load (int8 files keep their non-Q8 weights
        /// in F16 on disk; f32 multiplies faster on CPUs).
        upcast: bool,
    },
    /// The trainer's variables (created from the specs).
    Vars(Mutex<BTreeMap<String, Var>>),
}

impl Store {
    /// Fresh trainable variables for a module, seeded.
    pub fn vars(cfg: &VlmConfig, seed: u64) -> Result<Store> {
        let mut map = BTreeMap::new();
        for s in specs(cfg) {
            map.insert(s.name.clone(), Var::from_tensor(&random_tensor(&s, seed)?)?);
        }
        Ok(Store::Vars(Mutex::new(map)))
    }

    /// The variables, by name (for the optimiser and for saving).
    pub fn variables(&self) -> Vec<(String, Var)> {
        match self {
            Store::Vars(m) => m
                .lock()
                .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
                .unwrap_or_default(),
            Store::File { .. } => Vec::new(),
        }
    }

    fn file(&self) -> &str {
        match self {
            Store::File { file, .. } => file,
            Store::Vars(_) => "(trainer variables)",
        }
    }

    fn get(&self, name: &str) -> Option<Stored> {
        match self {
            Store::File { tensors, .. } => tensors.get(name).cloned(),
            Store::Vars(m) => m
                .lock()
                .ok()
                .and_then(|m| m.get(name).map(|v| Stored::Dense(v.as_tensor().clone()))),
        }
    }
}

/// A view of a store under a name prefix.
pub struct Loader<'a> {
    store: &'a Store,
    prefix: String,
    /// Where the tensors it gives live (the store itself is on the CPU).
    device: Device,
}

impl<'a> Loader<'a> {
    /// Tensors on the CPU.
    pub fn new(store: &'a Store) -> Loader<'a> {
        Loader::on(store, &Device::Cpu)
    }

    /// Tensors on `device` (crate::device): copied there as they are loaded.
    pub fn on(store: &'a Store, device: &Device) -> Loader<'a> {
        Loader {
            store,
            prefix: String::new(),
            device: device.clone(),
        }
    }

    pub fn push(&self, p: &str) -> Loader<'a> {
        Loader {
            store: self.store,
            prefix: self.full(p),
            device: self.device.clone(),
        }
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// A CPU Q8_0 tensor on this loader's device.
    fn q8_here(&self, q: Arc<QTensor>) -> Result<Arc<QTensor>> {
        if self.device.is_cpu() {
            return Ok(q);
        }
        Ok(Arc::new(io::q8_on(&q, &self.device)?))
    }

    fn full(&self, n: &str) -> String {
        if self.prefix.is_empty() {
            n.to_string()
        } else {
            format!("{}.{n}", self.prefix)
        }
    }

    fn err(&self, name: &str, message: String) -> RuntimeError {
        RuntimeError::Tensor {
            file: self.store.file().to_string(),
            tensor: name.to_string(),
            message,
        }
    }

    fn fetch(&self, n: &str, shape: &[usize]) -> Result<Stored> {
        let name = self.full(n);
        let stored = self
            .store
            .get(&name)
            .ok_or_else(|| self.err(&name, "missing".into()))?;
        let dims = match &stored {
            Stored::Dense(t) => t.dims().to_vec(),
            Stored::Q8(q) => q.shape().dims().to_vec(),
        };
        if dims != shape {
            return Err(self.err(&name, format!("shape {dims:?}, expected {shape:?}")));
        }
        Ok(stored)
    }

    /// An f32 tensor (norms, biases, position embeddings).
    pub fn dense(&self, n: &str, shape: &[usize]) -> Result<Tensor> {
        let t = match self.fetch(n, shape)? {
            Stored::Dense(t) if t.dtype() == DType::F32 => t,
            Stored::Dense(t) => t.to_dtype(DType::F32)?,
            Stored::Q8(q) => q.dequantize(&Device::Cpu)?,
        };
        Ok(t.to_device(&self.device)?)
    }

    /// A matmul weight `[out, in]`.
    pub fn matmul(&self, n: &str, out: usize, inp: usize) -> Result<Weight> {
        match self.fetch(n, &[out, inp])? {
            Stored::Q8(q) if inp <= crate::model::layers::NARROW_WIDTH => {
                let dense = q.dequantize(&Device::Cpu)?.to_device(&self.device)?;
                Ok(Weight::Q8Narrow(
                    Arc::new(QMatMul::from_arc(self.q8_here(q)?)?),
                    dense,
                ))
            }
            Stored::Q8(q) => match crate::model::layers::tile_width(out, inp) {
                Some(width) => Ok(Weight::Q8Padded(
                    Arc::new(QMatMul::from_arc(
                        self.q8_here(Arc::new(io::q8_pad_cols(&q, width)?))?,
                    )?),
                    width - inp,
                )),
                None => Ok(Weight::Q8(Arc::new(QMatMul::from_arc(self.q8_here(q)?)?))),
            },
            Stored::Dense(t) => Ok(Weight::Dense(
                self.matmul_dtype(t)?.to_device(&self.device)?,
            )),
        }
    }

    fn matmul_dtype(&self, t: Tensor) -> Result<Tensor> {
        let upcast = matches!(self.store, Store::File { upcast: true, .. });
        Ok(match t.dtype() {
            DType::F32 => t,
            DType::F16 if !upcast => t,
            _ => t.to_dtype(DType::F32)?,
        })
    }

    pub fn embedding(&self, n: &str, vocab: usize, hidden: usize) -> Result<Embedding> {
        match self.fetch(n, &[vocab, hidden])? {
            // The table stays on the CPU for row lookups; the tied head's copy is on the device.
            Stored::Q8(q) => Ok(Embedding::Q8 {
                matmul: Arc::new(QMatMul::from_arc(self.q8_here(q.clone())?)?),
                table: q,
                hidden,
                device: self.device.clone(),
            }),
            Stored::Dense(t) => Ok(Embedding::Dense(
                self.matmul_dtype(t)?.to_device(&self.device)?,
            )),
        }
    }
}

/// Safetensors bytes of a module with seeded random weights at `precision` (tensor by tensor,
/// so a 2B model never exists in f32 all at once).
pub fn random_module_bytes(cfg: &VlmConfig, seed: u64, precision: Precision) -> Result<Vec<u8>> {
    let mut enc = Vec::new();
    for s in specs(cfg) {
        let t = random_tensor(&s, seed)?;
        enc.push((s.name.clone(), io::encode(&s, &t, precision)?));
    }
    io::serialize(&enc, precision)
}

/// The store `io::deserialize(random_module_bytes(..))` gives, built tensor by tensor: an 8B
/// model's weights exist once, not three times (encoded, file bytes, store). Tensors are
/// generated and quantised in parallel; each has its own seeded stream, so the result does
/// not depend on the thread count (single-threaded on wasm32).
pub fn random_store(cfg: &VlmConfig, seed: u64, precision: Precision) -> Result<Store> {
    use rayon::prelude::*;
    let tensors = specs(cfg)
        .into_par_iter()
        .map(|s| {
            let enc = io::encode(&s, &random_tensor(&s, seed)?, precision)?;
            Ok((s.name.clone(), io::stored(&enc)?))
        })
        .collect::<Result<BTreeMap<_, _>>>()?;
    Ok(Store::File {
        file: format!("random {} weights (seed {seed})", precision.name()),
        tensors,
        upcast: precision == Precision::Int8,
    })
}

/// Safetensors bytes of a module's tensors (from a store: trained variables or a loaded file)
/// at `precision`.
pub fn module_bytes(cfg: &VlmConfig, store: &Store, precision: Precision) -> Result<Vec<u8>> {
    let dense = io::dense_tensors(store)?;
    let mut enc = Vec::new();
    for s in specs(cfg) {
        let t = dense.get(&s.name).ok_or_else(|| RuntimeError::Tensor {
            file: store.file().to_string(),
            tensor: s.name.clone(),
            message: "missing".into(),
        })?;
        if t.dims() != s.shape.as_slice() {
            return Err(RuntimeError::Tensor {
                file: store.file().to_string(),
                tensor: s.name.clone(),
                message: format!("shape {:?}, expected {:?}", t.dims(), s.shape),
            });
        }
        enc.push((s.name.clone(), io::encode(&s, t, precision)?));
    }
    io::serialize(&enc, precision)
}

/// Bytes a module takes at each precision (weights only).
pub fn module_size(cfg: &VlmConfig, precision: Precision) -> usize {
    specs(cfg)
        .iter()
        .map(|s| match precision {
            Precision::F32 => 4 * s.numel(),
            Precision::F16 => 2 * s.numel(),
            Precision::Int8 if s.quantizable() => s.numel() + s.numel() / 32 * 2,
            Precision::Int8 => 2 * s.numel(),
        })
        .sum()
}
