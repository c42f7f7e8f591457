//! NVILA's `mlp_downsample` projector: 2x2 patch merge (VILA's `flat_square`, same order) ->
//! LayerNorm -> Linear -> GELU -> Linear. HF names `layers.1`, `layers.2`, `layers.4`.
//! With `merge` 1 (the `small64t` preset) each patch is its own token and the merge is skipped.

use super::layers::{gelu, LayerNorm, Linear, Mode};
use crate::weights::Loader;
use candle_core::{Result, Tensor};

#[derive(Clone, Debug)]
pub struct Projector {
    merge: usize,
    ln: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl Projector {
    /// `merge`: 2 (NVILA's 2x2 merge) or 1 (none).
    pub fn load(lw: &Loader, vision: usize, llm: usize, merge: usize) -> crate::Result<Projector> {
        let width = merge * merge * vision;
        Ok(Projector {
            merge,
            ln: LayerNorm::load(lw, "layers.1", width, 1e-5)?,
            fc1: Linear::load(lw, "layers.2", llm, width, true)?,
            fc2: Linear::load(lw, "layers.4", llm, llm, true)?,
        })
    }

    /// `x`: `[n, g*g, c]` ViT features. Returns `[n, ceil(g/2)^2, llm_hidden]` (merge 2) or
    /// `[n, g*g, llm_hidden]` (merge 1).
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let merged = if self.merge == 1 {
            x.clone()
        } else {
            flat_square(x)?
        };
        let h = self.ln.forward(&merged, mode)?;
        self.fc2.forward(&gelu(&self.fc1.forward(&h)?)?)
    }
}

/// VILA's DownSampleBlock: `[n, L, c]` -> `[n, L/4, 4c]`, padding odd grids with zeros.
fn flat_square(x: &Tensor) -> Result<Tensor> {
    let (n, l, c) = x.dims3()?;
    let g = (l as f64).sqrt().round() as usize;
    let mut x = x.reshape((n, g, g, c))?;
    let (mut w, mut h) = (g, g);
    if w % 2 == 1 {
        x = Tensor::cat(&[&x, &x.narrow(1, 0, 1)?.zeros_like()?], 1)?;
        w += 1;
    }
    if h % 2 == 1 {
        x = Tensor::cat(&[&x, &x.narrow(2, 0, 1)?.zeros_like()?], 2)?;
        h += 1;
    }
    let x = x.contiguous()?.reshape((n, w, h / 2, c * 2))?;
    let x = x.permute((0, 2, 1, 3))?.contiguous()?;
    let x = x.reshape((n, h / 2, w / 2, c * 4))?;
    let x = x.permute((0, 2, 1, 3))?.contiguous()?;
    x.reshape((n, (w / 2) * (h / 2), c * 4))
}
