//! One NVILA-style module: frames -> ViT -> projector -> image tokens, interleaved with text
//! token embeddings, through the decoder.

use super::decoder::{causal_mask, Decoder};
use super::layers::{Linear, Mode};
use super::projector::Projector;
use super::vit::Vit;
use crate::cache::KvCache;
use crate::config::VlmConfig;
use crate::weights::Loader;
use candle_core::{Device, Result, Tensor};

/// A piece of a prompt: text tokens, or the image tokens of one frame (`[tokens, hidden]`).
#[derive(Clone, Debug)]
pub enum Piece<'a> {
    Tokens(&'a [u32]),
    Frame(&'a Tensor),
    /// No tokens: the pieces after it take RoPE positions this many places further on (the
    /// fixed progress slot, docs/METHOD.md "Prompts").
    Gap(usize),
}

#[derive(Clone, Debug)]
pub struct Vlm {
    cfg: VlmConfig,
    vit: Vit,
    projector: Projector,
    llm: Decoder,
    /// The numeric-progress PRM's scalar head.
    head: Option<Linear>,
    /// Where its weights live and its passes run.
    device: Device,
}

impl Vlm {
    pub fn load(cfg: &VlmConfig, lw: &Loader, max_positions: usize) -> crate::Result<Vlm> {
        cfg.validate()?;
        Ok(Vlm {
            cfg: cfg.clone(),
            vit: Vit::load(&cfg.vision, &lw.push("vision_tower"))?,
            projector: Projector::load(
                &lw.push("mm_projector"),
                cfg.vision.hidden_size,
                cfg.llm.hidden_size,
                cfg.merge,
            )?,
            llm: Decoder::load(&cfg.llm, &lw.push("llm"), max_positions)?,
            head: if cfg.progress_head {
                Some(Linear::load(
                    lw,
                    "progress_head",
                    1,
                    cfg.llm.hidden_size,
                    true,
                )?)
            } else {
                None
            },
            device: lw.device().clone(),
        })
    }

    pub fn config(&self) -> &VlmConfig {
        &self.cfg
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn decoder(&self) -> &Decoder {
        &self.llm
    }

    /// Image tokens of `n` frames: `pixels` `[n, 3, S, S]` in [-1, 1] -> `[n, tokens, hidden]`.
    pub fn encode_frames(&self, pixels: &Tensor, mode: Mode) -> Result<Tensor> {
        self.project(&self.vision_features(pixels, mode)?, mode)
    }

    /// The vision tower's features at the select layer, `[n, patches, vision hidden]`: what a
    /// frozen tower's cache keeps (the trainer computes them once per frame).
    pub fn vision_features(&self, pixels: &Tensor, mode: Mode) -> Result<Tensor> {
        self.vit.forward(&pixels.to_device(&self.device)?, mode)
    }

    /// The projector: vision features `[n, patches, vision hidden]` -> image tokens.
    pub fn project(&self, features: &Tensor, mode: Mode) -> Result<Tensor> {
        self.projector.forward(
            &features
                .to_device(&self.device)?
                .to_dtype(candle_core::DType::F32)?,
            mode,
        )
    }

    /// The embeddings `[1, t, hidden]` of a prompt.
    pub fn embed(&self, pieces: &[Piece]) -> Result<Tensor> {
        let mut parts = Vec::with_capacity(pieces.len());
        for p in pieces {
            match p {
                Piece::Tokens([]) => {}
                Piece::Tokens(ids) => parts.push(self.llm.embed(ids)?),
                Piece::Frame(f) => parts.push((*f).clone()),
                Piece::Gap(_) => {}
            }
        }
        Tensor::cat(&parts, 0)?.unsqueeze(0)
    }

    /// Tokens `pieces` hold (gaps hold none).
    fn piece_len(&self, p: &Piece) -> Result<usize> {
        Ok(match p {
            Piece::Tokens(ids) => ids.len(),
            Piece::Frame(f) => f.dim(0)?,
            Piece::Gap(_) => 0,
        })
    }

    /// Decoder pass over a prompt; returns hidden states `[1, t, hidden]`.
    pub fn forward(
        &self,
        pieces: &[Piece],
        cache: Option<&mut KvCache>,
        mode: Mode,
    ) -> Result<Tensor> {
        if !pieces.iter().any(|p| matches!(p, Piece::Gap(n) if *n > 0)) {
            let x = self.embed(pieces)?;
            return self.llm.forward(&x, cache, mode);
        }
        match cache {
            // Each stretch between gaps through the cache, the gap opened between them.
            Some(cache) => {
                let mut out = Vec::new();
                let mut stretch: Vec<Piece> = Vec::new();
                for p in pieces.iter().chain([&Piece::Gap(0)]) {
                    if let Piece::Gap(n) = p {
                        if stretch.iter().any(|q| !matches!(q, Piece::Tokens([]))) {
                            let x = self.embed(&stretch)?;
                            out.push(self.llm.forward(&x, Some(&mut *cache), mode)?);
                        }
                        stretch.clear();
                        cache.skip_positions(*n);
                    } else {
                        stretch.push(p.clone());
                    }
                }
                Tensor::cat(&out, 1)
            }
            // One causal pass at explicit positions.
            None => {
                let mut positions = Vec::new();
                let mut at = 0u32;
                for p in pieces {
                    if let Piece::Gap(n) = p {
                        at += *n as u32;
                    }
                    for _ in 0..self.piece_len(p)? {
                        positions.push(at);
                        at += 1;
                    }
                }
                let mask = causal_mask(positions.len(), 0, &self.device)?;
                self.forward_packed(pieces, &positions, &mask, mode)
            }
        }
    }

    /// Decoder pass over several prompts packed into one sequence (no cache): explicit RoPE
    /// positions, one per token, and an additive mask `[t, t]` (see
    /// [`Decoder::forward_packed`]).
    pub fn forward_packed(
        &self,
        pieces: &[Piece],
        positions: &[u32],
        mask: &Tensor,
        mode: Mode,
    ) -> Result<Tensor> {
        let x = self.embed(pieces)?;
        self.llm.forward_packed(&x, positions, mask, mode)
    }

    /// The completed fraction in [0, 1] that the scalar head reads from hidden states
    /// `[..., hidden]` (`[..., 1]`); an error when this module has no head.
    pub fn progress_fraction(&self, hidden: &Tensor) -> Result<Tensor> {
        match &self.head {
            Some(h) => candle_nn::ops::sigmoid(&h.forward(hidden)?),
            None => candle_core::bail!("this module has no progress head"),
        }
    }

    /// Logits for hidden states `[..., hidden]`.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        self.llm.logits(hidden)
    }
}
