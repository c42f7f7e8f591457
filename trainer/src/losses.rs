//! The losses of shared/METHOD.md, on tensors (differentiable) and on plain numbers (rewards).
//!
//! SAPP, for one sample: `lsm` holds log-softmax rows after 0..=L teacher-forced instruction
//! tokens, so l_i = lsm[i-1][w_i] and e_k = lsm[k][eos];
//! CE_k = -(l_1 + .. + l_k + e_k); p(k) = softmax_k(-CE_k / tau) over k = 1..L;
//! k_hat = sum_k k p(k); L_prefix = -tau logsumexp_k(-CE_k / tau).

use candle_core::{DType, Device, IndexOp, Result, Tensor, D};

/// CE_k for k = 0..=L (`[L + 1]`; index 0 is the empty progress, `-e_0`).
pub fn prefix_ce(lsm: &Tensor, instruction: &[u32], eos: u32) -> Result<Tensor> {
    let l = instruction.len();
    let (rows, _) = lsm.dims2()?;
    if rows != l + 1 {
        candle_core::bail!("prefix_ce: {rows} rows for an instruction of {l} tokens");
    }
    let dev = lsm.device();
    let ids = Tensor::from_vec(instruction.to_vec(), (l, 1), dev)?;
    let tok = lsm.narrow(0, 0, l)?.gather(&ids, 1)?.squeeze(1)?; // [L]: l_1..l_L
    let zero = Tensor::zeros(1, DType::F32, dev)?;
    let cum = Tensor::cat(&[&zero, &tok.cumsum(0)?], 0)?; // [L+1]: 0, l_1, l_1+l_2, ..
    let e = lsm.i((.., eos as usize))?; // [L+1]
    (cum + e)?.neg()
}

/// L_prefix, k_hat and log p(k) (k = 1..=L) from CE_1..CE_L (`[L]`).
pub struct Prefix {
    pub loss: Tensor,
    pub k_hat: Tensor,
    pub log_p: Tensor,
}

pub fn prefix_terms(ce: &Tensor, tau: f64) -> Result<Prefix> {
    let l = ce.dim(0)?;
    let s = (ce.neg()? / tau)?; // -CE_k / tau
    let m = s.max_keepdim(0)?.detach();
    let lse = ((s.broadcast_sub(&m)?.exp()?.sum_keepdim(0)?.log()?) + &m)?; // [1]
    let log_p = s.broadcast_sub(&lse)?;
    let ks = Tensor::arange(1u32, l as u32 + 1, ce.device())?.to_dtype(DType::F32)?;
    let k_hat = (log_p.exp()? * ks)?.sum_all()?;
    let loss = (lse.squeeze(0)? * (-tau))?;
    Ok(Prefix { loss, k_hat, log_p })
}

/// L_mono: mean over the pairs (i, j) of one episode with t_i < t_j of
/// max(0, k_hat_i - k_hat_j). `None` when there is no pair.
pub fn mono(k_hats: &[(usize, Tensor)]) -> Result<Option<Tensor>> {
    let mut terms = Vec::new();
    for (a, (ta, ka)) in k_hats.iter().enumerate() {
        for (tb, kb) in &k_hats[a + 1..] {
            let d = match ta.cmp(tb) {
                std::cmp::Ordering::Less => (ka - kb)?,
                std::cmp::Ordering::Greater => (kb - ka)?,
                std::cmp::Ordering::Equal => continue,
            };
            terms.push(d.relu()?);
        }
    }
    if terms.is_empty() {
        return Ok(None);
    }
    let n = terms.len() as f64;
    Ok(Some((Tensor::stack(&terms, 0)?.sum_all()? / n)?))
}

/// The named time prior: cross-entropy -sum_k q(k) log p(k), q a discretised Gaussian over
/// k = 1..=L centred on `center` with standard deviation `sigma` tokens.
pub fn time_prior(log_p: &Tensor, center: f64, sigma: f64) -> Result<Tensor> {
    let l = log_p.dim(0)?;
    let sigma = sigma.max(0.5);
    let mut q: Vec<f32> = (1..=l)
        .map(|k| (-(k as f64 - center).powi(2) / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let z: f32 = q.iter().sum();
    q.iter_mut().for_each(|x| *x /= z.max(f32::MIN_POSITIVE));
    let q = Tensor::from_vec(q, l, log_p.device())?;
    (q * log_p)?.sum_all()?.neg()
}

/// Summed log-probabilities of `targets` under log-softmax rows `[n, V]`.
pub fn sequence_logprob(lsm: &Tensor, targets: &[u32]) -> Result<Tensor> {
    let ids = Tensor::from_vec(targets.to_vec(), (targets.len(), 1), lsm.device())?;
    lsm.gather(&ids, 1)?.sum_all()
}

/// log-softmax over the last dimension (differentiable).
pub fn log_softmax(logits: &Tensor) -> Result<Tensor> {
    candle_nn::ops::log_softmax(logits, D::Minus1)
}

/// r_act: the length of the longest correct prefix of the chunk (0..=K).
pub fn r_act(chunk: &[u32], expert: &[u32]) -> f32 {
    chunk.iter().zip(expert).take_while(|(a, b)| a == b).count() as f32
}

/// r_fmt: 1 if the chunk is exactly `k` valid action tokens.
pub fn r_fmt(chunk: &[u32], actions: &[u32; 10], k: usize) -> f32 {
    (chunk.len() == k && chunk.iter().all(|t| actions.contains(t))) as u8 as f32
}

/// r_len: 1 if the progress is no longer than the instruction, else -beta per extra token.
pub fn r_len(progress_len: usize, instruction_len: usize, beta: f64) -> f32 {
    if progress_len <= instruction_len {
        1.0
    } else {
        (-beta * (progress_len - instruction_len) as f64) as f32
    }
}

/// Group-normalised advantages (r - mean) / (std + 1e-6), std over the group (ddof 0).
pub fn advantages(r: &[f32]) -> Vec<f32> {
    let n = r.len().max(1) as f32;
    let mean = r.iter().sum::<f32>() / n;
    let std = (r.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / n).sqrt();
    r.iter().map(|x| (x - mean) / (std + 1e-6)).collect()
}

/// The clipped surrogate -mean_n min(rho A, clip(rho, 1 - eps, 1 + eps) A), with
/// rho = exp(log_ratio) (`[N]`).
pub fn surrogate(log_ratio: &Tensor, adv: &[f32], eps: f64) -> Result<Tensor> {
    let a = Tensor::from_vec(adv.to_vec(), adv.len(), log_ratio.device())?;
    let rho = log_ratio.exp()?;
    let clipped = rho.clamp(1.0 - eps, 1.0 + eps)?;
    let s = (rho * &a)?.minimum(&(clipped * &a)?)?;
    s.mean_all()?.neg()
}

/// A scalar on the CPU.
pub fn scalar(x: f32) -> Result<Tensor> {
    Tensor::new(x, &Device::Cpu)
}
