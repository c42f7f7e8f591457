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
        self.branch_after(0, ids)
    }

    /// [`Seq::branch`] with `gap` RoPE positions skipped before the branch's first token.
    pub fn branch_after(&mut self, gap: usize, ids: &[u32]) -> usize {
        self.branches += 1;
        let at = self.src.len();
        for (i, &id) in ids.iter().enumerate() {
            self.src.push(Src::Tok(id));
            self.pos.push(self.next_pos + (gap + i) as u32);
            self.owner.push(self.branches);
        }
        at
    }

    /// Skips `n` RoPE positions: the next shared tokens take positions `n` places further on.
    pub fn skip(&mut self, n: usize) {
        self.next_pos += n as u32;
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
    /// `[R, hidden]`: the decoder's output at each target's row (differentiable; what a
    /// scalar head such as the numeric PRM's reads).
    pub hidden: Tensor,
    pub targets: Vec<Target>,
}

/// How [`forward`] lays a batch out.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// Every sequence padded to the longest, one `[b, n, n]` mask
    /// (`Decoder::forward_batch`): the reference.
    Dense,
    /// The shared rows of each sequence as a trunk, its branches packed end to end into branch
    /// rows that read the trunk's keys (`Decoder::forward_tree`): no scores between branches,
    /// none between a trunk and the branches after it, and no branch padded to the longest
    /// sequence. A batch without branches takes the dense layout, which is then the same.
    Tree,
}

/// Runs `seqs` as one padded batch, laid out as trees ([`Layout::Tree`]). `frames` holds the
/// image tokens of the batch's frames (`[F, per_frame, hidden]`, already projected).
pub fn forward(vlm: &Vlm, seqs: &[Seq], frames: Option<&Tensor>, mode: Mode) -> Result<Scored> {
    forward_as(vlm, seqs, frames, mode, Layout::Tree)
}

/// [`forward`] with the layout given: both give the same scores (up to float rounding).
pub fn forward_as(
    vlm: &Vlm,
    seqs: &[Seq],
    frames: Option<&Tensor>,
    mode: Mode,
    layout: Layout,
) -> Result<Scored> {
    if seqs.is_empty() {
        return Err(TrainError::Invalid("empty batch".into()));
    }
    let dev = Device::Cpu;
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
    let zero_row = (vocab + parts.get(1).map_or(0, |p| p.dim(0).unwrap_or(0))) as u32;
    parts.push(Tensor::zeros((1, hidden), DType::F32, &dev)?);
    let table = Tensor::cat(&parts, 0)?;
    let source = |src: Src| -> Result<u32> {
        match src {
            Src::Tok(t) if t as usize >= vocab => Err(TrainError::Invalid(format!(
                "token {t} is outside the vocabulary of {vocab}"
            ))),
            Src::Tok(t) => Ok(t),
            Src::Frame(..) if frames.is_none() => Err(TrainError::Invalid(
                "a sequence has frames but the batch has none".into(),
            )),
            Src::Frame(f, j) => Ok((vocab + f * per_frame + j) as u32),
        }
    };
    let embed = |idx: Vec<u32>, rows: usize| -> Result<Tensor> {
        Ok(table
            .index_select(&Tensor::from_vec(idx, rows, &dev)?, 0)?
            .reshape((rows, hidden))?)
    };
    let tree = TreeShape::of(seqs);
    // The tree layout was faster in every batch measured (docs/METHOD.md, "Training
    // throughput"); without a branch it is the dense one.
    let use_tree = match layout {
        Layout::Dense => false,
        Layout::Tree => !tree.branches.is_empty(),
    };
    // Each sequence's rows, as rows of the decoder's output `[rows, hidden]`.
    let (h, row_of) = if use_tree {
        let (bt, nt, nb, lb) = (seqs.len(), tree.nt, tree.branches.len(), tree.lb);
        let mut t_idx = vec![zero_row; bt * nt];
        let mut t_pos = vec![0u32; bt * nt];
        let mut t_mask = vec![f32::NEG_INFINITY; bt * nt * nt];
        let mut b_idx = vec![zero_row; nb * lb];
        let mut b_pos = vec![0u32; nb * lb];
        let mut b_mask = vec![f32::NEG_INFINITY; nb * lb * (nt + lb)];
        let mut row_of: Vec<Vec<usize>> = Vec::with_capacity(seqs.len());
        for (s, q) in seqs.iter().enumerate() {
            let mut rows = Vec::with_capacity(q.len());
            let mut trunk = 0;
            for i in 0..q.len() {
                if q.owner[i] == 0 {
                    t_idx[s * nt + trunk] = source(q.src[i])?;
                    t_pos[s * nt + trunk] = q.pos[i];
                    rows.push(s * nt + trunk);
                    trunk += 1;
                } else {
                    let (br, j) = tree.at[s][i];
                    b_idx[br * lb + j] = source(q.src[i])?;
                    b_pos[br * lb + j] = q.pos[i];
                    rows.push(bt * nt + br * lb + j);
                }
            }
            let m = &mut t_mask[s * nt * nt..(s + 1) * nt * nt];
            for i in 0..nt {
                if i < trunk {
                    m[i * nt..=i * nt + i].fill(0.0);
                } else {
                    // Padding rows see themselves.
                    m[i * nt + i] = 0.0;
                }
            }
            row_of.push(rows);
        }
        for (br, b) in tree.branches.iter().enumerate() {
            let m = &mut b_mask[br * lb * (nt + lb)..(br + 1) * lb * (nt + lb)];
            for part in &b.parts {
                for i in part.start..part.start + part.len {
                    let row = &mut m[i * (nt + lb)..(i + 1) * (nt + lb)];
                    row[..part.sees].fill(0.0);
                    row[nt + part.start..=nt + i].fill(0.0);
                }
            }
            // Padding rows see themselves.
            for i in b.len..lb {
                m[i * (nt + lb) + nt + i] = 0.0;
            }
        }
        let of: Vec<u32> = tree.branches.iter().map(|b| b.trunk as u32).collect();
        let trunk = embed(t_idx, bt * nt)?.reshape((bt, nt, hidden))?;
        let branch = embed(b_idx, nb * lb)?.reshape((nb, lb, hidden))?;
        let t_pos = Tensor::from_vec(t_pos, (bt, nt), &dev)?;
        let t_mask = Tensor::from_vec(t_mask, (bt, nt, nt), &dev)?;
        let b_pos = Tensor::from_vec(b_pos, (nb, lb), &dev)?;
        let b_of = Tensor::from_vec(of, nb, &dev)?;
        let b_mask = Tensor::from_vec(b_mask, (nb, lb, nt + lb), &dev)?;
        let (ht, hb) = vlm.decoder().forward_tree(
            &pthink_runtime::model::decoder::Tree {
                trunk: &trunk,
                trunk_pos: &t_pos,
                trunk_mask: &t_mask,
                branch: &branch,
                branch_pos: &b_pos,
                branch_of: &b_of,
                branch_mask: &b_mask,
            },
            mode,
        )?;
        let h = Tensor::cat(
            &[
                ht.reshape((bt * nt, hidden))?,
                hb.reshape((nb * lb, hidden))?,
            ],
            0,
        )?;
        (h, row_of)
    } else {
        let b = seqs.len();
        let n = seqs.iter().map(Seq::len).max().unwrap_or(0).max(1);
        let mut idx = vec![zero_row; b * n];
        let mut pos = vec![0u32; b * n];
        let mut mask = vec![f32::NEG_INFINITY; b * n * n];
        for (s, q) in seqs.iter().enumerate() {
            for (i, src) in q.src.iter().enumerate() {
                idx[s * n + i] = source(*src)?;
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
        let x = embed(idx, b * n)?.reshape((b, n, hidden))?;
        let positions = Tensor::from_vec(pos, (b, n), &dev)?;
        let mask = Tensor::from_vec(mask, (b, n, n), &dev)?;
        let h = vlm
            .decoder()
            .forward_batch(&x, &positions, &mask, mode)?
            .reshape((b * n, hidden))?;
        let row_of = seqs
            .iter()
            .enumerate()
            .map(|(s, q)| (0..q.len()).map(|i| s * n + i).collect())
            .collect();
        (h, row_of)
    };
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
            rows.push(row_of[s][t.row] as u32);
            toks.push(t.token);
            targets.push(*t);
        }
    }
    if rows.is_empty() {
        return Err(TrainError::Invalid("a batch without targets".into()));
    }
    let r = rows.len();
    let hr = h.index_select(&Tensor::from_vec(rows, r, &dev)?, 0)?;
    let lsm = losses::log_softmax(&vlm.logits(&hr)?)?;
    let logprob = lsm
        .gather(&Tensor::from_vec(toks, (r, 1), &dev)?, 1)?
        .squeeze(1)?;
    Ok(Scored {
        logprob,
        rows: lsm,
        hidden: hr,
        targets,
    })
}

/// One branch row of a [`Layout::Tree`] batch: the branches of one sequence packed
/// end to end, each seeing its part of the trunk and itself.
struct BranchRow {
    /// Its sequence, whose shared rows are its trunk.
    trunk: usize,
    len: usize,
    parts: Vec<Part>,
}

/// One branch in a [`BranchRow`]: where it starts in the row, its length, and how many of the
/// trunk's rows it sees (those before it in its sequence).
struct Part {
    start: usize,
    len: usize,
    sees: usize,
}

/// The shape of a batch as trees: the longest trunk, the longest branch (the rows' length),
/// the branch rows, and where each branch token of each sequence goes (`(row, index)`).
struct TreeShape {
    nt: usize,
    lb: usize,
    branches: Vec<BranchRow>,
    at: Vec<Vec<(usize, usize)>>,
}

impl TreeShape {
    fn of(seqs: &[Seq]) -> TreeShape {
        // Each sequence's branches in order: (trunk rows before it, its token rows).
        let mut per_seq: Vec<Vec<(usize, Vec<usize>)>> = Vec::with_capacity(seqs.len());
        let mut nt = 1;
        for q in seqs {
            let mut trunk = 0;
            let mut ids = std::collections::HashMap::new();
            let mut branches: Vec<(usize, Vec<usize>)> = Vec::new();
            for i in 0..q.len() {
                if q.owner[i] == 0 {
                    trunk += 1;
                    continue;
                }
                let k = *ids.entry(q.owner[i]).or_insert_with(|| {
                    branches.push((trunk, Vec::new()));
                    branches.len() - 1
                });
                branches[k].1.push(i);
            }
            nt = nt.max(trunk);
            per_seq.push(branches);
        }
        let lb = per_seq
            .iter()
            .flatten()
            .map(|(_, rows)| rows.len())
            .max()
            .unwrap_or(1)
            .max(1);
        let mut shape = TreeShape {
            nt,
            lb,
            branches: Vec::new(),
            at: seqs.iter().map(|q| vec![(0, 0); q.len()]).collect(),
        };
        // Each sequence's branches packed into rows of `lb`, longest first, each into the
        // first row it fits (so most rows are short branches side by side, not padding).
        for (s, branches) in per_seq.iter().enumerate() {
            let mut order: Vec<usize> = (0..branches.len()).collect();
            order.sort_by_key(|&k| std::cmp::Reverse(branches[k].1.len()));
            let first = shape.branches.len();
            for k in order {
                let (sees, rows) = &branches[k];
                let r = match (first..shape.branches.len())
                    .find(|&r| shape.branches[r].len + rows.len() <= lb)
                {
                    Some(r) => r,
                    None => {
                        shape.branches.push(BranchRow {
                            trunk: s,
                            len: 0,
                            parts: Vec::new(),
                        });
                        shape.branches.len() - 1
                    }
                };
                let row = &mut shape.branches[r];
                for (j, &i) in rows.iter().enumerate() {
                    shape.at[s][i] = (r, row.len + j);
                }
                row.parts.push(Part {
                    start: row.len,
                    len: rows.len(),
                    sees: *sees,
                });
                row.len += rows.len();
            }
        }
        shape
    }
}

impl Scored {
    /// The first scored row of each of `groups` target groups (`usize::MAX` for a group
    /// without targets): a group whose targets were added together has its rows consecutive
    /// from there.
    pub fn first_rows(&self, groups: usize) -> Vec<usize> {
        let mut first = vec![usize::MAX; groups];
        for (r, t) in self.targets.iter().enumerate() {
            if first[t.group] == usize::MAX {
                first[t.group] = r;
            }
        }
        first
    }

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
        let best = self.best_among(candidates)?;
        Ok(self
            .targets
            .iter()
            .zip(best)
            .zip(lp)
            .map(|((t, b), lp)| (-lp as f64, b == t.token))
            .collect())
    }

    /// Per target: the token of `candidates` (the whole vocabulary when empty) with the
    /// highest score in its row (of equal scores, the last: `Iterator::max_by`).
    pub fn best_among(&self, candidates: &[u32]) -> Result<Vec<u32>> {
        let rows: Vec<Vec<f32>> = self.rows.to_vec2()?;
        Ok(rows
            .iter()
            .map(|row| {
                if candidates.is_empty() {
                    (0..row.len())
                        .max_by(|&a, &b| row[a].total_cmp(&row[b]))
                        .unwrap_or(0) as u32
                } else {
                    *candidates
                        .iter()
                        .max_by(|&&a, &&b| row[a as usize].total_cmp(&row[b as usize]))
                        .unwrap_or(&0)
                }
            })
            .collect())
    }
}
