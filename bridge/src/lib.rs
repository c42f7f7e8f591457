//! The one bridge between the runtime and the simulator, which know nothing of each other
//! (shared/ARCHITECTURE.md): the runtime's actions as the sim's, [`execute`] for one decision's
//! actions in an [`Env`], and [`AgentPolicy`], the agent as a [`Policy`]. The demo, the
//! evaluations, DAgger's rollouts, the browser build and the benchmarks all step the sim
//! through it.
//!
//! The action space has two tables, one per crate, because neither crate may depend on the
//! other: `pthink_runtime::ACTIONS` (the model's tokens, with the metres and degrees the
//! server reports) and `pthink_sim::Action` (what the sim executes). [`action`] maps by index
//! and checks the name, and this crate's tests hold the two tables equal, geometry included.

use pthink_runtime::{Agent, ChosenAction, Episode as AgentEpisode, StepOutput};
use pthink_sim::instruction::true_progress;
use pthink_sim::{Action, BoxError, Env, Episode, GroundTruth, Observation, Policy};
use std::collections::BTreeMap;
use std::sync::Arc;

#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error("the model produced action {index} (`{name}`), which the simulator does not have")]
    UnknownAction { index: usize, name: String },
    #[error(transparent)]
    Runtime(#[from] pthink_runtime::RuntimeError),
}

pub type Result<T> = std::result::Result<T, BridgeError>;

/// The sim's action for one of the runtime's: same index, same name.
pub fn action(a: &ChosenAction) -> Result<Action> {
    Action::from_index(a.index)
        .filter(|s| s.name() == a.name)
        .ok_or_else(|| BridgeError::UnknownAction {
            index: a.index,
            name: a.name.clone(),
        })
}

/// The actions a decision executes (`StepOutput::actions`), as the sim's.
pub fn actions(out: &StepOutput) -> Result<Vec<Action>> {
    out.actions.iter().map(action).collect()
}

/// What [`execute`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct Executed {
    /// The actions the sim executed, in order (those after the episode ended are not).
    pub actions: Vec<Action>,
    /// Whether the episode is over.
    pub done: bool,
}

/// Executes one decision's actions in `env`, stopping when the episode ends.
pub fn execute(env: &mut Env, out: &StepOutput) -> Result<Executed> {
    let mut done = env.done();
    let mut executed = Vec::new();
    for a in actions(out)? {
        if done {
            break;
        }
        executed.push(a);
        done = env.step(a);
    }
    Ok(Executed {
        actions: executed,
        done,
    })
}

/// The runtime's agent as a sim policy: one agent episode per sim episode, one decision per
/// call, its progress text recorded.
pub struct AgentPolicy {
    agent: Arc<Agent>,
    episode: Option<AgentEpisode>,
    oracle: Option<Oracle>,
    /// Progress text at each call of the current episode.
    pub progress: Vec<String>,
}

/// Ground-truth progress for the policy instead of the PRM's ([`AgentPolicy::with_oracle`]).
struct Oracle {
    truth: Arc<BTreeMap<u64, GroundTruth>>,
    /// The current episode's ground truth and instruction token ids.
    current: Option<(u64, Vec<u32>)>,
    /// The furthest expert step reached so far in the current episode.
    furthest: usize,
}

impl AgentPolicy {
    pub fn new(agent: Arc<Agent>) -> AgentPolicy {
        AgentPolicy {
            agent,
            episode: None,
            oracle: None,
            progress: Vec::new(),
        }
    }

    /// The agent with an oracle PRM, a diagnostic: at each decision the policy reads the
    /// ground-truth progress of the agent's position (the instruction's first round(k_true)
    /// tokens at the expert step nearest to where the agent stands, never moving back) in
    /// place of the PRM's. What a perfect PRM would buy in closed loop. `truth` holds the
    /// ground truth of every episode to be played.
    pub fn with_oracle(agent: Arc<Agent>, truth: Arc<BTreeMap<u64, GroundTruth>>) -> AgentPolicy {
        AgentPolicy {
            oracle: Some(Oracle {
                truth,
                current: None,
                furthest: 0,
            }),
            ..AgentPolicy::new(agent)
        }
    }
}

impl Policy for AgentPolicy {
    fn reset(&mut self, episode: &Episode) -> std::result::Result<(), BoxError> {
        self.episode = Some(self.agent.start(&episode.instruction_text)?);
        self.progress.clear();
        if let Some(o) = &mut self.oracle {
            if !o.truth.contains_key(&episode.episode_id) {
                return Err(format!(
                    "the oracle has no ground truth for episode {}",
                    episode.episode_id
                )
                .into());
            }
            let ids = self.agent.tokenizer.encode(&episode.instruction_text)?;
            if ids.len() != episode.instruction_tokens.len() {
                return Err(format!(
                    "episode {}: the tokenizer makes {} tokens of the instruction and the \
                     simulator {}, so the ground-truth spans do not apply",
                    episode.episode_id,
                    ids.len(),
                    episode.instruction_tokens.len()
                )
                .into());
            }
            o.current = Some((episode.episode_id, ids));
            o.furthest = 0;
        }
        Ok(())
    }

    fn act(&mut self, obs: &Observation<'_>) -> std::result::Result<Vec<Action>, BoxError> {
        let ep = self.episode.as_mut().ok_or("act before reset")?;
        let f = obs.frame();
        let (w, h) = (f.width as usize, f.height as usize);
        let out = match &mut self.oracle {
            None => ep.step(&f.data, w, h)?,
            Some(o) => {
                let (id, ids) = o.current.as_ref().ok_or("act before reset")?;
                let gt = &o.truth[id];
                let pose = obs.pose();
                o.furthest = o.furthest.max(gt.nearest_step((pose.x, pose.y)));
                let k = true_progress(&gt.sub_instructions, o.furthest)
                    .map(|(_, k)| k.round() as usize)
                    .unwrap_or(0)
                    .min(ids.len());
                ep.step_with_progress(&f.data, w, h, &ids[..k])?
            }
        };
        self.progress.push(out.progress.text.clone());
        Ok(actions(&out)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_runtime_and_the_sim_have_the_same_action_table() {
        assert_eq!(pthink_runtime::ACTIONS.len(), Action::ALL.len());
        for (i, (spec, a)) in pthink_runtime::ACTIONS.iter().zip(Action::ALL).enumerate() {
            assert_eq!(a.index(), i);
            assert_eq!(spec.name, a.name(), "action {i}");
            assert_eq!(spec.forward_m, a.forward_m(), "{}: metres", a.name());
            assert_eq!(spec.turn_deg, a.turn_deg(), "{}: degrees", a.name());
        }
    }

    #[test]
    fn an_action_the_sim_lacks_is_an_error_naming_it() {
        let ok = ChosenAction {
            index: 3,
            name: "left_15".into(),
            prob: 1.0,
        };
        assert_eq!(action(&ok).unwrap(), Action::Left15);
        for (index, name) in [(10, "fly"), (3, "right_15")] {
            let bad = ChosenAction {
                index,
                name: name.into(),
                prob: 1.0,
            };
            let e = action(&bad).unwrap_err().to_string();
            assert!(e.contains(name) && e.contains(&index.to_string()), "{e}");
        }
    }
}
