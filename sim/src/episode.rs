//! Episodes, splits and their seeded generation.

use crate::action::{Action, Pose};
use crate::expert::expert_trajectory;
use crate::house::House;
use crate::instruction::{self, Instruction, Style};
use crate::world::World;
use crate::SimError;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::sync::Arc;

/// VLN-CE's success distance, metres.
pub const SUCCESS_DISTANCE: f32 = 3.0;
/// VLN-CE's action cap per episode.
pub const MAX_STEPS: usize = 500;

/// One navigation episode: where to start, where to go, and how it is described.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    pub episode_id: u64,
    pub trajectory_id: u64,
    /// Scene file path relative to the data directory, e.g. `scenes/house_00012.json.gz`.
    pub scene_id: String,
    pub start: Pose,
    pub goal: (f32, f32),
    pub goal_radius: f32,
    pub geodesic_distance: f32,
    pub instruction_text: String,
    pub instruction_tokens: Vec<String>,
    /// Reference path on the floor plane (the expert's positions, start first).
    pub reference_path: Vec<(f32, f32)>,
}

/// Ground truth kept apart from the episodes (`{split}_gt.json.gz`), for evaluation only.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    pub episode_id: u64,
    /// Expert positions after every action, start first.
    pub locations: Vec<(f32, f32)>,
    pub actions: Vec<Action>,
    /// Sub-instruction alignment: token spans and expert action ranges.
    pub sub_instructions: Vec<instruction::SubInstruction>,
}

impl GroundTruth {
    /// The expert step whose position is nearest to `p` (the latest of equally near ones,
    /// so that a spot where the expert turned in place counts as turned). 0 without
    /// locations.
    pub fn nearest_step(&self, p: (f32, f32)) -> usize {
        let mut best = (f32::INFINITY, 0);
        for (i, l) in self.locations.iter().enumerate() {
            let d = (l.0 - p.0).powi(2) + (l.1 - p.1).powi(2);
            if d <= best.0 {
                best = (d, i);
            }
        }
        best.1
    }
}

/// The four splits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    Train,
    ValSeen,
    ValUnseen,
    RxrValUnseen,
}

impl Split {
    pub const ALL: [Split; 4] = [
        Split::Train,
        Split::ValSeen,
        Split::ValUnseen,
        Split::RxrValUnseen,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::ValSeen => "val_seen",
            Split::ValUnseen => "val_unseen",
            Split::RxrValUnseen => "rxr_val_unseen",
        }
    }

    pub fn style(self) -> Style {
        match self {
            Split::RxrValUnseen => Style::Rxr,
            _ => Style::R2r,
        }
    }

    /// Whether the split's houses are the training houses.
    pub fn seen_houses(self) -> bool {
        matches!(self, Split::Train | Split::ValSeen)
    }
}

impl std::str::FromStr for Split {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Split, SimError> {
        Split::ALL
            .into_iter()
            .find(|sp| sp.name() == s)
            .ok_or_else(|| SimError::UnknownSplit(s.to_string()))
    }
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Sizes and seed of a generated data set. The defaults are sized for training on a 2-core CPU.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetConfig {
    pub seed: u64,
    /// Houses of train and val_seen.
    pub train_houses: usize,
    /// Houses of val_unseen and rxr_val_unseen, never used in train.
    pub unseen_houses: usize,
    pub train_episodes: usize,
    pub val_seen_episodes: usize,
    pub val_unseen_episodes: usize,
    pub rxr_val_unseen_episodes: usize,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        DatasetConfig {
            seed: 0,
            train_houses: 48,
            unseen_houses: 12,
            train_episodes: 2000,
            val_seen_episodes: 100,
            val_unseen_episodes: 200,
            rxr_val_unseen_episodes: 200,
        }
    }
}

impl DatasetConfig {
    pub fn episodes(&self, split: Split) -> usize {
        match split {
            Split::Train => self.train_episodes,
            Split::ValSeen => self.val_seen_episodes,
            Split::ValUnseen => self.val_unseen_episodes,
            Split::RxrValUnseen => self.rxr_val_unseen_episodes,
        }
    }

    pub fn set_episodes(&mut self, split: Split, n: usize) {
        match split {
            Split::Train => self.train_episodes = n,
            Split::ValSeen => self.val_seen_episodes = n,
            Split::ValUnseen => self.val_unseen_episodes = n,
            Split::RxrValUnseen => self.rxr_val_unseen_episodes = n,
        }
    }

    /// Seeds of the split's houses. Seen and unseen seeds never overlap.
    pub fn house_seeds(&self, split: Split) -> Vec<u64> {
        let base = self.seed.wrapping_mul(1_000_003);
        if split.seen_houses() {
            (0..self.train_houses as u64).map(|i| base + i).collect()
        } else {
            (0..self.unseen_houses as u64)
                .map(|i| base + 500_000 + i)
                .collect()
        }
    }
}

/// A split in memory: episodes, their ground truth and their scenes.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub split: Split,
    pub episodes: Vec<Episode>,
    /// Ground truth by episode id.
    pub ground_truth: BTreeMap<u64, GroundTruth>,
    /// Scenes by scene id.
    pub scenes: BTreeMap<String, House>,
}

impl Dataset {
    /// Generates a split. Deterministic in `config` (same config, same episodes).
    pub fn generate(split: Split, config: &DatasetConfig) -> Result<Dataset, SimError> {
        let seeds = config.house_seeds(split);
        if seeds.is_empty() {
            return Err(SimError::Config(format!("split {split} has no houses")));
        }
        let mut worlds = Vec::with_capacity(seeds.len());
        for &seed in &seeds {
            worlds.push(World::new(House::generate(seed)?));
        }
        let split_tag = match split {
            Split::Train => 11,
            Split::ValSeen => 23,
            Split::ValUnseen => 37,
            Split::RxrValUnseen => 41,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed ^ (split_tag << 40));
        let target = config.episodes(split);
        let mut episodes = Vec::with_capacity(target);
        let mut ground_truth = BTreeMap::new();
        let mut failures = 0;
        while episodes.len() < target {
            let world = &worlds[episodes.len() % worlds.len()];
            let id = episodes.len() as u64 + 1;
            match sample_episode(world, id, split.style(), &mut rng) {
                Some((ep, gt)) => {
                    ground_truth.insert(id, gt);
                    episodes.push(ep);
                }
                None => {
                    failures += 1;
                    if failures > 200 * (target + 1) {
                        return Err(SimError::Config(format!(
                            "could not sample {target} episodes for {split}"
                        )));
                    }
                }
            }
        }
        let scenes = worlds
            .into_iter()
            .map(|w| (scene_id(&w.house.id), w.house))
            .filter(|(id, _)| episodes.iter().any(|e| &e.scene_id == id))
            .collect();
        Ok(Dataset {
            split,
            episodes,
            ground_truth,
            scenes,
        })
    }

    /// The default data set's `split` with only its first `episodes` episodes (at least 1, at
    /// most the default count): what `pthink demo`, the trainer's evaluation and the browser
    /// demo all play, so that their numbers are comparable.
    pub fn standard(split: Split, episodes: usize) -> Result<Dataset, SimError> {
        let mut c = DatasetConfig::default();
        c.set_episodes(split, episodes.min(c.episodes(split)).max(1));
        Dataset::generate(split, &c)
    }

    pub fn episode(&self, episode_id: u64) -> Result<&Episode, SimError> {
        self.episodes
            .iter()
            .find(|e| e.episode_id == episode_id)
            .ok_or_else(|| SimError::UnknownEpisode {
                split: self.split.name().to_string(),
                episode: episode_id.to_string(),
                known: match (
                    self.episodes.iter().map(|e| e.episode_id).min(),
                    self.episodes.iter().map(|e| e.episode_id).max(),
                ) {
                    (Some(lo), Some(hi)) => format!(
                        "its {} episodes have ids from {lo} to {hi}",
                        self.episodes.len()
                    ),
                    _ => "it has no episodes".to_string(),
                },
            })
    }

    /// The simulation world of an episode's scene.
    pub fn world(&self, episode: &Episode) -> Result<Arc<World>, SimError> {
        let house = self
            .scenes
            .get(&episode.scene_id)
            .ok_or_else(|| SimError::MissingScene {
                episode: episode.episode_id,
                scene: episode.scene_id.clone(),
            })?;
        Ok(Arc::new(World::new(house.clone())))
    }
}

/// The scene id (path relative to the data directory) of a house.
pub fn scene_id(house_id: &str) -> String {
    format!("scenes/{house_id}.json.gz")
}

fn sample_episode(
    world: &World,
    id: u64,
    style: Style,
    rng: &mut ChaCha8Rng,
) -> Option<(Episode, GroundTruth)> {
    let house = &world.house;
    if house.objects.is_empty() {
        return None;
    }
    let goal_object = rng.random_range(0..house.objects.len());
    let obj = &house.objects[goal_object];
    // Goal: a navigable point 0.3-0.9 m from the landmark, in its room.
    let (w, h) = world.grid_size();
    let near: Vec<usize> = (0..w * h)
        .filter(|&i| world.nav[i])
        .filter(|&i| {
            let (x, y) = world.cell_centre(i);
            let d = obj.distance_to(x, y);
            (0.3..=0.9).contains(&d) && world.room_at(x, y) == Some(obj.room)
        })
        .collect();
    if near.is_empty() {
        return None;
    }
    let goal = world.cell_centre(near[rng.random_range(0..near.len())]);
    let field = world.distance_field(goal);
    let starts: Vec<usize> = (0..w * h)
        .filter(|&i| {
            let d = field.at(i);
            if !d.is_finite() || !(4.0..=22.0).contains(&d) {
                return false;
            }
            let (x, y) = world.cell_centre(i);
            matches!(world.room_at(x, y), Some(r) if r != obj.room)
        })
        .collect();
    if starts.is_empty() {
        return None;
    }
    let (sx, sy) = world.cell_centre(starts[rng.random_range(0..starts.len())]);
    let heading = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
    let start = Pose::new(sx, sy, heading);
    let (actions, poses) = expert_trajectory(world, &field, start, MAX_STEPS);
    let end = poses.last()?;
    if actions.last() != Some(&Action::Stop) || field.distance(end.x, end.y) >= 1.0 {
        return None;
    }
    let instr: Instruction = instruction::generate(world, start, &poses, goal_object, style, rng)?;
    let mut locations = vec![(start.x, start.y)];
    locations.extend(poses.iter().map(|p| (p.x, p.y)));
    let mut reference_path = vec![(start.x, start.y)];
    for &(x, y) in &locations[1..] {
        if reference_path.last() != Some(&(x, y)) {
            reference_path.push((x, y));
        }
    }
    let episode = Episode {
        episode_id: id,
        trajectory_id: id,
        scene_id: scene_id(&house.id),
        start,
        goal,
        goal_radius: crate::episode::SUCCESS_DISTANCE,
        geodesic_distance: field.distance(start.x, start.y),
        instruction_text: instr.text,
        instruction_tokens: instr.tokens,
        reference_path,
    };
    let gt = GroundTruth {
        episode_id: id,
        locations,
        actions,
        sub_instructions: instr.sub_instructions,
    };
    Some((episode, gt))
}
