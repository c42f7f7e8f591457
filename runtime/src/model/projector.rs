//! NVILA's `mlp_downsample` projector: 2x2 patch merge (VILA's `flat_square`, same order) ->
//! LayerNorm -> Linear -> GELU -> Linear. HF names `layers.1`, `layers.2`, `layers.4`.
//! `merge` m generalises the 2x2 merge to m x m patches a token, in the same order: 1 (the
//! `small64t` preset) skips it, 4 (`small128p8`) folds a 16 x 16 patch grid into 16 tokens.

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
    /// `merge`: m x m patches a token (2: NVILA's 2x2 merge; 1: none).
    pub fn load(lw: &Loader, vision: usize, llm: usize, merge: usize) -> crate::Result<Projector> {
        let width = merge * merge * vision;
        Ok(Projector {
            merge,
            ln: LayerNorm::load(lw, "layers.1", width, 1e-5)?,
            fc1: Linear::load(lw, "layers.2", llm, width, true)?,
            fc2: Linear::load(lw, "layers.4", llm, llm, true)?,
        })
    }

    /// `x`: `[n, g*g, c]` ViT features. Returns `[n, ceil(g/m)^2, llm_hidden]` for merge m.
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let merged = if self.merge == 1 {
            x.clone()
        } else {
            flat_square(x, self.merge)?
        };
        let h = self.ln.forward(&merged, mode)?;
        self.fc2.forward(&gelu(&self.fc1.forward(&h)?)?)
    }
}

/// VILA's DownSampleBlock, for m x m blocks (VILA's is m = 2): `[n, g*g, c]` ->
/// `[n, ceil(g/m)^2, m*m*c]`, padding the grid with zeros to a multiple of m. Token (i, j)
/// holds the patches (m*i + r, m*j + s) in row-major order of (r, s).
fn flat_square(x: &Tensor, m: usize) -> Result<Tensor> {
    let (n, l, c) = x.dims3()?;
    let g = (l as f64).sqrt().round() as usize;
    let mut x = x.reshape((n, g, g, c))?;
    let padded = g.div_ceil(m) * m;
    if padded > g {
        let rows = Tensor::zeros((n, padded - g, g, c), x.dtype(), x.device())?;
        x = Tensor::cat(&[&x, &rows], 1)?;
        let cols = Tensor::zeros((n, padded, padded - g, c), x.dtype(), x.device())?;
        x = Tensor::cat(&[&x, &cols], 2)?;
    }
    let b = padded / m;
    let x = x.contiguous()?.reshape((n, padded, b, m * c))?;
    let x = x.permute((0, 2, 1, 3))?.contiguous()?;
    let x = x.reshape((n, b, b, m * m * c))?;
    let x = x.permute((0, 2, 1, 3))?.contiguous()?;
    x.reshape((n, b * b, m * m * c))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The reshapes against the definition: token (i, j) is the patches (m*i + r, m*j + s),
    /// (r, s) row-major, zeros past the grid; for VILA's 2 and for 3 and 4, on even and odd grids.
    #[test]
    fn flat_square_puts_each_block_of_patches_in_one_token() {
        for (g, m) in [(4, 2), (5, 2), (8, 4), (6, 4), (7, 3)] {
            let c = 3;
            let x: Vec<f32> = (0..g * g * c).map(|v| v as f32 + 1.0).collect();
            let t = Tensor::from_vec(x.clone(), (1, g * g, c), &Device::Cpu).unwrap();
            let got = flat_square(&t, m).unwrap();
            let b = g.div_ceil(m);
            assert_eq!(got.dims(), &[1, b * b, m * m * c], "g {g} m {m}");
            let got = got.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let mut want = Vec::new();
            for i in 0..b {
                for j in 0..b {
                    for r in 0..m {
                        for s in 0..m {
                            let (row, col) = (m * i + r, m * j + s);
                            for k in 0..c {
                                want.push(if row < g && col < g {
                                    x[(row * g + col) * c + k]
                                } else {
                                    0.0
                                });
                            }
                        }
                    }
                }
            }
            assert_eq!(got, want, "g {g} m {m}");
        }
    }
}
