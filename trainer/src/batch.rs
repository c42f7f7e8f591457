//! Batched training passes: many prompts (each possibly several decision points packed over
//! one shared prefix) right-padded into one `[b, n, hidden]` decoder pass, with per-sequence
//! RoPE positions and masks, and the scored rows gathered into one logits matmul. At the
//! `small` widths candle is overhead-bound, so this is what turns a step into a few large
//! matmuls that both cores share (docs/METHOD.md, "Training throughput").
//!
//! A [`Seq`] is built from *shared* pieces (the prompt prefix and frames, which every later
//! token may see) and *branches* (a decision point's suffix, seen only by itself), each branch
//! at the positions it would have alone. Targets name a row and the token it must predict.

use crate::error::{Result, TrainError};
use crate::losses;
use candle_core::{DType, Device, Tensor};
use pthink_runtime::prompt::{frame_slots, Slot};
use pthink_runtime::{Mode, Vlm};

/// Where one input row comes from.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Src {
    Tok(u32),
    /// Frame `f` of the batch's frame list, its image token `j`.
    Frame(usize, usize),
}

/// A scored row: predict `token` at `row`, with `weight`, counted in `group`.
#[derive(Clone, Copy, Debug)]
pub struct Target {
    pub row: usize,
    pub token: u32,
    pub weight: f32,
    pub group: usize,
}

/// One sequence of a batch.
#[derive(Clone, Debug, Default)]
pub struct Seq {
    src: Vec<Src>,
    pos: Vec<u32>,
    /// 0: shared (visible to every later row); i > 0: branch i (visible to itself only).
    owner: Vec<u32>,
    next_pos: u32,
    branches: u32,
    pub targets: Vec<Target>,
}

impl Seq {
    pub fn new() -> Seq {
        Seq::default()
    }

    pub fn len(&self) -> usize {
        self.src.len()
    }

    pub fn is_empty(&self) -> bool {
        self.src.is_empty()
    }

    /// Appends shared tokens; returns the row of the first.
    pub fn tokens(&mut self, ids: &[u32]) -> usize {
        let at = self.src.len();
        for &id in ids {
            self.src.push(Src::Tok(id));
            self.pos.push(self.next_pos);
            self.owner.push(0);
            self.next_pos += 1;
        }
        at
    }

    /// Appends the `per_frame` image tokens of batch frame `f` (shared); returns the row of
    /// the first.
    pub fn frame(&mut self, f: usize, per_frame: usize) -> usize {
        let at = self.src.len();
        for j in 0..per_frame {
            self.src.push(Src::Frame(f, j));
            self.pos.push(self.next_pos);
            self.owner.push(0);
            self.next_pos += 1;
        }
        at
    }

    /// Appends batch frame `f` as a prompt holds it (`pthink_runtime::prompt::frame_slots`: the
    /// `marker`, then the frame's `per_frame` image tokens); returns the row of the first
    /// image token.
    pub fn image(&mut self, marker: &[u32; 1], f: usize, per_frame: usize) -> usize {
        let mut at = self.src.len();
        for s in frame_slots(marker, f) {
            match s {
                Slot::Tokens(t) => {
                    self.tokens(t);
                }
                Slot::Frame(f) => at = self.frame(f, per_frame),
            }
        }
        at
    }

    /// Appends a branch: tokens at the positions after the shared part so far, visible only to
    /// each other; later shared pieces continue from where the shared part stood. Returns the
    /// row of the branch's first token.
    pub fn branch(&mut self, ids: &[u32]) -> usize {
        self.branches += 1;
        let at = self.src.len();
        for (i, &id) in ids.iter().enumerate() {
            self.src.push(Src::Tok(id));
            self.pos.push(self.next_pos + i as u32);
            self.owner.push(self.branches);
        }
        at
    }

    /// Scores the rows `first_row..first_row + tokens.len()` against `tokens` (each row
    /// predicts the next token).
    pub fn targets(&mut self, first_row: usize, tokens: &[u32], weight: f32, group: usize) {
        for (i, &t) in tokens.iter().enumerate() {
            self.targets.push(Target {
                row: first_row + i,
                token: t,
                weight,
                group,
            });
        }
    }
}

/// The result of a batched pass: per-target log-probabilities (differentiable) and the
/// log-softmax rows they came from (for accuracies).
pub struct Scored {
    /// `[R]`, in the order of the sequences' targets.
    pub logprob: Tensor,
    /// `[R, vocab]` log-softmax rows.
    pub rows: Tensor,
    pub targets: Vec<Target>,
}

/// Runs `seqs` as one padded batch. `frames` holds the image tokens of the batch's frames
/// (`[F, per_frame, hidden]`, already projected).
pub fn forward(vlm: &Vlm, seqs: &[Seq], frames: Option<&Tensor>, mode: Mode) -> Result<Scored> {
    if seqs.is_empty() {
        return Err(TrainError::Invalid("empty batch".into()));
    }
    let dev = Device::Cpu;
    let b = seqs.len();
    let n = seqs.iter().map(Seq::len).max().unwrap_or(0).max(1);
    let vocab = vlm.config().llm.vocab_size;
    let hidden = vlm.config().llm.hidden_size;
    // One source table: every token embedding, then every frame token, then a zero row.
    let all_ids: Vec<u32> = (0..vocab as u32).collect();
    let mut parts = vec![vlm.decoder().embed(&all_ids)?];
    let per_frame = match frames {
        Some(f) => {
            let (nf, pf, h) = f.dims3()?;
            parts.push(f.reshape((nf * pf, h))?);
            pf
        }
        None => 0,
    };
    let zero_row = vocab + parts.get(1).map_or(0, |p| p.dim(0).unwrap_or(0));
    parts.push(Tensor::zeros((1, hidden), DType::F32, &dev)?);
    let table = Tensor::cat(&parts, 0)?;
    let mut idx = vec![zero_row as u32; b * n];
    let mut pos = vec![0u32; b * n];
    let mut mask = vec![f32::NEG_INFINITY; b * n * n];
    for (s, q) in seqs.iter().enumerate() {
        for (i, src) in q.src.iter().enumerate() {
            idx[s * n + i] = match *src {
                Src::Tok(t) => {
                    if t as usize >= vocab {
                        return Err(TrainError::Invalid(format!(
                            "token {t} is outside the vocabulary of {vocab}"
                        )));
                    }
                    t
                }
                Src::Frame(f, j) => {
                    if frames.is_none() {
                        return Err(TrainError::Invalid(
                            "a sequence has frames but the batch has none".into(),
                        ));
                    }
                    (vocab + f * per_frame + j) as u32
                }
            };
            pos[s * n + i] = q.pos[i];
        }
        let base = s * n * n;
        for i in 0..n {
            if i >= q.len() {
                mask[base + i * n + i] = 0.0;
                continue;
            }
            let oi = q.owner[i];
            for j in 0..=i {
                let oj = q.owner[j];
                if oj == 0 || oj == oi {
                    mask[base + i * n + j] = 0.0;
                }
            }
        }
    }
    let x = table
        .index_select(&Tensor::from_vec(idx, b * n, &dev)?, 0)?
        .reshape((b, n, hidden))?;
    let positions = Tensor::from_vec(pos, (b, n), &dev)?;
    let mask = Tensor::from_vec(mask, (b, n, n), &dev)?;
    let h = vlm.decoder().forward_batch(&x, &positions, &mask, mode)?;
    let mut rows = Vec::new();
    let mut toks = Vec::new();
    let mut targets = Vec::new();
    for (s, q) in seqs.iter().enumerate() {
        for t in &q.targets {
            if t.row >= q.len() {
                return Err(TrainError::Invalid(format!(
                    "target row {} is past the sequence's {} tokens",
                    t.row,
                    q.len()
                )));
            }
            rows.push((s * n + t.row) as u32);
            toks.push(t.token);
            targets.push(*t);
        }
    }
    if rows.is_empty() {
        return Err(TrainError::Invalid("a batch without targets".into()));
    }
    let r = rows.len();
    let hr = h
        .reshape((b * n, hidden))?
        .index_select(&Tensor::from_vec(rows, r, &dev)?, 0)?;
    let lsm = losses::log_softmax(&vlm.logits(&hr)?)?;
    let logprob = lsm
        .gather(&Tensor::from_vec(toks, (r, 1), &dev)?, 1)?
        .squeeze(1)?;
    Ok(Scored {
        logprob,
        rows: lsm,
        targets,
    })
}

impl Scored {
    /// `-sum_r w_r log p_r / norm`.
    pub fn weighted_nll(&self, norm: f64) -> Result<Tensor> {
        let w: Vec<f32> = self.targets.iter().map(|t| t.weight).collect();
        let w = Tensor::from_vec(w, self.targets.len(), &Device::Cpu)?;
        Ok(((&self.logprob * w)?.sum_all()?.neg()? / norm.max(1e-9))?)
    }

    /// Per target: its NLL and whether its token is the argmax among `candidates` (the whole
    /// vocabulary when empty), e.g. the first action's accuracy over the 10 action tokens.
    pub fn target_stats(&self, candidates: &[u32]) -> Result<Vec<(f64, bool)>> {
        let lp: Vec<f32> = self.logprob.to_vec1()?;
        let rows: Vec<Vec<f32>> = self.rows.to_vec2()?;
        Ok(self
            .targets
            .iter()
            .enumerate()
            .map(|(i, t)| {
                let row = &rows[i];
                let best = if candidates.is_empty() {
                    (0..row.len())
                        .max_by(|&a, &b| row[a].total_cmp(&row[b]))
                        .unwrap_or(0) as u32
                } else {
                    *candidates
                        .iter()
                        .max_by(|&&a, &&b| row[a as usize].total_cmp(&row[b as usize]))
                        .unwrap_or(&0)
                };
                (-lp[i] as f64, best == t.token)
            })
            .collect())
    }
}
