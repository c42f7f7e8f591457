//! Shared layers: a linear layer over f32, f16 or int8 (Q8_0) weights, RMSNorm and LayerNorm
//! with a differentiable training path and a fused inference path.

use crate::weights::Loader;
use candle_core::quantized::QMatMul;
use candle_core::{DType, Module, Result, Tensor, D};
use std::sync::Arc;

/// Which ops the forward pass uses. Candle's fused ops (softmax_last_dim, rms_norm,
/// layer_norm, rope) have no backward and silently cut gradients, so training uses the slow,
/// differentiable ones; tests check that both give the same logits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    Train,
    Infer,
}

/// A matmul weight, `[out, in]`.
#[derive(Clone, Debug)]
pub enum Weight {
    /// f32 or f16 (f16 multiplies in f16: half the memory, and slower on most CPUs).
    Dense(Tensor),
    /// Q8_0 blocks of 32 with f16 scales, multiplied by candle's quantized kernels; on a CPU
    /// without candle's tiled kernel, a multiply of many rows dequantises the weight for the
    /// call and multiplies in f32 instead ([`untiled_dense`]).
    Q8(Arc<QMatMul>),
    /// Q8_0 plus its dequantised f32 copy, for narrow layers: candle's Q8_0 kernel is several
    /// times slower than f32 on many rows at small widths (docs/BENCHMARKS.md, kernels), and
    /// the copy costs little there. Single rows (decode) keep the int8 kernel.
    Q8Narrow(Arc<QMatMul>, Tensor),
    /// Q8_0 whose rows were widened with zero blocks (the `usize` extra columns) to a multiple
    /// of 256, so that candle's tiled int8 kernel takes it (see [`tile_width`]); inputs get as
    /// many zero columns.
    Q8Padded(Arc<QMatMul>, usize),
}

/// Input width of candle's tiled Q8_0 kernel. On x86 CPUs with VNNI (AVX-512 or AVX-VNNI)
/// candle 0.11 multiplies a Q8_0 weight through repacked 16-row tiles, several times faster
/// than its generic dot-product path, but only when the input width is a multiple of 256 and
/// the output width a multiple of 16 (`quantized/repack_x86.rs`). SigLIP's 1152 is not.
const TILE_K: usize = 256;
const TILE_N: usize = 16;

/// The width to which an int8 layer `[out, inp]` is padded so the tiled kernel takes it, or
/// `None` where padding would not reach it (no tiled kernel on this CPU, already aligned, an
/// output width it cannot tile, or a narrow layer, which keeps an f32 copy instead).
pub fn tile_width(out: usize, inp: usize) -> Option<usize> {
    let aligned = inp.is_multiple_of(TILE_K);
    if aligned || inp <= NARROW_WIDTH || !out.is_multiple_of(TILE_N) || !q8_tiles() {
        return None;
    }
    Some(inp.next_multiple_of(TILE_K))
}

/// Whether candle has its tiled Q8_0 kernel on this CPU (the feature test of candle's
/// `repack_x86::level`, which also honours its `MISTRALRS_FORCE_AVX2=1` override), tested
/// once.
fn q8_tiles() -> bool {
    static TILES: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *TILES.get_or_init(q8_tiles_now)
}

fn q8_tiles_now() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        if std::env::var("MISTRALRS_FORCE_AVX2").as_deref() == Ok("1") {
            return false;
        }
        (is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512vnni"))
            || (is_x86_feature_detected!("avxvnni") && is_x86_feature_detected!("avx2"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Rows from which a narrow int8 layer multiplies its f32 copy instead, and an untiled wide
/// one its weight dequantised for the call.
const DENSE_ROWS: usize = 16;
/// The largest int8 weight (values) that a multiply dequantises for the call: 256 MB of f32
/// (nvila-2b's largest layer is 14M values; its tied 151,936-row output head stays int8).
const DEQUANT_MAX: usize = 64 << 20;

/// For an int8 weight on a CPU where candle has no tiled Q8_0 kernel (x86 without VNNI, e.g.
/// AMD Zen 3, and every other architecture), its f32 values when `x` has at least
/// [`DENSE_ROWS`] rows, or `None` (keep candle's kernel). There candle's generic Q8_0 path multiplies several times slower
/// than its f32 gemm (docs/BENCHMARKS.md: 17.9 against 103.9 GFLOP/s on a Zen 3 EPYC), so at
/// prefill and vision widths dequantising the weight (a pass over it) and multiplying in f32
/// costs less; single rows (decode), bound by reading the weight, keep int8. The f32 values are
/// exact (each int8 value times its scale); the int8 kernel also rounds `x` to Q8_0, which
/// this path does not, so it is the closer of the two to f32.
pub fn untiled_dense(q: &QMatMul, x: &Tensor) -> Result<Option<Tensor>> {
    let QMatMul::QTensor(qt) = q else {
        return Ok(None);
    };
    if !x.device().is_cpu() || x.dtype() != DType::F32 || q8_tiles() {
        return Ok(None);
    }
    if rows(x)? < DENSE_ROWS || qt.shape().elem_count() > DEQUANT_MAX {
        return Ok(None);
    }
    Ok(Some(crate::weights::io::q8_to_f32(qt)?))
}
/// The rows of `x`: every dimension but the last.
fn rows(x: &Tensor) -> Result<usize> {
    Ok(x.elem_count() / x.dim(D::Minus1)?.max(1))
}

/// Input widths up to which an int8 layer keeps an f32 copy.
pub const NARROW_WIDTH: usize = 512;

#[derive(Clone, Debug)]
pub struct Linear {
    weight: Weight,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn load(
        lw: &Loader,
        name: &str,
        out: usize,
        inp: usize,
        bias: bool,
    ) -> crate::Result<Linear> {
        let weight = lw.matmul(&format!("{name}.weight"), out, inp)?;
        let bias = if bias {
            Some(lw.dense(&format!("{name}.bias"), &[out])?)
        } else {
            None
        };
        Ok(Linear { weight, bias })
    }

    pub fn from_weight(weight: Weight, bias: Option<Tensor>) -> Linear {
        Linear { weight, bias }
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = match &self.weight {
            Weight::Dense(w) => {
                let xw = if w.dtype() == x.dtype() {
                    x.clone()
                } else {
                    x.to_dtype(w.dtype())?
                };
                // Rows of any leading shape as one 2-D matmul: one gemm, and in training a
                // weight gradient from one matmul instead of a per-batch product summed over
                // a broadcast (candle's strided sum was a fifth of a training step).
                let y = match xw.dims() {
                    [_, _] => xw.matmul(&w.t()?)?,
                    dims => {
                        let (lead, inp) = dims.split_at(dims.len() - 1);
                        let rows: usize = lead.iter().product();
                        let mut shape = lead.to_vec();
                        shape.push(w.dim(0)?);
                        xw.reshape((rows, inp[0]))?
                            .matmul(&w.t()?)?
                            .reshape(shape)?
                    }
                };
                if y.dtype() == DType::F32 {
                    y
                } else {
                    y.to_dtype(DType::F32)?
                }
            }
            Weight::Q8(q) => match untiled_dense(q, x)? {
                Some(w) => Linear::from_weight(Weight::Dense(w), None).forward(x)?,
                None => q.forward(x)?,
            },
            Weight::Q8Padded(q, pad) => q.forward(&x.pad_with_zeros(D::Minus1, 0, *pad)?)?,
            Weight::Q8Narrow(q, w) => {
                if rows(x)? >= DENSE_ROWS {
                    Linear::from_weight(Weight::Dense(w.clone()), None).forward(x)?
                } else {
                    q.forward(x)?
                }
            }
        };
        match &self.bias {
            Some(b) => super::fused::add_rows(&y, b),
            None => Ok(y),
        }
    }
}

#[derive(Clone, Debug)]
pub struct RmsNorm {
    weight: Tensor,
    eps: f32,
}

impl RmsNorm {
    pub fn load(lw: &Loader, name: &str, dim: usize, eps: f64) -> crate::Result<RmsNorm> {
        Ok(RmsNorm {
            weight: lw.dense(&format!("{name}.weight"), &[dim])?,
            eps: eps as f32,
        })
    }

    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        match mode {
            Mode::Train => {
                super::fused::mul_rows(&super::fused::rms_normalize(x, self.eps)?, &self.weight)
            }
            Mode::Infer => candle_nn::ops::rms_norm(&x.contiguous()?, &self.weight, self.eps),
        }
    }
}

#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

impl LayerNorm {
    pub fn load(lw: &Loader, name: &str, dim: usize, eps: f64) -> crate::Result<LayerNorm> {
        Ok(LayerNorm {
            weight: lw.dense(&format!("{name}.weight"), &[dim])?,
            bias: lw.dense(&format!("{name}.bias"), &[dim])?,
            eps: eps as f32,
        })
    }

    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        match mode {
            Mode::Train => {
                let y = super::fused::layer_normalize(x, self.eps)?;
                super::fused::add_rows(&super::fused::mul_rows(&y, &self.weight)?, &self.bias)
            }
            Mode::Infer => {
                candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps)
            }
        }
    }
}

pub fn softmax(x: &Tensor, mode: Mode) -> Result<Tensor> {
    match mode {
        Mode::Train => super::fused::softmax(x),
        Mode::Infer => candle_nn::ops::softmax_last_dim(&x.contiguous()?),
    }
}

/// GELU with the tanh approximation (SigLIP's `gelu_pytorch_tanh`, NVILA's projector uses
/// the same approximation here; the difference to erf-GELU is below 1e-3).
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    super::fused::gelu(x)
}
