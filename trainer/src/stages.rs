//! The per-sample losses of the three stages and the variants' extra terms. Each function
//! builds the graph for one trajectory's samples; the trainer sums them and steps.

use crate::config::TrainConfig;
use crate::data::Trajectory;
use crate::error::Result;
use crate::losses;
use crate::prompt::{self, FrameBank};
use candle_core::backprop::GradStore;
use candle_core::Tensor;
use pthink_runtime::cache::KvCache;
use pthink_runtime::decode::{
    decode_progress, most_likely_prefix_len, prefix_loglik, sample_prefix, sample_progress,
    ProgressQuery, Sampler,
};
use pthink_runtime::{
    numeric_progress_text, Mode, ModelConfig, Module, Piece, ProgressDecode, ProgressKind,
    Tokenizer, Vlm,
};
use pthink_sim::Action;
use std::collections::BTreeMap;

pub type Metrics = BTreeMap<String, f64>;

/// What every loss needs to know.
pub struct Ctx<'a> {
    pub model: &'a ModelConfig,
    pub tok: &'a Tokenizer,
    pub cfg: &'a TrainConfig,
}

fn needed(ctx: &Ctx, module: Module, steps: &[usize]) -> Vec<Option<usize>> {
    steps
        .iter()
        .flat_map(|&t| prompt::history(ctx.model, module, t))
        .collect()
}

fn add(m: &mut Metrics, k: &str, v: f64) {
    *m.entry(k.to_string()).or_insert(0.0) += v;
}

/// Adds every metric of `m` into `into`.
pub(crate) fn merge(into: &mut Metrics, m: Metrics) {
    for (k, v) in m {
        *into.entry(k).or_insert(0.0) += v;
    }
}

/// SAPP over decision points `steps` of one trajectory, one pass per point (the reference
/// for [`sapp_batch`]): the sum over samples of L_prefix (or the final-step anchor CE_L, or
/// the start anchor), plus L_mono over the pairs, plus the time prior when enabled. Returns
/// (loss, metrics summed over samples).
pub fn sapp(
    prm: &Vlm,
    traj: &Trajectory,
    steps: &[usize],
    ctx: &Ctx,
    mono: bool,
) -> Result<(Tensor, Metrics)> {
    let sp = &ctx.tok.special;
    let bank = FrameBank::encode(prm, traj, needed(ctx, Module::Prm, steps), Mode::Train)?;
    let pre = prompt::prefix(sp, &traj.instruction);
    let l = traj.instruction.len();
    let suffix = sapp_suffix(ctx, traj);
    let mut points = Vec::new();
    let mut m = Metrics::new();
    for &t in steps {
        let hist = prompt::history(ctx.model, Module::Prm, t);
        let h =
            prompt::Prompt::new(&bank, &pre, sp.image).forward(prm, &hist, &suffix, Mode::Train)?;
        let rows = prompt::last_rows_logsoftmax(prm, &h, l + 1)?;
        points.push(sapp_point(&rows, traj, t, ctx, &mut m)?);
    }
    let loss = sapp_sum(points, mono, ctx, &mut m)?;
    Ok((loss, m))
}

/// SAPP's suffix after the prompt: `<progress> w_1 .. w_L`.
fn sapp_suffix(ctx: &Ctx, traj: &Trajectory) -> Vec<u32> {
    let mut suffix = prompt::prm_suffix(&ctx.tok.special).to_vec();
    suffix.extend_from_slice(&traj.instruction);
    suffix
}

/// One SAPP decision point from its `L + 1` log-softmax rows (at `<progress>`, w_1 .. w_L):
/// its loss (L_prefix, or an anchor, plus the time prior when enabled) and k_hat, at step `t`.
fn sapp_point(
    rows: &Tensor,
    traj: &Trajectory,
    t: usize,
    ctx: &Ctx,
    m: &mut Metrics,
) -> Result<(usize, Tensor, Tensor)> {
    let l = traj.instruction.len();
    let ce = losses::prefix_ce(rows, &traj.instruction, ctx.tok.special.eos)?; // CE_0..CE_L
    let terms = losses::prefix_terms(&ce.narrow(0, 1, l)?, ctx.cfg.tau)?;
    let mut loss = if t == traj.len() - 1 {
        add(m, "anchor_final", 1.0);
        ce.get(l)?
    } else if t == 0 && ctx.cfg.start_anchor {
        add(m, "anchor_start", 1.0);
        ce.get(0)?
    } else {
        terms.loss.clone()
    };
    add(m, "prefix", terms.loss.to_scalar::<f32>()? as f64);
    if ctx.cfg.time_prior > 0.0 {
        let center = l as f64 * traj.fraction(t);
        let tp = losses::time_prior(&terms.log_p, center, ctx.cfg.time_prior_sigma * l as f64)?;
        add(m, "time_prior", tp.to_scalar::<f32>()? as f64);
        loss = (loss + (tp * ctx.cfg.time_prior)?)?;
    }
    let kh = terms.k_hat.to_scalar::<f32>()? as f64;
    add(m, "k_hat_frac", kh / l as f64);
    add(m, "elapsed_frac", traj.fraction(t));
    add(m, "samples", 1.0);
    Ok((t, loss, terms.k_hat))
}

/// One trajectory's SAPP loss from its points' `(t, loss, k_hat)`: the sum of the losses, plus
/// L_mono over the pairs when `mono`.
fn sapp_sum(
    points: Vec<(usize, Tensor, Tensor)>,
    mono: bool,
    ctx: &Ctx,
    m: &mut Metrics,
) -> Result<Tensor> {
    let n = points.len();
    let (total, k_hats): (Vec<Tensor>, Vec<(usize, Tensor)>) =
        points.into_iter().map(|(t, l, k)| (l, (t, k))).unzip();
    let mut loss = Tensor::stack(&total, 0)?.sum_all()?;
    if mono {
        if let Some(lm) = losses::mono(&k_hats)? {
            add(m, "mono", lm.to_scalar::<f32>()? as f64);
            // L_mono is one term per episode; weight it like one sample per pair-set.
            loss = (loss + (lm * (ctx.cfg.mono_weight * n as f64))?)?;
        }
    }
    Ok(loss)
}

/// [`sapp`] over many trajectories in one batched pass (`crate::batch`, decision points laid
/// out as [`pgpp_batch`] lays them out): the sum of each trajectory's SAPP loss, divided by
/// `norm`, and the metrics summed over samples. Equals the per-point passes up to float
/// rounding.
pub fn sapp_batch(
    prm: &Vlm,
    items: &[(&Trajectory, Vec<usize>)],
    ctx: &Ctx,
    mono: bool,
    norm: f64,
) -> Result<(Tensor, Metrics)> {
    let eos = ctx.tok.special.eos;
    let suffixes: Vec<Vec<Vec<u32>>> = items
        .iter()
        .map(|(traj, steps)| vec![sapp_suffix(ctx, traj); steps.len()])
        .collect();
    let (mut seqs, keys, placed) = layout(ctx, Module::Prm, prm, items, &suffixes, &|_, _| 0);
    for (g, p) in placed.iter().enumerate() {
        let instr = &items[p.item].0.instruction;
        let mut toks = instr.clone();
        toks.push(eos);
        // The rows at `<progress>`, w_1 .. w_L: the suffix's last L + 1.
        seqs[p.seq].targets(p.row + p.len - toks.len(), &toks, 1.0, g);
    }
    let trajs: Vec<&Trajectory> = items.iter().map(|(t, _)| *t).collect();
    let frames = prompt::frame_tokens(prm, &trajs, &keys.keys, Mode::Train)?;
    let scored = crate::batch::forward(prm, &seqs, Some(&frames), Mode::Train)?;
    // Each point's rows are consecutive in the scored order.
    let first = scored.first_rows(placed.len());
    let mut m = Metrics::new();
    let mut per_item: Vec<Vec<(usize, Tensor, Tensor)>> = vec![Vec::new(); items.len()];
    let mut order: Vec<usize> = (0..placed.len()).collect();
    order.sort_by_key(|&g| (placed[g].item, placed[g].t));
    for g in order {
        let p = &placed[g];
        let traj = items[p.item].0;
        let rows = scored
            .rows
            .narrow(0, first[g], traj.instruction.len() + 1)?;
        per_item[p.item].push(sapp_point(&rows, traj, p.t, ctx, &mut m)?);
    }
    let mut losses = Vec::with_capacity(items.len());
    for points in per_item.into_iter().filter(|p| !p.is_empty()) {
        losses.push(sapp_sum(points, mono, ctx, &mut m)?);
    }
    let loss = (Tensor::stack(&losses, 0)?.sum_all()? / norm.max(1e-9))?;
    Ok((loss, m))
}

/// The numeric-progress variant's stage 1: the PRM's scalar head regresses t / (T - 1) at
/// the progress marker (squared error).
pub fn numeric(
    prm: &Vlm,
    traj: &Trajectory,
    steps: &[usize],
    ctx: &Ctx,
) -> Result<(Tensor, Metrics)> {
    let sp = &ctx.tok.special;
    let bank = FrameBank::encode(prm, traj, needed(ctx, Module::Prm, steps), Mode::Train)?;
    let pre = prompt::prefix(sp, &traj.instruction);
    let mut total = Vec::new();
    let mut m = Metrics::new();
    for &t in steps {
        let hist = prompt::history(ctx.model, Module::Prm, t);
        let h = prompt::Prompt::new(&bank, &pre, sp.image).forward(
            prm,
            &hist,
            &prompt::prm_suffix(sp),
            Mode::Train,
        )?;
        let n = h.dim(1)?;
        let f = prm
            .progress_fraction(&h.narrow(1, n - 1, 1)?)?
            .flatten_all()?
            .squeeze(0)?;
        let target = traj.fraction(t);
        let err = (f - target)?.sqr()?;
        add(&mut m, "mse", err.to_scalar::<f32>()? as f64);
        add(&mut m, "samples", 1.0);
        total.push(err);
    }
    Ok((Tensor::stack(&total, 0)?.sum_all()?, m))
}

/// [`numeric`] over many trajectories in one batched pass (`crate::batch`, decision points laid
/// out as [`sapp_batch`] lays them out): the summed squared errors divided by `norm`. Equals
/// the per-point passes up to float rounding. Metrics: mse (summed), samples.
pub fn numeric_batch(
    prm: &Vlm,
    items: &[(&Trajectory, Vec<usize>)],
    ctx: &Ctx,
    norm: f64,
) -> Result<(Tensor, Metrics)> {
    let sp = &ctx.tok.special;
    let marker = prompt::prm_suffix(sp).to_vec();
    let suffixes: Vec<Vec<Vec<u32>>> = items
        .iter()
        .map(|(_, steps)| vec![marker.clone(); steps.len()])
        .collect();
    let (mut seqs, keys, placed) = layout(ctx, Module::Prm, prm, items, &suffixes, &|_, _| 0);
    // One unweighted target per point at the marker's last row: only its hidden state is read.
    for (g, p) in placed.iter().enumerate() {
        seqs[p.seq].targets(p.row + p.len - 1, &[sp.eos], 0.0, g);
    }
    let trajs: Vec<&Trajectory> = items.iter().map(|(t, _)| *t).collect();
    let frames = prompt::frame_tokens(prm, &trajs, &keys.keys, Mode::Train)?;
    let scored = crate::batch::forward(prm, &seqs, Some(&frames), Mode::Train)?;
    let f = prm.progress_fraction(&scored.hidden)?.flatten_all()?;
    let truth: Vec<f32> = scored
        .targets
        .iter()
        .map(|t| {
            let p = &placed[t.group];
            items[p.item].0.fraction(p.t) as f32
        })
        .collect();
    let n = truth.len();
    let err = (f - Tensor::from_vec(truth, n, &candle_core::Device::Cpu)?)?
        .sqr()?
        .sum_all()?;
    let mut m = Metrics::new();
    add(&mut m, "mse", err.to_scalar::<f32>()? as f64);
    add(&mut m, "samples", n as f64);
    Ok(((err / norm.max(1e-9))?, m))
}

/// The frozen PRM's progress at decision points `steps`, computed as the runtime computes it
/// (speculative = greedy decoding, prefix decoding, or the numeric head), stored in the
/// trajectory.
pub fn label_progress(prm: &Vlm, traj: &mut Trajectory, steps: &[usize], ctx: &Ctx) -> Result<()> {
    let todo: Vec<usize> = steps
        .iter()
        .copied()
        .filter(|&t| traj.progress[t].is_none())
        .collect();
    if todo.is_empty() {
        return Ok(());
    }
    let sp = &ctx.tok.special;
    if !ctx.model.use_progress {
        for t in todo {
            traj.progress[t] = Some(Vec::new());
        }
        return Ok(());
    }
    let bank = FrameBank::encode(prm, traj, needed(ctx, Module::Prm, &todo), Mode::Infer)?;
    let pre = prompt::prefix(sp, &traj.instruction);
    let mut cache = KvCache::new(&prm.config().llm, ctx.model.max_sequence(Module::Prm))?;
    for t in todo {
        let hist = prompt::history(ctx.model, Module::Prm, t);
        prompt::Prompt::new(&bank, &pre, sp.image).prefill(prm, &hist, &mut cache)?;
        let p = match ctx.model.progress {
            ProgressKind::Text => decode_progress(
                prm,
                &mut cache,
                &progress_query(ctx, traj),
                ctx.model.progress_decode,
                true,
            )?,
            ProgressKind::Numeric => {
                let h = prm.forward(
                    &[Piece::Tokens(&prompt::prm_suffix(sp))],
                    Some(&mut cache),
                    Mode::Infer,
                )?;
                let f: Vec<f32> = prm.progress_fraction(&h)?.flatten_all()?.to_vec1()?;
                ctx.tok
                    .encode(&numeric_progress_text(f.last().copied().unwrap_or(0.0)))?
            }
        };
        traj.progress[t] = Some(p);
    }
    Ok(())
}

/// Labels every decision point of many trajectories with the frozen PRM's progress: with prefix
/// decoding (`ProgressDecode::Prefix`) all their points go through batched passes of runs of
/// trajectories holding about `batch` decision points (one trajectory at least), each point's
/// CE_k read from its rows
/// as the runtime's `prefix_progress` reads them; otherwise each trajectory goes through
/// [`label_progress`], the trajectories spread over the trainer's pool. Points already labelled
/// are skipped.
pub fn label_progress_batch(
    prm: &Vlm,
    trajs: &mut [&mut Trajectory],
    ctx: &Ctx,
    batch: usize,
) -> Result<()> {
    let prefix = ctx.model.use_progress
        && ctx.model.progress == ProgressKind::Text
        && ctx.model.progress_decode == ProgressDecode::Prefix;
    if !prefix {
        // One trajectory at a time on each of the pool's threads (each is independent of the
        // others, so the labels are the same on any number of threads).
        use rayon::prelude::*;
        return crate::parallel::install(|| {
            trajs.par_iter_mut().try_for_each(|t| {
                let steps: Vec<usize> = (0..t.len()).collect();
                label_progress(prm, t, &steps, ctx)
            })
        });
    }
    // Trajectories in runs whose sequences fill about one batch, each run's passes on one of
    // rayon's threads; in order of instruction length, so that a run's trunks and branches
    // (the instruction is the draft) are padded little.
    let mut order: Vec<usize> = (0..trajs.len()).collect();
    order.sort_by_key(|&i| (trajs[i].instruction.len(), trajs[i].len()));
    let mut runs: Vec<Vec<usize>> = Vec::new();
    let mut start = 0;
    while start < order.len() {
        let mut end = start;
        let mut seqs_est = 0;
        while end < order.len() && (end == start || seqs_est + trajs[order[end]].len() <= batch) {
            seqs_est += trajs[order[end]].len();
            end += 1;
        }
        runs.push(order[start..end].to_vec());
        start = end;
    }
    use rayon::prelude::*;
    let shared: &[&mut Trajectory] = trajs;
    // Per run: (trajectory, step, progress).
    type Labels = Vec<(usize, usize, Vec<u32>)>;
    let labels: Vec<Result<Labels>> = crate::parallel::install(|| {
        runs.par_iter()
            .map(|run| {
                let todo: Vec<Vec<usize>> = run
                    .iter()
                    .map(|&i| {
                        let t = &shared[i];
                        (0..t.len()).filter(|&j| t.progress[j].is_none()).collect()
                    })
                    .collect();
                let which: Vec<usize> = (0..run.len()).filter(|&k| !todo[k].is_empty()).collect();
                if which.is_empty() {
                    return Ok(Vec::new());
                }
                let items: Vec<(&Trajectory, Vec<usize>)> = which
                    .iter()
                    .map(|&k| (&*shared[run[k]], todo[k].clone()))
                    .collect();
                let mut out = Vec::new();
                for (item, t, ll) in prefix_scores(prm, &items, ctx)? {
                    let draft = &items[item].0.instruction;
                    out.push((
                        run[which[item]],
                        t,
                        draft[..most_likely_prefix_len(&ll)].to_vec(),
                    ));
                }
                Ok(out)
            })
            .collect()
    });
    for run in labels {
        for (i, t, progress) in run? {
            trajs[i].progress[t] = Some(progress);
        }
    }
    Ok(())
}

/// -CE_k (k = 1..=L, the instruction cut to `max_progress_tokens`) at each decision point of
/// `items`, in batched passes, as `(item, step, scores)` in no particular order; the scores of
/// one point equal the runtime's single-pass `prefix_loglik` on that point's prompt.
pub fn prefix_scores(
    prm: &Vlm,
    items: &[(&Trajectory, Vec<usize>)],
    ctx: &Ctx,
) -> Result<Vec<(usize, usize, Vec<f32>)>> {
    let sp = &ctx.tok.special;
    let max = ctx.model.max_progress_tokens;
    let drafts: Vec<&[u32]> = items
        .iter()
        .map(|(t, _)| &t.instruction[..t.instruction.len().min(max)])
        .collect();
    let suffixes: Vec<Vec<Vec<u32>>> = items
        .iter()
        .zip(&drafts)
        .map(|((_, steps), d)| {
            let mut sfx = prompt::prm_suffix(sp).to_vec();
            sfx.extend_from_slice(d);
            vec![sfx; steps.len()]
        })
        .collect();
    let (mut seqs, keys, placed) = layout(ctx, Module::Prm, prm, items, &suffixes, &|_, _| 0);
    for (g, p) in placed.iter().enumerate() {
        let mut toks = drafts[p.item].to_vec();
        toks.push(sp.eos);
        seqs[p.seq].targets(p.row, &toks, 1.0, g);
    }
    let trajs: Vec<&Trajectory> = items.iter().map(|(t, _)| *t).collect();
    let frames = prompt::frame_tokens(prm, &trajs, &keys.keys, Mode::Infer)?;
    let scored = crate::batch::forward(prm, &seqs, Some(&frames), Mode::Infer)?;
    // Each point's rows are consecutive in the scored order.
    let first = scored.first_rows(placed.len());
    let mut out = Vec::with_capacity(placed.len());
    for (g, p) in placed.iter().enumerate() {
        let d = drafts[p.item];
        let ll = if d.is_empty() {
            Vec::new()
        } else {
            prefix_loglik(&scored.rows.narrow(0, first[g], d.len() + 1)?, d, sp.eos)?
        };
        out.push((p.item, p.t, ll));
    }
    Ok(out)
}

/// The PRM's progress query for `traj`: its instruction as the draft, the model's cap.
fn progress_query<'a>(ctx: &Ctx, traj: &'a Trajectory) -> ProgressQuery<'a> {
    ProgressQuery {
        marker: ctx.tok.special.progress,
        draft: &traj.instruction,
        eos: ctx.tok.special.eos,
        max: ctx.model.max_progress_tokens,
    }
}

/// The PG-VLA's suffix: `<progress> progress <actions>` (just `<actions>` without progress).
pub fn policy_suffix(ctx: &Ctx, progress: &[u32]) -> Vec<u32> {
    prompt::policy_suffix(&ctx.tok.special, ctx.model.use_progress, progress)
}

/// PGPP: -log pi(a*_t..a*_{t+K-1} | history, instruction, progress), summed over the samples
/// (progress must be labelled). Metrics: nll, first-action accuracy (argmax over the 10).
/// Decision points whose history still starts at frame 0 share one packed pass (the same
/// prompts, each masked to its own; `pgpp_unpacked` is the one-pass-per-sample reference).
pub fn pgpp(pg: &Vlm, traj: &Trajectory, steps: &[usize], ctx: &Ctx) -> Result<(Tensor, Metrics)> {
    pgpp_with(pg, traj, steps, ctx, true)
}

/// PGPP with one forward pass per decision point (the reference for the packed pass).
pub fn pgpp_unpacked(
    pg: &Vlm,
    traj: &Trajectory,
    steps: &[usize],
    ctx: &Ctx,
) -> Result<(Tensor, Metrics)> {
    pgpp_with(pg, traj, steps, ctx, false)
}

fn pgpp_with(
    pg: &Vlm,
    traj: &Trajectory,
    steps: &[usize],
    ctx: &Ctx,
    pack: bool,
) -> Result<(Tensor, Metrics)> {
    let sp = &ctx.tok.special;
    let k = ctx.model.chunk;
    let bank = FrameBank::encode(pg, traj, needed(ctx, Module::PgVla, steps), Mode::Train)?;
    let pre = prompt::prefix(sp, &traj.instruction);
    let mut total = Vec::new();
    let mut m = Metrics::new();
    // (gap, suffix, targets) of point t.
    let suffix_of = |t: usize| -> (usize, Vec<u32>, Vec<u32>) {
        let progress = traj.progress[t].clone().unwrap_or_default();
        let targets: Vec<u32> = traj.labels[t].iter().map(|&i| sp.action[i]).collect();
        let mut suffix = policy_suffix(ctx, &progress);
        suffix.extend_from_slice(&targets[..k - 1]);
        (ctx.model.policy_gap(progress.len()), suffix, targets)
    };
    let mut score = |t: usize, rows: Tensor, targets: &[u32]| -> Result<()> {
        let lp = losses::sequence_logprob(&rows, targets)?;
        let first: Vec<f32> = rows.get(0)?.to_vec1()?;
        let best = (0..10)
            .max_by(|&a, &b| first[sp.action[a] as usize].total_cmp(&first[sp.action[b] as usize]))
            .unwrap_or(0);
        add(
            &mut m,
            "acc_first",
            (best == traj.labels[t][0]) as u8 as f64,
        );
        let nll = lp.neg()?;
        add(&mut m, "nll", nll.to_scalar::<f32>()? as f64);
        add(&mut m, "samples", 1.0);
        total.push(nll);
        Ok(())
    };
    let mut sorted = steps.to_vec();
    sorted.sort_unstable();
    sorted.dedup();
    let (mut packed, mut single): (Vec<usize>, Vec<usize>) = if pack {
        sorted
            .iter()
            .partition(|&&t| prompt::packable(ctx.model, Module::PgVla, t))
    } else {
        (Vec::new(), sorted)
    };
    if packed.len() < 2 {
        // One point gains nothing from packing.
        single.append(&mut packed);
    }
    if !packed.is_empty() {
        let mut suffixes = Vec::with_capacity(packed.len());
        let mut targets = Vec::with_capacity(packed.len());
        for &t in &packed {
            let (g, s, a) = suffix_of(t);
            suffixes.push((t, g, s));
            targets.push(a);
        }
        let (h, ends) = prompt::forward_packed(
            pg,
            &prompt::Prompt::new(&bank, &pre, sp.image),
            &suffixes,
            Mode::Train,
        )?;
        // The K rows of every suffix in one logits pass.
        let idx: Vec<u32> = ends
            .iter()
            .flat_map(|&e| (e + 1 - k..=e).map(|r| r as u32))
            .collect();
        let rows = h
            .squeeze(0)?
            .index_select(&Tensor::new(idx.as_slice(), h.device())?, 0)?;
        let lsm = losses::log_softmax(&pg.logits(&rows)?)?;
        for (i, ((t, _, _), a)) in suffixes.iter().zip(&targets).enumerate() {
            score(*t, lsm.narrow(0, i * k, k)?, a)?;
        }
    }
    for t in single {
        let (gap, suffix, targets) = suffix_of(t);
        let hist = prompt::history(ctx.model, Module::PgVla, t);
        let h = prompt::Prompt::new(&bank, &pre, sp.image).forward_after_gap(
            pg,
            &hist,
            gap,
            &suffix,
            Mode::Train,
        )?;
        let rows = prompt::last_rows_logsoftmax(pg, &h, k)?;
        score(t, rows, &targets)?;
    }
    Ok((Tensor::stack(&total, 0)?.sum_all()?, m))
}

/// Instruction reasoning (the Aux-Think / NaVid-style variant's auxiliary task): from W frames
/// spread over the whole trajectory and no instruction in the prompt, reconstruct the
/// instruction; mean token NLL.
pub fn instruction_reasoning(pg: &Vlm, traj: &Trajectory, ctx: &Ctx) -> Result<(Tensor, Metrics)> {
    let sp = &ctx.tok.special;
    let hist = reasoning_frames(ctx, traj.len());
    let bank = FrameBank::encode(pg, traj, hist.clone(), Mode::Train)?;
    let (suffix, targets) = reasoning_text(ctx, traj);
    let h =
        prompt::Prompt::new(&bank, &[sp.bos], sp.image).forward(pg, &hist, &suffix, Mode::Train)?;
    let rows = prompt::last_rows_logsoftmax(pg, &h, targets.len())?;
    let nll = (losses::sequence_logprob(&rows, &targets)?.neg()? / targets.len() as f64)?;
    let mut m = Metrics::new();
    add(&mut m, "aux_nll", nll.to_scalar::<f32>()? as f64);
    Ok((nll, m))
}

/// The `window` frames of instruction reasoning's prompt: spread evenly over a trajectory of
/// `n` frames, first and last included.
fn reasoning_frames(ctx: &Ctx, n: usize) -> Vec<Option<usize>> {
    let w = ctx.model.window.min(n);
    (0..w)
        .map(|i| {
            Some(if w <= 1 {
                n - 1
            } else {
                (i * (n - 1) + (w - 1) / 2) / (w - 1)
            })
        })
        .collect()
}

/// Instruction reasoning's suffix after the frames (the PRM's answer marker, then the
/// instruction, teacher-forced) and its targets (the instruction, then EOS).
fn reasoning_text(ctx: &Ctx, traj: &Trajectory) -> (Vec<u32>, Vec<u32>) {
    let sp = &ctx.tok.special;
    let mut suffix = prompt::prm_suffix(sp).to_vec();
    suffix.extend_from_slice(&traj.instruction);
    let mut targets = traj.instruction.clone();
    targets.push(sp.eos);
    (suffix, targets)
}

/// One GRPO group for one state: N progress hypotheses, each conditioning one sampled chunk.
#[derive(Clone, Debug)]
pub struct Group {
    pub t: usize,
    pub hypotheses: Vec<(Vec<u32>, bool)>,
    pub chunks: Vec<Vec<u32>>,
    pub rewards: Vec<f32>,
    pub advantages: Vec<f32>,
}

fn last_logits(vlm: &Vlm, h: &Tensor) -> Result<Vec<f32>> {
    let n = h.dim(1)?;
    Ok(vlm
        .logits(&h.narrow(1, n - 1, 1)?)?
        .flatten_all()?
        .to_vec1()?)
}

/// Samples a GRPO group at decision point `t` with frozen copies of both modules; rewards
/// r_act + r_fmt (+ r_len when `length_reward`).
pub fn ppcf_sample(
    prm: &Vlm,
    pg: &Vlm,
    traj: &Trajectory,
    t: usize,
    ctx: &Ctx,
    sampler: &mut Sampler,
    length_reward: bool,
) -> Result<Group> {
    let sp = &ctx.tok.special;
    let k = ctx.model.chunk;
    let hist_p = prompt::history(ctx.model, Module::Prm, t);
    let hist = prompt::history(ctx.model, Module::PgVla, t);
    let pre = prompt::prefix(sp, &traj.instruction);
    let bank_p = FrameBank::encode(prm, traj, hist_p.clone(), Mode::Infer)?;
    let bank_g = FrameBank::encode(pg, traj, hist.clone(), Mode::Infer)?;
    let mut cp = KvCache::new(&prm.config().llm, ctx.model.max_sequence(Module::Prm))?;
    let mut cg = KvCache::new(&pg.config().llm, ctx.model.max_sequence(Module::PgVla))?;
    let ckp = prompt::Prompt::new(&bank_p, &pre, sp.image).prefill(prm, &hist_p, &mut cp)?;
    let ckg = prompt::Prompt::new(&bank_g, &pre, sp.image).prefill(pg, &hist, &mut cg)?;
    let expert: Vec<u32> = traj.labels[t].iter().map(|&i| sp.action[i]).collect();
    let mut g = Group {
        t,
        hypotheses: Vec::new(),
        chunks: Vec::new(),
        rewards: Vec::new(),
        advantages: Vec::new(),
    };
    for _ in 0..ctx.cfg.group {
        let (hyp, ended) = if ctx.model.progress_decode == ProgressDecode::Prefix {
            let hyp = sample_prefix(prm, &mut cp, &progress_query(ctx, traj), sampler)?;
            (hyp, true)
        } else {
            let (hyp, _, ended) =
                sample_progress(prm, &mut cp, &progress_query(ctx, traj), sampler)?;
            (hyp, ended)
        };
        cp.truncate(ckp);
        // Unconstrained chunk: K tokens from the whole vocabulary (r_fmt scores the format).
        let suffix = policy_suffix(ctx, &hyp);
        cg.skip_positions(ctx.model.policy_gap(hyp.len()));
        let h = pg.forward(&[Piece::Tokens(&suffix)], Some(&mut cg), Mode::Infer)?;
        let mut logits = last_logits(pg, &h)?;
        let mut chunk = Vec::with_capacity(k);
        for j in 0..k {
            let (tok, _) = sampler.sample(&logits);
            chunk.push(tok as u32);
            if j + 1 < k {
                let h = pg.forward(&[Piece::Tokens(&[tok as u32])], Some(&mut cg), Mode::Infer)?;
                logits = last_logits(pg, &h)?;
            }
        }
        cg.truncate(ckg);
        let mut r = losses::r_act(&chunk, &expert) + losses::r_fmt(&chunk, &sp.action, k);
        if length_reward {
            r += losses::r_len(hyp.len(), traj.instruction.len(), ctx.cfg.length_beta);
        }
        g.rewards.push(r);
        g.hypotheses.push((hyp, ended));
        g.chunks.push(chunk);
    }
    g.advantages = losses::advantages(&g.rewards);
    Ok(g)
}

/// Sequence log-probs (`[N]`) of a group's hypotheses under the PRM plus its chunks under the
/// PG-VLA, with gradients (train mode).
pub fn ppcf_logprobs(
    prm: &Vlm,
    pg: &Vlm,
    traj: &Trajectory,
    g: &Group,
    ctx: &Ctx,
) -> Result<Tensor> {
    let sp = &ctx.tok.special;
    let k = ctx.model.chunk;
    let hist_p = prompt::history(ctx.model, Module::Prm, g.t);
    let hist = prompt::history(ctx.model, Module::PgVla, g.t);
    let pre = prompt::prefix(sp, &traj.instruction);
    let bank_p = FrameBank::encode(prm, traj, hist_p.clone(), Mode::Train)?;
    let bank_g = FrameBank::encode(pg, traj, hist.clone(), Mode::Train)?;
    let mut out = Vec::with_capacity(g.hypotheses.len());
    for ((hyp, ended), chunk) in g.hypotheses.iter().zip(&g.chunks) {
        let mut suffix = prompt::prm_suffix(sp).to_vec();
        suffix.extend_from_slice(hyp);
        let h = prompt::Prompt::new(&bank_p, &pre, sp.image).forward(
            prm,
            &hist_p,
            &suffix,
            Mode::Train,
        )?;
        let mut targets = hyp.clone();
        if *ended {
            targets.push(sp.eos);
        }
        let lp_f = if targets.is_empty() {
            Tensor::zeros((), candle_core::DType::F32, &candle_core::Device::Cpu)?
        } else {
            let rows = prompt::last_rows_logsoftmax(prm, &h, hyp.len() + 1)?.narrow(
                0,
                0,
                targets.len(),
            )?;
            losses::sequence_logprob(&rows, &targets)?
        };
        let mut suffix = policy_suffix(ctx, hyp);
        suffix.extend_from_slice(&chunk[..k - 1]);
        let h = prompt::Prompt::new(&bank_g, &pre, sp.image).forward_after_gap(
            pg,
            &hist,
            ctx.model.policy_gap(hyp.len()),
            &suffix,
            Mode::Train,
        )?;
        let rows = prompt::last_rows_logsoftmax(pg, &h, k)?;
        let lp_pi = losses::sequence_logprob(&rows, chunk)?;
        out.push((lp_f + lp_pi)?);
    }
    Ok(Tensor::stack(&out, 0)?)
}

/// Where [`layout`] put one decision point: its item, step, sequence, and the row and length
/// of its suffix.
struct Placed {
    item: usize,
    t: usize,
    seq: usize,
    row: usize,
    len: usize,
}

impl Placed {
    fn at(item: usize, t: usize, seq: usize, row: usize, len: usize) -> Placed {
        Placed {
            item,
            t,
            seq,
            row,
            len,
        }
    }
}

/// The frames a batch reads, each once: `(item, frame)` keys in first-use order (what
/// `prompt::frame_tokens` takes) and the index of each.
#[derive(Default)]
struct FrameKeys {
    keys: Vec<(usize, Option<usize>)>,
    index: std::collections::HashMap<(usize, Option<usize>), usize>,
}

impl FrameKeys {
    /// The index of frame `f` of item `ti`, added on first use.
    fn key(&mut self, ti: usize, f: Option<usize>) -> usize {
        *self.index.entry((ti, f)).or_insert_with(|| {
            self.keys.push((ti, f));
            self.keys.len() - 1
        })
    }
}

/// Batch sequences (without targets), the frames they read, and where each decision point
/// went.
type Layout = (Vec<crate::batch::Seq>, FrameKeys, Vec<Placed>);

/// Lays out decision points as batch sequences (`crate::batch`): each trajectory's points whose
/// histories are runs of frames from the same first frame (the streaming window between two
/// drops) nest, so they share one packed sequence with a branch per suffix; the others get one
/// sequence each. `suffixes[i][j]` is the suffix of `items[i].1[j]`. Returns the sequences
/// (without targets), the frame keys for `prompt::frame_tokens`, and every point's place, in
/// no particular order.
fn layout(
    ctx: &Ctx,
    module: Module,
    vlm: &Vlm,
    items: &[(&Trajectory, Vec<usize>)],
    suffixes: &[Vec<Vec<u32>>],
    gap: &dyn Fn(usize, usize) -> usize,
) -> Layout {
    use crate::batch::Seq;
    let sp = &ctx.tok.special;
    let per_frame = vlm.config().tokens_per_frame();
    let marker = pthink_runtime::prompt::frame_marker(sp);
    let mut keys = FrameKeys::default();
    let mut seqs = Vec::new();
    let mut placed = Vec::new();
    for (ti, (traj, steps)) in items.iter().enumerate() {
        let pre = prompt::prefix(sp, &traj.instruction);
        let mut sorted: Vec<(usize, usize)> = steps.iter().copied().zip(0..).collect();
        sorted.sort_unstable();
        sorted.dedup_by_key(|p| p.0);
        let mut groups: std::collections::BTreeMap<usize, Vec<(usize, usize)>> = Default::default();
        let mut single = Vec::new();
        for &(t, j) in &sorted {
            let h = prompt::history(ctx.model, module, t);
            match h.first().copied().flatten() {
                Some(s0) if h.iter().enumerate().all(|(i, f)| *f == Some(s0 + i)) => {
                    groups.entry(s0).or_default().push((t, j))
                }
                _ => single.push((t, j)),
            }
        }
        for (s0, points) in groups {
            let last = points.last().expect("groups are never empty").0;
            let mut q = Seq::new();
            q.tokens(&pre);
            let mut next = points.iter().peekable();
            for f in s0..=last {
                q.image(&marker, keys.key(ti, Some(f)), per_frame);
                while let Some(&(t, j)) = next.next_if(|p| p.0 == f) {
                    let sfx = &suffixes[ti][j];
                    let row = q.branch_after(gap(ti, j), sfx);
                    placed.push(Placed::at(ti, t, seqs.len(), row, sfx.len()));
                }
            }
            seqs.push(q);
        }
        for (t, j) in single {
            let mut q = Seq::new();
            q.tokens(&pre);
            for f in prompt::history(ctx.model, module, t) {
                q.image(&marker, keys.key(ti, f), per_frame);
            }
            let sfx = &suffixes[ti][j];
            q.skip(gap(ti, j));
            placed.push(Placed::at(ti, t, seqs.len(), q.tokens(sfx), sfx.len()));
            seqs.push(q);
        }
    }
    (seqs, keys, placed)
}

/// The loss weight of decision point `t`: `inflection_weight` where the expert's action
/// changes (VLN-CE), 1 elsewhere; times `pool_stop_weight` where a DAgger rollout's expert
/// chunk starts with stop (`dagger_stop_weight`: the pool's rollouts seldom stand at the goal,
/// so they teach stops far more rarely than the expert's paths do).
pub fn point_weight(
    traj: &Trajectory,
    t: usize,
    inflection_weight: f64,
    pool_stop_weight: f64,
) -> f64 {
    let w = if traj.inflection(t) {
        inflection_weight
    } else {
        1.0
    };
    let stop = Action::Stop.index();
    if traj.on_policy && traj.labels.get(t).and_then(|l| l.first()) == Some(&stop) {
        w * pool_stop_weight
    } else {
        w
    }
}

/// PGPP over many trajectories in one batched pass (`crate::batch`): each trajectory's decision
/// points whose history starts at frame 0 share one packed sequence, the others get one each;
/// the loss is the sum over decision points of the chunk NLL, weighted by [`point_weight`],
/// divided by `norm` (the points' total weight, or the total of a larger batch that `items` is
/// one shard of). Progress must be labelled. With `aux_weight` (the instruction-reasoning
/// variant) each trajectory adds [`instruction_reasoning`]'s loss, times `aux_weight` and its
/// number of decision points, in the same pass.
/// Metrics: nll (unweighted sum), acc_first, samples, inflections (and aux_nll).
pub fn pgpp_batch(
    pg: &Vlm,
    items: &[(&Trajectory, Vec<usize>)],
    ctx: &Ctx,
    inflection_weight: f64,
    aux_weight: Option<f64>,
    norm: f64,
) -> Result<(Tensor, Metrics)> {
    let sp = &ctx.tok.special;
    let k = ctx.model.chunk;
    let mut m = Metrics::new();
    let suffixes: Vec<Vec<Vec<u32>>> = items
        .iter()
        .map(|(traj, steps)| {
            steps
                .iter()
                .map(|&t| {
                    let progress = traj.progress[t].clone().unwrap_or_default();
                    let mut suffix = policy_suffix(ctx, &progress);
                    suffix.extend(traj.labels[t][..k - 1].iter().map(|&i| sp.action[i]));
                    suffix
                })
                .collect()
        })
        .collect();
    // The fixed progress slot's gap of item i's j-th point.
    let gap = |i: usize, j: usize| {
        let (traj, steps) = &items[i];
        let m = traj.progress[steps[j]].as_ref().map_or(0, Vec::len);
        ctx.model.policy_gap(m)
    };
    let (mut seqs, mut keys, placed) = layout(ctx, Module::PgVla, pg, items, &suffixes, &gap);
    for (group, p) in placed.iter().enumerate() {
        let traj = items[p.item].0;
        let targets: Vec<u32> = traj.labels[p.t].iter().map(|&i| sp.action[i]).collect();
        if traj.inflection(p.t) {
            add(&mut m, "inflections", 1.0);
        }
        let w = point_weight(traj, p.t, inflection_weight, ctx.cfg.dagger_stop_weight);
        seqs[p.seq].targets(p.row + p.len - k, &targets, w as f32, group);
    }
    let group = placed.len();
    if let Some(aux) = aux_weight {
        // Instruction reasoning: one more sequence per trajectory, its mean token NLL counted
        // `aux` times per decision point of the trajectory (as `instruction_reasoning` in
        // the unbatched step). Its targets take groups after the decision points'.
        let marker = pthink_runtime::prompt::frame_marker(sp);
        let per_frame = pg.config().tokens_per_frame();
        for (ti, (traj, steps)) in items.iter().enumerate() {
            let mut q = crate::batch::Seq::new();
            q.tokens(&[sp.bos]);
            for f in reasoning_frames(ctx, traj.len()) {
                q.image(&marker, keys.key(ti, f), per_frame);
            }
            let (suffix, targets) = reasoning_text(ctx, traj);
            let row = q.tokens(&suffix);
            let w = aux * steps.len() as f64 / targets.len() as f64;
            q.targets(
                row + suffix.len() - targets.len(),
                &targets,
                w as f32,
                group + ti,
            );
            seqs.push(q);
        }
    }
    let trajs: Vec<&Trajectory> = items.iter().map(|(t, _)| *t).collect();
    let frames = prompt::frame_tokens(pg, &trajs, &keys.keys, Mode::Train)?;
    let scored = crate::batch::forward(pg, &seqs, Some(&frames), Mode::Train)?;
    let loss = scored.weighted_nll(norm)?;
    let stats = scored.target_stats(&sp.action)?;
    let mut seen = vec![false; group];
    let mut aux_nll = vec![0.0; items.len()];
    for (t, (nll, ok)) in scored.targets.iter().zip(&stats) {
        if t.group >= group {
            aux_nll[t.group - group] += *nll;
            continue;
        }
        add(&mut m, "nll", *nll);
        if !seen[t.group] {
            seen[t.group] = true;
            add(&mut m, "acc_first", *ok as u8 as f64);
        }
    }
    if aux_weight.is_some() {
        // Per-token NLL of each trajectory's reconstruction, once per decision point (a mean
        // over decision points once the step divides by `samples`).
        for (ti, (traj, steps)) in items.iter().enumerate() {
            let tokens = traj.instruction.len() + 1;
            add(
                &mut m,
                "aux_nll",
                aux_nll[ti] / tokens as f64 * steps.len() as f64,
            );
        }
    }
    add(&mut m, "samples", group as f64);
    Ok((loss, m))
}

/// Splits items of the given sizes into at most `shards` parts of about equal total size
/// (largest first, each to the lightest part so far; ties to the first), each part's indices
/// in their original order. Empty parts are dropped. Deterministic.
pub fn balance(sizes: &[usize], shards: usize) -> Vec<Vec<usize>> {
    let shards = shards.max(1);
    let mut order: Vec<usize> = (0..sizes.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(sizes[i]));
    let mut parts = vec![Vec::new(); shards];
    let mut load = vec![0usize; shards];
    for i in order {
        let p = (0..shards).min_by_key(|&p| load[p]).expect("shards >= 1");
        load[p] += sizes[i];
        parts[p].push(i);
    }
    parts.retain(|p| !p.is_empty());
    for p in &mut parts {
        p.sort_unstable();
    }
    parts
}

/// The summed gradients, summed loss values and summed metrics of one loss per part, each
/// computed and back-propagated at once on rayon's pool (data parallel), summed in part order:
/// deterministic for the same parts on any number of threads. Each part's loss must already be
/// scaled to its share of the step's loss.
pub fn grads_in_parallel<T: Sync>(
    parts: &[T],
    loss_of: impl Fn(&T) -> Result<(Tensor, Metrics)> + Sync,
) -> Result<(GradStore, f64, Metrics)> {
    use rayon::prelude::*;
    let work = || -> Vec<Result<(GradStore, f64, Metrics)>> {
        parts
            .par_iter()
            .map(|part| {
                let (loss, m) = loss_of(part)?;
                let l = loss.to_scalar::<f32>()? as f64;
                Ok((loss.backward()?, l, m))
            })
            .collect()
    };
    let done = crate::parallel::install(work);
    let mut grads: Option<GradStore> = None;
    let mut loss = 0.0;
    let mut metrics = Metrics::new();
    for d in done {
        let (g, l, m) = d?;
        loss += l;
        merge(&mut metrics, m);
        match grads.as_mut() {
            None => grads = Some(g),
            Some(all) => all.extend(g)?,
        }
    }
    let grads = grads.ok_or_else(|| crate::TrainError::Invalid("a step without samples".into()))?;
    Ok((grads, loss, metrics))
}

/// One stage-2 step's loss and gradient: [`pgpp_batch`] over `shards` parts of `items` at once
/// ([`grads_in_parallel`], one batched pass per part). Each part's loss is divided by the whole
/// batch's weight, so the sum is the loss of one pass over all of `items`; it and its gradient
/// differ from that pass only by float rounding, and the same `shards` gives the same bits on
/// any number of threads. Returns the summed gradients, the loss and the summed metrics of
/// [`pgpp_batch`].
pub fn pgpp_sharded(
    pg: &Vlm,
    items: &[(&Trajectory, Vec<usize>)],
    ctx: &Ctx,
    inflection_weight: f64,
    aux_weight: Option<f64>,
    shards: usize,
) -> Result<(GradStore, f64, Metrics)> {
    let norm: f64 = items
        .iter()
        .flat_map(|(t, steps)| {
            steps
                .iter()
                .map(|&i| point_weight(t, i, inflection_weight, ctx.cfg.dagger_stop_weight))
        })
        .sum();
    let sizes: Vec<usize> = items.iter().map(|(_, s)| s.len()).collect();
    grads_in_parallel(&balance(&sizes, shards), |part| {
        let sub: Vec<(&Trajectory, Vec<usize>)> = part
            .iter()
            .map(|&i| (items[i].0, items[i].1.clone()))
            .collect();
        pgpp_batch(pg, &sub, ctx, inflection_weight, aux_weight, norm)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three decision points, one action apart: forward, forward, then the stop.
    fn walk(on_policy: bool) -> Trajectory {
        let (f, s) = (Action::Forward25.index(), Action::Stop.index());
        Trajectory {
            episode_id: 0,
            scene_id: String::new(),
            instruction_text: String::new(),
            instruction: Vec::new(),
            frames: vec![Vec::new(); 3],
            frame_size: (1, 1),
            labels: vec![vec![f, f, s], vec![f, s, s], vec![s, s, s]],
            decisions: vec![0, 1, 2],
            actions: vec![Action::Forward25, Action::Forward25],
            progress: vec![None; 3],
            features: None,
            on_policy,
        }
    }

    #[test]
    fn the_pool_stop_weight_multiplies_only_a_dagger_rollouts_stops() {
        // Point 0 is an inflection (the first), point 1 is not, point 2 is (forward -> stop).
        let expert = walk(false);
        let pool = walk(true);
        let w = |t: &Trajectory, i| point_weight(t, i, 3.2, 5.0);
        assert_eq!(
            [w(&expert, 0), w(&expert, 1), w(&expert, 2)],
            [3.2, 1.0, 3.2]
        );
        assert_eq!([w(&pool, 0), w(&pool, 1), w(&pool, 2)], [3.2, 1.0, 16.0]);
        // At 1 the pool weighs as the expert's paths do.
        assert_eq!(point_weight(&pool, 2, 3.2, 1.0), 3.2);
    }
}
