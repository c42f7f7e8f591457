//! Closed-loop evaluation (NE/OSR/SR/SPL through the sim's episode runner and the runtime's
//! agent) and the PRM's progress alignment against the sim's ground-truth sub-instruction
//! boundaries. Alignment is measured only here, never used in training.

use crate::data::{self, Driver};
use crate::error::Result;
use crate::stages::{self, Ctx};
use crate::{TrainConfig, Variant};
use pthink_runtime::{Agent, ProgressKind};
use pthink_sim::{Dataset, Episode, Runner, Split, Summary};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

pub use pthink_bridge::AgentPolicy;

/// One episode's outcome, with what the granularity analysis buckets by.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub episode_id: u64,
    pub success: bool,
    pub oracle_success: bool,
    pub spl: f32,
    pub ne: f32,
    pub steps: usize,
    pub instruction_words: usize,
    pub geodesic_distance: f32,
}

/// Progress alignment of the PRM on expert trajectories.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Alignment {
    /// Decision points scored.
    pub samples: usize,
    /// Mean |k_hat - k_true|, tokens (k_hat: the length of the progress's agreement with the
    /// instruction, or for a numeric PRM its fraction of the instruction's L tokens, rounded;
    /// k_true: the ground-truth completed prefix, interpolated inside the sub-instruction
    /// being carried out).
    pub mean_abs_error_tokens: f64,
    /// Share of decision points whose predicted prefix ends inside the sub-instruction being
    /// carried out (its token span, ends included), percent.
    pub inside_share: f64,
    /// `inside_share` at the decision points before the policy's window first drops a frame
    /// (t < W) and at those after (t >= W), with their counts: where a PRM whose window is
    /// longer than the policy's sees what the policy no longer does.
    #[serde(default)]
    pub inside_share_early: f64,
    #[serde(default)]
    pub inside_share_late: f64,
    #[serde(default)]
    pub samples_late: usize,
    /// Share of progress texts that are exact prefixes of the instruction, percent.
    pub prefix_share: f64,
    /// Mean k_hat / L and mean elapsed fraction t / (T - 1): equal means at every step
    /// "whole instruction" (the collapse METHOD.md warns of) shows as k_hat/L near 1.
    pub mean_khat_frac: f64,
    pub mean_ktrue_frac: f64,
    /// Pearson correlation of k_hat / L with k_true / L.
    pub correlation: f64,
    /// Spearman's rank correlation of k_hat with k_true (over all points).
    #[serde(default)]
    pub spearman: f64,
    /// Frame-blind references on the same points (`scripts/progress_baselines.py` computes
    /// them from a split's files): a step index that knows only the step and the scored
    /// episodes' mean path length, and a clock that knows the path's length (in tenths, as a
    /// perfect numeric PRM's text reads). A PRM that follows the instruction should beat the
    /// step index; in the sim's instructions the clock comes close to the truth.
    #[serde(default)]
    pub step_index: Reference,
    #[serde(default)]
    pub clock: Reference,
    /// The points where the path's length does not tell the sub-instruction: those at which
    /// the clock ends outside the sub-instruction being carried out. There a PRM that only
    /// estimates the elapsed share of the path is wrong too; one that reads the instruction
    /// against the frames need not be.
    #[serde(default)]
    pub off_clock: OffClock,
    /// Episodes skipped because the simulator's and the tokenizer's token counts differ.
    pub skipped: usize,
    /// The first episodes' curves ((decision point, k_hat, k_true) per point), for the plot.
    #[serde(default)]
    pub examples: Vec<Vec<(usize, usize, f64)>>,
}

/// A frame-blind reference's alignment ([`Alignment::step_index`], [`Alignment::clock`]).
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct Reference {
    /// Percent of the points whose k_hat ends inside the sub-instruction being carried out.
    pub inside_share: f64,
    pub spearman: f64,
}

/// The alignment at the points where the clock misses ([`Alignment::off_clock`]).
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct OffClock {
    /// Decision points at which the clock ends outside the sub-instruction being carried out.
    pub samples: usize,
    /// Percent of them at which the PRM's k_hat ends inside it (the clock's is 0 by definition).
    pub inside_share: f64,
    /// The same for the step index.
    pub step_index_inside_share: f64,
    /// The PRM's and the clock's mean |k_hat - k_true| there, tokens.
    pub mean_abs_error_tokens: f64,
    pub clock_mean_abs_error_tokens: f64,
}

/// A scored decision point: its action step, the expert path's length, the instruction's
/// length, the sub-instruction's token span, k_true, the PRM's k_hat, and whether the policy's
/// window has dropped a frame by then (t >= W).
#[derive(Clone, Copy)]
struct Point {
    step: usize,
    path: usize,
    l: usize,
    span: (usize, usize),
    k_true: f64,
    k_hat: usize,
    late: bool,
}

impl Point {
    /// Whether `k` ends inside the sub-instruction being carried out (its span, ends included).
    fn inside(&self, k: usize) -> bool {
        k >= self.span.0 && k <= self.span.1
    }

    /// `share` of the instruction's tokens, rounded.
    fn tokens(&self, share: f64) -> usize {
        share_tokens(share, self.l)
    }

    /// The step index's k_hat: the step over the scored episodes' mean path length.
    fn step_index_k(&self, mean_path: f64) -> usize {
        self.tokens(self.step as f64 / (mean_path - 1.0).max(1.0))
    }

    /// The clock's k_hat: the elapsed share of this path, in tenths.
    fn clock_k(&self) -> usize {
        let share = self.step as f64 / (self.path.max(2) - 1) as f64;
        self.tokens((share * 10.0).round() / 10.0)
    }
}

/// `share` (clamped to 0..=1) of `l` tokens, rounded: how a share of the path or a numeric
/// PRM's percentage reads as an instruction prefix.
fn share_tokens(share: f64, l: usize) -> usize {
    (share.clamp(0.0, 1.0) * l as f64).round() as usize
}

/// `n` of `of`, percent (0 of none).
fn percent(n: usize, of: usize) -> f64 {
    100.0 * n as f64 / of.max(1) as f64
}

impl Reference {
    /// The inside share and Spearman of a k_hat at each point, `k_hat(point)`.
    fn of(points: &[Point], k_hat: impl Fn(&Point) -> usize) -> Reference {
        let ks: Vec<(f64, f64)> = points.iter().map(|p| (k_hat(p) as f64, p.k_true)).collect();
        let inside = points.iter().filter(|p| p.inside(k_hat(p))).count();
        Reference {
            inside_share: percent(inside, points.len()),
            spearman: spearman(&ks),
        }
    }
}

/// The frame-blind references of `points` (see [`Alignment::step_index`]).
fn references(points: &[Point], mean_path: f64) -> (Reference, Reference) {
    let step_index = Reference::of(points, |p| p.step_index_k(mean_path));
    let clock = Reference::of(points, Point::clock_k);
    (step_index, clock)
}

impl OffClock {
    /// The PRM's alignment at the points of `points` where the clock ends outside the
    /// sub-instruction.
    fn of(points: &[Point], mean_path: f64) -> OffClock {
        let off: Vec<&Point> = points.iter().filter(|p| !p.inside(p.clock_k())).collect();
        let n = off.len().max(1) as f64;
        let error = |k: fn(&Point) -> usize| {
            off.iter()
                .map(|p| (k(p) as f64 - p.k_true).abs())
                .sum::<f64>()
                / n
        };
        let inside = |k: &dyn Fn(&Point) -> usize| off.iter().filter(|p| p.inside(k(p))).count();
        OffClock {
            samples: off.len(),
            inside_share: percent(inside(&|p| p.k_hat), off.len()),
            step_index_inside_share: percent(inside(&|p| p.step_index_k(mean_path)), off.len()),
            mean_abs_error_tokens: error(|p| p.k_hat),
            clock_mean_abs_error_tokens: error(Point::clock_k),
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalReport {
    pub split: String,
    pub summary: Summary,
    pub seconds_per_episode: f64,
    pub episodes: Vec<EpisodeResult>,
    pub alignment: Option<Alignment>,
    #[serde(default)]
    pub policy: Option<PolicyProbe>,
}

/// Does the PG-VLA use what it sees? Its teacher-forced NLL of the expert's 3-action chunks
/// on expert trajectories, with the real frames and with every frame black, next to priors
/// that see nothing (fitted on the train split's expert chunks). A policy whose NLL with
/// frames is no lower than with black frames, or than the prior, navigates blind.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct PolicyProbe {
    /// Decision points scored.
    pub samples: usize,
    /// Mean -log pi(chunk), nats per decision point (3 actions), with the real frames.
    pub nll: f64,
    /// The same with every frame replaced by a black one (progress unchanged).
    pub nll_black_frames: f64,
    /// Cross-entropy of the chunks under the train split's chunk frequencies (add-0.1
    /// smoothing over all 10^K chunks): a policy that sees nothing.
    pub prior_nll: f64,
    /// The same prior conditioned on the decision point's index (capped at 8): a policy that
    /// sees only how far into the episode it is.
    pub prior_step_nll: f64,
    /// First-action accuracy (argmax), percent: real frames, black frames, and always
    /// predicting the train split's most frequent first action.
    pub acc_first: f64,
    pub acc_first_black_frames: f64,
    pub acc_first_majority: f64,
    /// Train-split episodes the priors were fitted on.
    pub prior_episodes: usize,
    /// Variants whose policy reads progress text: the NLL with the ground-truth progress in
    /// the prompt (the instruction's first round(k_true) tokens, [`true_progress`]) instead of
    /// the PRM's. Far below `nll`: the PRM's errors cost the policy; equal: it ignores them.
    #[serde(default)]
    pub nll_true_progress: Option<f64>,
    /// The same with no progress made (an empty progress text) at every point. Equal to
    /// `nll`: the policy ignores the progress.
    #[serde(default)]
    pub nll_empty_progress: Option<f64>,
    /// Does the policy read the instruction? The NLL with the instruction of another episode
    /// of the same house in its place (the split's next such episode; a progress text is cut
    /// from that instruction at the same length), over the `other_samples` decision points of
    /// episodes that have such a neighbour; `nll_same_instruction` is the real instruction's NLL
    /// over those same points. Equal: the policy navigates on the frames alone.
    #[serde(default)]
    pub nll_other_instruction: Option<f64>,
    #[serde(default)]
    pub nll_same_instruction: Option<f64>,
    #[serde(default)]
    pub other_samples: usize,
}

/// A split's data set with its first `n` episodes (the sim's default generator).
pub fn dataset(split: Split, n: usize) -> Result<Dataset> {
    Ok(Dataset::standard(split, n)?)
}

/// Plays `n` episodes of `split` with the agent; `on_episode` is called after each.
pub fn evaluate(
    agent: &Arc<Agent>,
    split: Split,
    n: usize,
    on_episode: &mut dyn FnMut(&EpisodeResult),
) -> Result<EvalReport> {
    use rayon::prelude::*;
    let ds = dataset(split, n)?;
    let camera = data::camera(agent.image_size());
    let t0 = Instant::now();
    let mut results = Vec::new();
    let mut metrics = Vec::new();
    // Episodes are independent: both cores play them, a few at a time so that `on_episode`
    // (a progress bar) still moves, and in order, so the report is the same on any machine.
    let eps: Vec<&Episode> = ds.episodes.iter().take(n).collect();
    let per = crate::parallel::threads().max(1) * 2;
    for part in eps.chunks(per) {
        let recs = crate::parallel::install(|| {
            part.par_iter()
                .map_init(
                    || Runner::new(&ds, camera),
                    |runner, ep| {
                        let mut policy = AgentPolicy::new(agent.clone());
                        Ok(runner.run_episode(ep, &mut policy)?)
                    },
                )
                .collect::<Result<Vec<_>>>()
        })?;
        for (ep, rec) in part.iter().zip(recs) {
            let r = EpisodeResult {
                episode_id: ep.episode_id,
                success: rec.metrics.success,
                oracle_success: rec.metrics.oracle_success,
                spl: rec.metrics.spl,
                ne: rec.metrics.ne,
                steps: rec.metrics.steps,
                instruction_words: pthink_sim::instruction::word_count(&ep.instruction_tokens),
                geodesic_distance: ep.geodesic_distance,
            };
            on_episode(&r);
            results.push(r);
            metrics.push(rec.metrics);
        }
    }
    let summary = Summary::of(metrics.iter());
    Ok(EvalReport {
        split: split.name().to_string(),
        summary,
        seconds_per_episode: t0.elapsed().as_secs_f64() / results.len().max(1) as f64,
        episodes: results,
        alignment: None,
        policy: None,
    })
}

/// The expert's trajectory of `ep` at the agent's decision points, with the agent's own
/// progress (and chunk, unused) computed at each one along the expert's path.
fn expert_with_progress(
    runner: &mut Runner,
    ep: &Episode,
    agent: &Arc<Agent>,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Result<data::Trajectory> {
    let k = agent.config.chunk;
    data::rollout(
        runner,
        ep,
        &agent.tokenizer,
        k,
        k,
        200,
        Driver::Mixed {
            agent,
            beta: 1.0,
            rng,
        },
    )
}

pub use pthink_sim::instruction::true_progress;

/// Episodes whose progress curves an [`Alignment`] keeps for its plot.
pub const PLOTTED_EPISODES: usize = 3;

/// The PRM's alignment on the expert trajectories of `n` episodes of `split`.
pub fn alignment(agent: &Arc<Agent>, split: Split, n: usize) -> Result<Alignment> {
    let ds = dataset(split, n)?;
    let mut runner = Runner::new(&ds, data::camera(agent.image_size()));
    let mut a = Alignment::default();
    let w = agent.config.window;
    let numeric = agent.config.progress == ProgressKind::Numeric;
    let (mut points, mut paths, mut prefix) = (Vec::new(), Vec::new(), 0usize);
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
    for ep in ds.episodes.iter().take(n) {
        let Some(gt) = ds.ground_truth.get(&ep.episode_id) else {
            continue;
        };
        let ids = agent.tokenizer.encode(&ep.instruction_text)?;
        if ids.len() != ep.instruction_tokens.len() {
            a.skipped += 1;
            continue;
        }
        let traj = expert_with_progress(&mut runner, ep, agent, &mut rng)?;
        let l = ids.len();
        let mut curve = Vec::new();
        for (t, p) in traj.progress.iter().enumerate() {
            let Some((sub, k_true)) = true_progress(&gt.sub_instructions, traj.decisions[t]) else {
                continue;
            };
            let p = p.clone().unwrap_or_default();
            let k_hat = if numeric {
                numeric_k_hat(&agent.tokenizer.decode(&p)?, l)?
            } else {
                let agree = p.iter().zip(&ids).take_while(|(x, y)| x == y).count();
                prefix += (agree == p.len()) as usize;
                agree
            };
            curve.push((t, k_hat, k_true));
            points.push(Point {
                step: traj.decisions[t],
                path: traj.actions.len(),
                l,
                span: sub.tokens,
                k_true,
                k_hat,
                late: t >= w,
            });
        }
        paths.push(traj.actions.len());
        if a.examples.len() < PLOTTED_EPISODES && !curve.is_empty() {
            a.examples.push(curve);
        }
    }
    a.samples = points.len();
    let n = a.samples.max(1) as f64;
    let mean = |f: &dyn Fn(&Point) -> f64| points.iter().map(f).sum::<f64>() / n;
    a.mean_abs_error_tokens = mean(&|p| (p.k_hat as f64 - p.k_true).abs());
    let prm = Reference::of(&points, |p| p.k_hat);
    (a.inside_share, a.spearman) = (prm.inside_share, prm.spearman);
    let (early, late): (Vec<Point>, Vec<Point>) = points.iter().copied().partition(|p| !p.late);
    a.samples_late = late.len();
    a.inside_share_early = Reference::of(&early, |p| p.k_hat).inside_share;
    a.inside_share_late = Reference::of(&late, |p| p.k_hat).inside_share;
    a.prefix_share = percent(prefix, a.samples);
    a.mean_khat_frac = mean(&|p| p.k_hat as f64 / p.l as f64);
    a.mean_ktrue_frac = mean(&|p| p.k_true / p.l as f64);
    let fracs: Vec<(f64, f64)> = points
        .iter()
        .map(|p| (p.k_hat as f64 / p.l as f64, p.k_true / p.l as f64))
        .collect();
    a.correlation = pearson(&fracs);
    let mean_path = paths.iter().sum::<usize>() as f64 / paths.len().max(1) as f64;
    (a.step_index, a.clock) = references(&points, mean_path);
    a.off_clock = OffClock::of(&points, mean_path);
    Ok(a)
}

/// A numeric PRM's k_hat: its progress text ([`pthink_runtime::numeric_progress_text`], "40
/// %") as that fraction of the instruction's `l` tokens, rounded: the completed fraction of the
/// path read as the completed fraction of the instruction.
fn numeric_k_hat(text: &str, l: usize) -> Result<usize> {
    let percent: Option<u32> = text
        .strip_suffix('%')
        .and_then(|n| n.trim().parse().ok())
        .filter(|&n| n <= 100);
    let percent = percent.ok_or_else(|| {
        crate::error::TrainError::Invalid(format!(
            "numeric progress {text:?}: expected a percentage from 0 to 100, as \"40 %\""
        ))
    })?;
    Ok(share_tokens(percent as f64 / 100.0, l))
}

/// The expert's chunks at the decision points of `n` train episodes, with each decision
/// point's index (the trainer's own expert rollouts, at a 16-pixel camera: frames unused).
fn expert_chunks(
    n: usize,
    tok: &pthink_runtime::Tokenizer,
    k: usize,
) -> Result<Vec<(usize, Vec<usize>)>> {
    let ds = dataset(Split::Train, n)?;
    let mut runner = Runner::new(&ds, data::camera(16));
    let mut out = Vec::new();
    for ep in ds.episodes.iter().take(n) {
        let traj = data::rollout(&mut runner, ep, tok, k, k, 200, Driver::Expert)?;
        out.extend(traj.labels.into_iter().enumerate());
    }
    Ok(out)
}

/// Add-alpha smoothed chunk log-probabilities, optionally per decision-point bucket.
struct ChunkPrior {
    counts: BTreeMap<(usize, Vec<usize>), f64>,
    totals: BTreeMap<usize, f64>,
    space: f64,
    by_step: bool,
}

const PRIOR_ALPHA: f64 = 0.1;
const PRIOR_STEP_CAP: usize = 8;

impl ChunkPrior {
    fn fit(chunks: &[(usize, Vec<usize>)], by_step: bool, k: usize) -> ChunkPrior {
        let mut p = ChunkPrior {
            counts: BTreeMap::new(),
            totals: BTreeMap::new(),
            space: (pthink_sim::Action::ALL.len() as f64).powi(k as i32),
            by_step,
        };
        for (t, c) in chunks {
            let b = p.bucket(*t);
            *p.counts.entry((b, c.clone())).or_insert(0.0) += 1.0;
            *p.totals.entry(b).or_insert(0.0) += 1.0;
        }
        p
    }

    fn bucket(&self, t: usize) -> usize {
        if self.by_step {
            t.min(PRIOR_STEP_CAP)
        } else {
            0
        }
    }

    /// -log P(c); a bucket never seen in training gets the uniform distribution.
    fn nll(&self, t: usize, c: &[usize]) -> f64 {
        let b = self.bucket(t);
        let n = self.counts.get(&(b, c.to_vec())).copied().unwrap_or(0.0);
        let total = self.totals.get(&b).copied().unwrap_or(0.0);
        -((n + PRIOR_ALPHA) / (total + PRIOR_ALPHA * self.space)).ln()
    }
}

/// The policy probe (see [`PolicyProbe`]) on the expert trajectories of `n` episodes of
/// `split`, with priors fitted on `prior_episodes` train episodes. Progress in the prompt is
/// the agent's own PRM output along the expert's path, as in PGPP.
pub fn policy_probe(
    agent: &Arc<Agent>,
    split: Split,
    n: usize,
    prior_episodes: usize,
) -> Result<PolicyProbe> {
    let k = agent.config.chunk;
    let train = expert_chunks(prior_episodes, &agent.tokenizer, k)?;
    let prior = ChunkPrior::fit(&train, false, k);
    let step_prior = ChunkPrior::fit(&train, true, k);
    let mut first_counts = [0usize; 10];
    for (_, c) in &train {
        if let Some(&a) = c.first() {
            first_counts[a.min(9)] += 1;
        }
    }
    let majority = (0..10).max_by_key(|&a| first_counts[a]).unwrap_or(0);
    let tcfg = TrainConfig::new("small", Variant::Full, 0)?;
    let ctx = Ctx {
        model: &agent.config,
        tok: &agent.tokenizer,
        cfg: &tcfg,
    };
    let ds = dataset(split, n)?;
    let mut runner = Runner::new(&ds, data::camera(agent.image_size()));
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
    let mut p = PolicyProbe {
        prior_episodes,
        ..PolicyProbe::default()
    };
    let (mut nll, mut nll_black, mut acc, mut acc_black, mut acc_major) = (0.0, 0.0, 0.0, 0.0, 0);
    let text = agent.config.use_progress && agent.config.progress == ProgressKind::Text;
    let (mut nll_true, mut nll_empty) = (0.0, 0.0);
    let (mut nll_other, mut nll_same) = (0.0, 0.0);
    let episodes = &ds.episodes[..n.min(ds.episodes.len())];
    for (i, ep) in episodes.iter().enumerate() {
        let traj = expert_with_progress(&mut runner, ep, agent, &mut rng)?;
        if traj.is_empty() {
            continue;
        }
        let steps: Vec<usize> = (0..traj.len()).collect();
        let (_, m) = stages::pgpp(&agent.pgvla, &traj, &steps, &ctx)?;
        let neighbour = (1..episodes.len())
            .map(|d| &episodes[(i + d) % episodes.len()])
            .find(|o| o.scene_id == ep.scene_id && o.instruction_text != ep.instruction_text);
        if let Some(o) = neighbour {
            let tokens = agent.tokenizer.encode(&o.instruction_text)?;
            let other = with_instruction(&traj, &o.instruction_text, &tokens);
            let (_, mo) = stages::pgpp(&agent.pgvla, &other, &steps, &ctx)?;
            nll_other += mo.get("nll").copied().unwrap_or(0.0);
            nll_same += m.get("nll").copied().unwrap_or(0.0);
            p.other_samples += traj.len();
        }
        if text {
            let subs = ds
                .ground_truth
                .get(&ep.episode_id)
                .map_or(&[][..], |g| &g.sub_instructions[..]);
            let max = agent.config.max_progress_tokens.min(traj.instruction.len());
            let mut truth = traj.clone();
            for (t, p) in truth.progress.iter_mut().enumerate() {
                let k = true_progress(subs, traj.decisions[t])
                    .map_or(0, |(_, k)| (k.round() as usize).min(max));
                *p = Some(traj.instruction[..k].to_vec());
            }
            let (_, mt) = stages::pgpp(&agent.pgvla, &truth, &steps, &ctx)?;
            nll_true += mt.get("nll").copied().unwrap_or(0.0);
            let mut empty = traj.clone();
            empty
                .progress
                .iter_mut()
                .for_each(|p| *p = Some(Vec::new()));
            let (_, me) = stages::pgpp(&agent.pgvla, &empty, &steps, &ctx)?;
            nll_empty += me.get("nll").copied().unwrap_or(0.0);
        }
        let mut black = traj.clone();
        for f in &mut black.frames {
            f.iter_mut().for_each(|v| *v = 0);
        }
        let (_, mb) = stages::pgpp(&agent.pgvla, &black, &steps, &ctx)?;
        let get = |m: &stages::Metrics, key: &str| m.get(key).copied().unwrap_or(0.0);
        nll += get(&m, "nll");
        acc += get(&m, "acc_first");
        nll_black += get(&mb, "nll");
        acc_black += get(&mb, "acc_first");
        for (t, c) in traj.labels.iter().enumerate() {
            p.prior_nll += prior.nll(t, c);
            p.prior_step_nll += step_prior.nll(t, c);
            acc_major += (c.first() == Some(&majority)) as usize;
        }
        p.samples += traj.len();
    }
    let s = p.samples.max(1) as f64;
    p.nll = nll / s;
    p.nll_black_frames = nll_black / s;
    p.prior_nll /= s;
    p.prior_step_nll /= s;
    p.acc_first = 100.0 * acc / s;
    p.acc_first_black_frames = 100.0 * acc_black / s;
    p.acc_first_majority = 100.0 * acc_major as f64 / s;
    if text {
        p.nll_true_progress = Some(nll_true / s);
        p.nll_empty_progress = Some(nll_empty / s);
    }
    if p.other_samples > 0 {
        let so = p.other_samples as f64;
        p.nll_other_instruction = Some(nll_other / so);
        p.nll_same_instruction = Some(nll_same / so);
    }
    Ok(p)
}

/// `traj` with `instruction` in place of its own; each progress text becomes the same number
/// of `instruction`'s first tokens (at most all of them).
fn with_instruction(traj: &data::Trajectory, text: &str, instruction: &[u32]) -> data::Trajectory {
    let mut t = traj.clone();
    t.instruction_text = text.to_string();
    t.instruction = instruction.to_vec();
    for p in t.progress.iter_mut().flatten() {
        *p = instruction[..p.len().min(instruction.len())].to_vec();
    }
    t
}

/// Ranks from 1, ties given their mean rank.
fn ranks(v: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0.0; v.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && v[order[j + 1]] == v[order[i]] {
            j += 1;
        }
        let mean = (i + j) as f64 / 2.0 + 1.0;
        for &o in &order[i..=j] {
            r[o] = mean;
        }
        i = j + 1;
    }
    r
}

/// Spearman's rank correlation: Pearson's on the ranks (ties averaged).
pub fn spearman(v: &[(f64, f64)]) -> f64 {
    let a = ranks(&v.iter().map(|p| p.0).collect::<Vec<_>>());
    let b = ranks(&v.iter().map(|p| p.1).collect::<Vec<_>>());
    pearson(&a.into_iter().zip(b).collect::<Vec<_>>())
}

fn pearson(v: &[(f64, f64)]) -> f64 {
    let n = v.len() as f64;
    if n < 2.0 {
        return 0.0;
    }
    let (mx, my) = (
        v.iter().map(|p| p.0).sum::<f64>() / n,
        v.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (x, y) in v {
        sxy += (x - mx) * (y - my);
        sxx += (x - mx).powi(2);
        syy += (y - my).powi(2);
    }
    if sxx == 0.0 || syy == 0.0 {
        0.0
    } else {
        sxy / (sxx * syy).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spearman_matches_hand_computed_values() {
        // Monotone but not linear: rank correlation 1, reversed -1.
        let up: Vec<(f64, f64)> = (1..=6).map(|i| (i as f64, (i as f64).powi(3))).collect();
        assert!((spearman(&up) - 1.0).abs() < 1e-12);
        let down: Vec<(f64, f64)> = up.iter().map(|&(a, b)| (a, -b)).collect();
        assert!((spearman(&down) + 1.0).abs() < 1e-12);
        // Ties take their mean rank: x ranks [1.5, 1.5, 3], y ranks [1, 2, 3].
        let tied = [(0.0, 1.0), (0.0, 2.0), (5.0, 3.0)];
        let (rx, ry) = ([1.5, 1.5, 3.0], [1.0, 2.0, 3.0]);
        let want = pearson(&rx.into_iter().zip(ry).collect::<Vec<_>>());
        assert!((spearman(&tied) - want).abs() < 1e-12);
        assert!((want - 0.8660254037844386).abs() < 1e-9);
    }

    /// The numeric PRM's text, as the runtime writes it and as the tokenizer gives it back,
    /// read as that share of the instruction's tokens; anything else is an error naming it.
    #[test]
    fn numeric_progress_reads_as_that_share_of_the_instruction() {
        let tok = crate::run::sim_tokenizer().unwrap();
        for (fraction, l, want) in [(0.4, 20, 8), (0.0, 5, 0), (1.0, 7, 7), (0.26, 11, 3)] {
            let text = pthink_runtime::numeric_progress_text(fraction);
            let decoded = tok.decode(&tok.encode(&text).unwrap()).unwrap();
            assert_eq!(
                numeric_k_hat(&decoded, l).unwrap(),
                want,
                "{text} -> {decoded}"
            );
        }
        for bad in ["", "walk forward", "120 %", "-10 %"] {
            let e = numeric_k_hat(bad, 10).unwrap_err().to_string();
            assert!(e.contains(&format!("{bad:?}")), "{e}");
        }
    }

    /// The decision points of one 11-action path, 10 tokens in two sub-instructions: tokens
    /// (0, `end`) over steps 0 to `split` - 1, (`end`, 10) over the rest, k_true interpolated
    /// over each; the PRM says `k_hat(step)`.
    fn two_part_path(split: usize, end: usize, k_hat: impl Fn(usize) -> usize) -> Vec<Point> {
        (0..=10)
            .map(|step| {
                let (span, k_true) = if step < split {
                    ((0, end), (end * step) as f64 / split as f64)
                } else {
                    let done = (step - split) as f64 / (11 - split) as f64;
                    ((end, 10), end as f64 + (10 - end) as f64 * done)
                };
                Point {
                    step,
                    path: 11,
                    l: 10,
                    span,
                    k_true,
                    k_hat: k_hat(step),
                    late: false,
                }
            })
            .collect()
    }

    /// One 11-action path, 10 tokens in two sub-instructions ((0, 5) over steps 0-4, (5, 10)
    /// over steps 5-10): the clock's k_hat is the step itself, always inside; a step index
    /// that expects 31-action paths says a third of the step, rounded (0, 0, 1, 1, 1 | 2, 2,
    /// 2, 3, 3, 3), inside at the first five points only.
    #[test]
    fn frame_blind_references_match_hand_counts() {
        let points = two_part_path(5, 5, |_| 0);
        let (step_index, clock) = references(&points, 31.0);
        assert!((clock.inside_share - 100.0).abs() < 1e-9, "{clock:?}");
        assert!((clock.spearman - 1.0).abs() < 1e-12, "{clock:?}");
        assert!(
            (step_index.inside_share - 500.0 / 11.0).abs() < 1e-9,
            "{step_index:?}"
        );
        assert!(
            step_index.spearman > 0.9 && step_index.spearman < 1.0,
            "{step_index:?}"
        );
    }

    /// One 11-action path whose first sub-instruction is short for its segment: tokens (0, 2)
    /// over steps 0-7 (k_true = step / 4), (2, 10) over steps 8-10. The clock says the step
    /// itself, outside at steps 3-7; there a PRM that says 2 is inside at all five (mean error
    /// 0.75 tokens against the clock's 3.75), and a step index that expects 11-action paths is
    /// the clock without its tenths, outside too.
    #[test]
    fn off_clock_points_are_where_the_clock_misses() {
        let points = two_part_path(8, 2, |step| if step < 8 { step.min(2) } else { step });
        let o = OffClock::of(&points, 11.0);
        assert_eq!(o.samples, 5, "{o:?}");
        assert!((o.inside_share - 100.0).abs() < 1e-9, "{o:?}");
        assert!(o.step_index_inside_share.abs() < 1e-9, "{o:?}");
        assert!((o.mean_abs_error_tokens - 0.75).abs() < 1e-9, "{o:?}");
        assert!((o.clock_mean_abs_error_tokens - 3.75).abs() < 1e-9, "{o:?}");
        // A PRM that copies the clock is outside wherever the clock is.
        let copy: Vec<Point> = points
            .iter()
            .map(|p| Point {
                k_hat: p.clock_k(),
                ..*p
            })
            .collect();
        assert!(OffClock::of(&copy, 11.0).inside_share.abs() < 1e-9);
    }

    #[test]
    fn chunk_priors_match_hand_counts() {
        let chunks = vec![(0, vec![0, 0, 0]), (0, vec![0, 0, 0]), (1, vec![1, 1, 1])];
        let p = ChunkPrior::fit(&chunks, false, 3);
        // 2 of 3 chunks, add-0.1 over 1000 possible chunks.
        let want = -((2.0 + 0.1) / (3.0 + 100.0f64)).ln();
        assert!((p.nll(5, &[0, 0, 0]) - want).abs() < 1e-12);
        let unseen = -(0.1 / 103.0f64).ln();
        assert!((p.nll(0, &[2, 2, 2]) - unseen).abs() < 1e-12);
        let s = ChunkPrior::fit(&chunks, true, 3);
        let at1 = -((1.0 + 0.1) / (1.0 + 100.0f64)).ln();
        assert!((s.nll(1, &[1, 1, 1]) - at1).abs() < 1e-12);
        // Step 0 never saw [1, 1, 1]; a step bucket never seen is uniform.
        assert!((s.nll(0, &[1, 1, 1]) + (0.1 / 102.0f64).ln()).abs() < 1e-12);
        assert!((s.nll(7, &[1, 1, 1]) - 1000f64.ln()).abs() < 1e-12);
        // Steps past the cap share the last bucket.
        let late = vec![(PRIOR_STEP_CAP, vec![3, 3, 3]), (20, vec![3, 3, 3])];
        let l = ChunkPrior::fit(&late, true, 3);
        assert!((l.nll(50, &[3, 3, 3]) + (2.1 / 102.0f64).ln()).abs() < 1e-12);
    }
}
