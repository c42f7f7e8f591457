//! One episode played by the agent in the simulator, call by call, in plain Rust (the
//! bindings in `lib.rs` only convert types), so that it is tested natively as well as in wasm.

use crate::Error;
use pthink_runtime::tokenizer::pre_tokenize_spans;
use pthink_runtime::{Agent, ChosenAction, Timings};
use pthink_sim::map::{top_down, Image};
use pthink_sim::{Camera, Dataset, Env, EpisodeMetrics, Frame};
use serde::Serialize;
use std::cell::OnceCell;
use std::sync::Arc;

/// What one agent call did, as the demo shows it.
#[derive(Clone, Debug, Serialize)]
pub struct Call {
    /// 1-based call number in the episode.
    pub call: usize,
    /// The actions executed in the simulator (the first E of the chunk, fewer if the episode
    /// ended on one of them).
    pub executed: Vec<String>,
    /// The whole predicted chunk with probabilities.
    pub chunk: Vec<ChosenAction>,
    /// The PRM's progress text.
    pub progress: String,
    /// Leading instruction tokens the progress text repeats exactly.
    pub prefix_tokens: usize,
    /// End of that prefix in the instruction, in UTF-16 code units (JavaScript string
    /// indices).
    pub prefix_end: usize,
    /// The runtime's own timings of this call.
    pub timings: Timings,
    pub done: bool,
    /// Actions executed so far in the episode.
    pub steps: usize,
    /// Geodesic distance to the goal after this call, metres.
    pub distance_to_goal: f32,
}

/// An episode in progress.
pub struct Navigator {
    env: Env,
    episode: pthink_runtime::Episode,
    calls: usize,
    /// The view at the current pose, rendered once whether the page draws it, the agent
    /// takes it, or both.
    view: OnceCell<Frame>,
}

impl Navigator {
    /// Starts episode `index` (0-based position in `dataset`) with `agent`. The camera is the
    /// one the agent was trained with: square frames at the model's image size.
    pub fn new(agent: &Arc<Agent>, dataset: &Dataset, index: usize) -> Result<Navigator, Error> {
        let ep = dataset.episodes.get(index).ok_or_else(|| {
            Error::Invalid(format!(
                "episode index {index} is out of range: split {} has {} episodes",
                dataset.split,
                dataset.episodes.len()
            ))
        })?;
        let world = dataset.world(ep)?;
        let env = Env::new(world, ep, Camera::square(agent.image_size() as u32));
        let episode = agent.start(&ep.instruction_text)?;
        Ok(Navigator {
            env,
            episode,
            calls: 0,
            view: OnceCell::new(),
        })
    }

    pub fn instruction(&self) -> &str {
        &self.env.episode().instruction_text
    }

    pub fn done(&self) -> bool {
        self.env.done()
    }

    /// One agent call on the current view; executes its actions. Errors once the episode is
    /// over.
    pub fn step(&mut self) -> Result<Call, Error> {
        if self.env.done() {
            return Err(Error::Invalid(
                "the episode is over; start a new Navigation".into(),
            ));
        }
        let f = self.view.take().unwrap_or_else(|| self.env.observe());
        let out = self
            .episode
            .step(&f.data, f.width as usize, f.height as usize)?;
        let executed = pthink_bridge::execute(&mut self.env, &out)?
            .actions
            .iter()
            .map(|a| a.to_string())
            .collect();
        self.calls += 1;
        let (prefix_tokens, prefix_end) = prefix_highlight(self.instruction(), &out.progress.text);
        Ok(Call {
            call: self.calls,
            executed,
            chunk: out.chunk,
            progress: out.progress.text,
            prefix_tokens,
            prefix_end,
            timings: out.timings,
            done: self.env.done(),
            steps: self.env.steps(),
            distance_to_goal: self.env.distance_to_goal(),
        })
    }

    /// The egocentric view at the current pose (what the agent sees next).
    pub fn view(&self) -> &Frame {
        self.view.get_or_init(|| self.env.observe())
    }

    /// The top-down map with the reference path, the agent's path so far, start and goal.
    pub fn map(&self) -> Image {
        top_down(self.env.world(), &self.env.overlay())
    }

    pub fn metrics(&self) -> EpisodeMetrics {
        self.env.metrics()
    }
}

/// How many leading tokens of `instruction` the progress text repeats, and where that prefix
/// ends in `instruction` in UTF-16 code units. Tokens are compared as the word-level
/// tokenizer sees them (lower case, punctuation split off).
pub fn prefix_highlight(instruction: &str, progress: &str) -> (usize, usize) {
    let inst = pre_tokenize_spans(instruction);
    let prog = pre_tokenize_spans(progress);
    let k = inst
        .iter()
        .zip(&prog)
        .take_while(|((a, _), (b, _))| a == b)
        .count();
    let end = if k == 0 { 0 } else { inst[k - 1].1.end };
    (k, instruction[..end].encode_utf16().count())
}

/// RGB bytes to RGBA (opaque), the layout of a canvas `ImageData`.
pub fn rgba(rgb: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(rgb.len() / 3 * 4);
    for p in rgb.chunks_exact(3) {
        out.extend_from_slice(&[p[0], p[1], p[2], 255]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn highlight_counts_the_repeated_prefix_in_utf16_units() {
        let inst = "Walk past the café, then stop.";
        assert_eq!(prefix_highlight(inst, ""), (0, 0));
        assert_eq!(prefix_highlight(inst, "walk"), (1, 4));
        assert_eq!(prefix_highlight(inst, "walk past the café ,"), (5, 19));
        // A progress text that leaves the instruction stops the highlight there.
        assert_eq!(prefix_highlight(inst, "walk past a door"), (2, 9));
        assert_eq!(prefix_highlight(inst, inst), (8, inst.chars().count()));
    }

    #[test]
    fn rgba_adds_an_opaque_alpha() {
        assert_eq!(rgba(&[1, 2, 3, 4, 5, 6]), [1, 2, 3, 255, 4, 5, 6, 255]);
    }
}
