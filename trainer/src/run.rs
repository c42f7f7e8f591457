//! A training run: its directory, the stage loops, checkpoints and resume.
//!
//! `DIR/run.json` (the TrainConfig, stages, data source), `config.json` + `tokenizer.json`
//! (the runtime's model config), `log.jsonl` (one line per optimiser step and per event),
//! `checkpoint/` (weights, optimiser moments, step, DAgger pool), `after_<stage>/` (a runtime
//! model directory after each stage, f32), `model/` (the final one), `eval_<stage>.json`.
//!
//! Determinism: every random choice of step s of a stage comes from a generator seeded by
//! (seed, stage, s), and DAgger rounds happen at fixed steps, so a run resumed from a
//! checkpoint makes the same choices as one that never stopped.

use crate::config::{Stage, TrainConfig, Variant};
use crate::data::{self, Driver, Trajectory, TrajectoryRecord};
use crate::error::{file_err, Result, TrainError};
use crate::eval;
use crate::experts;
use crate::labels;
use crate::module::{self, write_atomic, TrainModule};
use crate::optim::AdamW;
use crate::stages::{self, merge, Ctx, Metrics};
use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor};
use pthink_runtime::decode::Sampler;
use pthink_runtime::model_dir::safetensors_name;
use pthink_runtime::{
    preset, Agent, ModelConfig, ModelDir, Module, Precision, ProgressKind, Tokenizer,
};
use pthink_sim::{Dataset, DatasetConfig, Runner, Split};
use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// What the trainer reports while it runs (the CLI draws progress bars from it).
pub enum Event<'a> {
    StageStart {
        stage: Stage,
        steps: usize,
        from: usize,
    },
    Step {
        stage: Stage,
        step: usize,
        metrics: &'a Metrics,
    },
    Info(String),
    /// Stage 0 (the base model, `base::Pretrainer`).
    BaseStart {
        steps: usize,
        from: usize,
    },
    BaseStep {
        step: usize,
        metrics: &'a Metrics,
    },
    StageEnd {
        stage: Stage,
        seconds: f64,
    },
}

pub trait Observer {
    fn event(&mut self, _e: &Event) {}
}

/// Reports nothing.
pub struct Quiet;
impl Observer for Quiet {}

/// `run.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunSpec {
    pub train: TrainConfig,
    pub stages: Vec<Stage>,
    /// Offline trajectories (the documented layout) instead of the simulator's.
    pub offline: Option<PathBuf>,
    /// A model directory whose weights start the run.
    pub init: Option<PathBuf>,
    /// The base model (stage 0) both modules start from: a `pthink pretrain` run or its
    /// model directory.
    #[serde(default)]
    pub base: Option<PathBuf>,
    /// Another run's expert data (`checkpoint/experts.bin`) to start from: hard-linked (or
    /// copied) into this run when it was made from the same data, so that runs on one split
    /// roll the expert out once.
    #[serde(default)]
    pub experts_from: Option<PathBuf>,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct RunState {
    completed: Vec<Stage>,
    stage: Option<Stage>,
    step: usize,
    opt_steps: [usize; 2],
    #[serde(serialize_with = "one_record_a_line")]
    pool: Vec<TrajectoryRecord>,
    seconds: HashMap<String, f64>,
    /// The length of `log.jsonl` when this checkpoint was written: a resumed run cuts the log
    /// back to it, so that the steps it redoes are logged once (absent in older checkpoints).
    #[serde(default)]
    log_bytes: Option<u64>,
}

/// The DAgger pool inside the pretty-printed `state.json`: each record compact on its own line
/// (pretty-printing put every action, decision and label on a line of its own: four times the
/// bytes, 19.7 MB for a pool of 4,000 trajectories).
fn one_record_a_line<S: serde::Serializer>(
    pool: &[TrajectoryRecord],
    s: S,
) -> std::result::Result<S::Ok, S::Error> {
    use serde::ser::{Error, SerializeSeq};
    let mut seq = s.serialize_seq(Some(pool.len()))?;
    for r in pool {
        let line = serde_json::to_string(r).map_err(S::Error::custom)?;
        let raw = serde_json::value::RawValue::from_string(line).map_err(S::Error::custom)?;
        seq.serialize_element(&raw)?;
    }
    seq.end()
}

pub struct Trainer {
    pub dir: PathBuf,
    pub spec: RunSpec,
    pub model: ModelConfig,
    pub tok: Tokenizer,
    pub prm: TrainModule,
    pub pg: TrainModule,
    state: RunState,
    train: Arc<Dataset>,
    offline: Option<Vec<Trajectory>>,
    experts: HashMap<usize, Trajectory>,
    pool: Vec<Trajectory>,
    /// Stop after this many optimiser steps in this process (tests: simulate a kill).
    pub stop_after: Option<usize>,
    /// The fingerprint of the expert data (`experts::fingerprint`), once it is ready.
    experts_fp: Option<u64>,
    /// The run directory's lock ([`lock_run`]), held while this trainer lives.
    _lock: std::fs::File,
}

/// Refuses to make a new run in `dir` when it already holds one.
pub(crate) fn refuse_existing_run(dir: &Path) -> Result<()> {
    if dir.join("run.json").exists() {
        return Err(TrainError::Invalid(format!(
            "{} already holds a run: pass --resume to continue it, or choose another --out",
            dir.display()
        )));
    }
    Ok(())
}

/// Takes the run directory's lock (`DIR/.lock`, an advisory file lock that the OS releases
/// when the process ends, however it ends), so that two trainers never write one run: a
/// second `pthink train` or `pretrain` on the same `--out` is refused while the first lives.
pub fn lock_run(dir: &Path) -> Result<std::fs::File> {
    std::fs::create_dir_all(dir).map_err(|e| file_err(dir, e))?;
    let path = dir.join(".lock");
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|e| file_err(&path, e))?;
    match f.try_lock() {
        Ok(()) => Ok(f),
        Err(std::fs::TryLockError::WouldBlock) => Err(TrainError::Invalid(format!(
            "{} is in use by another training process (it holds {}); wait for it to end or stop it first",
            dir.display(),
            path.display()
        ))),
        Err(std::fs::TryLockError::Error(e)) => Err(file_err(&path, e)),
    }
}

/// Stage-2 training throughput, the per-trajectory path that trains the tower (pthink before
/// the frozen, cached tower and batched passes) against the batched path, on the same data.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PgppBench {
    pub steps: usize,
    pub threads: usize,
    pub before_points: f64,
    pub before_seconds: f64,
    pub before_points_per_second: f64,
    pub after_points: f64,
    pub after_seconds: f64,
    pub after_points_per_second: f64,
    pub speedup: f64,
}

/// Names of the vision tower's variables.
const VISION_PREFIX: &str = "vision_tower.";
/// The most decisions of an expert rollout.
const EXPERT_DECISIONS: usize = 200;
/// Expert episodes rolled out before their frames are encoded and freed (bounds the frames
/// held at once: about 1 GB at 128-pixel frames).
const EXPERT_PART: usize = 2048;
/// Sequences per batched labelling pass of the frozen PRM (stage 2).
const LABEL_BATCH: usize = 128;
/// Expert trajectories labelled per call before stage 2 (`Trainer::label_experts`).
const LABEL_CHUNK: usize = 256;

fn step_rng(seed: u64, stage: Stage, step: usize) -> ChaCha8Rng {
    let mut x = seed
        ^ (stage.number() as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (step as u64).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 30)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ChaCha8Rng::seed_from_u64(x ^ (x >> 31))
}

/// The runtime model config of a variant.
pub fn model_config(train: &TrainConfig, vocab: usize) -> Result<ModelConfig> {
    let variant = train.variant;
    let mut m = preset(&train.preset, vocab)?;
    m.use_progress = variant.uses_progress();
    m.progress_decode = train.progress_decode;
    m.prm_window = train.prm_window;
    m.progress_slot = train.progress_slot;
    if let Some(n) = train.policy_layers {
        m.pgvla.llm.num_hidden_layers = n;
    }
    if variant == Variant::NumericProgress {
        m.progress = ProgressKind::Numeric;
        m.prm.progress_head = true;
    }
    Ok(m)
}

/// The word-level tokenizer every pthink model of the sim uses (deterministic).
pub fn sim_tokenizer() -> Result<Tokenizer> {
    let texts = data::tokenizer_texts()?;
    Ok(Tokenizer::word_level(texts.iter().map(String::as_str))?)
}

pub(crate) fn read_json<T: serde::de::DeserializeOwned>(p: &Path) -> Result<T> {
    let s = std::fs::read_to_string(p).map_err(|e| file_err(p, e))?;
    serde_json::from_str(&s).map_err(|e| file_err(p, format!("invalid JSON: {e}")))
}

pub(crate) fn write_json<T: Serialize>(p: &Path, v: &T) -> Result<()> {
    let s = serde_json::to_string_pretty(v).map_err(|e| file_err(p, e))?;
    write_atomic(p, s.as_bytes())
}

/// The length of a run directory's `log.jsonl` (none before its first line), which a
/// checkpoint records so that a resume can [`cut_log`] back to it.
pub(crate) fn log_len(dir: &Path) -> Option<u64> {
    std::fs::metadata(dir.join("log.jsonl"))
        .ok()
        .map(|m| m.len())
}

/// Cuts a run directory's `log.jsonl` back to its first `len` bytes (the lines written after
/// the checkpoint a resumed run starts from); a shorter log is left as it is.
pub(crate) fn cut_log(dir: &Path, len: u64) -> Result<()> {
    let p = dir.join("log.jsonl");
    let f = match std::fs::OpenOptions::new().write(true).open(&p) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(file_err(&p, e)),
    };
    if f.metadata().map_err(|e| file_err(&p, e))?.len() > len {
        f.set_len(len).map_err(|e| file_err(&p, e))?;
    }
    Ok(())
}

/// Appends one line to a run directory's `log.jsonl`.
pub(crate) fn append_log(dir: &Path, v: serde_json::Value) -> Result<()> {
    let p = dir.join("log.jsonl");
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&p)
        .map_err(|e| file_err(&p, e))?;
    writeln!(f, "{v}").map_err(|e| file_err(&p, e))
}

/// A PRM kept as `--init` trained it (no stage 1) must read the history it was trained on:
/// refused, before anything is written, when the run's PRM window differs from the init's.
fn check_init_window(spec: &RunSpec, model: &ModelConfig) -> Result<()> {
    let Some(init) = &spec.init else {
        return Ok(());
    };
    if !model.use_progress || spec.stages.contains(&Stage::Sapp) {
        return Ok(());
    }
    let init = ModelDir::at(init);
    let theirs = init.config()?.window_of(Module::Prm);
    let ours = model.window_of(Module::Prm);
    if theirs != ours {
        return Err(TrainError::Config(format!(
            "{}: its PRM reads a history of {theirs} frames, this run's {ours} (prm_window), and \
             stage 1 is not run to retrain it; set prm_window={theirs}, or run stage 1",
            init.config_path().display()
        )));
    }
    Ok(())
}

/// Writes a runtime model directory (config, tokenizer, both modules at `precisions`).
pub fn write_model_dir(
    dir: &Path,
    model: &ModelConfig,
    tok: &Tokenizer,
    prm: &TrainModule,
    pg: &TrainModule,
    precisions: &[Precision],
) -> Result<()> {
    let d = ModelDir::create(dir)?;
    d.write_config(model)?;
    d.write_tokenizer(tok)?;
    for &p in precisions {
        d.write_weights(Module::Prm, p, &prm.to_bytes(p)?)?;
        d.write_weights(Module::PgVla, p, &pg.to_bytes(p)?)?;
    }
    Ok(())
}

impl Trainer {
    /// A new run in `dir` (which must not hold a run already).
    pub fn create(dir: &Path, spec: RunSpec) -> Result<Trainer> {
        spec.train.validate()?;
        refuse_existing_run(dir)?;
        for s in &spec.stages {
            if !spec.train.variant.stages().contains(s) {
                return Err(TrainError::Config(format!(
                    "variant {} has no stage {} (its stages: {:?})",
                    spec.train.variant,
                    s.number(),
                    spec.train
                        .variant
                        .stages()
                        .iter()
                        .map(|s| s.number())
                        .collect::<Vec<_>>()
                )));
            }
        }
        if let Some(src) = spec.experts_from.as_ref().filter(|p| !p.exists()) {
            return Err(file_err(
                src,
                "no such file (--experts-from names another run's checkpoint/experts.bin)",
            ));
        }
        let lock = lock_run(dir)?;
        // Another process may have made the run between the check above and the lock.
        refuse_existing_run(dir)?;
        let tok = sim_tokenizer()?;
        let model = model_config(&spec.train, tok.vocab_size())?;
        check_init_window(&spec, &model)?;
        write_json(&dir.join("run.json"), &spec)?;
        let d = ModelDir::at(dir);
        d.write_config(&model)?;
        d.write_tokenizer(&tok)?;
        let t = Trainer::open(dir, spec, model, tok, lock)?;
        t.initialise()?;
        Ok(t)
    }

    /// Continues the run in `dir` from its last checkpoint (or from the start if it has none).
    pub fn resume(dir: &Path) -> Result<Trainer> {
        let spec: RunSpec = read_json(&dir.join("run.json"))?;
        // A hand-edited run.json is checked as `create` checks its settings.
        spec.train
            .validate()
            .map_err(|e| file_err(&dir.join("run.json"), e))?;
        let lock = lock_run(dir)?;
        let d = ModelDir::open(dir)?;
        let model = d.config()?;
        let tok = d.tokenizer()?;
        let mut t = Trainer::open(dir, spec, model, tok, lock)?;
        let ck = dir.join("checkpoint");
        if ck.join("state.json").exists() {
            t.state = read_json(&ck.join("state.json"))?;
            if let Some(n) = t.state.log_bytes {
                cut_log(dir, n)?;
            }
            t.prm.load(&ck.join(safetensors_name(Module::Prm.name())))?;
            t.pg.load(&ck.join(safetensors_name(Module::PgVla.name())))?;
            t.pool = t
                .replay_pool()
                .map_err(|e| file_err(&ck.join("state.json"), e))?;
        } else {
            t.initialise()?;
        }
        Ok(t)
    }

    /// The DAgger pool rebuilt from `state.json`'s records: replayed on all cores, in parts
    /// (so that only one part's frames are held before the frozen tower's features replace
    /// them), in the records' order.
    fn replay_pool(&self) -> Result<Vec<Trajectory>> {
        const PART: usize = 512;
        let mut pool = Vec::with_capacity(self.state.pool.len());
        for part in self.state.pool.chunks(PART) {
            let mut replayed =
                self.on_runners(part, |runner, r| r.replay(runner, &self.train, &self.tok))?;
            let mut refs: Vec<&mut Trajectory> = replayed.iter_mut().collect();
            self.features(&mut refs)?;
            pool.extend(replayed);
        }
        Ok(pool)
    }

    /// `f` over `items` on all cores, each thread with its own [`Runner`] of the train split;
    /// the results in `items`' order.
    fn on_runners<T: Sync, R: Send>(
        &self,
        items: &[T],
        f: impl Fn(&mut Runner, &T) -> Result<R> + Sync + Send,
    ) -> Result<Vec<R>> {
        use rayon::prelude::*;
        let (train, camera) = (&*self.train, self.camera());
        crate::parallel::install(|| {
            items
                .par_iter()
                .map_init(|| Runner::new(train, camera), |runner, x| f(runner, x))
                .collect::<Result<Vec<_>>>()
        })
    }

    /// The weights a new run starts from: the base (both modules), then `--init`'s; a frozen
    /// tower is the PG-VLA's in both modules, so that one feature cache serves both.
    fn initialise(&self) -> Result<()> {
        if let Some(base) = &self.spec.base {
            let dir = crate::base::base_model_dir(base)?;
            // The base has no numeric-progress head: that one starts from its random init.
            let f = dir.weights_path(Module::PgVla, Precision::F32);
            self.prm.load_matching(&f, &["progress_head"])?;
            self.pg.load_grown(&f, &["progress_head"])?;
        }
        if let Some(init) = &self.spec.init {
            let init = ModelDir::at(init);
            self.prm
                .load(&init.weights_path(Module::Prm, Precision::F32))?;
            self.pg
                .load_grown(&init.weights_path(Module::PgVla, Precision::F32), &[])?;
        }
        if !self.spec.train.train_vision {
            self.prm.copy_vision_from(&self.pg)?;
        }
        Ok(())
    }

    /// The variables a stage's optimiser updates: all but a frozen vision tower's.
    fn trainable(&self, m: &TrainModule) -> Vec<(String, candle_core::Var)> {
        m.vars()
            .into_iter()
            .filter(|(n, _)| self.spec.train.train_vision || !n.starts_with(VISION_PREFIX))
            .collect()
    }

    /// Fills the frozen tower's features of trajectories that lack them and frees their
    /// frames, which nothing reads again (no-op while the tower trains).
    fn features(&self, trajs: &mut [&mut Trajectory]) -> Result<()> {
        if self.spec.train.train_vision {
            return Ok(());
        }
        data::compute_features(&self.pg.vlm, trajs)?;
        for t in trajs.iter_mut() {
            t.drop_frames();
        }
        Ok(())
    }

    fn open(
        dir: &Path,
        spec: RunSpec,
        model: ModelConfig,
        tok: Tokenizer,
        lock: std::fs::File,
    ) -> Result<Trainer> {
        model.validate()?;
        let c = &spec.train;
        let max_pos = Module::ALL
            .iter()
            .map(|&m| model.max_sequence(m))
            .max()
            .unwrap_or(0)
            + model.max_instruction_tokens;
        let prm = TrainModule::new(&model.prm, c.seed.wrapping_mul(2).wrapping_add(1), max_pos)?;
        let pg = TrainModule::new(
            &model.pgvla,
            c.seed.wrapping_mul(2).wrapping_add(2),
            max_pos,
        )?;
        let mut dc = DatasetConfig {
            train_houses: c.train_houses,
            ..DatasetConfig::default()
        };
        dc.set_episodes(Split::Train, c.train_episodes);
        let train = Arc::new(Dataset::generate(Split::Train, &dc)?);
        let offline = match &spec.offline {
            Some(p) => Some(data::read_offline(p, &tok, model.chunk)?),
            None => None,
        };
        Ok(Trainer {
            dir: dir.to_path_buf(),
            spec,
            model,
            tok,
            prm,
            pg,
            state: RunState::default(),
            train,
            offline,
            experts: HashMap::new(),
            pool: Vec::new(),
            stop_after: None,
            experts_fp: None,
            _lock: lock,
        })
    }

    /// The camera that renders frames at the models' input size.
    fn camera(&self) -> pthink_sim::Camera {
        data::camera(self.model.prm.vision.image_size)
    }

    fn ctx(&self) -> Ctx<'_> {
        Ctx {
            model: &self.model,
            tok: &self.tok,
            cfg: &self.spec.train,
        }
    }

    fn log(&self, v: serde_json::Value) -> Result<()> {
        append_log(&self.dir, v)
    }

    /// Number of trajectories a stage samples from (expert or offline).
    fn base_len(&self) -> usize {
        match &self.offline {
            Some(o) => o.len(),
            None => self.train.episodes.len(),
        }
    }

    /// The expert (or offline) trajectory `i`, generated once.
    fn base(&mut self, i: usize) -> Result<&mut Trajectory> {
        if self.offline.is_some() {
            if !self.spec.train.train_vision {
                if let Some(o) = self.offline.as_mut() {
                    data::compute_features(&self.pg.vlm, &mut [&mut o[i]])?;
                }
            }
            return self
                .offline
                .as_mut()
                .map(|o| &mut o[i])
                .ok_or_else(|| TrainError::Invalid("no offline data".into()));
        }
        if !self.experts.contains_key(&i) {
            self.make_experts(&[i])?;
        }
        Ok(self.experts.get_mut(&i).expect("inserted above"))
    }

    fn pick_steps(&self, rng: &mut ChaCha8Rng, len: usize) -> Vec<usize> {
        let g = self.spec.train.steps_per_episode.min(len);
        let mut all: Vec<usize> = (0..len).collect();
        let mut out = Vec::with_capacity(g);
        for _ in 0..g {
            let j = rng.random_range(0..all.len());
            out.push(all.swap_remove(j));
        }
        out.sort_unstable();
        out
    }

    fn checkpoint(&self, prm_opt: Option<&AdamW>, pg_opt: Option<&AdamW>) -> Result<()> {
        let ck = self.dir.join("checkpoint");
        std::fs::create_dir_all(&ck).map_err(|e| file_err(&ck, e))?;
        self.prm
            .save(&ck.join(safetensors_name(Module::Prm.name())))?;
        self.pg
            .save(&ck.join(safetensors_name(Module::PgVla.name())))?;
        if let Some(o) = prm_opt {
            o.save(&ck.join(safetensors_name("adam_prm")))?;
        }
        if let Some(o) = pg_opt {
            o.save(&ck.join(safetensors_name("adam_pgvla")))?;
        }
        // The state last: a checkpoint counts only once its weights are written.
        let state = RunState {
            log_bytes: log_len(&self.dir),
            ..self.state.clone()
        };
        write_json(&ck.join("state.json"), &state)
    }

    /// Where stage 2 keeps the frozen PRM's labels of the expert data (`labels`).
    fn labels_path(&self) -> PathBuf {
        self.dir.join("checkpoint").join("labels.bin")
    }

    /// Stage 2's expert (or offline) trajectories in index order, while all of them exist.
    fn base_trajectories(&self) -> Option<Vec<&Trajectory>> {
        match &self.offline {
            Some(o) => Some(o.iter().collect()),
            None => (0..self.base_len()).map(|i| self.experts.get(&i)).collect(),
        }
    }

    /// Writes the expert data's progress labels during stage 2 when the PG-VLA reads progress
    /// (the DAgger pool's travel in `state.json`: its rollouts label themselves). Only
    /// `label_experts` calls it: after it every expert point is labelled, and the labels never
    /// change in the stage, so checkpoints do not rewrite them.
    fn save_labels(&self) -> Result<()> {
        if self.state.stage != Some(Stage::Pgpp) || !self.model.use_progress {
            return Ok(());
        }
        let fp = self.labels_fingerprint()?;
        if let Some(trajs) = self.base_trajectories() {
            write_atomic(&self.labels_path(), &labels::encode(fp, trajs.into_iter()))?;
        }
        Ok(())
    }

    /// What stage 2's labels depend on: the expert data, the frozen PRM (the PRM as stage 2
    /// starts; it does not change in the stage) and the progress settings.
    fn labels_fingerprint(&self) -> Result<u64> {
        let mut h = experts::Fnv::default();
        h.u64(self.experts_fp.unwrap_or(0))
            .u64(self.base_len() as u64)
            .bytes(
                format!(
                    "{:?} {:?} {}",
                    self.model.progress, self.model.progress_decode, self.model.max_progress_tokens
                )
                .as_bytes(),
            );
        // The frames the PRM reads; added only where they are not the defaults, so that the
        // labels of runs made before the PRM had its own window keep their fingerprint.
        let window = self.model.window_of(Module::Prm);
        if window != pthink_runtime::config::DEFAULT_WINDOW
            || self.model.history != pthink_runtime::HistoryMode::Streaming
        {
            h.bytes(format!("{:?} {window}", self.model.history).as_bytes());
        }
        for (name, v) in self.prm.vars() {
            h.bytes(name.as_bytes()).u64(0);
            for x in v
                .as_tensor()
                .flatten_all()?
                .to_dtype(DType::F32)?
                .to_vec1::<f32>()?
            {
                h.bytes(&x.to_bits().to_le_bytes());
            }
        }
        Ok(h.finish())
    }

    /// Reads the labels a killed stage 2 saved; returns the points labelled (0 without a file).
    /// A file of the first format (no fingerprint) is written again with its fingerprint.
    fn load_labels(&mut self) -> Result<usize> {
        let path = self.labels_path();
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(0),
            Err(e) => return Err(file_err(&path, e)),
        };
        let stored = labels::fingerprint(&path, &bytes)?;
        if let Some(f) = stored {
            if f != self.labels_fingerprint()? {
                // Made from other data or another PRM: labelled again (and the file replaced).
                return Ok(0);
            }
        }
        let loaded = self.apply_labels(&path, &bytes)?;
        if stored.is_none() && loaded > 0 {
            self.save_labels()?;
        }
        Ok(loaded)
    }

    /// Applies the labels in `bytes` (read from `path`) to the expert (or offline)
    /// trajectories; returns the points labelled.
    fn apply_labels(&mut self, path: &Path, bytes: &[u8]) -> Result<usize> {
        let mut trajs: Vec<&mut Trajectory> = match &mut self.offline {
            Some(o) => o.iter_mut().collect(),
            None => {
                let mut all: Vec<(&usize, &mut Trajectory)> = self.experts.iter_mut().collect();
                all.sort_unstable_by_key(|(i, _)| **i);
                all.into_iter().map(|(_, t)| t).collect()
            }
        };
        labels::decode_into(path, bytes, &mut trajs)
    }

    /// The labels of the run whose expert data this run started from (`experts_from`), when
    /// they were made from the same expert data, PRM and progress settings: copied into this
    /// run and read. Returns the points labelled (0 when there are none to share).
    fn shared_labels(&mut self, obs: &mut dyn Observer) -> Result<usize> {
        let Some(src) = self
            .spec
            .experts_from
            .as_ref()
            .map(|p| p.with_file_name("labels.bin"))
        else {
            return Ok(0);
        };
        let Ok(bytes) = std::fs::read(&src) else {
            return Ok(0);
        };
        if labels::fingerprint(&src, &bytes)? != Some(self.labels_fingerprint()?) {
            obs.event(&Event::Info(format!(
                "{} holds labels of another PRM or other data (or has no fingerprint): labelling here",
                src.display()
            )));
            return Ok(0);
        }
        write_atomic(&self.labels_path(), &bytes)?;
        obs.event(&Event::Info(format!(
            "labels from {} (the same expert data and PRM)",
            src.display()
        )));
        self.apply_labels(&src, &bytes)
    }

    /// Labels every expert (or offline) decision point with the frozen PRM before stage 2's
    /// first step, in large batches on all cores, saving the labels every few minutes so that a
    /// killed run keeps them. Labels saved by an earlier attempt at this stage are reused.
    fn label_experts(
        &mut self,
        frozen: &pthink_runtime::Vlm,
        resuming: bool,
        obs: &mut dyn Observer,
    ) -> Result<()> {
        if !self.model.use_progress {
            return Ok(());
        }
        let loaded = if resuming {
            self.load_labels()?
        } else {
            match std::fs::remove_file(self.labels_path()) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(file_err(&self.labels_path(), e))
                }
                _ => self.shared_labels(obs)?,
            }
        };
        let n = self.base_len();
        let todo = self.unlabelled(0..n)?;
        obs.event(&Event::Info(format!(
            "labelling {} of {n} expert trajectories with the frozen PRM ({loaded} points read from {})",
            todo.len(),
            self.labels_path().display()
        )));
        let t0 = Instant::now();
        let mut saved = Instant::now();
        let mut done = 0;
        for chunk in todo.chunks(LABEL_CHUNK) {
            self.label_many(chunk, frozen)?;
            done += chunk.len();
            if saved.elapsed().as_secs() >= 300 {
                self.save_labels()?;
                saved = Instant::now();
                obs.event(&Event::Info(format!(
                    "labelled {done} of {} trajectories in {:.0} s",
                    todo.len(),
                    t0.elapsed().as_secs_f64()
                )));
            }
        }
        if !todo.is_empty() {
            self.save_labels()?;
        }
        let mut points = 0;
        for &i in &todo {
            points += self.stage2_trajectory(i)?.len();
        }
        self.log(serde_json::json!({"event": "labels", "trajectories": todo.len(), "points": points, "loaded_points": loaded, "seconds": t0.elapsed().as_secs_f64()}))
    }

    /// Rolls out the expert on every training episode not done yet, on all cores, and computes
    /// a frozen tower's features for them: the data every stage draws from, made once up front
    /// instead of one trajectory at a time inside the training steps. Returns the seconds spent.
    pub fn prepare_experts(&mut self) -> Result<f64> {
        if self.offline.is_some() {
            return Ok(0.0);
        }
        let t0 = Instant::now();
        let todo: Vec<usize> = (0..self.train.episodes.len())
            .filter(|i| !self.experts.contains_key(i))
            .collect();
        self.make_experts(&todo)?;
        let secs = t0.elapsed().as_secs_f64();
        self.log(
            serde_json::json!({"event": "experts", "trajectories": todo.len(), "seconds": secs}),
        )?;
        Ok(secs)
    }

    /// [`Trainer::prepare_experts`] through `checkpoint/experts.bin` (`expert_cache`): the
    /// trajectories are read from it when it was made from the same data (split, camera, chunk,
    /// frozen tower), else rolled out and written to it. Returns the seconds spent.
    fn cached_experts(&mut self, obs: &mut dyn Observer) -> Result<f64> {
        if self.offline.is_some() || !self.spec.train.expert_cache {
            return self.prepare_experts();
        }
        let path = self.dir.join("checkpoint").join("experts.bin");
        let tower: Option<Vec<(String, Tensor)>> = (!self.spec.train.train_vision).then(|| {
            self.pg
                .vars()
                .into_iter()
                .filter(|(n, _)| n.starts_with(VISION_PREFIX))
                .map(|(n, v)| (n, v.as_tensor().clone()))
                .collect()
        });
        let Some(first) = self.train.episodes.first() else {
            return self.prepare_experts();
        };
        let chunk = self.model.chunk;
        let mut runner = Runner::new(&self.train, self.camera());
        let probe = data::rollout(
            &mut runner,
            first,
            &self.tok,
            chunk,
            chunk,
            EXPERT_DECISIONS,
            Driver::Expert,
        )?;
        let fp = experts::fingerprint(
            &self.train,
            &probe,
            chunk,
            EXPERT_DECISIONS,
            tower.as_deref(),
        )?;
        self.experts_fp = Some(fp);
        let t0 = Instant::now();
        let n = self.train.episodes.len();
        if let Some(src) = self.spec.experts_from.clone() {
            if !path.exists() {
                // The source was there when the run began (`create` checks); a resumed run on
                // another machine may find it gone, and rolls the expert out instead.
                let msg = if !src.exists() {
                    format!("{} is gone; rolling the expert out", src.display())
                } else if experts::stored_fingerprint(&src)? == fp {
                    experts::link_or_copy(&src, &path)?;
                    format!(
                        "expert data from {} (made from the same data)",
                        src.display()
                    )
                } else {
                    format!(
                        "{} was made from other data (split, camera, chunk or tower); rolling the expert out",
                        src.display()
                    )
                };
                obs.event(&Event::Info(msg));
            }
        }
        if let Some(done) = experts::read(&path, fp, &self.train, &self.tok)? {
            if done.len() == n {
                self.experts.extend(done);
                let secs = t0.elapsed().as_secs_f64();
                self.log(serde_json::json!({"event": "experts", "trajectories": n,
                    "seconds": secs, "read": path.display().to_string()}))?;
                return Ok(secs);
            }
        }
        let secs = self.prepare_experts()?;
        obs.event(&Event::Info(format!("writing {}", path.display())));
        let t1 = Instant::now();
        let mut all: Vec<(usize, &Trajectory)> =
            self.experts.iter().map(|(i, t)| (*i, t)).collect();
        all.sort_unstable_by_key(|(i, _)| *i);
        experts::write(&path, fp, &all)?;
        let bytes = std::fs::metadata(&path).map_or(0, |m| m.len());
        self.log(
            serde_json::json!({"event": "experts_written", "bytes": bytes,
            "seconds": t1.elapsed().as_secs_f64()}),
        )?;
        Ok(secs + t1.elapsed().as_secs_f64())
    }

    /// The expert trajectories of training episodes `todo` (on all cores), with a frozen
    /// tower's features, added to the expert data.
    fn make_experts(&mut self, todo: &[usize]) -> Result<()> {
        // In parts, so that only one part's frames are held before the frozen tower's
        // features replace them.
        for part in todo.chunks(EXPERT_PART) {
            let picks: Vec<(usize, usize, u64)> =
                part.iter().map(|&i| (i, EXPERT_DECISIONS, 0)).collect();
            let done = self.rollouts(&picks, None)?;
            self.experts.extend(done);
        }
        Ok(())
    }

    /// Rolls out training episodes on all cores, one for each `(episode, most decisions,
    /// seed)` of `picks`: under the expert (`mixed` None), or under DAgger's mix of the agent
    /// and the expert at `beta` (each rollout with its own generator from its seed). The
    /// trajectories come back in `picks`' order, with the frozen tower's features.
    fn rollouts(
        &self,
        picks: &[(usize, usize, u64)],
        mixed: Option<(&Arc<Agent>, f64)>,
    ) -> Result<Vec<(usize, Trajectory)>> {
        let chunk = self.model.chunk;
        let mut done = self.on_runners(picks, |runner, &(i, max, seed)| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let driver = match mixed {
                None => Driver::Expert,
                Some((agent, beta)) => Driver::Mixed {
                    agent,
                    beta,
                    rng: &mut rng,
                },
            };
            let t = data::rollout(
                runner,
                &self.train.episodes[i],
                &self.tok,
                chunk,
                chunk,
                max,
                driver,
            )?;
            Ok((i, t))
        })?;
        {
            let mut refs: Vec<&mut Trajectory> = done.iter_mut().map(|(_, t)| t).collect();
            self.features(&mut refs)?;
        }
        Ok(done)
    }

    /// Both modules at f32, in the runtime's layout, as `name` under the run directory.
    fn write_f32_model(&self, name: &str) -> Result<()> {
        write_model_dir(
            &self.dir.join(name),
            &self.model,
            &self.tok,
            &self.prm,
            &self.pg,
            &[Precision::F32],
        )
    }

    /// Runs the remaining stages.
    pub fn run(&mut self, obs: &mut dyn Observer) -> Result<()> {
        let stages = self.spec.stages.clone();
        if stages.iter().any(|s| !self.state.completed.contains(s)) {
            let n = self.train.episodes.len();
            obs.event(&Event::Info(format!(
                "the expert's trajectories on {n} training episodes (read from the expert data, else rolled out)"
            )));
            let secs = self.cached_experts(obs)?;
            obs.event(&Event::Info(format!(
                "{n} expert trajectories ready in {secs:.1} s"
            )));
        }
        let mut budget = self.stop_after;
        for stage in stages {
            if self.state.completed.contains(&stage) {
                continue;
            }
            let stopped = self.run_stage(stage, obs, &mut budget)?;
            if stopped {
                return Ok(());
            }
        }
        // The final model (f32) in the runtime's layout.
        self.write_f32_model("model")?;
        self.log(serde_json::json!({"event": "done"}))?;
        Ok(())
    }

    /// One stage from the saved step; returns true if `budget` ran out (a simulated kill).
    fn run_stage(
        &mut self,
        stage: Stage,
        obs: &mut dyn Observer,
        budget: &mut Option<usize>,
    ) -> Result<bool> {
        let sched = self.spec.train.schedule(stage).clone();
        let resuming = self.state.stage == Some(stage);
        if !resuming {
            self.state.stage = Some(stage);
            self.state.step = 0;
            self.state.opt_steps = [0, 0];
        }
        let ck = self.dir.join("checkpoint");
        let mut prm_opt = match stage {
            Stage::Sapp | Stage::Ppcf => Some(AdamW::new(self.trainable(&self.prm))?),
            Stage::Pgpp => None,
        };
        let mut pg_opt = match stage {
            Stage::Pgpp | Stage::Ppcf => Some(AdamW::new(self.trainable(&self.pg))?),
            Stage::Sapp => None,
        };
        if resuming && self.state.step > 0 {
            if let Some(o) = prm_opt.as_mut() {
                o.load(
                    &ck.join(safetensors_name("adam_prm")),
                    self.state.opt_steps[0],
                )?;
            }
            if let Some(o) = pg_opt.as_mut() {
                o.load(
                    &ck.join(safetensors_name("adam_pgvla")),
                    self.state.opt_steps[1],
                )?;
            }
        }
        let from = self.state.step;
        obs.event(&Event::StageStart {
            stage,
            steps: sched.steps,
            from,
        });
        self.log(serde_json::json!({"event": "stage_start", "stage": stage.name(), "from": from, "steps": sched.steps}))?;
        let t0 = Instant::now();
        let rounds = if self.offline.is_some() {
            0
        } else {
            self.spec.train.dagger_rounds
        };
        // The frozen PRM (stage 2) for progress labels and DAgger rollouts.
        let frozen_prm = if stage == Stage::Pgpp {
            Some(self.prm.snapshot()?)
        } else {
            None
        };
        if let Some(frozen) = &frozen_prm {
            if !resuming {
                // A killed labelling pass resumes from here, its labels with it.
                self.checkpoint(prm_opt.as_ref(), pg_opt.as_ref())?;
            }
            self.label_experts(frozen, resuming, obs)?;
        }
        for step in from..sched.steps {
            if let Some(b) = budget {
                if *b == 0 {
                    return Ok(true);
                }
                *b -= 1;
            }
            let mut rng = step_rng(self.spec.train.seed, stage, step);
            let lr = sched.lr_at(step);
            let ts = Instant::now();
            let metrics = match stage {
                Stage::Sapp => {
                    let (g, loss, m) = self.sapp_step(&mut rng)?;
                    let o = prm_opt.as_mut().expect("stage 1 has a PRM optimiser");
                    let info = o.step(&g, lr, sched.weight_decay, sched.clip)?;
                    with_info(m, loss, info)
                }
                Stage::Pgpp => {
                    if rounds > 0 {
                        let every = (sched.steps / (rounds + 1)).max(1);
                        if step > 0 && step % every == 0 && step / every <= rounds {
                            let r = step / every;
                            self.dagger(r, frozen_prm.as_ref().expect("stage 2"), obs)?;
                        }
                    }
                    let (g, loss, m) =
                        self.pgpp_step(&mut rng, frozen_prm.as_ref().expect("stage 2"))?;
                    let o = pg_opt.as_mut().expect("stage 2 has a PG-VLA optimiser");
                    let info = o.step(&g, lr, sched.weight_decay, sched.clip)?;
                    with_info(m, loss, info)
                }
                Stage::Ppcf => self.ppcf_step(
                    &mut rng,
                    lr,
                    &sched,
                    prm_opt.as_mut().expect("both"),
                    pg_opt.as_mut().expect("both"),
                )?,
            };
            self.state.step = step + 1;
            self.state.opt_steps = [
                prm_opt.as_ref().map_or(0, |o| o.t),
                pg_opt.as_ref().map_or(0, |o| o.t),
            ];
            let mut line = serde_json::json!({"stage": stage.name(), "step": step, "lr": lr, "seconds": ts.elapsed().as_secs_f64()});
            for (k, v) in &metrics {
                line[k] = (*v).into();
            }
            self.log(line)?;
            obs.event(&Event::Step {
                stage,
                step,
                metrics: &metrics,
            });
            let every = self.spec.train.align_every;
            if stage == Stage::Sapp && every > 0 && (step + 1) % every == 0 {
                self.log_alignment(step, obs)?;
            }
            if (step + 1) % self.spec.train.checkpoint_every == 0 || step + 1 == sched.steps {
                self.checkpoint(prm_opt.as_ref(), pg_opt.as_ref())?;
            }
        }
        let secs = t0.elapsed().as_secs_f64()
            + self.state.seconds.get(stage.name()).copied().unwrap_or(0.0);
        self.state.seconds.insert(stage.name().into(), secs);
        self.write_f32_model(&format!("after_{}", stage.name()))?;
        if self.spec.train.eval_episodes > 0 && self.offline.is_none() {
            let agent = module::agent(&self.model, &self.tok, &self.prm, &self.pg)?;
            // val_seen: what a run reports about itself must not be a number anyone tunes on
            // val_unseen with.
            let rep = eval::evaluate(
                &agent,
                Split::ValSeen,
                self.spec.train.eval_episodes,
                &mut |_| {},
            )?;
            obs.event(&Event::Info(format!(
                "after {}: val_seen ({} episodes) SR {:.1} SPL {:.1} NE {:.2}",
                stage.name(),
                rep.summary.episodes,
                rep.summary.sr,
                rep.summary.spl,
                rep.summary.ne
            )));
            write_json(&self.dir.join(format!("eval_{}.json", stage.name())), &rep)?;
            self.log(serde_json::json!({"event": "eval", "stage": stage.name(), "sr": rep.summary.sr, "spl": rep.summary.spl, "ne": rep.summary.ne}))?;
        }
        self.state.completed.push(stage);
        self.state.stage = None;
        self.state.step = 0;
        self.checkpoint(None, None)?;
        self.log(
            serde_json::json!({"event": "stage_end", "stage": stage.name(), "seconds": secs}),
        )?;
        obs.event(&Event::StageEnd {
            stage,
            seconds: secs,
        });
        Ok(false)
    }

    /// Logs the PRM's progress alignment on val_seen expert trajectories (stage 1's track).
    fn log_alignment(&mut self, step: usize, obs: &mut dyn Observer) -> Result<()> {
        let agent = module::agent(&self.model, &self.tok, &self.prm, &self.pg)?;
        let a = eval::alignment(&agent, Split::ValSeen, self.spec.train.align_episodes)?;
        obs.event(&Event::Info(format!(
            "SAPP step {}: val_seen alignment inside {:.1}%, Spearman {:.2}, |k_hat - k_true| \
             {:.2}, k_hat/L {:.2} (truth {:.2})",
            step + 1,
            a.inside_share,
            a.spearman,
            a.mean_abs_error_tokens,
            a.mean_khat_frac,
            a.mean_ktrue_frac
        )));
        self.log(
            serde_json::json!({"event": "alignment", "stage": "sapp", "step": step,
            "split": "val_seen", "samples": a.samples, "inside": a.inside_share,
            "spearman": a.spearman, "pearson": a.correlation, "mae": a.mean_abs_error_tokens,
            "khat_frac": a.mean_khat_frac, "ktrue_frac": a.mean_ktrue_frac,
            "prefix_share": a.prefix_share}),
        )
    }

    /// One stage-1 step's gradients, loss and metrics: `episodes_per_step` episodes drawn in
    /// order, each with `steps_per_episode` points; the loss (divided by the step's points) of
    /// `shards` batched parts back-propagated at once (`stages::grads_in_parallel`).
    fn sapp_step(&mut self, rng: &mut ChaCha8Rng) -> Result<(GradStore, f64, Metrics)> {
        let numeric = self.model.progress == ProgressKind::Numeric;
        let mono = self.spec.train.variant.mono();
        let mut picks = Vec::new();
        for _ in 0..self.spec.train.episodes_per_step {
            let i = rng.random_range(0..self.base_len());
            let len = self.base(i)?.len();
            let steps = self.pick_steps(rng, len);
            picks.push((self.base(i)?.clone(), steps));
        }
        let n = picks.iter().map(|(_, s)| s.len()).sum::<usize>().max(1) as f64;
        let ctx = self.ctx();
        let prm = &self.prm.vlm;
        // One batched pass per shard (`stages::sapp_batch`, `stages::numeric_batch`), the
        // shards at once.
        let sizes: Vec<usize> = picks.iter().map(|(_, s)| s.len()).collect();
        let parts = stages::balance(&sizes, self.spec.train.shards);
        let (grads, loss, m) = stages::grads_in_parallel(&parts, |part| {
            let sub: Vec<(&Trajectory, Vec<usize>)> = part
                .iter()
                .map(|&i| (&picks[i].0, picks[i].1.clone()))
                .collect();
            if numeric {
                stages::numeric_batch(prm, &sub, &ctx, n)
            } else {
                stages::sapp_batch(prm, &sub, &ctx, mono, n)
            }
        })?;
        Ok((grads, loss, per_sample(m)))
    }

    /// One stage-2 step's gradients, loss and metrics.
    fn pgpp_step(
        &mut self,
        rng: &mut ChaCha8Rng,
        frozen: &pthink_runtime::Vlm,
    ) -> Result<(GradStore, f64, Metrics)> {
        if self.spec.train.batch_trajectories > 0 {
            return self.pgpp_batch_step(rng, frozen);
        }
        let (loss, m) = self.pgpp_unbatched(rng, frozen)?;
        Ok((loss.backward()?, loss.to_scalar::<f32>()? as f64, m))
    }

    /// Stage 2 one trajectory at a time: `episodes_per_step` x `steps_per_episode` points.
    fn pgpp_unbatched(
        &mut self,
        rng: &mut ChaCha8Rng,
        frozen: &pthink_runtime::Vlm,
    ) -> Result<(Tensor, Metrics)> {
        let aux = self.spec.train.variant == Variant::InstructionReasoning;
        let mut losses = Vec::new();
        let mut metrics = Metrics::new();
        for _ in 0..self.spec.train.episodes_per_step {
            let i = self.draw_trajectory(rng);
            let len = self.stage2_trajectory(i)?.len();
            let steps = self.pick_steps(rng, len);
            let traj = self.labelled(i, &steps, frozen)?;
            let ctx = self.ctx();
            let (l, m) = stages::pgpp(&self.pg.vlm, &traj, &steps, &ctx)?;
            losses.push(l);
            merge(&mut metrics, m);
            if aux {
                let (a, mut m) = stages::instruction_reasoning(&self.pg.vlm, &traj, &ctx)?;
                losses.push((a * (self.spec.train.aux_weight * steps.len() as f64))?);
                // Once per decision point: a mean over them after `finish`.
                m.values_mut().for_each(|v| *v *= steps.len() as f64);
                merge(&mut metrics, m);
            }
        }
        finish(losses, metrics)
    }

    /// Times `steps` optimiser steps of stage 2 on each path from a fresh start (trajectories
    /// rolled out, and features computed, as a real run does on first use); the run's weights
    /// are left as the last path's steps made them.
    pub fn bench_pgpp(&mut self, steps: usize) -> Result<PgppBench> {
        let frozen = self.prm.snapshot()?;
        let saved = self.spec.train.clone();
        // The expert data is made once, before either path is timed (a run does the same).
        let time = |t: &mut Trainer| -> Result<(f64, f64)> {
            t.experts.clear();
            t.prepare_experts()?;
            let sched = t.spec.train.pgpp.clone();
            let mut opt = AdamW::new(t.trainable(&t.pg))?;
            let t0 = Instant::now();
            let mut points = 0.0;
            for s in 0..steps {
                let mut rng = step_rng(t.spec.train.seed, Stage::Pgpp, s);
                let (g, _, m) = t.pgpp_step(&mut rng, &frozen)?;
                opt.step(&g, sched.lr_at(s), sched.weight_decay, sched.clip)?;
                points += m.get("samples").copied().unwrap_or(0.0);
            }
            Ok((points, t0.elapsed().as_secs_f64()))
        };
        // Before: 2 trajectories x 4 decision points a step, tower trained, frames re-encoded.
        self.spec.train.train_vision = true;
        self.spec.train.batch_trajectories = 0;
        self.spec.train.episodes_per_step = 2;
        self.spec.train.steps_per_episode = 4;
        let before = time(self)?;
        self.spec.train = saved;
        self.spec.train.train_vision = false;
        if self.spec.train.batch_trajectories == 0 {
            self.spec.train.batch_trajectories = 16;
        }
        let after = time(self)?;
        let (bp, ap) = (before.0 / before.1, after.0 / after.1);
        Ok(PgppBench {
            steps,
            threads: crate::parallel::threads(),
            before_points: before.0,
            before_seconds: before.1,
            before_points_per_second: bp,
            after_points: after.0,
            after_seconds: after.1,
            after_points_per_second: ap,
            speedup: ap / bp,
        })
    }

    /// A batched PGPP step: `batch_trajectories` trajectories drawn from the expert data and the
    /// DAgger pool, every decision point of each (`stages::pgpp_batch`).
    fn pgpp_batch_step(
        &mut self,
        rng: &mut ChaCha8Rng,
        frozen: &pthink_runtime::Vlm,
    ) -> Result<(GradStore, f64, Metrics)> {
        let mut picked = Vec::new();
        let idx: Vec<usize> = (0..self.spec.train.batch_trajectories)
            .map(|_| self.draw_trajectory(rng))
            .collect();
        self.label_many(&idx, frozen)?;
        for i in idx {
            let steps: Vec<usize> = (0..self.stage2_trajectory(i)?.len()).collect();
            let traj = self.labelled(i, &steps, frozen)?;
            picked.push((traj, steps));
        }
        let items: Vec<(&Trajectory, Vec<usize>)> =
            picked.iter().map(|(t, s)| (t, s.clone())).collect();
        let ctx = self.ctx();
        let (grads, loss, m) = stages::pgpp_sharded(
            &self.pg.vlm,
            &items,
            &ctx,
            self.spec.train.inflection_weight,
            (self.spec.train.variant == Variant::InstructionReasoning)
                .then_some(self.spec.train.aux_weight),
            self.spec.train.shards,
        )?;
        Ok((grads, loss, per_sample(m)))
    }

    /// A stage-2 trajectory index ([`Self::stage2_trajectory`]): uniform over the expert data
    /// and the pool, or from the pool with probability `dagger_share` once it holds any.
    fn draw_trajectory(&self, rng: &mut ChaCha8Rng) -> usize {
        let (n, p) = (self.base_len(), self.pool.len());
        let share = self.spec.train.dagger_share;
        if share > 0.0 && p > 0 && n > 0 {
            if rng.random_bool(share.min(1.0)) {
                n + rng.random_range(0..p)
            } else {
                rng.random_range(0..n)
            }
        } else {
            rng.random_range(0..n + p)
        }
    }

    /// Stage 2's trajectory `i`: the expert (or offline) data first, then the DAgger pool.
    fn stage2_trajectory(&mut self, i: usize) -> Result<&mut Trajectory> {
        let n = self.base_len();
        if i < n {
            self.base(i)
        } else {
            Ok(&mut self.pool[i - n])
        }
    }

    /// Those of stage 2's trajectories `idx` with a decision point that has no progress yet.
    fn unlabelled(&mut self, idx: impl IntoIterator<Item = usize>) -> Result<Vec<usize>> {
        let mut out = Vec::new();
        for i in idx {
            if self
                .stage2_trajectory(i)?
                .progress
                .iter()
                .any(Option::is_none)
            {
                out.push(i);
            }
        }
        Ok(out)
    }

    /// Labels every decision point of stage 2's trajectories `idx` that has no progress yet,
    /// in batched passes (`stages::label_progress_batch`); the labels stay with them.
    fn label_many(&mut self, idx: &[usize], frozen: &pthink_runtime::Vlm) -> Result<()> {
        let mut need = self.unlabelled(idx.iter().copied())?;
        need.sort_unstable();
        need.dedup();
        if need.is_empty() {
            return Ok(());
        }
        let mut copies = Vec::with_capacity(need.len());
        for &i in &need {
            copies.push(self.stage2_trajectory(i)?.clone());
        }
        {
            let ctx = self.ctx();
            let mut refs: Vec<&mut Trajectory> = copies.iter_mut().collect();
            stages::label_progress_batch(frozen, &mut refs, &ctx, LABEL_BATCH)?;
        }
        for (i, c) in need.into_iter().zip(copies) {
            self.stage2_trajectory(i)?.progress = c.progress;
        }
        Ok(())
    }

    /// A copy of stage 2's trajectory `i` with the frozen PRM's progress at `steps`; the
    /// labels are kept with the trajectory (the PRM does not change in this stage).
    fn labelled(
        &mut self,
        i: usize,
        steps: &[usize],
        frozen: &pthink_runtime::Vlm,
    ) -> Result<Trajectory> {
        let mut traj = self.stage2_trajectory(i)?.clone();
        {
            let ctx = self.ctx();
            stages::label_progress(frozen, &mut traj, steps, &ctx)?;
        }
        self.stage2_trajectory(i)?.progress = traj.progress.clone();
        Ok(traj)
    }

    /// DAgger round `r`: roll out the current policy mixed with the expert (beta^r) on
    /// training episodes, labelled by the expert; the trajectories join the pool.
    fn dagger(
        &mut self,
        r: usize,
        frozen_prm: &pthink_runtime::Vlm,
        obs: &mut dyn Observer,
    ) -> Result<()> {
        let c = &self.spec.train;
        let beta = c.dagger_beta.powi(r as i32);
        let n = c.dagger_episodes;
        obs.event(&Event::Info(format!(
            "DAgger round {r}: {n} rollouts, beta {beta:.3}"
        )));
        let agent = module::agent_of(
            &self.model,
            &self.tok,
            frozen_prm.clone(),
            self.pg.snapshot()?,
        )?;
        let mut rng = step_rng(c.seed ^ 0xDA66E5, Stage::Pgpp, r);
        let t0 = Instant::now();
        // Which episodes, their step caps and each rollout's own generator, drawn up front so
        // that the rollouts can run on both cores and still give the same pool.
        let mut picks = Vec::with_capacity(n);
        for _ in 0..n {
            let i = rng.random_range(0..self.train.episodes.len());
            let max = (3 * self.base(i)?.len()).max(10);
            picks.push((i, max, rng.random::<u64>()));
        }
        // A rollout that ends before its first decision adds nothing to the pool.
        let rolled: Vec<(usize, Trajectory)> = self
            .rollouts(&picks, Some((&agent, beta)))?
            .into_iter()
            .filter(|(_, t)| !t.is_empty())
            .collect();
        let added = rolled.len();
        for (i, t) in rolled {
            self.state.pool.push(TrajectoryRecord::of(&t, i));
            self.pool.push(t);
        }
        self.log(serde_json::json!({"event": "dagger", "round": r, "beta": beta, "added": added, "pool": self.pool.len(), "seconds": t0.elapsed().as_secs_f64()}))?;
        Ok(())
    }

    fn ppcf_step(
        &mut self,
        rng: &mut ChaCha8Rng,
        lr: f64,
        sched: &crate::config::Schedule,
        prm_opt: &mut AdamW,
        pg_opt: &mut AdamW,
    ) -> Result<Metrics> {
        let c = self.spec.train.clone();
        let prm_s = self.prm.snapshot()?;
        let pg_s = self.pg.snapshot()?;
        // A state distribution the policy visits: a greedy rollout of the current agent.
        let traj = if self.offline.is_some() {
            let i = rng.random_range(0..self.base_len());
            self.base(i)?.clone()
        } else {
            let agent = module::agent_of(&self.model, &self.tok, prm_s.clone(), pg_s.clone())?;
            let i = rng.random_range(0..self.train.episodes.len());
            let ep = self.train.episodes[i].clone();
            let max = (2 * self.base(i)?.len()).max(10);
            let train = self.train.clone();
            let mut runner = Runner::new(&train, self.camera());
            let mut rr = ChaCha8Rng::seed_from_u64(rng.random());
            data::rollout(
                &mut runner,
                &ep,
                &self.tok,
                self.model.chunk,
                self.model.chunk,
                max,
                Driver::Mixed {
                    agent: &agent,
                    beta: 0.0,
                    rng: &mut rr,
                },
            )?
        };
        let mut traj = traj;
        self.features(&mut [&mut traj])?;
        let states: Vec<usize> = {
            let all: Vec<usize> = (0..traj.len()).collect();
            let mut v: Vec<usize> = all
                .choose_multiple(rng, c.ppcf_states.min(traj.len()))
                .copied()
                .collect();
            v.sort_unstable();
            v
        };
        let mut sampler = Sampler::new(rng.random(), c.temperature, 1.0);
        let ctx = self.ctx();
        let length_reward = c.variant.length_reward();
        let mut groups = Vec::new();
        let mut m = Metrics::new();
        for &t in &states {
            let g =
                stages::ppcf_sample(&prm_s, &pg_s, &traj, t, &ctx, &mut sampler, length_reward)?;
            let n = g.rewards.len() as f64;
            *m.entry("reward".into()).or_insert(0.0) +=
                g.rewards.iter().map(|&x| x as f64).sum::<f64>() / n;
            let expert: Vec<u32> = traj.labels[t]
                .iter()
                .map(|&i| ctx.tok.special.action[i])
                .collect();
            *m.entry("r_act".into()).or_insert(0.0) += g
                .chunks
                .iter()
                .map(|ch| crate::losses::r_act(ch, &expert) as f64)
                .sum::<f64>()
                / n;
            *m.entry("r_fmt".into()).or_insert(0.0) += g
                .chunks
                .iter()
                .map(|ch| crate::losses::r_fmt(ch, &ctx.tok.special.action, ctx.model.chunk) as f64)
                .sum::<f64>()
                / n;
            *m.entry("progress_len".into()).or_insert(0.0) +=
                g.hypotheses.iter().map(|h| h.0.len() as f64).sum::<f64>() / n;
            *m.entry("samples".into()).or_insert(0.0) += 1.0;
            if g.advantages.iter().any(|a| a.abs() > 1e-6) {
                groups.push(g);
            }
        }
        let mut old: Vec<Option<Vec<f32>>> = vec![None; groups.len()];
        let mut last_loss = 0.0;
        let mut clipped = 0usize;
        let mut count = 0usize;
        for _epoch in 0..c.ppcf_epochs {
            if groups.is_empty() {
                break;
            }
            let mut terms = Vec::new();
            for (gi, g) in groups.iter().enumerate() {
                let lp = stages::ppcf_logprobs(&self.prm.vlm, &self.pg.vlm, &traj, g, &ctx)?;
                let vals: Vec<f32> = lp.to_vec1()?;
                let base = old[gi].get_or_insert_with(|| vals.clone()).clone();
                for (a, b) in vals.iter().zip(&base) {
                    let rho = (a - b).exp() as f64;
                    clipped += (rho < 1.0 - c.clip_eps || rho > 1.0 + c.clip_eps) as usize;
                    count += 1;
                }
                let ratio = (lp - Tensor::from_vec(base, vals.len(), &candle_core::Device::Cpu)?)?;
                terms.push(crate::losses::surrogate(&ratio, &g.advantages, c.clip_eps)?);
            }
            let loss = (Tensor::stack(&terms, 0)?.sum_all()? / terms.len() as f64)?;
            last_loss = loss.to_scalar::<f32>()? as f64;
            let grads = loss.backward()?;
            prm_opt.step(&grads, lr, sched.weight_decay, sched.clip)?;
            pg_opt.step(&grads, lr, sched.weight_decay, sched.clip)?;
        }
        let s = m.get("samples").copied().unwrap_or(1.0).max(1.0);
        for (k, v) in m.iter_mut() {
            if k != "samples" {
                *v /= s;
            }
        }
        m.insert("loss".into(), last_loss);
        m.insert("groups_used".into(), groups.len() as f64);
        m.insert(
            "clip_frac".into(),
            if count > 0 {
                clipped as f64 / count as f64
            } else {
                0.0
            },
        );
        Ok(m)
    }
}

/// Mean loss over the samples, and per-sample means of the metrics.
fn finish(losses: Vec<Tensor>, m: Metrics) -> Result<(Tensor, Metrics)> {
    let n = m.get("samples").copied().unwrap_or(1.0).max(1.0);
    let loss = (Tensor::stack(&losses, 0)?.sum_all()? / n)?;
    Ok((loss, per_sample(m)))
}

/// Metrics summed over samples as per-sample means (the counts `samples` and `anchor_*` stay).
fn per_sample(mut m: Metrics) -> Metrics {
    let n = m.get("samples").copied().unwrap_or(1.0).max(1.0);
    for (k, v) in m.iter_mut() {
        if k != "samples" && !k.starts_with("anchor") {
            *v /= n;
        }
    }
    m
}

fn with_info(mut m: Metrics, loss: f64, info: crate::optim::StepInfo) -> Metrics {
    m.insert("loss".into(), loss);
    m.insert("grad_norm".into(), info.grad_norm);
    if info.missing > 0 {
        m.insert("vars_without_grad".into(), info.missing as f64);
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `state.json` keeps its pretty layout, with each DAgger record on one line, and reads
    /// back as the same state.
    #[test]
    fn the_pool_is_written_one_record_a_line_and_reads_back() {
        let record = |i: usize| TrajectoryRecord {
            episode_index: i,
            actions: vec!["forward_25".into(), "left_15".into(), "stop".into()],
            decisions: vec![0, 3],
            labels: vec![vec![1, 2, 3], vec![4, 5, 0]],
            progress: vec![Some(vec![7, 9]), None],
        };
        let state = RunState {
            step: 12,
            pool: vec![record(3), record(8)],
            log_bytes: Some(99),
            ..RunState::default()
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state.json");
        write_json(&path, &state).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        let whole_records = lines
            .iter()
            .filter(|l| l.contains("episode_index") && l.contains("progress"))
            .count();
        assert_eq!(whole_records, 2, "{text}");
        assert!(lines.iter().any(|l| l.trim() == "\"step\": 12,"), "{text}");
        assert!(
            text.contains(r#"{"episode_index":8,"actions":["forward_25","left_15","stop"]"#),
            "{text}"
        );
        let back: RunState = read_json(&path).unwrap();
        assert_eq!(
            serde_json::to_value(&back).unwrap(),
            serde_json::to_value(&state).unwrap()
        );
        assert_eq!(back.pool.len(), 2);
        assert_eq!(back.pool[1].progress, vec![Some(vec![7, 9]), None]);
    }
}
