//! Decoding: greedy; seeded temperature / top-p sampling that returns log-probs (GRPO needs
//! sequence log-probs); speculative prefix decoding for the PRM (the instruction is the draft,
//! verified in one forward pass, output identical to greedy); prefix decoding (the
//! instruction prefix the PRM finds most likely, and its sampled form); constrained action decoding for
//! the PG-VLA (exactly K tokens from the 10 actions).

use crate::cache::KvCache;
use crate::config::ProgressDecode;
use crate::model::{Mode, Piece, Vlm};
use candle_core::{Result, Tensor, D};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Seeded temperature / nucleus sampling.
#[derive(Clone, Debug)]
pub struct Sampler {
    pub temperature: f32,
    pub top_p: f32,
    rng: ChaCha8Rng,
}

impl Sampler {
    pub fn new(seed: u64, temperature: f32, top_p: f32) -> Sampler {
        Sampler {
            temperature: temperature.max(1e-4),
            top_p: top_p.clamp(1e-4, 1.0),
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// Draws an index from `logits`; returns it with its log-probability under the
    /// temperature-scaled distribution (before the top-p cut, which only restricts the draw).
    pub fn sample(&mut self, logits: &[f32]) -> (usize, f32) {
        let lp = log_softmax(logits, self.temperature);
        let mut order: Vec<usize> = (0..lp.len()).collect();
        order.sort_by(|&a, &b| lp[b].total_cmp(&lp[a]).then(a.cmp(&b)));
        let mut kept = Vec::new();
        let mut mass = 0.0f32;
        for &i in &order {
            kept.push(i);
            mass += lp[i].exp();
            if mass >= self.top_p {
                break;
            }
        }
        let total: f32 = kept.iter().map(|&i| lp[i].exp()).sum();
        let mut u = self.rng.random_range(0.0..total.max(f32::MIN_POSITIVE));
        for &i in &kept {
            u -= lp[i].exp();
            if u <= 0.0 {
                return (i, lp[i]);
            }
        }
        let last = *kept.last().unwrap_or(&0);
        (last, lp[last])
    }
}

/// log softmax(logits / t).
pub fn log_softmax(logits: &[f32], t: f32) -> Vec<f32> {
    let m = logits.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b / t));
    let z: f32 = logits.iter().map(|&l| (l / t - m).exp()).sum::<f32>().ln() + m;
    logits.iter().map(|&l| l / t - z).collect()
}

/// Index of the largest value (the first on ties).
pub fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

fn last_logits(vlm: &Vlm, hidden: &Tensor) -> Result<Vec<f32>> {
    let t = hidden.dim(1)?;
    vlm.logits(&hidden.narrow(1, t - 1, 1)?)?
        .flatten_all()?
        .to_vec1()
}

/// What the PRM's progress is decoded from, after its prompt is in the cache.
#[derive(Clone, Copy, Debug)]
pub struct ProgressQuery<'a> {
    /// The token that opens the progress (`<progress>`).
    pub marker: u32,
    /// The instruction: the progress is (almost always) a prefix of it, so it is the draft of
    /// speculative decoding and the candidates of prefix decoding.
    pub draft: &'a [u32],
    pub eos: u32,
    /// The most tokens the progress may have.
    pub max: usize,
}

/// The PRM's progress text as the model config says to decode it: the most likely prefix
/// ([`prefix_progress`]), or greedy text, verified against the draft when `speculative`
/// ([`speculative_progress`], the same output as [`greedy_progress`], faster). The cache is left
/// after what was fed (the caller rolls it back).
pub fn decode_progress(
    vlm: &Vlm,
    cache: &mut KvCache,
    q: &ProgressQuery,
    how: ProgressDecode,
    speculative: bool,
) -> Result<Vec<u32>> {
    match how {
        ProgressDecode::Prefix => prefix_progress(vlm, cache, q),
        ProgressDecode::Greedy if speculative => speculative_progress(vlm, cache, q),
        ProgressDecode::Greedy => greedy_progress(vlm, cache, q),
    }
}

/// Progress text from the PRM, greedy: feeds the marker, then decodes until eos or `max`
/// tokens (the draft is not used). The cache is left after the generated tokens.
pub fn greedy_progress(vlm: &Vlm, cache: &mut KvCache, q: &ProgressQuery) -> Result<Vec<u32>> {
    greedy_after(vlm, cache, q.marker, Vec::new(), q.eos, q.max)
}

/// Greedy decoding from `tok`, the next token to feed: appends to `out` until eos or `max`
/// tokens in all.
fn greedy_after(
    vlm: &Vlm,
    cache: &mut KvCache,
    mut tok: u32,
    mut out: Vec<u32>,
    eos: u32,
    max: usize,
) -> Result<Vec<u32>> {
    loop {
        let h = vlm.forward(&[Piece::Tokens(&[tok])], Some(cache), Mode::Infer)?;
        let next = argmax(&last_logits(vlm, &h)?) as u32;
        if next == eos || out.len() >= max {
            return Ok(out);
        }
        out.push(next);
        tok = next;
    }
}

/// Speculative prefix decoding: the progress is (almost always) a prefix of the instruction,
/// so the instruction's tokens are the draft. One forward pass over marker + draft yields the
/// greedy prediction after every draft prefix; the longest agreeing prefix is accepted, and
/// decoding continues greedily after the first disagreement. Identical to
/// [`greedy_progress`] by construction.
pub fn speculative_progress(vlm: &Vlm, cache: &mut KvCache, q: &ProgressQuery) -> Result<Vec<u32>> {
    let ProgressQuery {
        marker,
        draft,
        eos,
        max,
    } = *q;
    let base = cache.len();
    let draft = &draft[..draft.len().min(max)];
    let logits = draft_logits(vlm, cache, marker, draft)?; // [1 + L, vocab]
    let preds: Vec<u32> = logits.argmax(D::Minus1)?.to_vec1()?;
    let mut out = Vec::new();
    for (i, &g) in preds.iter().enumerate() {
        if g == eos || out.len() >= max {
            return Ok(out);
        }
        out.push(g);
        if i < draft.len() && g == draft[i] {
            continue;
        }
        // Disagreement (or the draft ran out): keep the cache up to what was verified, then
        // continue greedily from the accepted token.
        cache.truncate(base + 1 + i);
        return greedy_after(vlm, cache, g, out, eos, max);
    }
    Ok(out)
}

/// -CE_k for k = 1..=L (`[L]`), the log-likelihood of the progress "w_1..w_k <eos>", from
/// the logits `[L + 1, vocab]` after the marker and after each of the L `draft` tokens:
/// CE_k = -(l_1 + .. + l_k + e_k) with l_i = log p(w_i | w_<i), e_k = log p(eos | w_1..w_k)
/// (docs/METHOD.md, "Stage 1"). Empty when the draft is.
pub fn prefix_loglik(logits: &Tensor, draft: &[u32], eos: u32) -> Result<Vec<f32>> {
    let (rows, _) = logits.dims2()?;
    if rows != draft.len() + 1 {
        candle_core::bail!(
            "prefix_loglik: {rows} logit rows for a draft of {} tokens",
            draft.len()
        );
    }
    let lsm: Vec<Vec<f32>> = logits
        .to_vec2::<f32>()?
        .iter()
        .map(|r| log_softmax(r, 1.0))
        .collect();
    let mut out = Vec::with_capacity(draft.len());
    let mut cum = 0f32;
    for (i, &w) in draft.iter().enumerate() {
        cum += lsm[i][w as usize];
        out.push(cum + lsm[i + 1][eos as usize]);
    }
    Ok(out)
}

/// The length of the most likely prefix from its -CE_k scores ([`prefix_loglik`]): argmax + 1,
/// the first on ties; 0 when there are none.
pub fn most_likely_prefix_len(ll: &[f32]) -> usize {
    if ll.is_empty() {
        0
    } else {
        argmax(ll) + 1
    }
}

/// Logits `[1 + L, vocab]` after `marker` and each draft token, in one pass through the cache
/// (left after the draft; the caller rolls it back).
fn draft_logits(vlm: &Vlm, cache: &mut KvCache, marker: u32, draft: &[u32]) -> Result<Tensor> {
    let mut input = Vec::with_capacity(draft.len() + 1);
    input.push(marker);
    input.extend_from_slice(draft);
    let h = vlm.forward(&[Piece::Tokens(&input)], Some(cache), Mode::Infer)?;
    vlm.logits(&h)?.squeeze(0)
}

/// Progress as the most likely prefix of the instruction: argmin_k CE_k over k = 1..=L
/// (the first on ties), L the draft cut to `max` tokens, from one forward pass over marker +
/// draft. Empty for an empty draft.
pub fn prefix_progress(vlm: &Vlm, cache: &mut KvCache, q: &ProgressQuery) -> Result<Vec<u32>> {
    let (draft, ll) = scored_draft(vlm, cache, q)?;
    Ok(draft[..most_likely_prefix_len(&ll)].to_vec())
}

/// A sampled prefix hypothesis (PPCF with prefix decoding): k drawn from
/// softmax_k(-CE_k / temperature) over k = 1..=L. Returns the prefix; its sequence ends with
/// eos, so its log-probability under the PRM is -CE_k.
pub fn sample_prefix(
    vlm: &Vlm,
    cache: &mut KvCache,
    q: &ProgressQuery,
    sampler: &mut Sampler,
) -> Result<Vec<u32>> {
    let (draft, ll) = scored_draft(vlm, cache, q)?;
    Ok(match ll.is_empty() {
        true => Vec::new(),
        false => draft[..sampler.sample(&ll).0 + 1].to_vec(),
    })
}

/// The draft cut to `max` tokens and its -CE_k (empty for an empty draft, without a pass).
fn scored_draft<'a>(
    vlm: &Vlm,
    cache: &mut KvCache,
    q: &ProgressQuery<'a>,
) -> Result<(&'a [u32], Vec<f32>)> {
    let draft = &q.draft[..q.draft.len().min(q.max)];
    if draft.is_empty() {
        return Ok((draft, Vec::new()));
    }
    let ll = prefix_loglik(&draft_logits(vlm, cache, q.marker, draft)?, draft, q.eos)?;
    Ok((draft, ll))
}

/// Sampled progress text with per-token log-probs (for PPCF's hypotheses; the draft is not
/// used).
pub fn sample_progress(
    vlm: &Vlm,
    cache: &mut KvCache,
    q: &ProgressQuery,
    sampler: &mut Sampler,
) -> Result<(Vec<u32>, Vec<f32>, bool)> {
    let ProgressQuery {
        marker, eos, max, ..
    } = *q;
    let (mut out, mut lps) = (Vec::new(), Vec::new());
    let h = vlm.forward(&[Piece::Tokens(&[marker])], Some(cache), Mode::Infer)?;
    let mut logits = last_logits(vlm, &h)?;
    loop {
        let (tok, lp) = sampler.sample(&logits);
        lps.push(lp);
        if tok as u32 == eos {
            return Ok((out, lps, true));
        }
        if out.len() >= max {
            lps.pop();
            return Ok((out, lps, false));
        }
        out.push(tok as u32);
        let h = vlm.forward(&[Piece::Tokens(&[tok as u32])], Some(cache), Mode::Infer)?;
        logits = last_logits(vlm, &h)?;
    }
}

/// One decoded action: its index in the 10 actions and its probability among them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DecodedAction {
    pub index: usize,
    pub prob: f32,
}

/// Constrained action decoding: feeds `prompt` (ending with the actions marker), then picks
/// exactly `k` tokens among `actions`, each fed back through the cache for the next. The
/// grammar cannot produce anything but a valid chunk. The first may not be one of
/// `forbid_first` (indices into `actions`; `AgentOptions::break_cycles`).
pub fn decode_actions(
    vlm: &Vlm,
    cache: &mut KvCache,
    prompt: &[u32],
    actions: &[u32; 10],
    k: usize,
    forbid_first: &[usize],
    mut sampler: Option<&mut Sampler>,
) -> Result<Vec<DecodedAction>> {
    if forbid_first.len() >= actions.len() || forbid_first.iter().any(|&i| i >= actions.len()) {
        candle_core::bail!(
            "forbidden first actions {forbid_first:?}: expected some of 0..{}, not all",
            actions.len()
        );
    }
    let mut out = Vec::with_capacity(k);
    let h = vlm.forward(&[Piece::Tokens(prompt)], Some(cache), Mode::Infer)?;
    let mut logits = last_logits(vlm, &h)?;
    for j in 0..k {
        let mut restricted: Vec<f32> = actions.iter().map(|&a| logits[a as usize]).collect();
        if j == 0 {
            for &i in forbid_first {
                restricted[i] = f32::NEG_INFINITY;
            }
        }
        let lp = log_softmax(&restricted, 1.0);
        let index = match sampler.as_deref_mut() {
            Some(s) => s.sample(&restricted).0,
            None => argmax(&restricted),
        };
        out.push(DecodedAction {
            index,
            prob: lp[index].exp(),
        });
        if j + 1 < k {
            let h = vlm.forward(
                &[Piece::Tokens(&[actions[index]])],
                Some(cache),
                Mode::Infer,
            )?;
            logits = last_logits(vlm, &h)?;
        }
    }
    Ok(out)
}
