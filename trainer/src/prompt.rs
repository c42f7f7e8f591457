//! The trainer's passes over prompts. The layout itself is `pthink_runtime::prompt`'s (the
//! agent's own builder, re-exported here): `[bos] instruction ([image] frame-tokens)*` for the
//! history that `history_frames` gives, then the per-step suffix. The runtime prefills the
//! same sequence in pieces through its KV cache; positions are the same.

use crate::data::Trajectory;
use crate::error::Result;
use candle_core::{Device, Tensor};
use pthink_runtime::agent::preprocess;
use pthink_runtime::cache::KvCache;
use pthink_runtime::history::history_frames;
use pthink_runtime::{Mode, ModelConfig, Module, Piece, Vlm};
use std::collections::BTreeMap;

pub use pthink_runtime::prompt::{frame_pieces, policy_suffix, prefix, prm_suffix};

/// The frames `module` sees at decision point `t` (0-based): the history of the call after
/// t + 1 frames, in that module's window. `None` is a black frame.
pub fn history(cfg: &ModelConfig, module: Module, t: usize) -> Vec<Option<usize>> {
    history_frames(cfg.history, t + 1, cfg.window_of(module))
}

/// Image tokens of the frames a batch of one trajectory needs, from one ViT pass.
pub struct FrameBank {
    rows: BTreeMap<Option<usize>, usize>,
    tokens: Tensor,
}

impl FrameBank {
    pub fn encode(
        vlm: &Vlm,
        traj: &Trajectory,
        needed: impl IntoIterator<Item = Option<usize>>,
        mode: Mode,
    ) -> Result<FrameBank> {
        let mut rows = BTreeMap::new();
        for f in needed {
            let n = rows.len();
            rows.entry(f).or_insert(n);
        }
        let mut keys = vec![(0, None); rows.len()];
        for (f, &r) in &rows {
            keys[r] = (0, *f);
        }
        let tokens = frame_tokens(vlm, &[traj], &keys, mode)?;
        Ok(FrameBank { rows, tokens })
    }

    pub fn get(&self, f: Option<usize>) -> Result<Tensor> {
        let r = self.rows.get(&f).ok_or_else(|| {
            crate::TrainError::Invalid(format!("frame {f:?} was not encoded for this batch"))
        })?;
        Ok(self.tokens.get(*r)?)
    }
}

/// The image tokens `[F, per_frame, hidden]` of `keys` (trajectory, frame; `None` a black
/// frame): cached features where the trajectory has them, else the tower in `mode`, then the
/// projector.
pub fn frame_tokens(
    vlm: &Vlm,
    trajs: &[&Trajectory],
    keys: &[(usize, Option<usize>)],
    mode: Mode,
) -> Result<Tensor> {
    let size = vlm.config().vision.image_size;
    let mut rows: Vec<Option<Tensor>> = vec![None; keys.len()];
    let mut pixels = Vec::new();
    let mut live = Vec::new();
    let mut black = None;
    for (r, &(ti, f)) in keys.iter().enumerate() {
        let t = trajs[ti];
        match (&t.features, f) {
            (Some(feats), Some(i)) => {
                rows[r] = Some(feats.get(i)?.to_dtype(candle_core::DType::F32)?)
            }
            (Some(_), None) => {
                if black.is_none() {
                    black = Some(black_features(vlm)?);
                }
                rows[r] = black.clone();
            }
            (None, f) => {
                pixels.push(match f {
                    Some(i) => {
                        let (w, h) = t.frame_size;
                        preprocess(&t.frames[i], w, h, size)?
                    }
                    None => Tensor::full(-1f32, (1, 3, size, size), &Device::Cpu)?,
                });
                live.push(r);
            }
        }
    }
    if !pixels.is_empty() {
        let f = vlm.vision_features(&Tensor::cat(&pixels, 0)?, mode)?;
        for (j, &r) in live.iter().enumerate() {
            rows[r] = Some(f.get(j)?);
        }
    }
    let rows: Vec<Tensor> = rows.into_iter().flatten().collect();
    Ok(vlm.project(&Tensor::stack(&rows, 0)?, mode)?)
}

/// The vision features of a black frame (the sampled history's padding), without gradient.
pub fn black_features(vlm: &Vlm) -> Result<Tensor> {
    let size = vlm.config().vision.image_size;
    let px = Tensor::full(-1f32, (1, 3, size, size), &Device::Cpu)?;
    Ok(vlm.vision_features(&px, Mode::Infer)?.squeeze(0)?.detach())
}

/// What a trajectory's prompts share: its frames' tokens, its prefix (`[bos] instruction`)
/// and the image marker. Each decision point adds its history and suffix.
pub struct Prompt<'a> {
    pub bank: &'a FrameBank,
    pub prefix: &'a [u32],
    pub image: u32,
}

impl<'a> Prompt<'a> {
    pub fn new(bank: &'a FrameBank, prefix: &'a [u32], image: u32) -> Self {
        Prompt {
            bank,
            prefix,
            image,
        }
    }

    /// Hidden states `[1, n, hidden]` of prefix + `history` frames + `suffix` (no cache).
    pub fn forward(
        &self,
        vlm: &Vlm,
        history: &[Option<usize>],
        suffix: &[u32],
        mode: Mode,
    ) -> Result<Tensor> {
        self.run(vlm, history, 0, suffix, None, mode)
    }

    /// [`Prompt::forward`] with `gap` RoPE positions skipped before `suffix` (the PG-VLA's
    /// fixed progress slot, `ModelConfig::policy_gap`).
    pub fn forward_after_gap(
        &self,
        vlm: &Vlm,
        history: &[Option<usize>],
        gap: usize,
        suffix: &[u32],
        mode: Mode,
    ) -> Result<Tensor> {
        self.run(vlm, history, gap, suffix, None, mode)
    }

    /// Prefills `cache` with prefix + `history` frames (inference), for sampling and greedy
    /// progress; returns the checkpoint to roll back to.
    pub fn prefill(
        &self,
        vlm: &Vlm,
        history: &[Option<usize>],
        cache: &mut KvCache,
    ) -> Result<usize> {
        cache.truncate(0);
        self.run(vlm, history, 0, &[], Some(&mut *cache), Mode::Infer)?;
        Ok(cache.len())
    }

    /// The one place the prompt's pieces are laid out: prefix, then `[image]` + frame tokens
    /// for each history frame, then `suffix` (an empty suffix adds nothing).
    fn run(
        &self,
        vlm: &Vlm,
        history: &[Option<usize>],
        gap: usize,
        suffix: &[u32],
        cache: Option<&mut KvCache>,
        mode: Mode,
    ) -> Result<Tensor> {
        let frames = history
            .iter()
            .map(|f| self.bank.get(*f))
            .collect::<Result<Vec<_>>>()?;
        let marker = [self.image];
        let mut pieces = vec![Piece::Tokens(self.prefix)];
        pieces.extend(frame_pieces(&marker, &frames));
        pieces.push(Piece::Gap(gap));
        pieces.push(Piece::Tokens(suffix));
        Ok(vlm.forward(&pieces, cache, mode)?)
    }
}

/// Whether decision point `t`'s history is frames `0..=t` (no frame dropped yet), so that its
/// prompt is a prefix of every later such prompt and can be packed with them.
pub fn packable(cfg: &ModelConfig, module: Module, t: usize) -> bool {
    history(cfg, module, t)
        .iter()
        .enumerate()
        .all(|(j, f)| *f == Some(j))
}

/// Hidden states of several decision points' prompts in one pass: prefix, then each frame
/// `[image] tokens` in order, each suffix right after the frame of its decision point. Every
/// suffix attends only to the prefix, the frames up to its own and itself, at the positions
/// it has alone, so its hidden states are those of [`Prompt::forward_after_gap`] on its own
/// prompt. `suffixes`: (decision point, gap, suffix), points packable and strictly
/// increasing. Returns the hidden states `[1, n, hidden]` and, per suffix, the index of its
/// last token.
pub fn forward_packed(
    vlm: &Vlm,
    prompt: &Prompt,
    suffixes: &[(usize, usize, Vec<u32>)],
    mode: Mode,
) -> Result<(Tensor, Vec<usize>)> {
    let (bank, prefix, image) = (prompt.bank, prompt.prefix, prompt.image);
    let Some(&(last, _, _)) = suffixes.last() else {
        return Err(crate::TrainError::Invalid(
            "no decision point to pack".into(),
        ));
    };
    if suffixes.windows(2).any(|w| w[0].0 >= w[1].0) {
        return Err(crate::TrainError::Invalid(
            "packed decision points must be strictly increasing".into(),
        ));
    }
    let frames = (0..=last)
        .map(|j| bank.get(Some(j)))
        .collect::<Result<Vec<_>>>()?;
    let tpf = frames[0].dim(0)?;
    let marker = [image];
    let p = prefix.len();
    let mut pieces = vec![Piece::Tokens(prefix)];
    let mut positions: Vec<u32> = (0..p as u32).collect();
    // Which suffix each token belongs to (None: prefix and frames, visible to all later).
    let mut owner: Vec<Option<usize>> = vec![None; p];
    let mut ends = Vec::with_capacity(suffixes.len());
    let mut next = suffixes.iter().enumerate().peekable();
    for (j, f) in frames.iter().enumerate() {
        pieces.extend(frame_pieces(&marker, [f]));
        let at = (p + j * (tpf + 1)) as u32;
        positions.extend(at..at + (tpf + 1) as u32);
        owner.extend(std::iter::repeat_n(None, tpf + 1));
        while let Some((i, (t, gap, sfx))) = next.next_if(|(_, (t, _, _))| *t == j) {
            debug_assert_eq!(*t, j);
            pieces.push(Piece::Tokens(sfx));
            let at = (p + (j + 1) * (tpf + 1) + gap) as u32;
            positions.extend(at..at + sfx.len() as u32);
            owner.extend(std::iter::repeat_n(Some(i), sfx.len()));
            ends.push(owner.len() - 1);
        }
    }
    let n = owner.len();
    let mut mask = vec![f32::NEG_INFINITY; n * n];
    for i in 0..n {
        for j in 0..=i {
            if owner[j].is_none() || owner[j] == owner[i] {
                mask[i * n + j] = 0.0;
            }
        }
    }
    let mask = Tensor::from_vec(mask, (n, n), &Device::Cpu)?;
    let h = vlm.forward_packed(&pieces, &positions, &mask, mode)?;
    Ok((h, ends))
}

/// Log-softmax rows of the last `rows` positions of `hidden` (`[rows, vocab]`).
pub fn last_rows_logsoftmax(vlm: &Vlm, hidden: &Tensor, rows: usize) -> Result<Tensor> {
    let n = hidden.dim(1)?;
    let h = hidden.narrow(1, n - rows, rows)?.squeeze(0)?;
    Ok(crate::losses::log_softmax(&vlm.logits(&h)?)?)
}
