//! The interactive environment of one episode, and the episode runner any agent plugs into.

use crate::action::{Action, Pose};
use crate::episode::{Dataset, Episode, MAX_STEPS};
use crate::expert::expert_action;
use crate::map::MapOverlay;
use crate::metrics::{episode_metrics, EpisodeMetrics, Summary};
use crate::render::{Camera, Frame, Renderer};
use crate::world::{DistanceField, World};
use crate::SimError;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;

/// One episode being played.
#[derive(Clone, Debug)]
pub struct Env {
    world: Arc<World>,
    field: Arc<DistanceField>,
    renderer: Arc<Renderer>,
    episode: Episode,
    pose: Pose,
    positions: Vec<(f32, f32)>,
    actions: Vec<Action>,
    called_stop: bool,
    max_steps: usize,
}

impl Env {
    pub fn new(world: Arc<World>, episode: &Episode, camera: Camera) -> Env {
        let field = Arc::new(world.distance_field(episode.goal));
        let renderer = Arc::new(Renderer::new(&world, camera));
        Env::with_parts(world, field, renderer, episode)
    }

    fn with_parts(
        world: Arc<World>,
        field: Arc<DistanceField>,
        renderer: Arc<Renderer>,
        episode: &Episode,
    ) -> Env {
        Env {
            world,
            field,
            renderer,
            pose: episode.start,
            positions: vec![(episode.start.x, episode.start.y)],
            episode: episode.clone(),
            actions: Vec::new(),
            called_stop: false,
            max_steps: MAX_STEPS,
        }
    }

    pub fn episode(&self) -> &Episode {
        &self.episode
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    pub fn pose(&self) -> Pose {
        self.pose
    }

    /// Actions executed so far.
    pub fn steps(&self) -> usize {
        self.actions.len()
    }

    pub fn actions(&self) -> &[Action] {
        &self.actions
    }

    /// Positions visited, start first.
    pub fn positions(&self) -> &[(f32, f32)] {
        &self.positions
    }

    /// Whether the episode is over (stop called or the action cap reached).
    pub fn done(&self) -> bool {
        self.called_stop || self.actions.len() >= self.max_steps
    }

    /// The egocentric RGB frame at the current pose.
    pub fn observe(&self) -> Frame {
        self.renderer.render(&self.world, &self.pose)
    }

    /// Geodesic distance from the agent to the goal.
    pub fn distance_to_goal(&self) -> f32 {
        self.field.distance(self.pose.x, self.pose.y)
    }

    /// The expert's action from the current pose (privileged; for DAgger and baselines).
    pub fn expert_action(&self) -> Action {
        expert_action(&self.world, &self.field, &self.pose)
    }

    /// Executes one action; returns whether the episode is over. Actions after the end are
    /// ignored.
    pub fn step(&mut self, action: Action) -> bool {
        if self.done() {
            return true;
        }
        self.pose = self.world.apply(self.pose, action);
        self.actions.push(action);
        self.positions.push((self.pose.x, self.pose.y));
        if action == Action::Stop {
            self.called_stop = true;
        }
        self.done()
    }

    /// The top-down map overlay of the episode so far: reference and agent paths, start,
    /// agent, goal and its success radius.
    pub fn overlay(&self) -> MapOverlay {
        let ep = &self.episode;
        MapOverlay {
            reference_path: ep.reference_path.clone(),
            agent_path: self.positions.clone(),
            start: Some(ep.start),
            agent: Some(self.pose),
            goal: Some(ep.goal),
            goal_radius: ep.goal_radius,
        }
    }

    pub fn metrics(&self) -> EpisodeMetrics {
        episode_metrics(
            &self.field,
            &self.positions,
            self.actions.len(),
            self.called_stop,
            &self.episode.reference_path,
        )
    }
}

/// What a policy sees at a decision point. The frame is rendered on first use only, so that
/// agents that do not look (the expert, the random agent) cost nothing to render.
pub struct Observation<'a> {
    env: &'a Env,
    frame: std::cell::OnceCell<Frame>,
}

impl<'a> Observation<'a> {
    pub fn new(env: &'a Env) -> Observation<'a> {
        Observation {
            env,
            frame: std::cell::OnceCell::new(),
        }
    }

    pub fn frame(&self) -> &Frame {
        self.frame.get_or_init(|| self.env.observe())
    }

    pub fn instruction(&self) -> &str {
        &self.env.episode.instruction_text
    }

    pub fn episode(&self) -> &Episode {
        &self.env.episode
    }

    /// Actions executed so far in the episode.
    pub fn step(&self) -> usize {
        self.env.steps()
    }

    /// Privileged: the true pose.
    pub fn pose(&self) -> Pose {
        self.env.pose
    }

    /// Privileged: the expert's next action.
    pub fn expert_action(&self) -> Action {
        self.env.expert_action()
    }
}

pub type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// An agent the runner can drive. `act` returns the actions to execute before the next call
/// (one, or a chunk such as Progress-Think's 3); the runner stops early at `stop` or the cap.
pub trait Policy {
    fn reset(&mut self, _episode: &Episode) -> Result<(), BoxError> {
        Ok(())
    }
    fn act(&mut self, obs: &Observation<'_>) -> Result<Vec<Action>, BoxError>;
}

impl<F> Policy for F
where
    F: FnMut(&Observation<'_>) -> Result<Vec<Action>, BoxError>,
{
    fn act(&mut self, obs: &Observation<'_>) -> Result<Vec<Action>, BoxError> {
        self(obs)
    }
}

/// The shortest-path expert (upper bound).
pub struct ExpertPolicy;

impl Policy for ExpertPolicy {
    fn act(&mut self, obs: &Observation<'_>) -> Result<Vec<Action>, BoxError> {
        Ok(vec![obs.expert_action()])
    }
}

/// Uniformly random actions, seeded per episode (lower bound).
pub struct RandomPolicy {
    seed: u64,
    rng: ChaCha8Rng,
}

impl RandomPolicy {
    pub fn new(seed: u64) -> RandomPolicy {
        RandomPolicy {
            seed,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }
}

impl Policy for RandomPolicy {
    fn reset(&mut self, episode: &Episode) -> Result<(), BoxError> {
        self.rng = ChaCha8Rng::seed_from_u64(self.seed ^ episode.episode_id.wrapping_mul(0x9E37));
        Ok(())
    }
    fn act(&mut self, _obs: &Observation<'_>) -> Result<Vec<Action>, BoxError> {
        Ok(vec![
            Action::ALL[self.rng.random_range(0..Action::ALL.len())],
        ])
    }
}

/// Always `forward_75`, never stops (a blind baseline: SR is 0 by construction).
pub struct ForwardPolicy;

impl Policy for ForwardPolicy {
    fn act(&mut self, _obs: &Observation<'_>) -> Result<Vec<Action>, BoxError> {
        Ok(vec![Action::Forward75])
    }
}

/// One episode's result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub episode_id: u64,
    pub scene_id: String,
    #[serde(flatten)]
    pub metrics: EpisodeMetrics,
    pub actions: Vec<Action>,
    /// Model calls made (decision points).
    pub calls: usize,
    /// How far along the expert's path the agent got: the furthest expert step nearest to one
    /// of its positions ([`crate::GroundTruth::nearest_step`]; 0 is the start), and the
    /// expert's step count (its end). `None` without ground truth.
    #[serde(default)]
    pub furthest_expert_step: Option<(usize, usize)>,
}

/// Runs agents over a data set's episodes.
pub struct Runner<'d> {
    dataset: &'d Dataset,
    camera: Camera,
    worlds: BTreeMap<String, (Arc<World>, Arc<Renderer>)>,
}

impl<'d> Runner<'d> {
    pub fn new(dataset: &'d Dataset, camera: Camera) -> Runner<'d> {
        Runner {
            dataset,
            camera,
            worlds: BTreeMap::new(),
        }
    }

    /// A fresh environment for an episode; worlds and renderers are built once per scene.
    pub fn env(&mut self, episode: &Episode) -> Result<Env, SimError> {
        let (world, renderer) = match self.worlds.get(&episode.scene_id) {
            Some(w) => w.clone(),
            None => {
                let world = self.dataset.world(episode)?;
                let renderer = Arc::new(Renderer::new(&world, self.camera));
                self.worlds
                    .insert(episode.scene_id.clone(), (world.clone(), renderer.clone()));
                (world, renderer)
            }
        };
        let field = Arc::new(world.distance_field(episode.goal));
        Ok(Env::with_parts(world, field, renderer, episode))
    }

    /// Plays one episode to its end.
    pub fn run_episode(
        &mut self,
        episode: &Episode,
        policy: &mut dyn Policy,
    ) -> Result<EpisodeRecord, SimError> {
        let mut env = self.env(episode)?;
        let fail = |step: usize, e: BoxError| SimError::Policy {
            episode: episode.episode_id,
            step,
            message: e.to_string(),
        };
        policy.reset(episode).map_err(|e| fail(0, e))?;
        let mut calls = 0;
        while !env.done() {
            let actions = policy
                .act(&Observation::new(&env))
                .map_err(|e| fail(env.steps(), e))?;
            calls += 1;
            if actions.is_empty() {
                return Err(fail(env.steps(), "the policy returned no action".into()));
            }
            for a in actions {
                if env.step(a) {
                    break;
                }
            }
        }
        let furthest_expert_step = self
            .dataset
            .ground_truth
            .get(&episode.episode_id)
            .map(|gt| {
                let far = env
                    .positions()
                    .iter()
                    .map(|&p| gt.nearest_step(p))
                    .max()
                    .unwrap_or(0);
                (far, gt.actions.len())
            });
        Ok(EpisodeRecord {
            episode_id: episode.episode_id,
            scene_id: episode.scene_id.clone(),
            metrics: env.metrics(),
            actions: env.actions().to_vec(),
            calls,
            furthest_expert_step,
        })
    }

    /// Plays the first `limit` episodes (all when `None`), calling `on_episode` after each.
    pub fn run(
        &mut self,
        policy: &mut dyn Policy,
        limit: Option<usize>,
        mut on_episode: impl FnMut(&EpisodeRecord),
    ) -> Result<Evaluation, SimError> {
        let n = limit
            .unwrap_or(self.dataset.episodes.len())
            .min(self.dataset.episodes.len());
        let mut records = Vec::with_capacity(n);
        for episode in &self.dataset.episodes[..n] {
            let rec = self.run_episode(episode, policy)?;
            on_episode(&rec);
            records.push(rec);
        }
        let summary = Summary::of(records.iter().map(|r| &r.metrics));
        Ok(Evaluation { records, summary })
    }
}

/// Per-episode records and their summary.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Evaluation {
    pub records: Vec<EpisodeRecord>,
    pub summary: Summary,
}
