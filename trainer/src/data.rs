//! Training data from `sim`: trajectories sampled at the agent's decision points (one frame per
//! model call, E actions executed between calls), each decision point labelled with the
//! expert's next K actions from wherever the agent stands; DAgger rollouts of the current
//! policy; and the offline layout (episodes JSON + PNG frames) for trajectories exported from
//! elsewhere (Habitat), which `sim` can also write.
//!
//! Offline layout (`DIR/`):
//! ```text
//! episodes.json   [{"episode_id": 7, "scene_id": "...", "instruction": "...",
//!                   "frames": ["frames/7/000.png", ...],          // one per decision point
//!                   "labels": [["forward_75", "left_15", "stop"], ...]}, ...]  // next K actions
//! frames/<episode_id>/<t>.png   RGB (any size; resized to the model's)
//! ```

use crate::error::{file_err, Result, TrainError};
use pthink_runtime::{Agent, Tokenizer};
use pthink_sim::{Action, Camera, Dataset, Env, Episode, Runner};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Arc;

/// One trajectory at its decision points.
#[derive(Clone, Debug)]
pub struct Trajectory {
    pub episode_id: u64,
    pub scene_id: String,
    pub instruction_text: String,
    /// The instruction's token ids (without bos).
    pub instruction: Vec<u32>,
    /// RGB frames (`size x size x 3`), one per decision point; empty once a frozen tower's
    /// `features` hold them ([`Trajectory::drop_frames`]).
    pub frames: Vec<Vec<u8>>,
    pub frame_size: (usize, usize),
    /// The expert's next K action indices from each decision point (stop-padded).
    pub labels: Vec<Vec<usize>>,
    /// Actions executed before each decision point.
    pub decisions: Vec<usize>,
    /// Every executed action.
    pub actions: Vec<Action>,
    /// The frozen PRM's progress at each decision point, once known (PGPP).
    pub progress: Vec<Option<Vec<u32>>>,
    /// A frozen vision tower's features of `frames` (`[T, patches, vision hidden]`, f16),
    /// computed once and reused by every pass over this trajectory and by both modules
    /// (docs/METHOD.md, "Frozen vision"). `None` while the tower trains or until computed.
    pub features: Option<candle_core::Tensor>,
    /// A DAgger rollout (the agent chose some of its actions), not the expert's own path.
    pub on_policy: bool,
}

impl Trajectory {
    /// Decision points.
    pub fn len(&self) -> usize {
        self.decisions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.decisions.is_empty()
    }

    /// Frees the frames once the frozen tower's features stand for them: every later pass
    /// reads the features, and at 128-pixel frames the frames are four times their size
    /// (40,000 expert episodes: about 15 GB of frames against 4 GB of features). A no-op
    /// without features.
    pub fn drop_frames(&mut self) {
        if self.features.is_some() {
            self.frames = Vec::new();
        }
    }

    /// Whether decision point `t` is an inflection: the expert's next action differs from the
    /// action executed just before it (the first point counts as one), where VLN-CE weights
    /// the imitation loss up.
    pub fn inflection(&self, t: usize) -> bool {
        match (t, self.decisions.get(t)) {
            (0, _) | (_, None) | (_, Some(0)) => true,
            (_, Some(&d)) => self
                .actions
                .get(d - 1)
                .is_none_or(|a| a.index() != self.labels[t][0]),
        }
    }

    /// The elapsed fraction t / (T - 1) at decision point t (what METHOD.md's time prior and
    /// the numeric-progress regression target use; read from the trajectory itself).
    pub fn fraction(&self, t: usize) -> f64 {
        if self.len() <= 1 {
            1.0
        } else {
            t as f64 / (self.len() - 1) as f64
        }
    }
}

/// The expert's next `k` actions from the environment's current state (stop-padded).
pub fn expert_labels(env: &Env, k: usize) -> Vec<usize> {
    let mut e = env.clone();
    let mut out = Vec::with_capacity(k);
    for _ in 0..k {
        if e.done() {
            out.push(Action::Stop.index());
            continue;
        }
        let a = e.expert_action();
        out.push(a.index());
        e.step(a);
    }
    out
}

/// Who acts at a decision point of a rollout.
pub enum Driver<'a> {
    /// The expert (an expert trajectory).
    Expert,
    /// DAgger: the expert's chunk with probability `beta`, else the agent's (which sees every
    /// frame either way, so its history is the one it would have at inference).
    Mixed {
        agent: &'a Arc<Agent>,
        beta: f64,
        rng: &'a mut rand_chacha::ChaCha8Rng,
    },
}

/// Plays one episode at decision points of `executed` actions, at most `max_decisions` calls.
pub fn rollout(
    runner: &mut Runner,
    episode: &Episode,
    tok: &Tokenizer,
    k: usize,
    executed: usize,
    max_decisions: usize,
    mut driver: Driver,
) -> Result<Trajectory> {
    let mut env = runner.env(episode)?;
    let instruction = tok.encode(&episode.instruction_text)?;
    let mut agent_ep = match &driver {
        Driver::Mixed { agent, .. } => Some(agent.start(&episode.instruction_text)?),
        Driver::Expert => None,
    };
    let mut t = Trajectory {
        episode_id: episode.episode_id,
        scene_id: episode.scene_id.clone(),
        instruction_text: episode.instruction_text.clone(),
        instruction,
        frames: Vec::new(),
        frame_size: (0, 0),
        labels: Vec::new(),
        decisions: Vec::new(),
        actions: Vec::new(),
        progress: Vec::new(),
        features: None,
        on_policy: matches!(driver, Driver::Mixed { .. }),
    };
    while !env.done() && t.frames.len() < max_decisions {
        let f = env.observe();
        t.frame_size = (f.width as usize, f.height as usize);
        let labels = expert_labels(&env, k);
        let mut progress = None;
        let chosen: Vec<Action> = match (&mut driver, agent_ep.as_mut()) {
            (Driver::Mixed { beta, rng, .. }, Some(ep)) => {
                let out = ep.step(&f.data, f.width as usize, f.height as usize)?;
                progress = Some(out.progress.ids.clone());
                if rng.random::<f64>() < *beta {
                    labels[..executed]
                        .iter()
                        .filter_map(|&i| Action::from_index(i))
                        .collect()
                } else {
                    pthink_bridge::actions(&out)?
                }
            }
            _ => labels[..executed]
                .iter()
                .filter_map(|&i| Action::from_index(i))
                .collect(),
        };
        t.decisions.push(env.steps());
        t.frames.push(f.data);
        t.labels.push(labels);
        t.progress.push(progress);
        for a in chosen {
            t.actions.push(a);
            if env.step(a) {
                break;
            }
        }
    }
    Ok(t)
}

/// A trajectory without its frames: enough to rebuild it by replay (checkpoints keep DAgger
/// pools this way).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrajectoryRecord {
    pub episode_index: usize,
    pub actions: Vec<String>,
    pub decisions: Vec<usize>,
    pub labels: Vec<Vec<usize>>,
    pub progress: Vec<Option<Vec<u32>>>,
}

impl TrajectoryRecord {
    pub fn of(t: &Trajectory, episode_index: usize) -> TrajectoryRecord {
        TrajectoryRecord {
            episode_index,
            actions: t.actions.iter().map(|a| a.name().to_string()).collect(),
            decisions: t.decisions.clone(),
            labels: t.labels.clone(),
            progress: t.progress.clone(),
        }
    }

    /// Rebuilds the frames by replaying the recorded actions.
    pub fn replay(&self, runner: &mut Runner, ds: &Dataset, tok: &Tokenizer) -> Result<Trajectory> {
        let episode = ds.episodes.get(self.episode_index).ok_or_else(|| {
            TrainError::Invalid(format!(
                "pool: episode index {} is outside the {} training episodes",
                self.episode_index,
                ds.episodes.len()
            ))
        })?;
        let mut env = runner.env(episode)?;
        let mut frames = Vec::with_capacity(self.decisions.len());
        let mut size = (0, 0);
        let mut actions = Vec::with_capacity(self.actions.len());
        for name in &self.actions {
            actions
                .push(Action::from_name(name).ok_or_else(|| {
                    TrainError::Invalid(format!("pool: unknown action `{name}`"))
                })?);
        }
        if let Some(&d) = self.decisions.iter().find(|&&d| d > actions.len()) {
            return Err(TrainError::Invalid(format!(
                "pool: episode index {}: a decision at step {d} after only {} actions",
                self.episode_index,
                actions.len()
            )));
        }
        let mut next = 0;
        for &d in &self.decisions {
            while next < d {
                env.step(actions[next]);
                next += 1;
            }
            let f = env.observe();
            size = (f.width as usize, f.height as usize);
            frames.push(f.data);
        }
        Ok(Trajectory {
            episode_id: episode.episode_id,
            scene_id: episode.scene_id.clone(),
            instruction_text: episode.instruction_text.clone(),
            instruction: tok.encode(&episode.instruction_text)?,
            frames,
            frame_size: size,
            labels: self.labels.clone(),
            decisions: self.decisions.clone(),
            actions,
            progress: self.progress.clone(),
            features: None,
            on_policy: true,
        })
    }
}

/// One episode of the offline layout.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct OfflineEpisode {
    pub episode_id: u64,
    #[serde(default)]
    pub scene_id: String,
    pub instruction: String,
    pub frames: Vec<String>,
    pub labels: Vec<Vec<String>>,
}

/// Writes trajectories in the offline layout.
pub fn write_offline(dir: &Path, trajectories: &[Trajectory]) -> Result<()> {
    let mut eps = Vec::new();
    for t in trajectories {
        let fdir = dir.join("frames").join(t.episode_id.to_string());
        std::fs::create_dir_all(&fdir).map_err(|e| file_err(&fdir, e))?;
        let mut names = Vec::new();
        for (i, f) in t.frames.iter().enumerate() {
            let rel = format!("frames/{}/{i:03}.png", t.episode_id);
            let png = pthink_sim::map::encode_png(t.frame_size.0 as u32, t.frame_size.1 as u32, f)?;
            let p = dir.join(&rel);
            std::fs::write(&p, png).map_err(|e| file_err(&p, e))?;
            names.push(rel);
        }
        eps.push(OfflineEpisode {
            episode_id: t.episode_id,
            scene_id: t.scene_id.clone(),
            instruction: t.instruction_text.clone(),
            frames: names,
            labels: t
                .labels
                .iter()
                .map(|l| {
                    l.iter()
                        .map(|&i| pthink_runtime::ACTION_NAMES[i].to_string())
                        .collect()
                })
                .collect(),
        });
    }
    let p = dir.join("episodes.json");
    let json = serde_json::to_string_pretty(&eps).map_err(|e| file_err(&p, e))?;
    std::fs::write(&p, json).map_err(|e| file_err(&p, e))
}

/// Reads trajectories in the offline layout; errors name the file, the episode and the field.
pub fn read_offline(dir: &Path, tok: &Tokenizer, k: usize) -> Result<Vec<Trajectory>> {
    let p = dir.join("episodes.json");
    let text = std::fs::read_to_string(&p).map_err(|e| file_err(&p, e))?;
    let eps: Vec<OfflineEpisode> =
        serde_json::from_str(&text).map_err(|e| file_err(&p, format!("invalid JSON: {e}")))?;
    let mut out = Vec::with_capacity(eps.len());
    for (n, e) in eps.iter().enumerate() {
        let bad = |field: String, m: String| {
            file_err(
                &p,
                format!("episode {} (#{n}): `{field}`: {m}", e.episode_id),
            )
        };
        if e.frames.len() != e.labels.len() {
            return Err(bad(
                "labels".into(),
                format!("{} labels for {} frames", e.labels.len(), e.frames.len()),
            ));
        }
        if e.frames.is_empty() {
            return Err(bad("frames".into(), "no frames".into()));
        }
        let mut labels = Vec::new();
        for (i, l) in e.labels.iter().enumerate() {
            if l.len() != k {
                return Err(bad(
                    format!("labels[{i}]"),
                    format!("{} actions, expected {k}", l.len()),
                ));
            }
            let mut row = Vec::new();
            for (j, a) in l.iter().enumerate() {
                let idx = pthink_runtime::ACTION_NAMES
                    .iter()
                    .position(|x| x == a)
                    .ok_or_else(|| {
                        bad(format!("labels[{i}][{j}]"), format!("unknown action `{a}`"))
                    })?;
                row.push(idx);
            }
            labels.push(row);
        }
        let mut frames = Vec::new();
        let mut size = (0, 0);
        for (i, f) in e.frames.iter().enumerate() {
            let fp = dir.join(f);
            let bytes = std::fs::read(&fp)
                .map_err(|err| bad(format!("frames[{i}]"), format!("{}: {err}", fp.display())))?;
            let img = pthink_sim::map::decode_png(&bytes)
                .map_err(|err| bad(format!("frames[{i}]"), format!("{}: {err}", fp.display())))?;
            if i > 0 && size != (img.width as usize, img.height as usize) {
                return Err(bad(
                    format!("frames[{i}]"),
                    "frames of one episode differ in size".into(),
                ));
            }
            size = (img.width as usize, img.height as usize);
            frames.push(img.data);
        }
        let n_frames = frames.len();
        out.push(Trajectory {
            episode_id: e.episode_id,
            scene_id: e.scene_id.clone(),
            instruction_text: e.instruction.clone(),
            instruction: tok.encode(&e.instruction)?,
            frames,
            frame_size: size,
            labels,
            decisions: (0..n_frames).collect(),
            actions: Vec::new(),
            progress: vec![None; n_frames],
            features: None,
            on_policy: false,
        });
    }
    Ok(out)
}

/// The simulator's instructions of both styles (600 train and 300 RxR episodes of the
/// default data set): the words of pthink's word-level tokenizers.
pub fn sim_instruction_texts() -> Result<Vec<String>> {
    use pthink_sim::{DatasetConfig, Split};
    let cfg = DatasetConfig {
        train_episodes: 600,
        rxr_val_unseen_episodes: 300,
        ..DatasetConfig::default()
    };
    let mut texts = Vec::new();
    for split in [Split::Train, Split::RxrValUnseen] {
        texts.extend(
            Dataset::generate(split, &cfg)?
                .episodes
                .into_iter()
                .map(|e| e.instruction_text),
        );
    }
    Ok(texts)
}

/// The texts the trainer's tokenizer is built from: [`sim_instruction_texts`], the
/// numeric-progress words ("0 %" .. "100 %") and the base model's caption words.
pub fn tokenizer_texts() -> Result<Vec<String>> {
    let mut texts = sim_instruction_texts()?;
    texts.push(crate::base::caption_vocabulary());
    texts.push(
        (0..=10)
            .map(|i| format!("{} %", i * 10))
            .collect::<Vec<_>>()
            .join(" "),
    );
    Ok(texts)
}

/// Computes the frozen tower's features of every trajectory that lacks them, in batches of
/// frames, the batches at once on the trainer's cores (f16, `[T, patches, hidden]` per
/// trajectory). The same frames give the same features on any number of threads.
pub fn compute_features(vlm: &pthink_runtime::Vlm, trajs: &mut [&mut Trajectory]) -> Result<()> {
    use candle_core::{DType, Tensor};
    use rayon::prelude::*;
    let size = vlm.config().vision.image_size;
    let todo: Vec<usize> = (0..trajs.len())
        .filter(|&i| trajs[i].features.is_none() && !trajs[i].frames.is_empty())
        .collect();
    const CHUNK: usize = 256;
    // Every frame to encode, as (trajectory, frame), in order, in batches of CHUNK.
    let frames: Vec<(usize, usize)> = todo
        .iter()
        .flat_map(|&i| (0..trajs[i].frames.len()).map(move |f| (i, f)))
        .collect();
    let shared: &[&mut Trajectory] = trajs;
    let batches: Vec<Result<Tensor>> = crate::parallel::install(|| {
        frames
            .par_chunks(CHUNK)
            .map(|batch| {
                let pixels = batch
                    .iter()
                    .map(|&(i, f)| {
                        let (w, h) = shared[i].frame_size;
                        Ok(pthink_runtime::agent::preprocess(
                            &shared[i].frames[f],
                            w,
                            h,
                            size,
                        )?)
                    })
                    .collect::<Result<Vec<Tensor>>>()?;
                Ok(vlm
                    .vision_features(&Tensor::cat(&pixels, 0)?, pthink_runtime::Mode::Infer)?
                    .to_dtype(DType::F16)?
                    .detach())
            })
            .collect()
    });
    let mut done: Vec<Vec<Tensor>> = vec![Vec::new(); trajs.len()];
    for (batch, f) in frames.chunks(CHUNK).zip(batches) {
        let f = f?;
        for (r, &(i, _)) in batch.iter().enumerate() {
            done[i].push(f.get(r)?);
        }
    }
    for i in todo {
        trajs[i].features = Some(Tensor::stack(&done[i], 0)?);
    }
    Ok(())
}

/// The camera that renders frames at the model's input size.
pub fn camera(size: usize) -> Camera {
    Camera::square(size as u32)
}
