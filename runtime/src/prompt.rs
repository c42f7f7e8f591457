//! The one builder of every prompt the two modules read (docs/METHOD.md, "Prompts"). The agent
//! and the trainer both lay their sequences out through these functions, so that training and
//! inference cannot disagree about a token:
//!
//! ```text
//! prefix                      [bos] instruction
//! one piece per history frame [image] frame-tokens
//! PRM suffix                  <progress>                     (progress tokens, <eos> follow)
//! PG-VLA suffix               <progress> progress <actions>  (K action tokens follow)
//!                             <actions>                      (variants without progress)
//! ```
//!
//! Which frames the history holds at a decision point is [`crate::history`]'s.

use crate::tokenizer::Special;
use crate::Piece;
use candle_core::Tensor;

/// `[bos] instruction`: what opens every prompt.
pub fn prefix(sp: &Special, instruction: &[u32]) -> Vec<u32> {
    let mut p = Vec::with_capacity(instruction.len() + 1);
    p.push(sp.bos);
    p.extend_from_slice(instruction);
    p
}

/// One place in a prompt whose frames the caller keys its own way (`F`): tokens, or one frame's
/// image tokens. [`frame_pieces`] turns them into the runtime's [`Piece`]s; the trainer's batch
/// layout writes the same slots into its packed sequences.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Slot<'a, F> {
    Tokens(&'a [u32]),
    Frame(F),
}

/// What opens each frame: `[image]`.
pub fn frame_marker(sp: &Special) -> [u32; 1] {
    [sp.image]
}

/// One frame's slots: `[image] frame-tokens`. `marker` is [`frame_marker`]'s, owned by the
/// caller so that the slots can borrow it.
pub fn frame_slots<F>(marker: &[u32; 1], frame: F) -> [Slot<'_, F>; 2] {
    [Slot::Tokens(marker), Slot::Frame(frame)]
}

/// [`frame_slots`] for each frame, in order, as [`Piece`]s.
pub fn frame_pieces<'a>(
    marker: &'a [u32; 1],
    frames: impl IntoIterator<Item = &'a Tensor>,
) -> Vec<Piece<'a>> {
    frames
        .into_iter()
        .flat_map(|f| frame_slots(marker, f))
        .map(|s| match s {
            Slot::Tokens(t) => Piece::Tokens(t),
            Slot::Frame(f) => Piece::Frame(f),
        })
        .collect()
}

/// The PRM's suffix: `<progress>`, after which it writes the progress and `<eos>`.
pub fn prm_suffix(sp: &Special) -> [u32; 1] {
    [sp.progress]
}

/// The PG-VLA's suffix: `<progress> progress <actions>`, or `<actions>` alone when the variant
/// reads no progress; the action tokens follow it.
pub fn policy_suffix(sp: &Special, use_progress: bool, progress: &[u32]) -> Vec<u32> {
    let mut s = Vec::with_capacity(progress.len() + 2);
    if use_progress {
        s.push(sp.progress);
        s.extend_from_slice(progress);
    }
    s.push(sp.actions);
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn special() -> Special {
        Special {
            bos: 2,
            eos: 3,
            image: 4,
            progress: 5,
            actions: 6,
            action: [7, 8, 9, 10, 11, 12, 13, 14, 15, 16],
        }
    }

    #[test]
    fn prompts_are_laid_out_as_method_md_says() {
        let sp = special();
        assert_eq!(prefix(&sp, &[20, 21]), vec![2, 20, 21]);
        assert_eq!(prm_suffix(&sp), [5]);
        assert_eq!(policy_suffix(&sp, true, &[20]), vec![5, 20, 6]);
        assert_eq!(policy_suffix(&sp, true, &[]), vec![5, 6]);
        assert_eq!(policy_suffix(&sp, false, &[20]), vec![6]);
        let f = Tensor::zeros((2, 3), candle_core::DType::F32, &candle_core::Device::Cpu).unwrap();
        let marker = frame_marker(&sp);
        assert_eq!(
            frame_slots(&marker, 7),
            [Slot::Tokens(&[4]), Slot::Frame(7)]
        );
        let pieces = frame_pieces(&marker, [&f, &f]);
        assert_eq!(pieces.len(), 4);
        assert!(matches!(pieces[0], Piece::Tokens(&[4])));
        assert!(matches!(pieces[1], Piece::Frame(_)));
        assert!(matches!(pieces[2], Piece::Tokens(&[4])));
    }
}
