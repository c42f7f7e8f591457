//! What a run trains: the variant (the paper's Tables 3 and 4), the stages, and every
//! hyper-parameter, stored in the run directory so that a run can be resumed and reproduced.

use crate::error::{Result, TrainError};
use serde::{Deserialize, Serialize};

/// The paper's variants.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// The PG-VLA alone, prompt without progress, trained like stage 2.
    NoProgress,
    /// A scalar head regresses the completed fraction of the path; the policy reads it as
    /// text ("40 %").
    NumericProgress,
    /// An auxiliary task reconstructs the whole instruction from the whole trajectory; no
    /// per-step progress.
    InstructionReasoning,
    /// SAPP with L_prefix only (+ the final-step anchor), then PGPP.
    SappPrefix,
    /// SAPP with L_prefix + L_mono, then PGPP.
    SappPrefixMono,
    /// + PPCF with r_act + r_fmt.
    PpcfArFr,
    /// + r_len (the paper's PLR): the full method.
    Full,
}

impl Variant {
    pub const NAMES: [&'static str; 7] = [
        "no-progress",
        "numeric-progress",
        "instruction-reasoning",
        "sapp-prefix",
        "sapp-prefix-mono",
        "ppcf-ar-fr",
        "full",
    ];
    pub const ALL: [Variant; 7] = [
        Variant::NoProgress,
        Variant::NumericProgress,
        Variant::InstructionReasoning,
        Variant::SappPrefix,
        Variant::SappPrefixMono,
        Variant::PpcfArFr,
        Variant::Full,
    ];

    pub fn name(self) -> &'static str {
        Self::NAMES[Self::ALL.iter().position(|v| *v == self).unwrap_or(0)]
    }

    /// The stages this variant trains, in order.
    pub fn stages(self) -> Vec<Stage> {
        match self {
            Variant::NoProgress | Variant::InstructionReasoning => vec![Stage::Pgpp],
            Variant::NumericProgress | Variant::SappPrefix | Variant::SappPrefixMono => {
                vec![Stage::Sapp, Stage::Pgpp]
            }
            Variant::PpcfArFr | Variant::Full => vec![Stage::Sapp, Stage::Pgpp, Stage::Ppcf],
        }
    }

    /// Whether the PG-VLA's prompt carries the PRM's progress.
    pub fn uses_progress(self) -> bool {
        !matches!(self, Variant::NoProgress | Variant::InstructionReasoning)
    }

    /// Whether stage 1 adds L_mono.
    pub fn mono(self) -> bool {
        !matches!(self, Variant::SappPrefix)
    }

    /// Whether PPCF's reward has r_len.
    pub fn length_reward(self) -> bool {
        self == Variant::Full
    }
}

impl std::str::FromStr for Variant {
    type Err = TrainError;
    fn from_str(s: &str) -> Result<Variant> {
        Self::NAMES
            .iter()
            .position(|n| *n == s)
            .map(|i| Self::ALL[i])
            .ok_or_else(|| TrainError::UnknownVariant(s.to_string()))
    }
}

impl std::fmt::Display for Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The three stages.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    /// Stage 1: Self-Aligned Progress Pretraining (PRM).
    Sapp,
    /// Stage 2: Progress-Guided Policy Pretraining (PG-VLA, PRM frozen), with DAgger.
    Pgpp,
    /// Stage 3: Progress-Policy Co-Finetuning (GRPO, both modules).
    Ppcf,
}

impl Stage {
    pub fn number(self) -> usize {
        match self {
            Stage::Sapp => 1,
            Stage::Pgpp => 2,
            Stage::Ppcf => 3,
        }
    }

    pub fn from_number(n: usize) -> Result<Stage> {
        match n {
            1 => Ok(Stage::Sapp),
            2 => Ok(Stage::Pgpp),
            3 => Ok(Stage::Ppcf),
            _ => Err(TrainError::Config(format!(
                "stage {n} does not exist (stages are 1, 2, 3)"
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Stage::Sapp => "sapp",
            Stage::Pgpp => "pgpp",
            Stage::Ppcf => "ppcf",
        }
    }
}

/// Optimiser schedule of one stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Schedule {
    pub steps: usize,
    pub lr: f64,
    /// Linear warm-up steps, then cosine decay to `lr / 10`.
    pub warmup: usize,
    pub weight_decay: f64,
    /// Global gradient-norm clip.
    pub clip: f64,
}

impl Schedule {
    pub fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup {
            return self.lr * (step + 1) as f64 / self.warmup as f64;
        }
        let span = (self.steps.saturating_sub(self.warmup)).max(1) as f64;
        let x = ((step - self.warmup) as f64 / span).min(1.0);
        let floor = self.lr / 10.0;
        floor + (self.lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * x).cos())
    }
}

/// Everything a run needs; `config.json` of the run directory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub preset: String,
    pub variant: Variant,
    pub seed: u64,
    /// Training episodes drawn from the sim's train split.
    pub train_episodes: usize,
    /// Episodes per optimiser step (each gives `steps_per_episode` decision points).
    pub episodes_per_step: usize,
    /// Decision points of one episode per step (L_mono needs at least 2).
    pub steps_per_episode: usize,
    pub sapp: Schedule,
    pub pgpp: Schedule,
    pub ppcf: Schedule,
    /// SAPP's temperature tau.
    pub tau: f64,
    /// Weight of L_mono (1 in METHOD.md).
    pub mono_weight: f64,
    /// Named remedy against the "whole instruction at every step" collapse: at the first
    /// decision point (before any move) the target is the empty progress. Off by default.
    pub start_anchor: bool,
    /// Named remedy: weight of a cross-entropy between p_theta(k) and a discretised Gaussian
    /// centred on L * t / T (sigma = `time_prior_sigma` * L). 0 = off (the default).
    pub time_prior: f64,
    pub time_prior_sigma: f64,
    /// How the PRM's text progress is read out, in training (stage 2's labels, stage 3's
    /// hypotheses) and in the exported model: free-running greedy (the paper) or the most
    /// likely instruction prefix (docs/METHOD.md, "Decoding the progress").
    #[serde(default)]
    pub progress_decode: pthink_runtime::ProgressDecode,
    /// The PRM's history window, frames (`None`: the policy's, W = 8). The paper's PRM reads
    /// the whole history; a longer window lets the progress carry what the policy's window has
    /// dropped (docs/METHOD.md, "History").
    #[serde(default)]
    pub prm_window: Option<usize>,
    /// The PG-VLA's fixed progress slot (`ModelConfig::progress_slot`): its actions sit at
    /// one distance from the frames whatever the progress's length. Off by default.
    #[serde(default)]
    pub progress_slot: bool,
    /// The PG-VLA's decoder layers (`None`: the preset's). Layers beyond those of the weights
    /// it starts from (`--base`, `--init`) start as the identity (docs/METHOD.md, "A deeper
    /// policy").
    #[serde(default)]
    pub policy_layers: Option<usize>,
    /// DAgger: rounds of rollouts during PGPP (0: expert data only).
    pub dagger_rounds: usize,
    /// Episodes rolled out per round.
    pub dagger_episodes: usize,
    /// Probability of executing the expert's chunk in round r is `dagger_beta ^ r`.
    pub dagger_beta: f64,
    /// Share of stage 2's trajectories drawn from the DAgger pool once it holds any (0: every
    /// trajectory, expert or pool, equally likely, so the pool's share grows with its size).
    /// VLN-CE's DAgger trains mostly on its aggregated on-policy data.
    #[serde(default)]
    pub dagger_share: f64,
    /// Loss weight (a factor on the others) of a DAgger-pool decision point whose expert chunk
    /// starts with stop: the pool's rollouts seldom stand at the goal (2.6% of its points
    /// against 12.7% of the expert's), so without it a pool-heavy stage 2 learns to stop too
    /// rarely (docs/METHOD.md, stage 2). Runs written before it existed read 1.
    #[serde(default = "one_f64")]
    pub dagger_stop_weight: f64,
    /// Weight of the instruction-reasoning auxiliary loss.
    pub aux_weight: f64,
    /// GRPO group size N.
    pub group: usize,
    /// States per PPCF step.
    pub ppcf_states: usize,
    /// Optimiser passes over each batch of samples (the ratio departs from 1 after the first).
    pub ppcf_epochs: usize,
    pub clip_eps: f64,
    /// r_len's penalty per token beyond the instruction.
    pub length_beta: f64,
    pub temperature: f32,
    pub checkpoint_every: usize,
    /// Episodes of val_seen scored after each stage (0: none).
    pub eval_episodes: usize,
    /// Houses of the train split (the sim makes more for free; val_unseen's never change).
    #[serde(default = "default_train_houses")]
    pub train_houses: usize,
    /// Train the vision tower in stages 1-3 (off: the tower is frozen, shared by both modules,
    /// and each frame's features are computed once; docs/METHOD.md, "Frozen vision").
    #[serde(default)]
    pub train_vision: bool,
    /// Stage 2 in batched passes of this many trajectories, all their decision points (0: the
    /// per-trajectory path with `episodes_per_step` x `steps_per_episode` points).
    #[serde(default)]
    pub batch_trajectories: usize,
    /// Stage 1's and stage 2's batches in this many data-parallel parts, one batched pass
    /// each on rayon's pool, gradients summed (`stages::pgpp_sharded`). Part of the run's
    /// definition, like the batch: the same value gives the same weights on any number of
    /// threads. Runs written before it existed read 1.
    #[serde(default = "one")]
    pub shards: usize,
    /// Loss weight of a decision point where the expert's action changes (VLN-CE: 3.2).
    #[serde(default = "default_inflection")]
    pub inflection_weight: f64,
    /// Stage 1 logs the PRM's progress alignment on the expert trajectories of
    /// `align_episodes` val_seen episodes every this many steps (0: never).
    #[serde(default)]
    pub align_every: usize,
    #[serde(default = "default_align_episodes")]
    pub align_episodes: usize,
    /// Keep the expert trajectories (frames, labels, frozen-tower features) in
    /// `checkpoint/experts.bin`, so that a resumed run reads them instead of rolling the expert
    /// out again. Costs about 24 KB a decision point on disk at `small`.
    #[serde(default = "yes")]
    pub expert_cache: bool,
}

fn default_align_episodes() -> usize {
    30
}

fn default_train_houses() -> usize {
    48
}

fn one() -> usize {
    1
}

fn yes() -> bool {
    true
}

fn one_f64() -> f64 {
    1.0
}

fn default_inflection() -> f64 {
    1.0
}

impl TrainConfig {
    /// Defaults for a preset and variant. `small`'s sizes come from the measured throughput of
    /// this 2-core machine (docs/RESULTS.md records the runs).
    pub fn new(preset: &str, variant: Variant, seed: u64) -> Result<TrainConfig> {
        let sched = |steps: usize, lr: f64, warmup: usize| Schedule {
            steps,
            lr,
            warmup,
            weight_decay: 0.01,
            clip: 1.0,
        };
        let mut c = TrainConfig {
            preset: preset.to_string(),
            variant,
            seed,
            train_episodes: 10_000,
            episodes_per_step: 2,
            steps_per_episode: 4,
            sapp: sched(300, 1e-3, 30),
            pgpp: sched(2000, 1e-3, 50),
            // 5e-5 undid stage 2 of `full` from the base (docs/RESULTS.md); 1e-6 is the paper's.
            ppcf: sched(100, 1e-6, 5),
            tau: 1.0,
            mono_weight: 1.0,
            start_anchor: false,
            time_prior: 0.0,
            time_prior_sigma: 0.15,
            progress_decode: pthink_runtime::ProgressDecode::Greedy,
            prm_window: None,
            progress_slot: false,
            policy_layers: None,
            dagger_rounds: 6,
            dagger_episodes: 150,
            dagger_beta: 0.5,
            dagger_share: 0.0,
            dagger_stop_weight: 1.0,
            aux_weight: 1.0,
            group: 4,
            ppcf_states: 2,
            ppcf_epochs: 2,
            clip_eps: 0.28,
            length_beta: 0.1,
            temperature: 1.0,
            checkpoint_every: 50,
            eval_episodes: 20,
            train_houses: 240,
            train_vision: false,
            batch_trajectories: 16,
            shards: 4,
            inflection_weight: 3.2,
            align_every: 100,
            align_episodes: 30,
            expert_cache: true,
        };
        match preset {
            p if pthink_runtime::SMALL_PRESETS.contains(&p) => {}
            "tiny" => {
                c.train_episodes = 40;
                c.sapp = sched(6, 3e-3, 2);
                c.pgpp = sched(6, 3e-3, 2);
                c.ppcf = sched(4, 1e-4, 1);
                c.dagger_rounds = 1;
                c.dagger_episodes = 2;
                c.ppcf_states = 1;
                c.checkpoint_every = 2;
                c.eval_episodes = 2;
                c.train_houses = 48;
                c.batch_trajectories = 2;
                c.align_every = 0;
            }
            other => {
                return Err(TrainError::Config(format!(
                    "preset `{other}` has no training defaults (train tiny or {}; nvila-2b \
                     needs a GPU and pretrained weights)",
                    pthink_runtime::SMALL_PRESETS.join(", ")
                )))
            }
        }
        Ok(c)
    }

    pub fn schedule(&self, stage: Stage) -> &Schedule {
        match stage {
            Stage::Sapp => &self.sapp,
            Stage::Pgpp => &self.pgpp,
            Stage::Ppcf => &self.ppcf,
        }
    }

    /// Caps every stage at `n` steps (`--max-steps`).
    pub fn cap_steps(&mut self, n: usize) {
        for s in [&mut self.sapp, &mut self.pgpp, &mut self.ppcf] {
            s.steps = s.steps.min(n);
            s.warmup = s.warmup.min(n.max(1));
        }
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(TrainError::Config(m));
        if self.steps_per_episode == 0 || self.episodes_per_step == 0 {
            return bad("episodes_per_step and steps_per_episode must be positive".into());
        }
        if self.group < 2 {
            return bad(format!("group {} must be at least 2 for GRPO", self.group));
        }
        if self.tau.is_nan() || self.tau <= 0.0 {
            return bad(format!("tau {} must be positive", self.tau));
        }
        if !(0.0..1.0).contains(&self.clip_eps) {
            return bad(format!("clip_eps {} is outside [0, 1)", self.clip_eps));
        }
        if self.checkpoint_every == 0 {
            return bad("checkpoint_every must be positive".into());
        }
        if self.shards == 0 {
            return bad("shards must be at least 1".into());
        }
        if self.train_episodes == 0 {
            return bad("train_episodes must be positive".into());
        }
        if self.policy_layers == Some(0) {
            return bad("policy_layers must be at least 1".into());
        }
        if !(0.0..=1.0).contains(&self.dagger_share) {
            return bad(format!(
                "dagger_share {} is outside [0, 1]",
                self.dagger_share
            ));
        }
        if !(0.0..=1.0).contains(&self.dagger_beta) {
            return bad(format!(
                "dagger_beta {} is outside [0, 1]",
                self.dagger_beta
            ));
        }
        if !(self.dagger_stop_weight.is_finite() && self.dagger_stop_weight > 0.0) {
            return bad(format!(
                "dagger_stop_weight {} must be a positive number",
                self.dagger_stop_weight
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dagger_shares_and_betas_outside_the_unit_interval_are_named() {
        let ok = TrainConfig::new("small", Variant::Full, 0).unwrap();
        assert!(ok.validate().is_ok());
        for (share, beta, field) in [
            (1.5, 0.5, "dagger_share 1.5"),
            (-0.1, 0.5, "dagger_share -0.1"),
            (0.5, 2.0, "dagger_beta 2"),
        ] {
            let mut c = ok.clone();
            c.dagger_share = share;
            c.dagger_beta = beta;
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        }
        let mut c = ok.clone();
        c.dagger_share = 1.0;
        assert!(c.validate().is_ok());
        for w in [0.0, -1.0, f64::NAN] {
            let mut c = ok.clone();
            c.dagger_stop_weight = w;
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains("dagger_stop_weight"), "{e}");
        }
    }

    #[test]
    fn a_run_written_before_the_pool_stop_weight_reads_one() {
        let c = TrainConfig::new("small", Variant::Full, 0).unwrap();
        let mut v = serde_json::to_value(&c).unwrap();
        v.as_object_mut().unwrap().remove("dagger_stop_weight");
        let back: TrainConfig = serde_json::from_value(v).unwrap();
        assert_eq!(back.dagger_stop_weight, 1.0);
    }
}
