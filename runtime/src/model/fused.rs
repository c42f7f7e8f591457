//! Fused CPU kernels that keep their gradients.
//!
//! Candle's own fused softmax and RMSNorm have no backward (they cut gradients silently), so
//! training used to compose them from five or six elementwise ops, each a pass over memory with
//! its own backward. These do the same work in one pass forward and one pass backward:
//! - [`masked_softmax`]: `softmax(scores + mask)` over the last dimension, the mask broadcast
//!   over heads, as attention needs it (training);
//! - [`rms_normalize`]: `x / sqrt(mean(x^2) + eps)` over the last dimension (the weight is then
//!   a plain `broadcast_mul`, which candle differentiates; training);
//! - [`gelu`]: tanh-GELU with a tanh from a rational function instead of libm's `tanhf`
//!   (training and inference). Candle calls `tanhf` once per element, and in the vision tower
//!   that was 38% of a frame's encoding (`perf`, the trainer's expert rollout).
//!
//! - [`layer_normalize`]: `(x - mean(x)) / sqrt(var(x) + eps)` over the last dimension, in
//!   one pass where candle's `layer_norm_slow` takes six ops (training);
//! - [`add_rows`] and [`mul_rows`]: `x + b` and `x * w` with `b`, `w` (a bias, a norm's
//!   weight, a position table) repeated over `x`'s leading rows. Candle differentiates a
//!   broadcast by summing its gradient over the broadcast dimensions, and its sum over leading
//!   dimensions computes an index per element: a fifth of a base-pretraining step (`perf`).
//!   Here that gradient is a sum of rows, in fixed blocks, so the result does not depend on the
//!   threads (training and inference; the forward values are the same adds and multiplies).
//!
//! All are f32 on the CPU; anything else (another dtype, a GPU tensor, a layout they do not
//! take) goes through the composed ops, which give the same values. Tests check values and
//! gradients against those composed ops.

use super::layers::{self, Mode};
use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

/// `softmax(scores + mask)` over the last dimension, for attention. `scores` is
/// `[b, g, rows, n]` (any `g`; any shape without a mask), `mask` is additive (0 or -inf),
/// `[rows_q, n]` shared by the batch or `[b, rows_q, n]`, where row `r` of a `[rows, n]` block
/// uses mask row `r % rows_q` (query heads folded into rows, as grouped-query attention does).
/// Every row must see at least one finite score. Training on the CPU at f32 takes the fused
/// kernel; everything else adds the mask, then [`layers::softmax`]. `scores` is taken by value
/// so that it is freed as soon as the masked scores exist (at a 2,000-token prefill each is
/// `[heads, t, t]` f32: 0.5 GB for an 8B).
pub fn masked_softmax(scores: Tensor, mask: Option<&Tensor>, mode: Mode) -> Result<Tensor> {
    let Some(mask) = mask else {
        return layers::softmax(&scores, mode);
    };
    let (b, g, rows, n) = scores.dims4()?;
    let (mb, rq) = match mask.dims() {
        &[rq, mn] if mn == n => (1, rq),
        &[mb, rq, mn] if mn == n && (mb == b || mb == 1) => (mb, rq),
        d => candle_core::bail!("mask {d:?} does not fit scores {:?}", scores.dims()),
    };
    if rq == 0 || rows % rq != 0 {
        candle_core::bail!("mask of {rq} rows does not divide {rows} score rows");
    }
    if mode == Mode::Train && cpu_f32(&scores) && cpu_f32(mask) {
        let op = MaskedSoftmax {
            rows,
            mask_rows: rq,
            mask_batch: mb,
        };
        return scores.contiguous()?.apply_op2(&mask.contiguous()?, op);
    }
    let m = mask.reshape((mb, 1, 1, rq, n))?;
    let masked = scores
        .reshape((b, g, rows / rq, rq, n))?
        .broadcast_add(&m)?
        .reshape((b, g, rows, n))?;
    drop(scores);
    layers::softmax(&masked, mode)
}

/// A differentiable softmax over the last dimension (the fused kernel on the CPU at f32).
pub fn softmax(x: &Tensor) -> Result<Tensor> {
    if cpu_f32(x) {
        x.contiguous()?.apply_op1(Softmax)
    } else {
        candle_nn::ops::softmax(x, D::Minus1)
    }
}

/// tanh-GELU, `0.5 x (1 + tanh(sqrt(2 / pi) (x + 0.044715 x^3)))` (SigLIP's
/// `gelu_pytorch_tanh`), differentiable. On the CPU at f32 one vectorisable pass (within 1e-6
/// of candle's `gelu`); elsewhere candle's.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if cpu_f32(x) {
        x.contiguous()?.apply_op1(Gelu)
    } else {
        x.gelu()
    }
}

const SQRT_2_OVER_PI: f32 = 0.797_884_6;
const GELU_CUBIC: f32 = 0.044_715;

/// tanh(x) as Eigen's rational approximation (a degree-13 odd polynomial over a degree-6
/// even one, clamped where tanh is 1 in f32): a few ulp from the true value, no libm call, so
/// the loops around it vectorise.
#[inline(always)]
fn tanh_rational(x: f32) -> f32 {
    let x = x.clamp(-7.905_311, 7.905_311);
    let x2 = x * x;
    let mut p = -2.760_768_5e-16_f32;
    p = p * x2 + 2.000_188e-13;
    p = p * x2 - 8.604_672e-11;
    p = p * x2 + 5.122_297e-8;
    p = p * x2 + 1.485_722_4e-5;
    p = p * x2 + 6.372_619_3e-4;
    p = p * x2 + 4.893_524_6e-3;
    let mut q = 1.198_258_4e-6_f32;
    q = q * x2 + 1.185_347_1e-4;
    q = q * x2 + 2.268_434_6e-3;
    q = q * x2 + 4.893_525e-3;
    x * p / q
}

#[inline(always)]
fn gelu_one(x: f32) -> f32 {
    0.5 * x * (1.0 + tanh_rational(SQRT_2_OVER_PI * x * (1.0 + GELU_CUBIC * x * x)))
}

#[inline(always)]
fn gelu_grad_one(x: f32) -> f32 {
    let t = tanh_rational(SQRT_2_OVER_PI * x * (1.0 + GELU_CUBIC * x * x));
    0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_CUBIC * x * x)
}

struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "pthink-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        map_rows(s, l, self.name(), |row| {
            for v in row.iter_mut() {
                *v = gelu_one(*v);
            }
        })
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let op = RowGrad {
            name: "pthink-gelu-grad",
            kernel: gelu_grad_row,
            eps: 0.0,
        };
        Ok(Some(
            arg.contiguous()?
                .apply_op2_no_bwd(&grad.contiguous()?, &op)?,
        ))
    }
}

fn cpu_f32(x: &Tensor) -> bool {
    x.dtype() == DType::F32 && x.device().is_cpu()
}

/// `x / sqrt(mean(x^2) + eps)` over the last dimension, differentiable.
pub fn rms_normalize(x: &Tensor, eps: f32) -> Result<Tensor> {
    if cpu_f32(x) {
        return x.contiguous()?.apply_op1(RmsNormalize { eps });
    }
    let r = (x.sqr()?.mean_keepdim(D::Minus1)? + eps as f64)?.sqrt()?;
    x.broadcast_div(&r)
}

/// `x / sqrt(mean(x^2) + eps)` after removing each row's mean: LayerNorm without its weight
/// and bias, over the last dimension, differentiable (the fused kernel on the CPU at f32).
pub fn layer_normalize(x: &Tensor, eps: f32) -> Result<Tensor> {
    if cpu_f32(x) {
        return x.contiguous()?.apply_op1(LayerNormalize { eps });
    }
    let n = x.dim(D::Minus1)? as f64;
    let x = x.broadcast_sub(&(x.sum_keepdim(D::Minus1)? / n)?)?;
    let var = (x.sqr()?.sum_keepdim(D::Minus1)? / n)?;
    x.broadcast_div(&(var + eps as f64)?.sqrt()?)
}

/// The length of the rows `b` repeats over in `x`, where `b`'s shape, less leading 1s, is the
/// shape of `x`'s last dimensions; `None` where it is not (the caller broadcasts instead).
fn repeat_len(x: &Tensor, b: &Tensor) -> Option<usize> {
    let mut bd = b.dims();
    while bd.len() > 1 && bd[0] == 1 {
        bd = &bd[1..];
    }
    let xd = x.dims();
    (bd.len() <= xd.len() && xd[xd.len() - bd.len()..] == *bd && b.elem_count() > 0)
        .then(|| b.elem_count())
}

/// `x + b`, `b` repeated over `x`'s leading rows (see [`repeat_len`]; anything else, or off the
/// CPU at f32, is candle's `broadcast_add`). Differentiable in both; `b`'s gradient is the sum
/// of the rows of `x`'s.
pub fn add_rows(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    rows(x, b, false)
}

/// `x * w`, `w` repeated over `x`'s leading rows, as [`add_rows`]; `w`'s gradient is the sum
/// of the rows of `x * grad`.
pub fn mul_rows(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    rows(x, w, true)
}

fn rows(x: &Tensor, b: &Tensor, mul: bool) -> Result<Tensor> {
    match repeat_len(x, b) {
        Some(n) if cpu_f32(x) && cpu_f32(b) => {
            x.contiguous()?.apply_op2(&b.contiguous()?, Rows { n, mul })
        }
        _ if mul => x.broadcast_mul(b),
        _ => x.broadcast_add(b),
    }
}

/// Rows summed a block at a time: each block of [`SUM_BLOCK`] rows summed in order on its own
/// thread, then the blocks' sums in order, so the bits do not depend on the threads.
const SUM_BLOCK: usize = 64;

fn sum_rows(rows: &[f32], n: usize, f: impl Fn(usize, &mut [f32]) + Sync) -> Vec<f32> {
    let blocks = rows.len().div_ceil(n * SUM_BLOCK);
    let partial: Vec<Vec<f32>> = (0..blocks)
        .into_par_iter()
        .map(|k| {
            let mut acc = vec![0f32; n];
            let end = ((k + 1) * SUM_BLOCK).min(rows.len() / n);
            for r in k * SUM_BLOCK..end {
                f(r, &mut acc);
            }
            acc
        })
        .collect();
    let mut total = vec![0f32; n];
    for p in partial {
        for (t, v) in total.iter_mut().zip(p) {
            *t += v;
        }
    }
    total
}

/// `x + b` or `x * b` with `b` (`n` values) repeated over the rows of `x`.
struct Rows {
    n: usize,
    mul: bool,
}

impl CustomOp2 for Rows {
    fn name(&self) -> &'static str {
        if self.mul {
            "pthink-mul-rows"
        } else {
            "pthink-add-rows"
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let b = contiguous(s2, l2, self.name())?;
        if b.len() != self.n {
            candle_core::bail!("{}: {} values for rows of {}", self.name(), b.len(), self.n);
        }
        let mul = self.mul;
        map_rows_of(s1, l1, self.n, self.name(), |row| {
            if mul {
                row.iter_mut().zip(b).for_each(|(v, w)| *v *= w);
            } else {
                row.iter_mut().zip(b).for_each(|(v, w)| *v += w);
            }
        })
    }

    fn bwd(
        &self,
        x: &Tensor,
        b: &Tensor,
        _: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        if !self.mul {
            let gb = grad.apply_op1_no_bwd(&SumRows { n: self.n })?;
            return Ok((Some(grad), Some(gb.reshape(b.shape())?)));
        }
        // `grad * b`: this op again, without its backward.
        let gx = grad.apply_op2_no_bwd(&b.contiguous()?, self)?;
        let gw = x
            .contiguous()?
            .apply_op2_no_bwd(&grad, &SumRowProducts { n: self.n })?;
        Ok((Some(gx), Some(gw.reshape(b.shape())?)))
    }
}

/// The sum of the `n`-value rows of a tensor, `[n]`.
struct SumRows {
    n: usize,
}

impl CustomOp1 for SumRows {
    fn name(&self) -> &'static str {
        "pthink-sum-rows"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = contiguous(s, l, self.name())?;
        let n = self.n;
        let total = sum_rows(g, n, |r, acc| {
            acc.iter_mut()
                .zip(&g[r * n..(r + 1) * n])
                .for_each(|(a, v)| *a += v)
        });
        Ok((CpuStorage::F32(total), Shape::from(n)))
    }
}

/// The sum of the `n`-value rows of `a * b`, `[n]`.
struct SumRowProducts {
    n: usize,
}

impl CustomOp2 for SumRowProducts {
    fn name(&self) -> &'static str {
        "pthink-sum-row-products"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (a, b) = same_shape((s1, l1), (s2, l2), self.name())?;
        let n = self.n;
        let total = sum_rows(a, n, |r, acc| {
            let (a, b) = (&a[r * n..(r + 1) * n], &b[r * n..(r + 1) * n]);
            for ((s, x), y) in acc.iter_mut().zip(a).zip(b) {
                *s += x * y;
            }
        });
        Ok((CpuStorage::F32(total), Shape::from(n)))
    }
}

struct LayerNormalize {
    eps: f32,
}

/// A row's mean and `1 / sqrt(var + eps)`.
fn mean_inv_std(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len() as f32;
    let mean = x.iter().sum::<f32>() / n;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

impl CustomOp1 for LayerNormalize {
    fn name(&self) -> &'static str {
        "pthink-layer-normalize"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        map_rows(s, l, self.name(), |row| {
            let (mean, r) = mean_inv_std(row, self.eps);
            row.iter_mut().for_each(|v| *v = (*v - mean) * r);
        })
    }

    fn bwd(&self, x: &Tensor, _: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let op = RowGrad {
            name: "pthink-layer-normalize-grad",
            kernel: layer_grad_row,
            eps: self.eps,
        };
        Ok(Some(
            x.contiguous()?.apply_op2_no_bwd(&grad.contiguous()?, &op)?,
        ))
    }
}

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{what}: f32 expected");
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{what}: contiguous input expected"),
    }
}

/// Two contiguous f32 inputs of one shape.
fn same_shape<'a>(
    (s1, l1): (&'a CpuStorage, &Layout),
    (s2, l2): (&'a CpuStorage, &Layout),
    what: &str,
) -> Result<(&'a [f32], &'a [f32])> {
    if l1.shape() != l2.shape() {
        candle_core::bail!("{what}: shapes {:?} and {:?}", l1.dims(), l2.dims());
    }
    Ok((contiguous(s1, l1, what)?, contiguous(s2, l2, what)?))
}

/// A copy of a contiguous f32 input with `f` applied to each last-dimension row.
fn map_rows(
    s: &CpuStorage,
    l: &Layout,
    what: &str,
    f: impl Fn(&mut [f32]) + Sync + Send,
) -> Result<(CpuStorage, Shape)> {
    map_rows_of(s, l, l.dims()[l.dims().len() - 1], what, f)
}

/// A copy of a contiguous f32 input with `f` applied to each row of `n` values.
fn map_rows_of(
    s: &CpuStorage,
    l: &Layout,
    n: usize,
    what: &str,
    f: impl Fn(&mut [f32]) + Sync + Send,
) -> Result<(CpuStorage, Shape)> {
    let mut dst = contiguous(s, l, what)?.to_vec();
    if n == 0 || dst.len() % n != 0 {
        candle_core::bail!("{what}: {} values are not rows of {n}", dst.len());
    }
    dst.par_chunks_mut(n).for_each(f);
    Ok((CpuStorage::F32(dst), l.shape().clone()))
}

fn softmax_row(dst: &mut [f32]) {
    let max = dst.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for d in dst.iter_mut() {
        *d = (*d - max).exp();
        sum += *d;
    }
    let inv = 1.0 / sum;
    for d in dst.iter_mut() {
        *d *= inv;
    }
}

/// The gradient of a softmax with output `y`.
fn softmax_grad(y: &Tensor, g: &Tensor) -> Result<Tensor> {
    let op = RowGrad {
        name: "pthink-softmax-grad",
        kernel: softmax_grad_row,
        eps: 0.0,
    };
    y.contiguous()?.apply_op2_no_bwd(&g.contiguous()?, &op)
}

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "pthink-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        map_rows(s, l, self.name(), softmax_row)
    }

    fn bwd(&self, _: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(softmax_grad(res, grad)?))
    }
}

struct MaskedSoftmax {
    /// Rows of one `[rows, n]` block of the scores.
    rows: usize,
    mask_rows: usize,
    /// 1 (one mask for the batch) or b.
    mask_batch: usize,
}

impl CustomOp2 for MaskedSoftmax {
    fn name(&self) -> &'static str {
        "pthink-masked-softmax"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let src = contiguous(s1, l1, self.name())?;
        let mask = contiguous(s2, l2, self.name())?;
        let dims = l1.dims();
        let (g, n) = (dims[1], dims[3]);
        let per_batch = g * self.rows;
        let mut dst = src.to_vec();
        dst.par_chunks_mut(n).enumerate().for_each(|(r, row)| {
            let batch = if self.mask_batch == 1 {
                0
            } else {
                r / per_batch
            };
            let mr = (batch * self.mask_rows + (r % self.rows) % self.mask_rows) * n;
            for (d, m) in row.iter_mut().zip(&mask[mr..mr + n]) {
                *d += m;
            }
            softmax_row(row);
        });
        Ok((CpuStorage::F32(dst), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _: &Tensor,
        _: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(softmax_grad(res, grad)?), None))
    }
}

struct RmsNormalize {
    eps: f32,
}

fn inv_rms(x: &[f32], eps: f32) -> f32 {
    let ms = x.iter().map(|v| v * v).sum::<f32>() / x.len() as f32;
    1.0 / (ms + eps).sqrt()
}

impl CustomOp1 for RmsNormalize {
    fn name(&self) -> &'static str {
        "pthink-rms-normalize"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        map_rows(s, l, self.name(), |row| {
            let r = inv_rms(row, self.eps);
            row.iter_mut().for_each(|v| *v *= r);
        })
    }

    fn bwd(&self, x: &Tensor, _: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let op = RowGrad {
            name: "pthink-rms-normalize-grad",
            kernel: rms_grad_row,
            eps: self.eps,
        };
        Ok(Some(
            x.contiguous()?.apply_op2_no_bwd(&grad.contiguous()?, &op)?,
        ))
    }
}

/// A backward pass row by row: `kernel(dx, a, g, eps)` writes one row of the gradient from
/// the same row of a saved tensor `a` (the softmax's output, or the normaliser's input) and of
/// the incoming gradient `g`.
struct RowGrad {
    name: &'static str,
    kernel: fn(&mut [f32], &[f32], &[f32], f32),
    eps: f32,
}

/// `dx = y * (g - sum(g * y))` for a softmax with output `y`.
fn softmax_grad_row(d: &mut [f32], y: &[f32], g: &[f32], _: f32) {
    let dot: f32 = y.iter().zip(g).map(|(a, b)| a * b).sum();
    for ((d, y), g) in d.iter_mut().zip(y).zip(g) {
        *d = y * (g - dot);
    }
}

/// `dx = g * gelu'(x)`.
fn gelu_grad_row(d: &mut [f32], x: &[f32], g: &[f32], _: f32) {
    for ((d, x), g) in d.iter_mut().zip(x).zip(g) {
        *d = g * gelu_grad_one(*x);
    }
}

/// `dx = r * (g - y * mean(g * y))` with `y = x * r`, `r = 1 / rms(x)`.
fn rms_grad_row(d: &mut [f32], x: &[f32], g: &[f32], eps: f32) {
    let r = inv_rms(x, eps);
    let mean = x.iter().zip(g).map(|(x, g)| x * r * g).sum::<f32>() / x.len() as f32;
    for ((d, x), g) in d.iter_mut().zip(x).zip(g) {
        *d = r * (g - x * r * mean);
    }
}

/// `dx = r * (g - mean(g) - y * mean(g * y))` with `y = (x - mean(x)) * r`,
/// `r = 1 / sqrt(var(x) + eps)`.
fn layer_grad_row(d: &mut [f32], x: &[f32], g: &[f32], eps: f32) {
    let (mean, r) = mean_inv_std(x, eps);
    let n = x.len() as f32;
    let mg = g.iter().sum::<f32>() / n;
    let mgy = x
        .iter()
        .zip(g)
        .map(|(x, g)| (x - mean) * r * g)
        .sum::<f32>()
        / n;
    for ((d, x), g) in d.iter_mut().zip(x).zip(g) {
        *d = r * (g - mg - (x - mean) * r * mgy);
    }
}

impl CustomOp2 for RowGrad {
    fn name(&self) -> &'static str {
        self.name
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (a, g) = same_shape((s1, l1), (s2, l2), self.name)?;
        let n = l1.dims()[l1.dims().len() - 1];
        let mut dst = vec![0f32; a.len()];
        dst.par_chunks_mut(n)
            .zip(a.par_chunks(n).zip(g.par_chunks(n)))
            .for_each(|(d, (a, g))| (self.kernel)(d, a, g, self.eps));
        Ok((CpuStorage::F32(dst), l1.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn close(a: &Tensor, b: &Tensor, tol: f32) {
        let d = crate::model::max_abs_diff(a, b);
        assert!(d <= tol, "max difference {d} > {tol}");
    }

    /// `ours` against `theirs` (two computations of one function of `x`), values within `tol`,
    /// and the gradient to `x` of each one's sum weighted by `w` within 1e-5.
    fn same_function(x: &Var, w: &Tensor, ours: Tensor, theirs: Tensor, tol: f32) {
        close(&ours, &theirs, tol);
        let grad = |y: Tensor| (y * w).unwrap().sum_all().unwrap().backward().unwrap();
        let (g1, g2) = (grad(ours), grad(theirs));
        close(g1.get(x).unwrap(), g2.get(x).unwrap(), 1e-5);
    }

    /// A causal mask with a few extra -inf entries, `[mb, rq, n]`.
    fn mask(mb: usize, rq: usize, n: usize) -> Tensor {
        let v: Vec<f32> = (0..mb * rq * n)
            .map(|i| {
                let (b, q, k) = (i / (rq * n), (i / n) % rq, i % n);
                if k > q + n - rq || (k + b) % 5 == 3 && k != q {
                    f32::NEG_INFINITY
                } else {
                    0.0
                }
            })
            .collect();
        Tensor::from_vec(v, (mb, rq, n), &Device::Cpu).unwrap()
    }

    fn composed(s: &Tensor, m: &Tensor, rq: usize) -> Tensor {
        let (b, g, rows, n) = s.dims4().unwrap();
        let mb = m.dim(0).unwrap();
        let m = m.reshape((mb, 1, 1, rq, n)).unwrap();
        let x = s
            .reshape((b, g, rows / rq, rq, n))
            .unwrap()
            .broadcast_add(&m)
            .unwrap()
            .reshape((b, g, rows, n))
            .unwrap();
        candle_nn::ops::softmax(&x, D::Minus1).unwrap()
    }

    #[test]
    fn masked_softmax_matches_composed_ops_with_gradients() {
        let dev = Device::Cpu;
        let (b, g, rq, rep, n) = (3, 2, 5, 2, 7);
        let w = Tensor::randn(0f32, 1.0, (b, g, rep * rq, n), &dev).unwrap();
        for mb in [1, b] {
            let m = mask(mb, rq, n);
            let s = Var::from_tensor(&(&w * 2.0).unwrap()).unwrap();
            let ours = masked_softmax(s.as_tensor().clone(), Some(&m), Mode::Train).unwrap();
            let theirs = composed(s.as_tensor(), &m, rq);
            close(&ours, &theirs, 1e-6);
            // Inference adds the mask, then takes candle's fused softmax.
            let infer = masked_softmax(s.as_tensor().clone(), Some(&m), Mode::Infer).unwrap();
            close(&infer, &theirs, 1e-6);
            let gs1 = (ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let gs2 = (theirs * &w)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            close(gs1.get(&s).unwrap(), gs2.get(&s).unwrap(), 1e-5);
            // A 2-D mask is the shared one.
            if mb == 1 {
                let m2 = m.squeeze(0).unwrap();
                let o2 = masked_softmax(s.as_tensor().clone(), Some(&m2), Mode::Train).unwrap();
                close(&o2, &composed(s.as_tensor(), &m, rq), 1e-6);
            }
        }
        let s = Var::from_tensor(&w).unwrap();
        let ours = softmax(s.as_tensor()).unwrap();
        let theirs = candle_nn::ops::softmax(s.as_tensor(), D::Minus1).unwrap();
        close(&ours, &theirs, 1e-6);
        let g1 = (ours.sqr().unwrap()).sum_all().unwrap().backward().unwrap();
        let g2 = (theirs.sqr().unwrap())
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        close(g1.get(&s).unwrap(), g2.get(&s).unwrap(), 1e-5);
    }

    #[test]
    fn gelu_matches_candles_with_gradients() {
        let dev = Device::Cpu;
        // Every value from -12 to 12 in steps of 1/256, and the extremes.
        let mut v: Vec<f32> = (-3072..=3072).map(|i| i as f32 / 256.0).collect();
        v.extend([-1e4, -50.0, 1e-8, -1e-8, 50.0, 1e4]);
        let w = Tensor::from_vec(v.clone(), v.len(), &dev).unwrap();
        let x = Var::from_tensor(&w).unwrap();
        let ours = gelu(x.as_tensor()).unwrap();
        let theirs = x.as_tensor().gelu().unwrap();
        let (a, b): (Vec<f32>, Vec<f32>) = (ours.to_vec1().unwrap(), theirs.to_vec1().unwrap());
        for ((x, a), b) in v.iter().zip(&a).zip(&b) {
            assert!(
                (a - b).abs() <= 1e-6 * x.abs().max(1.0),
                "gelu({x}): {a} against candle's {b}"
            );
        }
        // The gradient against candle's composed derivative (of `x.gelu()`).
        let g1 = ours.sum_all().unwrap().backward().unwrap();
        let g2 = theirs.sum_all().unwrap().backward().unwrap();
        close(g1.get(&x).unwrap(), g2.get(&x).unwrap(), 1e-5);
        // A strided input is made contiguous first.
        let m = Tensor::randn(0f32, 2.0, (6, 5), &dev).unwrap().t().unwrap();
        close(&gelu(&m).unwrap(), &m.gelu().unwrap(), 1e-6);
    }

    #[test]
    fn masked_softmax_rejects_a_mask_that_does_not_fit() {
        let s = Tensor::zeros((2, 2, 6, 4), DType::F32, &Device::Cpu).unwrap();
        let e = masked_softmax(s.clone(), Some(&mask(1, 4, 4)), Mode::Train).unwrap_err();
        assert!(e.to_string().contains("does not divide"), "{e}");
        let e = masked_softmax(s.clone(), Some(&mask(3, 3, 4)), Mode::Train).unwrap_err();
        assert!(e.to_string().contains("does not fit"), "{e}");
    }

    /// Values and both gradients of `add_rows` and `mul_rows` against candle's broadcasts, for
    /// a bias, a table of several dimensions, one with a leading 1, and enough rows for several
    /// of the sum's blocks; then a shape they do not take, which broadcasts as candle does.
    #[test]
    fn row_ops_match_candles_broadcasts_with_gradients() {
        let dev = Device::Cpu;
        for (xs, bs) in [
            (vec![3, 4, 5], vec![5]),
            (vec![3, 4, 5], vec![4, 5]),
            (vec![3, 4, 5], vec![1, 4, 5]),
            (vec![7, 50, 6], vec![6]),
            (vec![130, 3], vec![1, 3]),
        ] {
            let x = Var::randn(0f32, 1.0, xs.as_slice(), &dev).unwrap();
            let b = Var::randn(0f32, 1.0, bs.as_slice(), &dev).unwrap();
            let w = Tensor::randn(0f32, 1.0, xs.as_slice(), &dev).unwrap();
            for mul in [false, true] {
                let (ours, theirs) = if mul {
                    (
                        mul_rows(x.as_tensor(), b.as_tensor()).unwrap(),
                        x.as_tensor().broadcast_mul(b.as_tensor()).unwrap(),
                    )
                } else {
                    (
                        add_rows(x.as_tensor(), b.as_tensor()).unwrap(),
                        x.as_tensor().broadcast_add(b.as_tensor()).unwrap(),
                    )
                };
                // The same adds and multiplies: the same bits.
                assert_eq!(
                    crate::model::max_abs_diff(&ours, &theirs),
                    0.0,
                    "{xs:?} {bs:?}"
                );
                let g1 = (ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
                let g2 = (theirs * &w)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                close(g1.get(&x).unwrap(), g2.get(&x).unwrap(), 1e-5);
                let (gb1, gb2) = (g1.get(&b).unwrap(), g2.get(&b).unwrap());
                assert_eq!(gb1.dims(), b.dims());
                close(gb1, gb2, 1e-4);
            }
        }
        // b's shape is not x's trailing shape: candle's broadcast, errors included.
        let x = Tensor::randn(0f32, 1.0, (3, 4), &dev).unwrap();
        let col = Tensor::randn(0f32, 1.0, (3, 1), &dev).unwrap();
        let ours = add_rows(&x, &col).unwrap();
        close(&ours, &x.broadcast_add(&col).unwrap(), 0.0);
        assert!(mul_rows(&x, &Tensor::zeros(3, DType::F32, &dev).unwrap()).is_err());
    }

    /// The gradient of the sum does not depend on how many threads add the blocks up.
    #[test]
    fn row_sums_give_the_same_bits_on_any_threads() {
        let dev = Device::Cpu;
        let g = Tensor::randn(0f32, 1.0, (1000, 7), &dev).unwrap();
        let sum = |threads: usize| -> Vec<f32> {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    g.apply_op1_no_bwd(&SumRows { n: 7 })
                        .unwrap()
                        .to_vec1()
                        .unwrap()
                })
        };
        assert_eq!(sum(1), sum(3));
        let direct = g.sum(0).unwrap();
        close(&Tensor::new(sum(2), &dev).unwrap(), &direct, 1e-3);
    }

    #[test]
    fn layer_normalize_matches_candles_layer_norm_with_gradients() {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 1.0, (4, 3, 16), &dev).unwrap();
        let x = Var::from_tensor(&((&w * 3.0).unwrap() + 0.5).unwrap()).unwrap();
        let (ones, zeros) = (
            Tensor::ones(16, DType::F32, &dev).unwrap(),
            Tensor::zeros(16, DType::F32, &dev).unwrap(),
        );
        let ours = layer_normalize(x.as_tensor(), 1e-6).unwrap();
        let theirs = candle_nn::ops::layer_norm_slow(x.as_tensor(), &ones, &zeros, 1e-6).unwrap();
        same_function(&x, &w, ours, theirs, 1e-5);
    }

    #[test]
    fn rms_normalize_matches_composed_ops_with_gradients() {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 1.0, (4, 3, 16), &dev).unwrap();
        let x = Var::from_tensor(&(&w * 3.0).unwrap()).unwrap();
        let ours = rms_normalize(x.as_tensor(), 1e-6).unwrap();
        let ones = Tensor::ones(16, DType::F32, &dev).unwrap();
        let theirs = candle_nn::ops::rms_norm_slow(x.as_tensor(), &ones, 1e-6).unwrap();
        same_function(&x, &w, ours, theirs, 1e-5);
    }
}
