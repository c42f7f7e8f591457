//! Closed-loop evaluation (NE/OSR/SR/SPL through the sim's episode runner and the runtime's
//! agent) and the PRM's progress alignment against the sim's ground-truth sub-instruction
//! boundaries. Alignment is measured only here, never used in training.

use crate::data::{self, Driver};
use crate::error::Result;
use pthink_runtime::Agent;
use pthink_sim::{BoxError, Dataset, Episode, Observation, Policy, Runner, Split, Summary};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Instant;

/// The runtime's agent as a sim policy.
pub struct AgentPolicy {
    agent: Arc<Agent>,
    episode: Option<pthink_runtime::Episode>,
    /// Progress text at each call of the current episode.
    pub progress: Vec<String>,
}

impl AgentPolicy {
    pub fn new(agent: Arc<Agent>) -> AgentPolicy {
        AgentPolicy {
            agent,
            episode: None,
            progress: Vec::new(),
        }
    }
}

impl Policy for AgentPolicy {
    fn reset(&mut self, episode: &Episode) -> std::result::Result<(), BoxError> {
        self.episode = Some(self.agent.start(&episode.instruction_text)?);
        self.progress.clear();
        Ok(())
    }

    fn act(
        &mut self,
        obs: &Observation<'_>,
    ) -> std::result::Result<Vec<pthink_sim::Action>, BoxError> {
        let ep = self.episode.as_mut().ok_or("act before reset")?;
        let f = obs.frame();
        let out = ep.step(&f.data, f.width as usize, f.height as usize)?;
        self.progress.push(out.progress.text.clone());
        out.actions
            .iter()
            .map(|a| {
                pthink_sim::Action::from_index(a.index).ok_or_else(|| {
                    format!("the model produced an unknown action `{}`", a.name).into()
                })
            })
            .collect()
    }
}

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
    /// instruction; k_true: the ground-truth completed prefix, interpolated inside the
    /// sub-instruction being carried out).
    pub mean_abs_error_tokens: f64,
    /// Share of decision points whose predicted prefix ends inside the sub-instruction being
    /// carried out (its token span, ends included), percent.
    pub inside_share: f64,
    /// Share of progress texts that are exact prefixes of the instruction, percent.
    pub prefix_share: f64,
    /// Mean k_hat / L and mean elapsed fraction t / (T - 1): equal means at every step
    /// "whole instruction" (the collapse METHOD.md warns of) shows as k_hat/L near 1.
    pub mean_khat_frac: f64,
    pub mean_ktrue_frac: f64,
    /// Pearson correlation of k_hat / L with k_true / L.
    pub correlation: f64,
    /// Episodes skipped because the simulator's and the tokenizer's token counts differ.
    pub skipped: usize,
    /// One episode's curve (k_hat, k_true per decision point), for the plot.
    pub example: Vec<(usize, usize, f64)>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalReport {
    pub split: String,
    pub summary: Summary,
    pub seconds_per_episode: f64,
    pub episodes: Vec<EpisodeResult>,
    pub alignment: Option<Alignment>,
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
    let ds = dataset(split, n)?;
    let mut runner = Runner::new(&ds, data::camera(agent.image_size()));
    let mut policy = AgentPolicy::new(agent.clone());
    let t0 = Instant::now();
    let mut results = Vec::new();
    let mut metrics = Vec::new();
    for ep in ds.episodes.iter().take(n) {
        let rec = runner.run_episode(ep, &mut policy)?;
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
    let summary = Summary::of(metrics.iter());
    Ok(EvalReport {
        split: split.name().to_string(),
        summary,
        seconds_per_episode: t0.elapsed().as_secs_f64() / results.len().max(1) as f64,
        episodes: results,
        alignment: None,
    })
}

/// The PRM's alignment on the expert trajectories of `n` episodes of `split`.
pub fn alignment(agent: &Arc<Agent>, split: Split, n: usize) -> Result<Alignment> {
    let ds = dataset(split, n)?;
    let mut runner = Runner::new(&ds, data::camera(agent.image_size()));
    let k = agent.config.chunk;
    let mut a = Alignment::default();
    let (mut err, mut inside, mut prefix, mut kh, mut kt) = (0.0, 0usize, 0usize, 0.0, 0.0);
    let mut pairs = Vec::new();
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
        let traj = data::rollout(
            &mut runner,
            ep,
            &agent.tokenizer,
            k,
            k,
            200,
            Driver::Mixed {
                agent,
                beta: 1.0,
                rng: &mut rng,
            },
        )?;
        let l = ids.len();
        let mut curve = Vec::new();
        for (t, p) in traj.progress.iter().enumerate() {
            let p = p.clone().unwrap_or_default();
            let agree = p.iter().zip(&ids).take_while(|(x, y)| x == y).count();
            prefix += (agree == p.len()) as usize;
            let s = traj.decisions[t];
            let subs = &gt.sub_instructions;
            let Some(j) = subs
                .iter()
                .position(|x| s >= x.steps.0 && s < x.steps.1)
                .or(if subs.is_empty() {
                    None
                } else {
                    Some(subs.len() - 1)
                })
            else {
                continue;
            };
            let sub = &subs[j];
            let span = (sub.steps.1 - sub.steps.0).max(1) as f64;
            let within = ((s.saturating_sub(sub.steps.0)) as f64 / span).min(1.0);
            let k_true = sub.tokens.0 as f64 + within * (sub.tokens.1 - sub.tokens.0) as f64;
            err += (agree as f64 - k_true).abs();
            inside += (agree >= sub.tokens.0 && agree <= sub.tokens.1) as usize;
            kh += agree as f64 / l as f64;
            kt += k_true / l as f64;
            pairs.push((agree as f64 / l as f64, k_true / l as f64));
            curve.push((t, agree, k_true));
            a.samples += 1;
        }
        if a.example.is_empty() {
            a.example = curve;
        }
    }
    let n = a.samples.max(1) as f64;
    a.mean_abs_error_tokens = err / n;
    a.inside_share = 100.0 * inside as f64 / n;
    a.prefix_share = 100.0 * prefix as f64 / n;
    a.mean_khat_frac = kh / n;
    a.mean_ktrue_frac = kt / n;
    a.correlation = pearson(&pairs);
    Ok(a)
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
