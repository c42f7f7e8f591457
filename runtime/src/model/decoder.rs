//! Qwen2-style decoder: RMSNorm, grouped-query attention with RoPE (optional q/k/v bias),
//! SwiGLU MLP, tied embeddings. It takes input embeddings (text and image tokens interleaved)
//! and returns hidden states at every position; `logits` maps any of them to the vocabulary.

use super::layers::{Linear, Mode, RmsNorm, Weight};
use crate::cache::KvCache;
use crate::config::DecoderConfig;
use crate::weights::{Embedding, Loader};
use candle_core::{DType, Device, Result, Tensor};

#[derive(Clone, Debug)]
struct Layer {
    ln1: RmsNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    ln2: RmsNorm,
    gate: Linear,
    up: Linear,
    down: Linear,
}

impl Layer {
    /// The rest of a layer after attention: `x + o_proj(o)`, then its SwiGLU MLP, residual.
    fn residual_and_mlp(&self, x: &Tensor, o: &Tensor, mode: Mode) -> Result<Tensor> {
        let x = (x + self.o.forward(o)?)?;
        let h = self.ln2.forward(&x, mode)?;
        let mlp = self
            .down
            .forward(&(candle_nn::ops::silu(&self.gate.forward(&h)?)? * self.up.forward(&h)?)?)?;
        x + mlp
    }
}

#[derive(Clone, Debug)]
pub struct Decoder {
    cfg: DecoderConfig,
    embed: Embedding,
    layers: Vec<Layer>,
    norm: RmsNorm,
    lm_head: Linear,
    cos: Tensor,
    sin: Tensor,
}

/// A batch of prompt trees for [`Decoder::forward_tree`]: `trunk` `[bt, nt, hidden]` rows
/// (shared prefixes, each attending within its own trunk under `trunk_mask` `[bt, nt, nt]`)
/// and `branch` `[nb, lb, hidden]` rows (suffixes; branch `i` reads the keys of trunk
/// `branch_of[i]` and then its own, under `branch_mask` `[nb, lb, nt + lb]`). Masks are
/// additive (0 or -inf) and every row must see at least one key; positions are u32 RoPE
/// positions (`[bt, nt]`, `[nb, lb]`).
pub struct Tree<'a> {
    pub trunk: &'a Tensor,
    pub trunk_pos: &'a Tensor,
    pub trunk_mask: &'a Tensor,
    pub branch: &'a Tensor,
    pub branch_pos: &'a Tensor,
    pub branch_of: &'a Tensor,
    pub branch_mask: &'a Tensor,
}

impl Decoder {
    pub fn load(cfg: &DecoderConfig, lw: &Loader, max_positions: usize) -> crate::Result<Decoder> {
        let (h, eps) = (cfg.hidden_size, cfg.rms_norm_eps);
        let hd = h / cfg.num_attention_heads;
        let kv = cfg.num_key_value_heads * hd;
        let m = lw.push("model");
        let embed = m.embedding("embed_tokens.weight", cfg.vocab_size, h)?;
        let mut layers = Vec::with_capacity(cfg.num_hidden_layers);
        for i in 0..cfg.num_hidden_layers {
            let l = m.push(&format!("layers.{i}"));
            layers.push(Layer {
                ln1: RmsNorm::load(&l, "input_layernorm", h, eps)?,
                q: Linear::load(&l, "self_attn.q_proj", h, h, cfg.qkv_bias)?,
                k: Linear::load(&l, "self_attn.k_proj", kv, h, cfg.qkv_bias)?,
                v: Linear::load(&l, "self_attn.v_proj", kv, h, cfg.qkv_bias)?,
                o: Linear::load(&l, "self_attn.o_proj", h, h, false)?,
                ln2: RmsNorm::load(&l, "post_attention_layernorm", h, eps)?,
                gate: Linear::load(&l, "mlp.gate_proj", cfg.intermediate_size, h, false)?,
                up: Linear::load(&l, "mlp.up_proj", cfg.intermediate_size, h, false)?,
                down: Linear::load(&l, "mlp.down_proj", h, cfg.intermediate_size, false)?,
            });
        }
        let norm = RmsNorm::load(&m, "norm", h, eps)?;
        let lm_head = if cfg.tie_word_embeddings {
            Linear::from_weight(embed.as_weight(), None)
        } else {
            Linear::load(lw, "lm_head", cfg.vocab_size, h, false)?
        };
        let positions = max_positions.min(cfg.max_position_embeddings).max(16);
        let (cos, sin) = rope_tables(hd, positions, cfg.rope_theta, lw.device())?;
        Ok(Decoder {
            cfg: cfg.clone(),
            embed,
            layers,
            norm,
            lm_head,
            cos,
            sin,
        })
    }

    pub fn config(&self) -> &DecoderConfig {
        &self.cfg
    }

    /// Token embeddings, `[ids.len(), hidden]` f32.
    pub fn embed(&self, ids: &[u32]) -> Result<Tensor> {
        self.embed.lookup(ids)
    }

    /// Runs `x` (`[1, t, hidden]`) through the layers. With a cache, the new tokens take the
    /// positions after the cached ones and their K/V are appended; without, positions start
    /// at 0. Returns the final-norm hidden states `[1, t, hidden]`.
    pub fn forward(&self, x: &Tensor, cache: Option<&mut KvCache>, mode: Mode) -> Result<Tensor> {
        let (_, t, _) = x.dims3()?;
        let start = cache.as_ref().map(|c| c.len()).unwrap_or(0);
        // The first new token's RoPE position: after the cached entries and any gaps.
        let first = cache.as_ref().map(|c| c.next_position()).unwrap_or(0);
        if first + t > self.cos.dim(0)? {
            candle_core::bail!(
                "sequence of {} tokens exceeds the {} positions of this model",
                first + t,
                self.cos.dim(0)?
            );
        }
        let cos = self.cos.narrow(0, first, t)?;
        let sin = self.sin.narrow(0, first, t)?;
        let mask = if t > 1 {
            Some(causal_mask(t, start, x.device())?)
        } else {
            None
        };
        self.run(x, &cos, &sin, mask.as_ref(), cache, mode)
    }

    /// Runs `x` (`[1, t, hidden]`, no cache) with explicit RoPE positions (`t` of them) and an
    /// additive attention mask `[t, t]` (0 or -inf): several prompts that share a prefix packed
    /// into one sequence, each attending only to its own tokens, at the positions it would have
    /// alone. Returns the final-norm hidden states.
    pub fn forward_packed(
        &self,
        x: &Tensor,
        positions: &[u32],
        mask: &Tensor,
        mode: Mode,
    ) -> Result<Tensor> {
        let (_, t, _) = x.dims3()?;
        let max = self.cos.dim(0)?;
        if positions.len() != t {
            candle_core::bail!("{} positions for {t} tokens", positions.len());
        }
        if let Some(&p) = positions.iter().find(|&&p| p as usize >= max) {
            candle_core::bail!("position {p} exceeds the {max} positions of this model");
        }
        let idx = Tensor::new(positions, x.device())?;
        let cos = self.cos.index_select(&idx, 0)?;
        let sin = self.sin.index_select(&idx, 0)?;
        self.run(x, &cos, &sin, Some(mask), None, mode)
    }

    /// Runs a padded batch `x` (`[b, t, hidden]`, no cache) with per-sequence RoPE positions
    /// (`positions` `[b, t]` u32) and per-sequence additive masks `[b, t, t]` (0 or -inf): many
    /// packed prompts in one pass, which is what makes a training step large enough for both
    /// cores. Every row must see at least one key (padding rows see themselves). Returns the
    /// final-norm hidden states `[b, t, hidden]`.
    pub fn forward_batch(
        &self,
        x: &Tensor,
        positions: &Tensor,
        mask: &Tensor,
        mode: Mode,
    ) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        if positions.dims() != [b, t] || mask.dims() != [b, t, t] {
            candle_core::bail!(
                "batch of {b} x {t} tokens needs positions [{b}, {t}] and a mask [{b}, {t}, {t}], got {:?} and {:?}",
                positions.dims(),
                mask.dims()
            );
        }
        let (cos, sin) = self.rope_at(positions)?;
        self.run(x, &cos, &sin, Some(mask), None, mode)
    }

    /// RoPE tables `[b, t, head_dim / 2]` for per-row positions `[b, t]` (u32).
    fn rope_at(&self, positions: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, t) = positions.dims2()?;
        let max = self.cos.dim(0)? as u32;
        if b * t > 0 && positions.max_all()?.to_scalar::<u32>()? >= max {
            candle_core::bail!("a position exceeds the {max} positions of this model");
        }
        let idx = positions.flatten_all()?;
        let half = self.cos.dim(1)?;
        let cos = self.cos.index_select(&idx, 0)?.reshape((b, t, half))?;
        let sin = self.sin.index_select(&idx, 0)?.reshape((b, t, half))?;
        Ok((cos, sin))
    }

    /// Runs a batch of prompt trees (no cache): [`Tree`]'s trunks attend within themselves,
    /// its branches to a part of one trunk and within themselves, in one pass whose linear
    /// layers see every row at once. Equal to [`Decoder::forward_batch`] on the same prompts
    /// packed as dense sequences, without the dense pass's branch-by-branch and
    /// branch-by-trunk scores that its mask throws away. Returns the final-norm hidden states
    /// of the trunks `[bt, nt, hidden]` and of the branches `[nb, lb, hidden]`.
    pub fn forward_tree(&self, tree: &Tree, mode: Mode) -> Result<(Tensor, Tensor)> {
        let (bt, nt, hidden) = tree.trunk.dims3()?;
        let (nb, lb, hb) = tree.branch.dims3()?;
        let expect = |what: &str, got: &[usize], want: &[usize]| -> Result<()> {
            if got != want {
                candle_core::bail!("tree: {what} is {got:?}, expected {want:?}");
            }
            Ok(())
        };
        expect("the branches' width", &[hb], &[hidden])?;
        expect("trunk_pos", tree.trunk_pos.dims(), &[bt, nt])?;
        expect("trunk_mask", tree.trunk_mask.dims(), &[bt, nt, nt])?;
        expect("branch_pos", tree.branch_pos.dims(), &[nb, lb])?;
        expect("branch_of", tree.branch_of.dims(), &[nb])?;
        expect("branch_mask", tree.branch_mask.dims(), &[nb, lb, nt + lb])?;
        if nb > 0 && tree.branch_of.max_all()?.to_scalar::<u32>()? as usize >= bt {
            candle_core::bail!("tree: a branch reads a trunk past the {bt} trunks");
        }
        let (ct, st) = self.rope_at(tree.trunk_pos)?;
        let (cb, sb) = self.rope_at(tree.branch_pos)?;
        let heads = self.cfg.num_attention_heads;
        let kvh = self.cfg.num_key_value_heads;
        let hd = self.cfg.hidden_size / heads;
        let (rt, rb) = (bt * nt, nb * lb);
        let mut x = Tensor::cat(
            &[
                tree.trunk.reshape((rt, hidden))?,
                tree.branch.reshape((rb, hidden))?,
            ],
            0,
        )?;
        // Rows `0..rt` are the trunks', `rt..` the branches'; `[b, heads, t, hd]` of each.
        let split = |y: &Tensor, nh: usize| -> Result<(Tensor, Tensor)> {
            let yt = y.narrow(0, 0, rt)?.reshape((bt, nt, nh, hd))?;
            let yb = y.narrow(0, rt, rb)?.reshape((nb, lb, nh, hd))?;
            Ok((
                yt.transpose(1, 2)?.contiguous()?,
                yb.transpose(1, 2)?.contiguous()?,
            ))
        };
        for l in &self.layers {
            let h = l.ln1.forward(&x, mode)?;
            let (qt, qb) = split(&l.q.forward(&h)?, heads)?;
            let (kt, kb) = split(&l.k.forward(&h)?, kvh)?;
            let (vt, vb) = split(&l.v.forward(&h)?, kvh)?;
            let (qt, kt) = (rope_batched(&qt, &ct, &st)?, rope_batched(&kt, &ct, &st)?);
            let (qb, kb) = (rope_batched(&qb, &cb, &sb)?, rope_batched(&kb, &cb, &sb)?);
            let ot = attend(&qt, &kt, &vt, Some(tree.trunk_mask), mode)?;
            let o = if nb > 0 {
                // Each branch's keys: its trunk's, then its own.
                let keys = Tensor::cat(&[kt.index_select(tree.branch_of, 0)?, kb], 2)?;
                let values = Tensor::cat(&[vt.index_select(tree.branch_of, 0)?, vb], 2)?;
                let ob = attend(&qb, &keys, &values, Some(tree.branch_mask), mode)?;
                Tensor::cat(&[ot.reshape((rt, hidden))?, ob.reshape((rb, hidden))?], 0)?
            } else {
                ot.reshape((rt, hidden))?
            };
            x = l.residual_and_mlp(&x, &o, mode)?;
        }
        let x = self.norm.forward(&x, mode)?;
        Ok((
            x.narrow(0, 0, rt)?.reshape((bt, nt, hidden))?,
            x.narrow(0, rt, rb)?.reshape((nb, lb, hidden))?,
        ))
    }

    fn run(
        &self,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        mask: Option<&Tensor>,
        mut cache: Option<&mut KvCache>,
        mode: Mode,
    ) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        if b > 1 && cache.is_some() {
            candle_core::bail!("a KV cache holds one sequence, not a batch of {b}");
        }
        let heads = self.cfg.num_attention_heads;
        let kvh = self.cfg.num_key_value_heads;
        let hd = self.cfg.hidden_size / heads;
        let mut x = x.clone();
        for (li, l) in self.layers.iter().enumerate() {
            let h = l.ln1.forward(&x, mode)?;
            let q =
                l.q.forward(&h)?
                    .reshape((b, t, heads, hd))?
                    .transpose(1, 2)?
                    .contiguous()?;
            let k =
                l.k.forward(&h)?
                    .reshape((b, t, kvh, hd))?
                    .transpose(1, 2)?
                    .contiguous()?;
            let v =
                l.v.forward(&h)?
                    .reshape((b, t, kvh, hd))?
                    .transpose(1, 2)?
                    .contiguous()?;
            let (q, k) = match (mode, cos.rank()) {
                (_, 3) => (rope_batched(&q, cos, sin)?, rope_batched(&k, cos, sin)?),
                (Mode::Train, _) => (
                    candle_nn::rotary_emb::rope_slow(&q, cos, sin)?,
                    candle_nn::rotary_emb::rope_slow(&k, cos, sin)?,
                ),
                (Mode::Infer, _) => (
                    candle_nn::rotary_emb::rope(&q, cos, sin)?,
                    candle_nn::rotary_emb::rope(&k, cos, sin)?,
                ),
            };
            let (k, v) = match cache.as_deref_mut() {
                Some(c) => c.append(li, &k, &v)?,
                None => (k, v),
            };
            let o = attend(&q, &k, &v, mask, mode)?;
            x = l.residual_and_mlp(&x, &o, mode)?;
        }
        if let Some(c) = cache {
            c.advance(t);
        }
        self.norm.forward(&x, mode)
    }

    /// Logits over the vocabulary for hidden states `[..., hidden]`.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        self.lm_head.forward(hidden)
    }
}

/// Grouped-query attention of `q` `[b, heads, t, hd]` over `k`, `v` `[b, kv heads, s, hd]`
/// with an additive mask (`[t, s]` or `[b, t, s]`), without copying K/V: the query heads
/// that share a KV head are folded into the row dimension. Returns `[b, t, heads * hd]`.
fn attend(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>, mode: Mode) -> Result<Tensor> {
    let (b, heads, t, hd) = q.dims4()?;
    let kvh = k.dim(1)?;
    let qg = q.reshape((b, kvh, heads / kvh * t, hd))?;
    // The scale goes on the queries ([.., t, hd]), not on the scores ([.., t, keys]).
    let qg = (qg * (1.0 / (hd as f64).sqrt()))?;
    let att = super::fused::masked_softmax(qg.matmul(&k.t()?)?, mask, mode)?;
    att.matmul(v)?
        .reshape((b, heads, t, hd))?
        .transpose(1, 2)?
        .reshape((b, t, heads * hd))
}

/// RoPE (non-interleaved halves) with per-sequence tables `cos`, `sin` `[b, t, head_dim / 2]`
/// on `x` `[b, heads, t, head_dim]`, from differentiable ops.
fn rope_batched(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    let d = x.dim(3)?;
    let cos = Tensor::cat(&[cos, cos], 2)?.unsqueeze(1)?;
    let sin = Tensor::cat(&[sin, sin], 2)?.unsqueeze(1)?;
    let x1 = x.narrow(3, 0, d / 2)?;
    let x2 = x.narrow(3, d / 2, d / 2)?;
    let rot = Tensor::cat(&[&x2.neg()?, &x1], 3)?;
    x.broadcast_mul(&cos)? + rot.broadcast_mul(&sin)?
}

/// Additive causal mask `[t, start + t]` for `t` new queries after `start` cached keys.
pub(crate) fn causal_mask(t: usize, start: usize, dev: &Device) -> Result<Tensor> {
    let total = start + t;
    let data: Vec<f32> = (0..t)
        .flat_map(|i| {
            (0..total).map(move |j| {
                if j <= start + i {
                    0.0
                } else {
                    f32::NEG_INFINITY
                }
            })
        })
        .collect();
    Tensor::from_vec(data, (t, total), dev)
}

/// RoPE tables `[positions, head_dim / 2]` (non-interleaved halves, as Qwen2).
fn rope_tables(hd: usize, positions: usize, theta: f64, dev: &Device) -> Result<(Tensor, Tensor)> {
    let inv: Vec<f32> = (0..hd / 2)
        .map(|i| 1.0 / theta.powf(2.0 * i as f64 / hd as f64) as f32)
        .collect();
    let inv = Tensor::from_vec(inv, (1, hd / 2), dev)?;
    let pos = Tensor::arange(0u32, positions as u32, dev)?
        .to_dtype(DType::F32)?
        .reshape((positions, 1))?;
    let freqs = pos.broadcast_mul(&inv)?;
    Ok((freqs.cos()?, freqs.sin()?))
}

impl Embedding {
    fn as_weight(&self) -> Weight {
        match self {
            Embedding::Dense(t) => Weight::Dense(t.clone()),
            Embedding::Q8 { matmul, .. } => Weight::Q8(matmul.clone()),
        }
    }
}
