//! SigLIP-style vision transformer: patch embedding (as a matmul over flattened patches, the
//! same weights as HF's conv), learned position embeddings, pre-LN blocks with a GELU MLP,
//! and a selectable output layer (NVILA reads hidden_states[-2]; later layers are not run).

use super::layers::{gelu, softmax, LayerNorm, Linear, Mode};
use crate::config::VitConfig;
use crate::weights::Loader;
use candle_core::{Result, Tensor};

#[derive(Clone, Debug)]
struct Block {
    ln1: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

#[derive(Clone, Debug)]
pub struct Vit {
    cfg: VitConfig,
    patch: Linear,
    pos: Tensor,
    blocks: Vec<Block>,
    /// Applied only when the last layer is selected (HF's last_hidden_state).
    post_ln: Option<LayerNorm>,
}

impl Vit {
    pub fn load(cfg: &VitConfig, lw: &Loader) -> crate::Result<Vit> {
        let (w, eps) = (cfg.hidden_size, cfg.layer_norm_eps);
        let p = cfg.patch_size;
        let n_patches = (cfg.image_size / p).pow(2);
        let emb = lw.push("vision_model.embeddings");
        let patch = Linear::load(&emb, "patch_embedding", w, 3 * p * p, true)?;
        let pos = emb.dense("position_embedding.weight", &[n_patches, w])?;
        let used = used_layers(cfg);
        let enc = lw.push("vision_model.encoder.layers");
        let mut blocks = Vec::with_capacity(used);
        for i in 0..used {
            let b = enc.push(&i.to_string());
            blocks.push(Block {
                ln1: LayerNorm::load(&b, "layer_norm1", w, eps)?,
                q: Linear::load(&b, "self_attn.q_proj", w, w, true)?,
                k: Linear::load(&b, "self_attn.k_proj", w, w, true)?,
                v: Linear::load(&b, "self_attn.v_proj", w, w, true)?,
                o: Linear::load(&b, "self_attn.out_proj", w, w, true)?,
                ln2: LayerNorm::load(&b, "layer_norm2", w, eps)?,
                fc1: Linear::load(&b, "mlp.fc1", cfg.intermediate_size, w, true)?,
                fc2: Linear::load(&b, "mlp.fc2", w, cfg.intermediate_size, true)?,
            });
        }
        let post_ln = if cfg.select_layer == -1 || cfg.select_layer == cfg.num_hidden_layers as i32
        {
            Some(LayerNorm::load(
                &lw.push("vision_model"),
                "post_layernorm",
                w,
                eps,
            )?)
        } else {
            None
        };
        Ok(Vit {
            cfg: cfg.clone(),
            patch,
            pos,
            blocks,
            post_ln,
        })
    }

    /// `pixels`: `[n, 3, S, S]` normalised to [-1, 1]. Returns `[n, patches, hidden]`.
    pub fn forward(&self, pixels: &Tensor, mode: Mode) -> Result<Tensor> {
        let (n, c, s, _) = pixels.dims4()?;
        let p = self.cfg.patch_size;
        let g = s / p;
        // [n, c, g, p, g, p] -> [n, g, g, c, p, p]: the flattening order of a conv weight
        // [out, c, p, p].
        let patches = pixels
            .reshape((n, c, g, p, g, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .reshape((n, g * g, c * p * p))?;
        let mut x = super::fused::add_rows(&self.patch.forward(&patches)?, &self.pos)?;
        let heads = self.cfg.num_attention_heads;
        let hd = self.cfg.hidden_size / heads;
        let scale = 1.0 / (hd as f64).sqrt();
        for b in &self.blocks {
            let h = b.ln1.forward(&x, mode)?;
            let t = h.dim(1)?;
            let split = |y: Tensor| -> Result<Tensor> {
                y.reshape((n, t, heads, hd))?.transpose(1, 2)?.contiguous()
            };
            let q = split(b.q.forward(&h)?)?;
            let k = split(b.k.forward(&h)?)?;
            let v = split(b.v.forward(&h)?)?;
            let o = attention(&q, &k, &v, scale, mode, heads_per_pass(heads, n, t))?
                .transpose(1, 2)?
                .reshape((n, t, heads * hd))?;
            x = (x + b.o.forward(&o)?)?;
            let h = b.ln2.forward(&x, mode)?;
            x = (x.clone() + b.fc2.forward(&gelu(&b.fc1.forward(&h)?)?)?)?;
        }
        if let Some(ln) = &self.post_ln {
            x = ln.forward(&x, mode)?;
        }
        Ok(x)
    }
}

/// Attention scores (f32 values) one pass may hold: 16 MB. glibc serves larger blocks with
/// fresh pages from the kernel, which zeroes them, so at SigLIP-so400m's 1,024 patches the
/// 16 heads' scores at once (67 MB, three such buffers a layer) cost page faults and zeroing at
/// every layer; a pass over a few heads at a time reuses heap blocks instead. Each head's
/// scores are the same either way.
const MAX_SCORES: usize = 4 << 20;

/// Heads per attention pass over `n` sequences of `t` tokens, so that one pass's scores stay
/// within [`MAX_SCORES`] (at least one head; all of them when they fit).
fn heads_per_pass(heads: usize, n: usize, t: usize) -> usize {
    (MAX_SCORES / (n * t * t).max(1)).clamp(1, heads.max(1))
}

/// Unmasked attention over `[n, heads, t, hd]` queries, keys and values, `per` heads a pass.
fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    mode: Mode,
    per: usize,
) -> Result<Tensor> {
    let attend = |q: &Tensor, k: &Tensor, v: &Tensor| -> Result<Tensor> {
        softmax(&(q.matmul(&k.t()?)? * scale)?, mode)?.matmul(v)
    };
    let (heads, per) = (q.dim(1)?, per.max(1));
    if per >= heads {
        return attend(q, k, v);
    }
    let parts = (0..heads)
        .step_by(per)
        .map(|h0| {
            let w = per.min(heads - h0);
            let part = |x: &Tensor| x.narrow(1, h0, w)?.contiguous();
            attend(&part(q)?, &part(k)?, &part(v)?)
        })
        .collect::<Result<Vec<_>>>()?;
    Tensor::cat(&parts, 1)
}

/// Layers run for the configured output layer.
pub fn used_layers(cfg: &VitConfig) -> usize {
    let n = cfg.num_hidden_layers as i32;
    if cfg.select_layer < 0 {
        (n + 1 + cfg.select_layer) as usize
    } else {
        cfg.select_layer as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn attention_a_few_heads_a_pass_equals_all_heads_at_once() {
        let dev = Device::Cpu;
        let shape = (2, 5, 33, 8);
        let q = Tensor::randn(0f32, 1.0, shape, &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, shape, &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, shape, &dev).unwrap();
        let all = attention(&q, &k, &v, 0.35, Mode::Infer, 5).unwrap();
        for per in [1, 2, 3] {
            let some = attention(&q, &k, &v, 0.35, Mode::Infer, per).unwrap();
            let diff = crate::model::max_abs_diff(&all, &some);
            assert!(diff <= 1e-6, "{per} heads a pass: max difference {diff}");
        }
        // One pass's scores stay within the bound; all heads go at once when they fit.
        assert_eq!(heads_per_pass(16, 1, 1024), 4);
        assert_eq!(heads_per_pass(16, 1, 64), 16);
        assert_eq!(heads_per_pass(16, 8, 1024), 1);
    }
}
