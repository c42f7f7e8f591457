//! Per-episode caches: a KV cache per model with checkpoint and truncate (K/V live in
//! preallocated buffers; truncating only moves the length, appending writes in place), and
//! the frame-embedding cache (each frame goes through each model's ViT once).

use crate::config::DecoderConfig;
use candle_core::{DType, Device, Result, Tensor};

#[derive(Debug)]
pub struct KvCache {
    device: Device,
    k: Vec<Tensor>,
    v: Vec<Tensor>,
    len: usize,
    cap: usize,
    kv_heads: usize,
    head_dim: usize,
    /// Position gaps (`(entries before it, positions skipped)`, in order): the tokens
    /// appended after a gap take RoPE positions that many places further on.
    gaps: Vec<(usize, usize)>,
}

impl KvCache {
    /// A cache on the CPU.
    pub fn new(cfg: &DecoderConfig, capacity: usize) -> Result<KvCache> {
        KvCache::on(cfg, capacity, &Device::Cpu)
    }

    /// A cache on `device` (the model's, [`crate::Vlm::device`]).
    pub fn on(cfg: &DecoderConfig, capacity: usize, device: &Device) -> Result<KvCache> {
        let kv_heads = cfg.num_key_value_heads;
        let head_dim = cfg.hidden_size / cfg.num_attention_heads;
        let cap = capacity.max(1);
        let alloc = || Tensor::zeros((1, kv_heads, cap, head_dim), DType::F32, device);
        let mut k = Vec::with_capacity(cfg.num_hidden_layers);
        let mut v = Vec::with_capacity(cfg.num_hidden_layers);
        for _ in 0..cfg.num_hidden_layers {
            k.push(alloc()?);
            v.push(alloc()?);
        }
        Ok(KvCache {
            device: device.clone(),
            k,
            v,
            len: 0,
            cap,
            kv_heads,
            head_dim,
            gaps: Vec::new(),
        })
    }

    /// Tokens cached.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// A point to come back to with [`KvCache::truncate`].
    pub fn checkpoint(&self) -> usize {
        self.len
    }

    /// Forgets everything after `len` tokens (and the position gaps opened after them).
    pub fn truncate(&mut self, len: usize) {
        self.len = self.len.min(len);
        let len = self.len;
        self.gaps.retain(|&(at, _)| at < len);
    }

    /// Skips `n` RoPE positions: the next tokens appended take positions `n` places after
    /// where they would have been (no entries are added). Undone by truncating to a length
    /// at or before this point.
    pub fn skip_positions(&mut self, n: usize) {
        if n > 0 {
            self.gaps.push((self.len, n));
        }
    }

    /// The RoPE position the next appended token takes: the entries cached plus every gap.
    pub fn next_position(&self) -> usize {
        self.len + self.gaps.iter().map(|&(_, n)| n).sum::<usize>()
    }

    /// Bytes held by the buffers.
    pub fn bytes(&self) -> usize {
        buffer_bytes(self.k.len(), self.kv_heads, self.cap, self.head_dim)
    }

    /// Bytes [`KvCache::new`] allocates for `capacity` tokens of a decoder.
    pub fn bytes_for(cfg: &DecoderConfig, capacity: usize) -> usize {
        buffer_bytes(
            cfg.num_hidden_layers,
            cfg.num_key_value_heads,
            capacity.max(1),
            cfg.hidden_size / cfg.num_attention_heads,
        )
    }

    /// Writes layer `layer`'s new K/V (`[1, kv_heads, t, head_dim]`) after the cached tokens
    /// and returns views of everything cached for that layer, new tokens included.
    pub(crate) fn append(
        &mut self,
        layer: usize,
        k: &Tensor,
        v: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let t = k.dim(2)?;
        if self.len + t > self.cap {
            self.grow((self.len + t).max(self.cap * 2))?;
        }
        self.k[layer].slice_set(&k.contiguous()?, 2, self.len)?;
        self.v[layer].slice_set(&v.contiguous()?, 2, self.len)?;
        Ok((
            self.k[layer].narrow(2, 0, self.len + t)?,
            self.v[layer].narrow(2, 0, self.len + t)?,
        ))
    }

    /// Commits `t` appended tokens (after every layer has appended them).
    pub(crate) fn advance(&mut self, t: usize) {
        self.len += t;
    }

    fn grow(&mut self, cap: usize) -> Result<()> {
        for bufs in [&mut self.k, &mut self.v] {
            for b in bufs.iter_mut() {
                let nb = Tensor::zeros(
                    (1, self.kv_heads, cap, self.head_dim),
                    DType::F32,
                    &self.device,
                )?;
                if self.len > 0 {
                    nb.slice_set(&b.narrow(2, 0, self.len)?.contiguous()?, 2, 0)?;
                }
                *b = nb;
            }
        }
        self.cap = cap;
        Ok(())
    }
}

/// Image tokens of the frames of one episode, for one model, by frame number.
#[derive(Debug, Default)]
pub struct FrameCache {
    frames: Vec<Tensor>,
}

impl FrameCache {
    pub fn push(&mut self, tokens: Tensor) {
        self.frames.push(tokens);
    }

    pub fn get(&self, i: usize) -> Option<&Tensor> {
        self.frames.get(i)
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
}

/// f32 keys and values of every layer.
fn buffer_bytes(layers: usize, kv_heads: usize, cap: usize, head_dim: usize) -> usize {
    2 * layers * kv_heads * cap * head_dim * 4
}
