//! The agent loop: frame -> each model's ViT once (frame cache) -> PRM: extend the KV cache
//! with the new frame, decode the progress (speculative) -> PG-VLA: extend its cache, append
//! progress + actions marker, decode exactly K actions under the grammar -> roll both caches
//! back to the frame checkpoint -> StepOutput.

use crate::cache::{FrameCache, KvCache};
use crate::config::{numeric_progress_text, HistoryMode, ModelConfig, ProgressKind};
use crate::decode::{decode_actions, decode_progress, DecodedAction, ProgressQuery};
use crate::error::{Result, RuntimeError};
use crate::history::history_frames;
use crate::model::{Mode, Piece, Vlm};
use crate::model_dir::{ModelDir, Module};
use crate::prompt;
use crate::tokenizer::{Tokenizer, ACTIONS, ACTION_NAMES};
use crate::weights::{io, Loader, Precision, Store};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use web_time::Instant;

/// Per-step settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentOptions {
    /// Actions executed per call (E, 1..=K).
    pub executed: usize,
    /// Verify the instruction as a draft for the progress text (same output as greedy).
    pub speculative: bool,
    /// Encode each frame once and extend the KV caches (false: recompute everything per call).
    pub cache: bool,
    /// Break two-cycles of turns. Greedy decoding from the same view picks the same chunk, so
    /// an agent that turns one way and then straight back (only turns in both calls, to
    /// opposite sides) is back where the loop started and would repeat it to the step limit.
    /// With this on, the first action after such a pair may not turn to the older call's side:
    /// the most probable of the other actions is taken instead. Off by default.
    #[serde(default)]
    pub break_cycles: bool,
    /// Back off a wall. Forward moves stop at contact, so an agent that drives into a wall
    /// sees the same frame again and greedy decoding drives on to the step limit. With this
    /// on, when a call executed only forward moves and the next frame is the same, bit for
    /// bit, as that call's, the next call's first action may not move forward. Off by default.
    #[serde(default)]
    pub unstick: bool,
}

impl Default for AgentOptions {
    fn default() -> Self {
        AgentOptions {
            executed: 3,
            speculative: true,
            cache: true,
            break_cycles: false,
            unstick: false,
        }
    }
}

/// An action chosen by the agent.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChosenAction {
    /// Index among the 10 actions (the simulator's order).
    pub index: usize,
    pub name: String,
    /// Probability among the 10 actions.
    pub prob: f32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    pub text: String,
    /// Progress length in tokens.
    pub tokens: usize,
    /// The progress token ids (not part of the HTTP API).
    #[serde(skip)]
    pub ids: Vec<u32>,
}

/// Where one decision's time went, by phase, and the sizes that set each phase's floor.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Timings {
    /// Both modules' new frames through their vision tower and projector.
    pub vision_ms: f64,
    /// The PRM: `prm_prefill_ms + prm_decode_ms`.
    pub prm_ms: f64,
    /// The PG-VLA: `pgvla_prefill_ms + pgvla_decode_ms`.
    pub pgvla_ms: f64,
    pub total_ms: f64,
    /// Of `vision_ms`, the projectors.
    #[serde(default)]
    pub projector_ms: f64,
    /// The PRM's prompt (instruction, frames) into its cache.
    #[serde(default)]
    pub prm_prefill_ms: f64,
    /// The PRM's progress, from its marker on.
    #[serde(default)]
    pub prm_decode_ms: f64,
    /// The PG-VLA's prompt (instruction, frames) into its cache.
    #[serde(default)]
    pub pgvla_prefill_ms: f64,
    /// The PG-VLA's suffix (progress, actions marker) and its K action tokens.
    #[serde(default)]
    pub pgvla_decode_ms: f64,
    /// Tokens fed in each phase (the size of its cost; decode phases count every pass's).
    #[serde(default)]
    pub prm_prefill_tokens: usize,
    #[serde(default)]
    pub prm_decode_tokens: usize,
    #[serde(default)]
    pub pgvla_prefill_tokens: usize,
    #[serde(default)]
    pub pgvla_decode_tokens: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepOutput {
    /// The actions to execute now (the first E of the chunk).
    pub actions: Vec<ChosenAction>,
    /// The whole predicted chunk (K actions).
    pub chunk: Vec<ChosenAction>,
    pub progress: Progress,
    pub timings: Timings,
}

/// Both modules and their tokenizer. Cloning is cheap: the weights are shared.
#[derive(Clone, Debug)]
pub struct Agent {
    pub config: ModelConfig,
    pub tokenizer: Tokenizer,
    pub prm: Vlm,
    pub pgvla: Vlm,
    pub precision: Precision,
    pub options: AgentOptions,
}

impl Agent {
    /// Loads a model directory ([`ModelDir`]: config, tokenizer, both modules at `precision`)
    /// to run on the CPU.
    pub fn load(dir: &Path, precision: Precision) -> Result<Agent> {
        Agent::load_on(dir, precision, &Device::Cpu)
    }

    /// [`Agent::load`] onto `device` ([`crate::device::parse`]).
    pub fn load_on(dir: &Path, precision: Precision, device: &Device) -> Result<Agent> {
        let d = ModelDir::at(dir);
        let cfg = d.read(ModelDir::CONFIG)?;
        let tok = d.read(ModelDir::TOKENIZER)?;
        let prm = d.read_weights(Module::Prm, precision)?;
        let pg = d.read_weights(Module::PgVla, precision)?;
        let name = |p: PathBuf| p.display().to_string();
        Agent::parse(
            (&name(d.config_path()), &cfg),
            (&name(d.tokenizer_path()), &tok),
            (&name(d.weights_path(Module::Prm, precision)), &prm),
            (&name(d.weights_path(Module::PgVla, precision)), &pg),
            precision,
            device,
        )
    }

    /// Builds an agent from file contents (the browser fetches them); each pair is
    /// (name for errors, bytes).
    pub fn from_bytes(
        config: (&str, &[u8]),
        tokenizer: (&str, &[u8]),
        prm: (&str, &[u8]),
        pgvla: (&str, &[u8]),
        precision: Precision,
    ) -> Result<Agent> {
        Agent::parse(config, tokenizer, prm, pgvla, precision, &Device::Cpu)
    }

    fn parse(
        config: (&str, &[u8]),
        tokenizer: (&str, &[u8]),
        prm: (&str, &[u8]),
        pgvla: (&str, &[u8]),
        precision: Precision,
        device: &Device,
    ) -> Result<Agent> {
        let cfg: ModelConfig =
            serde_json::from_slice(config.1).map_err(|e| RuntimeError::File {
                path: config.0.to_string(),
                message: format!("invalid model config: {e}"),
            })?;
        cfg.validate()?;
        let tok = Tokenizer::from_bytes(tokenizer.0, tokenizer.1)?;
        let upcast = precision == Precision::Int8;
        let prm_store = io::deserialize(prm.0, prm.1, upcast)?;
        let pg_store = io::deserialize(pgvla.0, pgvla.1, upcast)?;
        Agent::from_stores(cfg, tok, &prm_store, &pg_store, precision, device)
    }

    /// Builds an agent on `device` from weight stores already in memory (a benchmark's
    /// random weights).
    pub fn from_stores(
        cfg: ModelConfig,
        tok: Tokenizer,
        prm: &Store,
        pgvla: &Store,
        precision: Precision,
        device: &Device,
    ) -> Result<Agent> {
        cfg.validate()?;
        let prm = Vlm::load(
            &cfg.prm,
            &Loader::on(prm, device),
            cfg.max_sequence(Module::Prm),
        )?;
        let pgvla = Vlm::load(
            &cfg.pgvla,
            &Loader::on(pgvla, device),
            cfg.max_sequence(Module::PgVla),
        )?;
        Agent::new(cfg, tok, prm, pgvla, precision)
    }

    /// An agent from models already built (the trainer's).
    pub fn new(
        config: ModelConfig,
        tokenizer: Tokenizer,
        prm: Vlm,
        pgvla: Vlm,
        precision: Precision,
    ) -> Result<Agent> {
        let (a, b) = (config.prm.llm.vocab_size, config.pgvla.llm.vocab_size);
        let t = tokenizer.vocab_size();
        if a != b {
            return Err(RuntimeError::TokenizerMismatch(format!(
                "the PRM has a vocabulary of {a} tokens, the PG-VLA of {b}"
            )));
        }
        if t > a {
            return Err(RuntimeError::TokenizerMismatch(format!(
                "tokenizer.json has {t} tokens but the models' vocabulary is {a}"
            )));
        }
        Ok(Agent {
            config,
            tokenizer,
            prm,
            pgvla,
            precision,
            options: AgentOptions::default(),
        })
    }

    /// Starts an episode. Errors on an empty or over-long instruction.
    /// The instruction's token ids, or why this model cannot take it (blank, or longer than
    /// its `max_instruction_tokens`).
    pub fn instruction_tokens(&self, instruction: &str) -> Result<Vec<u32>> {
        if instruction.trim().is_empty() {
            return Err(RuntimeError::Instruction("empty instruction".into()));
        }
        let ids = self.tokenizer.encode(instruction)?;
        if ids.len() > self.config.max_instruction_tokens {
            return Err(RuntimeError::Instruction(format!(
                "{} tokens is longer than the {} this model accepts",
                ids.len(),
                self.config.max_instruction_tokens
            )));
        }
        Ok(ids)
    }

    pub fn start(self: &Arc<Self>, instruction: &str) -> Result<Episode> {
        let ids = self.instruction_tokens(instruction)?;
        if !(1..=self.config.chunk).contains(&self.options.executed) {
            return Err(RuntimeError::Invalid(format!(
                "executed actions per call must be 1..={}, got {}",
                self.config.chunk, self.options.executed
            )));
        }
        let prefix = prompt::prefix(&self.tokenizer.special, &ids);
        Ok(Episode {
            agent: self.clone(),
            prm: ModuleState::new(&self.prm, &prefix, self.config.max_sequence(Module::Prm))?,
            pgvla: ModuleState::new(
                &self.pgvla,
                &prefix,
                self.config.max_sequence(Module::PgVla),
            )?,
            instruction: ids,
            pixels: Vec::new(),
            steps: 0,
            turns: [None, None],
            blocked: None,
        })
    }

    /// Frame size the models expect (square).
    pub fn image_size(&self) -> usize {
        self.config.prm.vision.image_size
    }
}

/// One model's per-episode state: its KV cache (prefix, then the frames of the window) and
/// its frame-embedding cache.
#[derive(Debug)]
struct ModuleState {
    cache: KvCache,
    frames: FrameCache,
    prefix: Vec<u32>,
    /// Cache length after the prefix.
    prefix_len: usize,
    /// Frames now in the cache, in order.
    in_cache: Vec<Option<usize>>,
}

impl ModuleState {
    fn new(vlm: &Vlm, prefix: &[u32], capacity: usize) -> Result<ModuleState> {
        Ok(ModuleState {
            cache: KvCache::on(&vlm.config().llm, capacity, vlm.device())?,
            frames: FrameCache::default(),
            prefix: prefix.to_vec(),
            prefix_len: 0,
            in_cache: Vec::new(),
        })
    }

    /// Brings the cache to prefix + `history` frames; returns the frame checkpoint. Only what
    /// is new is prefilled: the prefix once, then appended frames; a window shift re-prefills
    /// the kept frames from the frame cache.
    fn sync(
        &mut self,
        vlm: &Vlm,
        history: &[Option<usize>],
        image: u32,
        black: &Tensor,
        reuse: bool,
    ) -> Result<(usize, usize)> {
        let mut fed = 0;
        if !reuse || self.prefix_len == 0 {
            self.cache.truncate(0);
            vlm.forward(
                &[Piece::Tokens(&self.prefix)],
                Some(&mut self.cache),
                Mode::Infer,
            )?;
            self.prefix_len = self.cache.len();
            fed += self.prefix_len;
            self.in_cache.clear();
        }
        // What the cache already holds is reused when it is a prefix of this call's history.
        let keep = if reuse && history.starts_with(&self.in_cache) {
            self.in_cache.len()
        } else {
            0
        };
        if keep == 0 {
            self.cache.truncate(self.prefix_len);
            self.in_cache.clear();
        }
        let new = &history[keep..];
        if !new.is_empty() {
            let frames = new
                .iter()
                .map(|f| match f {
                    Some(i) => self
                        .frames
                        .get(*i)
                        .ok_or_else(|| RuntimeError::Invalid(format!("frame {i} not encoded"))),
                    None => Ok(black),
                })
                .collect::<Result<Vec<_>>>()?;
            let marker = [image];
            let pieces = prompt::frame_pieces(&marker, frames);
            let before = self.cache.len();
            vlm.forward(&pieces, Some(&mut self.cache), Mode::Infer)?;
            fed += self.cache.len() - before;
            self.in_cache.extend_from_slice(new);
        }
        Ok((self.cache.len(), fed))
    }
}

/// One episode in progress. It owns its caches and shares the agent.
#[derive(Debug)]
pub struct Episode {
    agent: Arc<Agent>,
    prm: ModuleState,
    pgvla: ModuleState,
    instruction: Vec<u32>,
    /// Preprocessed frames, kept for the sampled mode (which re-encodes every call).
    pixels: Vec<Tensor>,
    steps: usize,
    /// The turn side of the last two calls' executed actions, oldest first (`turn_side`).
    turns: [Option<Side>; 2],
    /// After a call that executed only forward moves: a hash of that call's frame (its bytes
    /// and size), which the next frame matches when none of the moves got anywhere.
    blocked: Option<u64>,
}

/// The side an action turns to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Side {
    Left,
    Right,
}

/// `Some(side)` when every one of `actions` (indices into [`ACTIONS`]) turns to that
/// side; `None` for an empty list, a forward move, a stop or a mix of sides.
fn turn_side(actions: &[usize]) -> Option<Side> {
    let side = |i: usize| match ACTIONS.get(i).map(|a| a.turn_deg) {
        Some(d) if d > 0.0 => Some(Side::Left),
        Some(d) if d < 0.0 => Some(Side::Right),
        _ => None,
    };
    let first = side(*actions.first()?)?;
    actions
        .iter()
        .all(|&i| side(i) == Some(first))
        .then_some(first)
}

/// The actions the first of a chunk may not be under `break_cycles`: after two calls that
/// turned to opposite sides, every action that turns to the older call's side.
fn cycle_breaking_mask(turns: &[Option<Side>; 2]) -> Vec<usize> {
    match turns {
        [Some(a), Some(b)] if a != b => (0..ACTION_NAMES.len())
            .filter(|&i| turn_side(&[i]) == Some(*a))
            .collect(),
        _ => Vec::new(),
    }
}

/// Whether every one of `actions` (indices into [`ACTIONS`]) moves forward; false for none.
fn all_forward(actions: &[usize]) -> bool {
    !actions.is_empty()
        && actions
            .iter()
            .all(|&i| ACTIONS.get(i).is_some_and(|a| a.forward_m > 0.0))
}

/// The actions that move forward: what `unstick` forbids against a wall.
fn forward_mask() -> Vec<usize> {
    (0..ACTIONS.len()).filter(|&i| all_forward(&[i])).collect()
}

/// A hash of a frame's bytes and size (deterministic: the std hasher with fixed keys).
fn frame_hash(rgb: &[u8], width: usize, height: usize) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::hash::DefaultHasher::new();
    (width, height).hash(&mut h);
    rgb.hash(&mut h);
    h.finish()
}

/// `[1, 3, size, size]` in [-1, 1] from RGB bytes (bilinear resize when sizes differ).
pub fn preprocess(rgb: &[u8], width: usize, height: usize, size: usize) -> Result<Tensor> {
    if width == 0 || height == 0 || width > 8192 || height > 8192 {
        return Err(RuntimeError::Frame(format!(
            "{width}x{height} is not a usable frame size"
        )));
    }
    if rgb.len() != width * height * 3 {
        return Err(RuntimeError::Frame(format!(
            "{width}x{height} RGB needs {} bytes, got {}",
            width * height * 3,
            rgb.len()
        )));
    }
    let mut out = vec![0f32; 3 * size * size];
    for y in 0..size {
        let fy =
            ((y as f32 + 0.5) * height as f32 / size as f32 - 0.5).clamp(0.0, (height - 1) as f32);
        let (y0, ty) = (fy.floor() as usize, fy.fract());
        let y1 = (y0 + 1).min(height - 1);
        for x in 0..size {
            let fx = ((x as f32 + 0.5) * width as f32 / size as f32 - 0.5)
                .clamp(0.0, (width - 1) as f32);
            let (x0, tx) = (fx.floor() as usize, fx.fract());
            let x1 = (x0 + 1).min(width - 1);
            for c in 0..3 {
                let p = |xx: usize, yy: usize| rgb[(yy * width + xx) * 3 + c] as f32;
                let v = p(x0, y0) * (1.0 - tx) * (1.0 - ty)
                    + p(x1, y0) * tx * (1.0 - ty)
                    + p(x0, y1) * (1.0 - tx) * ty
                    + p(x1, y1) * tx * ty;
                out[c * size * size + y * size + x] = v / 127.5 - 1.0;
            }
        }
    }
    Ok(Tensor::from_vec(out, (1, 3, size, size), &Device::Cpu)?)
}

impl Episode {
    /// Decision points so far.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// KV-cache bytes held by this episode (both models).
    pub fn cache_bytes(&self) -> usize {
        self.prm.cache.bytes() + self.pgvla.cache.bytes()
    }

    /// One decision: the next actions for this frame (RGB, `height x width x 3`).
    pub fn step(&mut self, rgb: &[u8], width: usize, height: usize) -> Result<StepOutput> {
        self.decide(rgb, width, height, None)
    }

    /// [`Episode::step`] with the progress given by the caller (token ids, a prefix of the
    /// instruction or any text the tokenizer makes) instead of the PRM's: an oracle, or a
    /// progress module that runs elsewhere. The PRM still runs and sees the frame, so that
    /// later steps may go back to it; its own text is not used. Errors when this model's
    /// policy reads no progress, or on ids outside the vocabulary or longer than
    /// `max_progress_tokens`.
    pub fn step_with_progress(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
        progress: &[u32],
    ) -> Result<StepOutput> {
        let cfg = &self.agent.config;
        if !cfg.use_progress {
            return Err(RuntimeError::Invalid(
                "this model's policy reads no progress, so none can be given".into(),
            ));
        }
        if progress.len() > cfg.max_progress_tokens {
            return Err(RuntimeError::Invalid(format!(
                "a given progress of {} tokens is longer than the {} this model accepts",
                progress.len(),
                cfg.max_progress_tokens
            )));
        }
        let vocab = cfg.pgvla.llm.vocab_size;
        if let Some(bad) = progress.iter().find(|&&id| id as usize >= vocab) {
            return Err(RuntimeError::Invalid(format!(
                "given progress token id {bad} is outside the vocabulary of {vocab}"
            )));
        }
        self.decide(rgb, width, height, Some(progress))
    }

    fn decide(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
        given: Option<&[u32]>,
    ) -> Result<StepOutput> {
        let agent = self.agent.clone();
        let cfg = &agent.config;
        let opts = &agent.options;
        let sp = &agent.tokenizer.special;
        let t0 = Instant::now();
        let mut projector = std::time::Duration::ZERO;
        let size = agent.image_size();
        let pixels = preprocess(rgb, width, height, size)?;
        let n = self.steps + 1;
        // Each module's frames: the PRM's window may be longer than the policy's.
        let history = history_frames(cfg.history, n, cfg.window_of(Module::PgVla));
        let history_prm = history_frames(cfg.history, n, cfg.window_of(Module::Prm));
        // Vision: each frame through each ViT once, unless caching is off or the mode
        // recomputes everything (NaVILA-style sampling).
        let reuse = opts.cache && cfg.history == HistoryMode::Streaming;
        let (black_prm, black_pg);
        let prm_on = cfg.use_progress;
        let none = || Tensor::zeros((1, 1), candle_core::DType::F32, &Device::Cpu);
        if reuse {
            self.prm.frames.push(if prm_on {
                encode(&agent.prm, &pixels, &mut projector)?
            } else {
                none()?
            });
            self.pgvla
                .frames
                .push(encode(&agent.pgvla, &pixels, &mut projector)?);
            black_prm = Tensor::zeros((1, 1), candle_core::DType::F32, &Device::Cpu)?;
            black_pg = black_prm.clone();
        } else {
            self.pixels.push(pixels);
            // Re-encode the frames this call sees.
            self.prm.frames = FrameCache::default();
            self.pgvla.frames = FrameCache::default();
            let mut needed = vec![false; n];
            for i in history.iter().chain(&history_prm).flatten() {
                needed[*i] = true;
            }
            for (i, px) in self.pixels.iter().enumerate() {
                let (a, b) = if needed[i] {
                    (
                        if prm_on {
                            encode(&agent.prm, px, &mut projector)?
                        } else {
                            none()?
                        },
                        encode(&agent.pgvla, px, &mut projector)?,
                    )
                } else {
                    let z = Tensor::zeros((1, 1), candle_core::DType::F32, &Device::Cpu)?;
                    (z.clone(), z)
                };
                self.prm.frames.push(a);
                self.pgvla.frames.push(b);
            }
            // Black padding frames exist only in the sampled mode's first calls; encoding one
            // otherwise would add two ViT passes to every call.
            if history.iter().chain(&history_prm).any(|f| f.is_none()) {
                let black = Tensor::full(-1f32, (1, 3, size, size), &Device::Cpu)?;
                black_prm = if prm_on {
                    encode(&agent.prm, &black, &mut projector)?
                } else {
                    none()?
                };
                black_pg = encode(&agent.pgvla, &black, &mut projector)?;
            } else {
                black_prm = Tensor::zeros((1, 1), candle_core::DType::F32, &Device::Cpu)?;
                black_pg = black_prm.clone();
            }
        }
        agent.prm.device().synchronize()?;
        let t_vision = t0.elapsed();

        // PRM: progress text (not run at all when the PG-VLA does not read it).
        let (mut prm_prefill, mut prm_fed, mut prm_decoded) = (t_vision, 0, 0);
        let progress = if cfg.use_progress {
            let (ck, fed) = self
                .prm
                .sync(&agent.prm, &history_prm, sp.image, &black_prm, reuse)?;
            agent.prm.device().synchronize()?;
            prm_prefill = t0.elapsed();
            prm_fed = fed;
            let max = cfg.max_progress_tokens;
            let p = match cfg.progress {
                ProgressKind::Numeric => {
                    let h = agent.prm.forward(
                        &[Piece::Tokens(&prompt::prm_suffix(sp))],
                        Some(&mut self.prm.cache),
                        Mode::Infer,
                    )?;
                    let f: Vec<f32> = agent.prm.progress_fraction(&h)?.flatten_all()?.to_vec1()?;
                    let text = numeric_progress_text(f.last().copied().unwrap_or(0.0));
                    agent.tokenizer.encode(&text)?
                }
                ProgressKind::Text => decode_progress(
                    &agent.prm,
                    &mut self.prm.cache,
                    &ProgressQuery {
                        marker: sp.progress,
                        draft: &self.instruction,
                        eos: sp.eos,
                        max,
                    },
                    cfg.progress_decode,
                    opts.speculative,
                )?,
            };
            prm_decoded = self.prm.cache.len() - ck;
            self.prm.cache.truncate(ck);
            match given {
                Some(g) => g.to_vec(),
                None => p,
            }
        } else {
            Vec::new()
        };
        agent.prm.device().synchronize()?;
        let t_prm = t0.elapsed();

        // PG-VLA: K actions conditioned on the progress.
        let (ck, pg_fed) = self
            .pgvla
            .sync(&agent.pgvla, &history, sp.image, &black_pg, reuse)?;
        agent.pgvla.device().synchronize()?;
        let pg_prefill = t0.elapsed();
        let suffix = prompt::policy_suffix(sp, cfg.use_progress, &progress);
        // The fixed progress slot's gap (rolled back with the suffix).
        self.pgvla
            .cache
            .skip_positions(cfg.policy_gap(progress.len()));
        let mut forbid = if opts.break_cycles {
            cycle_breaking_mask(&self.turns)
        } else {
            Vec::new()
        };
        let hash = opts.unstick.then(|| frame_hash(rgb, width, height));
        if hash.is_some() && hash == self.blocked {
            forbid.extend(forward_mask());
        }
        let chunk = decode_actions(
            &agent.pgvla,
            &mut self.pgvla.cache,
            &suffix,
            &sp.action,
            cfg.chunk,
            &forbid,
            None,
        )?;
        let pg_decoded = self.pgvla.cache.len() - ck;
        self.pgvla.cache.truncate(ck);
        agent.pgvla.device().synchronize()?;
        let t_all = t0.elapsed();

        self.steps += 1;
        let chosen: Vec<ChosenAction> = chunk.iter().map(named).collect();
        let mut actions: Vec<ChosenAction> = chosen.iter().take(opts.executed).cloned().collect();
        // Nothing after a stop is executed.
        if let Some(p) = actions.iter().position(|a| a.name == "stop") {
            actions.truncate(p + 1);
        }
        let executed: Vec<usize> = actions.iter().map(|a| a.index).collect();
        self.turns = [self.turns[1], turn_side(&executed)];
        self.blocked = hash.filter(|_| all_forward(&executed));
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        Ok(StepOutput {
            actions,
            chunk: chosen,
            progress: Progress {
                text: agent.tokenizer.decode(&progress)?,
                tokens: progress.len(),
                ids: progress,
            },
            timings: Timings {
                vision_ms: ms(t_vision),
                prm_ms: ms(t_prm - t_vision),
                pgvla_ms: ms(t_all - t_prm),
                total_ms: ms(t_all),
                projector_ms: ms(projector),
                prm_prefill_ms: ms(prm_prefill - t_vision),
                prm_decode_ms: ms(t_prm - prm_prefill),
                pgvla_prefill_ms: ms(pg_prefill - t_prm),
                pgvla_decode_ms: ms(t_all - pg_prefill),
                prm_prefill_tokens: prm_fed,
                prm_decode_tokens: prm_decoded,
                pgvla_prefill_tokens: pg_fed,
                pgvla_decode_tokens: pg_decoded,
            },
        })
    }
}

/// A frame's image tokens through `vlm` (tower, then projector), adding the projector's time
/// to `projector`.
fn encode(vlm: &Vlm, pixels: &Tensor, projector: &mut std::time::Duration) -> Result<Tensor> {
    let features = vlm.vision_features(pixels, Mode::Infer)?;
    vlm.device().synchronize()?;
    let t = Instant::now();
    let tokens = vlm.project(&features, Mode::Infer)?.squeeze(0)?;
    vlm.device().synchronize()?;
    *projector += t.elapsed();
    Ok(tokens)
}

fn named(a: &DecodedAction) -> ChosenAction {
    ChosenAction {
        index: a.index,
        name: ACTION_NAMES[a.index].to_string(),
        prob: a.prob,
    }
}

#[cfg(test)]
mod cycle_tests {
    use super::*;

    fn index(name: &str) -> usize {
        ACTION_NAMES.iter().position(|n| *n == name).unwrap()
    }

    #[test]
    fn a_call_turns_to_a_side_only_when_all_its_actions_do() {
        let (l45, l15, r30) = (index("left_45"), index("left_15"), index("right_30"));
        let (f75, stop) = (index("forward_75"), index("stop"));
        assert_eq!(turn_side(&[l45, l15, l45]), Some(Side::Left));
        assert_eq!(turn_side(&[r30]), Some(Side::Right));
        assert_eq!(turn_side(&[l45, r30]), None);
        assert_eq!(turn_side(&[l45, f75]), None);
        assert_eq!(turn_side(&[stop]), None);
        assert_eq!(turn_side(&[]), None);
    }

    #[test]
    fn a_wall_forbids_the_three_forward_moves_only_after_a_call_of_them() {
        let forwards: Vec<usize> = ["forward_25", "forward_50", "forward_75"].map(index).into();
        assert_eq!(forward_mask(), forwards);
        let (f25, f75, l15, stop) = (
            index("forward_25"),
            index("forward_75"),
            index("left_15"),
            index("stop"),
        );
        assert!(all_forward(&[f75, f25, f75]));
        for mixed in [&[f75, l15][..], &[f75, stop], &[stop], &[]] {
            assert!(!all_forward(mixed), "{mixed:?}");
        }
        // The same bytes at the same size hash alike; a changed pixel or size does not.
        let a = vec![7u8; 4 * 4 * 3];
        let mut b = a.clone();
        b[5] = 8;
        assert_eq!(frame_hash(&a, 4, 4), frame_hash(&a.clone(), 4, 4));
        assert_ne!(frame_hash(&a, 4, 4), frame_hash(&b, 4, 4));
        assert_ne!(frame_hash(&a, 4, 4), frame_hash(&a, 2, 8));
    }

    #[test]
    fn only_a_turn_and_its_reversal_forbid_the_older_side() {
        let lefts: Vec<usize> = ["left_15", "left_30", "left_45"].map(index).into();
        let rights: Vec<usize> = ["right_15", "right_30", "right_45"].map(index).into();
        let (l, r) = (Some(Side::Left), Some(Side::Right));
        let mut got = cycle_breaking_mask(&[l, r]);
        got.sort();
        assert_eq!(got, lefts);
        let mut got = cycle_breaking_mask(&[r, l]);
        got.sort();
        assert_eq!(got, rights);
        for turns in [[l, l], [None, r], [l, None], [None, None]] {
            assert!(cycle_breaking_mask(&turns).is_empty(), "{turns:?}");
        }
    }
}
