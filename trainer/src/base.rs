//! Stage 0: the base model, pthink's stand-in for NVILA-2B's pretraining (docs/METHOD.md,
//! "Stage 0"). One module of the agents' architecture (ViT, projector, decoder) learns, from
//! data the simulator makes for free and that holds no progress labels and no sub-instruction
//! boundaries:
//! - frame captions from the scene state: the room the camera is in, each visible landmark
//!   (category, colour, side, distance band) nearest first (`landmark_order`), and the visible
//!   doorways;
//! - dense targets at every image token of a captioned frame: the depth band of its region,
//!   and what its region shows (a landmark's category, `door`, `floor`, the room whose wall it
//!   is, or `none`), both from the renderer's scene state;
//! - inverse dynamics: the action between two consecutive frames;
//! - text: language modelling of train-split instructions, and copying a random prefix of
//!   one after `<progress>` (a copy skill, never paired with a trajectory).
//!
//! Both modules of every variant start from the base (`pthink train --base DIR`).
//!
//! Run directory: `run.json` (the [`BaseConfig`]), `log.jsonl`, `checkpoint/` (weights,
//! optimiser moments, state), `eval.json` (the last measurement on val_unseen houses), and
//! `model/`, a runtime model directory whose PRM and PG-VLA are both the base.

use crate::batch::{self, Seq};
use crate::config::Schedule;
use crate::error::{file_err, Result, TrainError};
use crate::module::TrainModule;
use crate::optim::AdamW;
use crate::run::{self, read_json, sim_tokenizer, write_json, Event, Observer};
use candle_core::Tensor;
use pthink_runtime::agent::preprocess;
use pthink_runtime::model_dir::{safetensors_name, Module};
use pthink_runtime::{preset, Mode, ModelConfig, ModelDir, Precision, Tokenizer};
use pthink_sim::world::Material;
use pthink_sim::{Action, Dataset, DatasetConfig, Dense, Label, Pose, Renderer, Split, World};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Everything a base run needs (`run.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BaseConfig {
    pub preset: String,
    pub seed: u64,
    /// Houses of the train split the frames come from (the sim's seeds; val_unseen's houses
    /// are never among them).
    pub train_houses: usize,
    pub schedule: Schedule,
    /// Samples of each task in one optimiser step.
    pub captions: usize,
    pub dynamics: usize,
    pub texts: usize,
    /// Weight of the instruction language-modelling tokens (copy tokens weigh 1).
    pub lm_weight: f64,
    /// Weight of the dense depth task: each image token of a captioned frame names the depth
    /// band of its region (`near` / `mid` / `far`, as in captions) through the LM head. 0: off
    /// (runs made before it existed).
    #[serde(default)]
    pub depth_weight: f64,
    /// Weight of the dense semantic task: each image token of a captioned frame names what its
    /// region shows ([`semantic_word`]), in a sequence of its own that starts `<bos> look`.
    /// 0: off (runs made before it existed).
    #[serde(default)]
    pub semantic_weight: f64,
    /// How many times a landmark's or a doorway's pixel counts when the dense semantic task
    /// picks the label a token's region shows ([`semantic_words`]): at 3 (the runs made before
    /// it was a setting, base3 among them) a landmark covering a quarter of the region names
    /// it, at 8 (small's default since models/base5) one covering an eighth.
    #[serde(default = "default_semantic_landmark_weight")]
    pub semantic_landmark_weight: u32,
    /// The regions the dense semantic task names ([`SemanticRegions`]; runs made before it was
    /// a setting name one per image token).
    #[serde(default)]
    pub semantic_regions: SemanticRegions,
    /// The order in which a caption lists the landmarks it keeps ([`LandmarkOrder`]; runs
    /// made before it was a setting list them nearest first).
    #[serde(default)]
    pub landmark_order: LandmarkOrder,
    /// Continue pretraining from this base (a base run or a model directory) rather than from
    /// random weights; the schedule (warm-up included) starts again.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<PathBuf>,
    /// Measure on val_unseen houses every this many steps (and at the end).
    pub eval_every: usize,
    /// Samples of each task in a measurement.
    pub eval_samples: usize,
    pub checkpoint_every: usize,
}

fn default_semantic_landmark_weight() -> u32 {
    3
}

/// The regions the dense semantic task names, each by [`semantic_words`]. Either way the
/// targets sit on the image tokens' rows of the `<bos> look` sequence; only the regions they
/// are read from differ.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SemanticRegions {
    /// One word per image token, for the region of the patches merged into it (16 x 16
    /// pixels at `small`): at landmark weight 8 a landmark needs 29 of its 256 pixels.
    #[default]
    Token,
    /// One word per patch of the tower (8 x 8 pixels at `small`), each a target of the image
    /// token that the patch is merged into, so a token names every label its patches show,
    /// each with a share of its weight: at landmark weight 8 a landmark needs 8 of a patch's 64
    /// pixels, the caption's own visibility floor.
    Patch,
}

/// The order of a caption's landmarks. Either way a caption keeps the [`MAX_LANDMARKS`]
/// nearest of those the frame shows; the order only decides which of them the caption names
/// next, so that naming the next landmark's category asks for a depth ranking (`nearest`) or
/// a position in the frame (`left_to_right`, by the mean column of its pixels).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LandmarkOrder {
    /// Nearest first, by the median depth of its pixels.
    #[default]
    Nearest,
    /// Leftmost first, by the mean column of its pixels.
    LeftToRight,
}

impl BaseConfig {
    pub fn new(preset_name: &str, seed: u64) -> Result<BaseConfig> {
        let sched = |steps, lr, warmup| Schedule {
            steps,
            lr,
            warmup,
            weight_decay: 0.01,
            clip: 1.0,
        };
        match preset_name {
            p if pthink_runtime::SMALL_PRESETS.contains(&p) => Ok(BaseConfig {
                preset: preset_name.into(),
                seed,
                train_houses: 240,
                // models/base5's recipe: one run from random weights, about 40 min on 2 cores.
                schedule: sched(3000, 1e-3, 100),
                captions: 32,
                dynamics: 24,
                texts: 16,
                lm_weight: 0.5,
                depth_weight: 1.0,
                semantic_weight: 1.0,
                semantic_landmark_weight: 8,
                semantic_regions: SemanticRegions::Token,
                landmark_order: LandmarkOrder::Nearest,
                init: None,
                eval_every: 250,
                eval_samples: 200,
                checkpoint_every: 100,
            }),
            "tiny" => Ok(BaseConfig {
                preset: preset_name.into(),
                seed,
                train_houses: 4,
                schedule: sched(6, 3e-3, 2),
                captions: 4,
                dynamics: 4,
                texts: 2,
                lm_weight: 0.5,
                depth_weight: 1.0,
                semantic_weight: 1.0,
                semantic_landmark_weight: 3,
                semantic_regions: SemanticRegions::Token,
                landmark_order: LandmarkOrder::Nearest,
                init: None,
                eval_every: 3,
                eval_samples: 8,
                checkpoint_every: 2,
            }),
            other => Err(TrainError::Config(format!(
                "preset `{other}` has no base-model defaults (pretrain tiny or {})",
                pthink_runtime::SMALL_PRESETS.join(", ")
            ))),
        }
    }

    pub fn validate(&self) -> Result<()> {
        if self.captions + self.dynamics + self.texts == 0 {
            return Err(TrainError::Config(
                "captions, dynamics and texts are all 0: nothing to train".into(),
            ));
        }
        if self.train_houses == 0 || self.checkpoint_every == 0 || self.eval_every == 0 {
            return Err(TrainError::Config(
                "train_houses, checkpoint_every and eval_every must be positive".into(),
            ));
        }
        Ok(())
    }
}

/// One attribute of a caption, for per-attribute accuracy.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Attribute {
    Room,
    Category,
    Colour,
    Side,
    Distance,
    Door,
    End,
}

impl Attribute {
    const ALL: [Attribute; 7] = [
        Attribute::Room,
        Attribute::Category,
        Attribute::Colour,
        Attribute::Side,
        Attribute::Distance,
        Attribute::Door,
        Attribute::End,
    ];
    fn name(self) -> &'static str {
        match self {
            Attribute::Room => "room",
            Attribute::Category => "category",
            Attribute::Colour => "colour",
            Attribute::Side => "side",
            Attribute::Distance => "distance",
            Attribute::Door => "door",
            Attribute::End => "end",
        }
    }
}

/// A caption: words, each tagged with the attribute it states.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Caption {
    pub words: Vec<(String, Attribute)>,
    /// Per listed landmark, in order: the share of the frame's pixels it covers.
    pub shares: Vec<f32>,
    /// Per listed landmark, in order: how much of it the frame shows.
    pub views: Vec<View>,
}

/// How much of a listed landmark a frame shows, from its dense rendering: all of it, a part
/// cut off by the frame's edge, or a part, the rest hidden behind a nearer surface (a wall, a
/// doorway's frame, another landmark). A small landmark that is whole is far; a small one cut
/// or hidden may be a sliver whose pixels do not show its shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum View {
    Whole,
    /// Some pixel on the frame's border (the frame's edge wins over a nearer surface).
    Cut,
    /// Some pixel beside a pixel of another surface, not the floor, at least [`HIDDEN_GAP`]
    /// nearer.
    Hidden,
}

/// How much nearer than a landmark's pixel a neighbouring pixel must be to hide part of it.
const HIDDEN_GAP: f32 = 0.1;

impl View {
    /// The key of the category accuracy of landmarks seen so ([`BaseEval::caption`]), over
    /// all landmarks and over those covering under 1/64 of the frame.
    fn keys(self) -> [&'static str; 2] {
        match self {
            View::Whole => [VIEW_KEYS[0], TINY_VIEW_KEYS[0]],
            View::Cut => [VIEW_KEYS[1], TINY_VIEW_KEYS[1]],
            View::Hidden => [VIEW_KEYS[2], TINY_VIEW_KEYS[2]],
        }
    }
}

/// The keys of the category accuracy of landmarks seen whole, cut by the frame's edge, partly
/// hidden ([`View`]).
const VIEW_KEYS: [&str; 3] = ["category_whole", "category_cut", "category_hidden"];

/// [`VIEW_KEYS`] over the landmarks covering under 1/64 of the frame.
const TINY_VIEW_KEYS: [&str; 3] = [
    "category_tiny_whole",
    "category_tiny_cut",
    "category_tiny_hidden",
];

impl Caption {
    pub fn text(&self) -> String {
        self.words
            .iter()
            .map(|(w, _)| w.as_str())
            .collect::<Vec<_>>()
            .join(" ")
    }
}

/// Doorways visible at most this far; at most this many landmarks and doorways.
const MAX_RANGE: f32 = 8.0;
const MAX_LANDMARKS: usize = 4;
const MAX_DOORS: usize = 2;
/// A landmark is visible, and captioned, where it covers at least one pixel in this many of
/// the frame (8 at 64 x 64, 32 at 128 x 128).
const VISIBLE_SHARE: usize = 512;
/// A landmark is on the left (right) where the mean column of its pixels lies in this share of
/// the frame's width from the left (right) edge: the ray 0.27 of the forward axis to the side
/// at a 90-degree field of view, the doorways' rule.
const SIDE_EDGE: f32 = 0.5 - 0.27 / 2.0;

/// Every word a caption can use (the tokenizer must know them).
pub fn caption_vocabulary() -> String {
    use pthink_sim::house::{Category, Colour, RoomKind};
    let mut w: Vec<String> = RoomKind::ALL.iter().map(|r| r.name().to_string()).collect();
    w.extend(Category::ALL.iter().map(|c| c.name().to_string()));
    w.extend(Colour::ALL.iter().map(|c| c.name().to_string()));
    w.extend(
        [
            "caption", "door", "left", "ahead", "right", "near", "mid", "far", "none",
        ]
        .map(String::from),
    );
    w.join(" ")
}

/// The keys of the category accuracy of near, mid and far landmarks in [`BaseEval::caption`].
const CATEGORY_BANDS: [&str; 3] = ["category_near", "category_mid", "category_far"];

/// The key of the order-free category diagnostic: the first token of a landmark's category
/// predicted as that of any landmark the caption has not listed yet (`LandmarkTarget::unlisted`).
const CATEGORY_ANY: &str = "category_unlisted";

/// The key of the recognition diagnostic: the first token of a landmark's category predicted
/// right among the categories' first tokens only (whether the caption lists one more landmark
/// left out; the nearest-first order kept).
const CATEGORY_AMONG: &str = "category_among";

/// The keys of the category accuracy by the share of the frame a landmark covers: under 1/64
/// (less than one 8-pixel patch of a 64-pixel frame), 1/64 to 1/16 (under one 2x2-merged
/// token's region), 1/16 or more.
const SIZE_BANDS: [&str; 3] = ["category_tiny", "category_small", "category_large"];

/// The [`SIZE_BANDS`] key of a landmark covering `share` of the frame.
fn size_key(share: f32) -> &'static str {
    if share < 1.0 / 64.0 {
        SIZE_BANDS[0]
    } else if share < 1.0 / 16.0 {
        SIZE_BANDS[1]
    } else {
        SIZE_BANDS[2]
    }
}

/// The recognition keys of [`CATEGORY_BANDS`], in the same order.
const AMONG_BANDS: [&str; 3] = [
    "category_near_among",
    "category_mid_among",
    "category_far_among",
];

/// The order-free keys of [`CATEGORY_BANDS`], in the same order.
const UNLISTED_BANDS: [&str; 3] = [
    "category_near_unlisted",
    "category_mid_unlisted",
    "category_far_unlisted",
];

/// The order-free key of a [`CATEGORY_BANDS`] key.
fn any_key(band: &str) -> Option<&'static str> {
    let i = CATEGORY_BANDS.iter().position(|b| *b == band)?;
    Some(UNLISTED_BANDS[i])
}

/// The recognition key of a [`CATEGORY_BANDS`] key.
fn among_key(band: &str) -> Option<&'static str> {
    let i = CATEGORY_BANDS.iter().position(|b| *b == band)?;
    Some(AMONG_BANDS[i])
}

/// Counts one scored word under each key of `keys` that is there: (hits, words).
fn tally<'a>(
    hits: &mut std::collections::BTreeMap<&'a str, (f64, f64)>,
    keys: [Option<&'a str>; 2],
    hit: bool,
) {
    for k in keys.into_iter().flatten() {
        let e = hits.entry(k).or_default();
        e.0 += hit as u8 as f64;
        e.1 += 1.0;
    }
}

/// The [`CATEGORY_BANDS`] key of a distance band word.
fn band_key(band: &str) -> Option<&'static str> {
    match band {
        "near" => Some(CATEGORY_BANDS[0]),
        "mid" => Some(CATEGORY_BANDS[1]),
        "far" => Some(CATEGORY_BANDS[2]),
        _ => None,
    }
}

/// The caption's distance band of `d` metres (also the dense depth task's).
fn distance_band(d: f32) -> &'static str {
    if d < 1.5 {
        "near"
    } else if d < 3.0 {
        "mid"
    } else {
        "far"
    }
}

fn side_and_band(pose: &Pose, p: (f32, f32)) -> Option<(f32, &'static str, &'static str)> {
    let (fx, fy) = pose.dir();
    let (dx, dy) = (p.0 - pose.x, p.1 - pose.y);
    let ahead = dx * fx + dy * fy;
    let right = dx * fy - dy * fx;
    let dist = (dx * dx + dy * dy).sqrt();
    // Inside the 90-degree field of view, in front of the camera.
    if ahead <= 0.05 || right.abs() > ahead || dist > MAX_RANGE {
        return None;
    }
    let side = if right > ahead * 0.27 {
        "right"
    } else if right < -ahead * 0.27 {
        "left"
    } else {
        "ahead"
    };
    Some((dist, side, distance_band(dist)))
}

/// Whether walls leave the line of sight from the camera to `p` open (sampled every 5 cm;
/// the last 15 cm, inside the target, are not checked).
fn line_of_sight(world: &World, from: (f32, f32), p: (f32, f32)) -> bool {
    let len = ((p.0 - from.0).powi(2) + (p.1 - from.1).powi(2)).sqrt();
    let n = ((len - 0.15).max(0.0) / 0.05).ceil() as usize;
    (0..n).all(|i| {
        let t = i as f32 * 0.05 / len.max(1e-6);
        let m = world.material_at(from.0 + (p.0 - from.0) * t, from.1 + (p.1 - from.1) * t);
        !matches!(m, Material::Wall | Material::Frame)
    })
}

/// The caption of the view from `pose`, from the scene state and the frame's dense rendering
/// `dense` (`Renderer::render_dense` at `pose`): the room; the [`MAX_LANDMARKS`] nearest
/// landmarks the frame shows (at least one pixel in [`VISIBLE_SHARE`]; near by the median
/// depth of their pixels), in `order`, each with its side (the mean column of its pixels) and
/// that depth's band; the doorways whose centre is in view with a clear line of sight.
pub fn caption(world: &World, pose: &Pose, dense: &Dense, order: LandmarkOrder) -> Caption {
    let house = &world.house;
    let mut c = Caption::default();
    let push = |s: &str, a: Attribute, c: &mut Caption| {
        for w in s.split_whitespace() {
            c.words.push((w.to_string(), a));
        }
    };
    let room = world
        .room_at(pose.x, pose.y)
        .map(|r| house.rooms[r].kind.name())
        .unwrap_or("none");
    push(room, Attribute::Room, &mut c);
    let width = dense.frame.width as usize;
    let height = dense.frame.height as usize;
    let min_pixels = (dense.objects.len() / VISIBLE_SHARE).max(1);
    // Per landmark: its pixels' columns summed, their depths, and how much of it they show.
    let mut shown: Vec<(usize, Vec<f32>, View)> =
        vec![(0, Vec::new(), View::Whole); house.objects.len()];
    for (i, &o) in dense.objects.iter().enumerate() {
        let Some((cols, depths, view)) = (o as usize).checked_sub(1).and_then(|k| shown.get_mut(k))
        else {
            continue;
        };
        let (r, c) = (i / width, i % width);
        *cols += c;
        depths.push(dense.depth[i]);
        if r == 0 || c == 0 || r + 1 == height || c + 1 == width {
            *view = View::Cut;
        } else if *view == View::Whole {
            let hides = |j: usize| {
                dense.objects[j] != o
                    && dense.labels[j] != Label::Floor
                    && dense.depth[j] < dense.depth[i] - HIDDEN_GAP
            };
            if [i - 1, i + 1, i - width, i + width].into_iter().any(hides) {
                *view = View::Hidden;
            }
        }
    }
    /// A landmark the frame shows: the median depth of its pixels, their mean column (a share
    /// of the width), the landmark, its side, its pixels and its view.
    struct Seen<'a> {
        depth: f32,
        column: f32,
        object: &'a pthink_sim::house::Object,
        side: &'static str,
        pixels: usize,
        view: View,
    }
    let mut seen: Vec<Seen> = house
        .objects
        .iter()
        .zip(&mut shown)
        .filter(|(_, (_, depths, _))| depths.len() >= min_pixels)
        .map(|(object, (cols, depths, view))| {
            depths.sort_by(f32::total_cmp);
            let column = (*cols as f32 / depths.len() as f32 + 0.5) / width as f32;
            let side = if column < SIDE_EDGE {
                "left"
            } else if column > 1.0 - SIDE_EDGE {
                "right"
            } else {
                "ahead"
            };
            Seen {
                depth: depths[depths.len() / 2],
                column,
                object,
                side,
                pixels: depths.len(),
                view: *view,
            }
        })
        .collect();
    // Nearest first; equal depths keep the house's order (stable sorts: deterministic).
    seen.sort_by(|a, b| a.depth.total_cmp(&b.depth));
    seen.truncate(MAX_LANDMARKS);
    if order == LandmarkOrder::LeftToRight {
        seen.sort_by(|a, b| a.column.total_cmp(&b.column));
    }
    for l in seen {
        c.shares.push(l.pixels as f32 / dense.objects.len() as f32);
        c.views.push(l.view);
        push(l.object.category.name(), Attribute::Category, &mut c);
        push(l.object.colour.name(), Attribute::Colour, &mut c);
        push(l.side, Attribute::Side, &mut c);
        push(distance_band(l.depth), Attribute::Distance, &mut c);
    }
    let mut doors: Vec<(f32, &str, &str)> = house
        .doors
        .iter()
        .filter_map(|d| {
            let p = d.centre();
            let (dist, side, band) = side_and_band(pose, p)?;
            line_of_sight(world, (pose.x, pose.y), p).then_some((dist, side, band))
        })
        .collect();
    doors.sort_by(|a, b| a.0.total_cmp(&b.0));
    for (_, side, band) in doors.into_iter().take(MAX_DOORS) {
        push("door", Attribute::Door, &mut c);
        push(side, Attribute::Side, &mut c);
        push(band, Attribute::Distance, &mut c);
    }
    c
}

/// The houses of one side of the split, with their renderers.
pub struct Houses {
    worlds: Vec<(Arc<World>, Renderer)>,
    instructions: Vec<String>,
}

impl Houses {
    /// Train houses (`train_houses` of them) or val_unseen's, rendering at `size` pixels.
    pub fn new(split: Split, train_houses: usize, size: usize, seed: u64) -> Result<Houses> {
        let cfg = DatasetConfig {
            seed,
            train_houses,
            train_episodes: train_houses * 4,
            val_unseen_episodes: 12,
            ..DatasetConfig::default()
        };
        let ds = Dataset::generate(split, &cfg)?;
        let camera = crate::data::camera(size);
        let worlds = ds
            .scenes
            .values()
            .map(|h| {
                let w = Arc::new(World::new(h.clone()));
                let r = Renderer::new(&w, camera);
                (w, r)
            })
            .collect();
        Ok(Houses {
            worlds,
            instructions: ds
                .episodes
                .into_iter()
                .map(|e| e.instruction_text)
                .collect(),
        })
    }

    fn pose(&self, rng: &mut ChaCha8Rng) -> (usize, Pose) {
        loop {
            let h = rng.random_range(0..self.worlds.len());
            let w = &self.worlds[h].0;
            let (wm, hm) = w.house.size_m();
            let (x, y) = (rng.random::<f32>() * wm, rng.random::<f32>() * hm);
            if w.is_navigable(x, y) {
                let heading = rng.random::<f32>() * std::f32::consts::TAU;
                return (h, Pose::new(x, y, heading));
            }
        }
    }
}

/// One sample of the pretraining tasks, made from a generator seeded per sample.
pub enum Sample {
    Caption {
        frame: Vec<u8>,
        caption: Caption,
        /// Each image token's depth band ([`depth_bands`]).
        depth: Vec<&'static str>,
        /// Per image token, the words of the dense semantic task ([`semantic_targets`]).
        semantic: Vec<Vec<&'static str>>,
    },
    Dynamics {
        before: Vec<u8>,
        after: Vec<u8>,
        action: Action,
    },
}

fn caption_sample(h: &Houses, rng: &mut ChaCha8Rng, task: CaptionTask) -> Sample {
    let (i, pose) = h.pose(rng);
    let (w, r) = &h.worlds[i];
    let d = r.render_dense(w, &pose);
    let size = r.camera().width as usize;
    let caption = caption(w, &pose, &d, task.order);
    Sample::Caption {
        frame: d.frame.data,
        caption,
        semantic: semantic_targets(
            w,
            &d.labels,
            size,
            task.grid,
            task.merge,
            task.landmark_weight,
        ),
        depth: depth_bands(&d.depth, size, task.grid),
    }
}

/// The word the dense semantic task names a label by: a landmark's category, `door` (a
/// doorway's frame or lintel), `floor`, the room kind whose wall it is (its first word:
/// `living` for the living room), or `none` (the ceiling, a wall of no room). Every such word
/// is one token of the sim's tokenizer, and no two labels share one.
pub fn semantic_word(world: &World, label: Label) -> &'static str {
    let first = |s: &'static str| s.split(' ').next().unwrap_or(s);
    match label {
        Label::Object(c) => first(c.name()),
        Label::Door => "door",
        Label::Floor => "floor",
        Label::Wall(Some(r)) => first(world.house.rooms[r].kind.name()),
        Label::Wall(None) | Label::Ceiling => "none",
    }
}

/// What each image token's region shows (row-major tokens, each covering a square of
/// `size / grid` pixels): the label with the most pixels, where landmark and door pixels
/// count `landmark_weight` times (at 3, a landmark covering a quarter of a region names it
/// rather than the wall behind).
pub fn semantic_words(
    world: &World,
    labels: &[Label],
    size: usize,
    grid: usize,
    landmark_weight: u32,
) -> Vec<&'static str> {
    let mut counts: Vec<(Label, u32)> = Vec::new();
    token_regions(size, grid)
        .map(|region| {
            counts.clear();
            for i in region {
                let l = labels[i];
                let w = if matches!(l, Label::Object(_) | Label::Door) {
                    landmark_weight
                } else {
                    1
                };
                match counts.iter_mut().find(|(k, _)| *k == l) {
                    Some((_, n)) => *n += w,
                    None => counts.push((l, w)),
                }
            }
            // The first of the most frequent (pixel order breaks ties: deterministic).
            let mut best = counts[0];
            for &c in &counts[1..] {
                if c.1 > best.1 {
                    best = c;
                }
            }
            semantic_word(world, best.0)
        })
        .collect()
}

/// Per image token (row-major, `grid` a side), the words of the dense semantic task: what each
/// of its `merge x merge` subregions shows ([`semantic_words`] on a grid `merge` times as
/// fine), row-major within the token. `merge` 1 names each token's whole region
/// ([`SemanticRegions::Token`]); the projector's merge names each patch
/// ([`SemanticRegions::Patch`]).
pub fn semantic_targets(
    world: &World,
    labels: &[Label],
    size: usize,
    grid: usize,
    merge: usize,
    landmark_weight: u32,
) -> Vec<Vec<&'static str>> {
    let fine = grid * merge;
    let words = semantic_words(world, labels, size, fine, landmark_weight);
    (0..grid * grid)
        .map(|t| {
            let (y, x) = (t / grid * merge, t % grid * merge);
            (0..merge * merge)
                .map(|k| words[(y + k / merge) * fine + x + k % merge])
                .collect()
        })
        .collect()
}

fn dynamics_sample(h: &Houses, rng: &mut ChaCha8Rng) -> Sample {
    loop {
        let (i, pose) = h.pose(rng);
        let (w, r) = &h.worlds[i];
        let action = Action::ALL[rng.random_range(0..9)];
        let next = w.apply(pose, action);
        // A forward move that a wall cut short looks like a shorter move: keep full moves.
        if action.forward_m() > 0.0 && next.dist(&pose) < action.forward_m() - 0.02 {
            continue;
        }
        return Sample::Dynamics {
            before: r.render(w, &pose).data,
            after: r.render(w, &next).data,
            action,
        };
    }
}

fn sample_rng(seed: u64, tag: u64, i: u64) -> ChaCha8Rng {
    let mut x =
        seed ^ tag.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ i.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 29)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ChaCha8Rng::seed_from_u64(x ^ (x >> 32))
}

/// How a caption sample is made: `grid`, image tokens a side; `merge`, subregions a side of
/// each token that the semantic task names ([`semantic_targets`]); `landmark_weight`, the
/// semantic task's ([`semantic_words`]); `order`, the caption's ([`LandmarkOrder`]).
#[derive(Clone, Copy)]
struct CaptionTask {
    grid: usize,
    merge: usize,
    landmark_weight: u32,
    order: LandmarkOrder,
}

impl CaptionTask {
    fn of(cfg: &BaseConfig, model: &ModelConfig) -> CaptionTask {
        CaptionTask {
            grid: grid(model),
            merge: match cfg.semantic_regions {
                SemanticRegions::Token => 1,
                SemanticRegions::Patch => model.pgvla.merge,
            },
            landmark_weight: cfg.semantic_landmark_weight,
            order: cfg.landmark_order,
        }
    }
}

/// `n` caption and `n` dynamics samples (`tag` separates steps and the evaluation set),
/// rendered in parallel; deterministic in (seed, tag).
fn samples(
    h: &Houses,
    (seed, tag): (u64, u64),
    captions: usize,
    dynamics: usize,
    task: CaptionTask,
) -> Vec<Sample> {
    crate::parallel::install(|| {
        (0..captions + dynamics)
            .into_par_iter()
            .map(|i| {
                let mut rng = sample_rng(seed, tag, i as u64);
                if i < captions {
                    caption_sample(h, &mut rng, task)
                } else {
                    dynamics_sample(h, &mut rng)
                }
            })
            .collect()
    })
}

/// Sequences and frames of a set of samples, plus text samples.
struct Built {
    seqs: Vec<Seq>,
    pixels: Vec<Tensor>,
    /// Per target: the task and attribute it scores.
    kinds: Vec<(Task, Option<Attribute>)>,
    /// Each landmark's first category token, by target index.
    landmarks: std::collections::HashMap<usize, LandmarkTarget>,
}

/// What the base eval scores a landmark's first category token by, beside the token itself.
struct LandmarkTarget {
    /// The first category tokens of this landmark and of every landmark listed after it. A
    /// caption lists landmarks in its [`LandmarkOrder`], so naming the next one's category also
    /// means knowing which of the visible ones comes next; a prediction in this set names a visible
    /// landmark that the caption has not listed yet (the order-free diagnostic of
    /// [`BaseEval::caption`]).
    unlisted: Vec<u32>,
    /// The [`SIZE_BANDS`] key of the share of the frame the landmark covers.
    size: Option<&'static str>,
    /// The [`VIEW_KEYS`] key of how much of it the frame shows, and the [`TINY_VIEW_KEYS`] one
    /// where it covers under 1/64 of the frame.
    view: [Option<&'static str>; 2],
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Task {
    /// A caption word; for a landmark's category, the distance band of that landmark.
    Caption(Option<&'static str>),
    Depth,
    /// A token of the dense semantic task; `true` where its region shows a landmark.
    Semantic(bool),
    Dynamics,
    Lm,
    Copy,
}

/// The depth band of each image token's region (row-major tokens, each covering a square of
/// `size / grid` pixels): the median depth, banded as captions band distances.
fn depth_bands(depth: &[f32], size: usize, grid: usize) -> Vec<&'static str> {
    token_regions(size, grid)
        .map(|region| {
            let mut vals: Vec<f32> = region.map(|i| depth[i]).collect();
            vals.sort_by(|a, b| a.total_cmp(b));
            distance_band(vals[vals.len() / 2])
        })
        .collect()
}

/// The pixels (row-major indices into a `size x size` frame) of each image token's region,
/// tokens row-major, each region a square of `size / grid` pixels read row by row.
fn token_regions(size: usize, grid: usize) -> impl Iterator<Item = impl Iterator<Item = usize>> {
    let cell = size / grid;
    (0..grid * grid).map(move |t| {
        let (y0, x0) = (t / grid * cell, t % grid * cell);
        (y0..y0 + cell).flat_map(move |y| (x0..x0 + cell).map(move |x| y * size + x))
    })
}

/// The weights of the tasks whose weight is configurable.
#[derive(Clone, Copy)]
struct Weights {
    lm: f32,
    depth: f32,
    semantic: f32,
}

impl Weights {
    fn of(c: &BaseConfig) -> Weights {
        Weights {
            lm: c.lm_weight as f32,
            depth: c.depth_weight as f32,
            semantic: c.semantic_weight as f32,
        }
    }
}

/// A step's batches, each its own pass and backward, run at once on the trainer's pool: one
/// pass per task (their sequence lengths differ, and padding them to the longest costs more
/// than the extra passes), the captions and the frame pairs each in two halves so that both
/// cores get about the same work. Which parts there are does not depend on the threads, so a
/// step gives the same bits on any number of them. `all`: `captions` captions, then the frame
/// pairs.
fn step_parts(
    all: &[Sample],
    captions: usize,
    texts: &[(Vec<u32>, usize)],
    tok: &Tokenizer,
    model: &ModelConfig,
    w: Weights,
) -> Result<Vec<Built>> {
    let (caps, dyns) = all.split_at(captions);
    let (c0, c1) = caps.split_at(caps.len() / 2);
    let (d0, d1) = dyns.split_at(dyns.len() / 2);
    let mut parts = Vec::new();
    for half in [c0, c1, d0, d1] {
        parts.push(build(half, &[], tok, model, w)?);
    }
    parts.push(build(&[], texts, tok, model, w)?);
    parts.retain(|b| !b.seqs.is_empty());
    Ok(parts)
}

/// Image tokens a side of one frame.
fn grid(model: &ModelConfig) -> usize {
    (model.pgvla.tokens_per_frame() as f64).sqrt().round() as usize
}

fn build(
    samples: &[Sample],
    texts: &[(Vec<u32>, usize)],
    tok: &Tokenizer,
    model: &ModelConfig,
    weights: Weights,
) -> Result<Built> {
    let sp = &tok.special;
    let size = model.pgvla.vision.image_size;
    let per_frame = model.pgvla.tokens_per_frame();
    let marker = pthink_runtime::prompt::frame_marker(sp);
    let caption_marker = tok.encode("caption")?;
    let look = tok.encode("look")?;
    let categories: Vec<u32> = pthink_sim::house::Category::ALL
        .iter()
        .map(|c| Ok(tok.encode(c.name())?[0]))
        .collect::<Result<_>>()?;
    let mut b = Built {
        seqs: Vec::new(),
        pixels: Vec::new(),
        kinds: Vec::new(),
        landmarks: Default::default(),
    };
    let frame = |b: &mut Built, rgb: &[u8]| -> Result<usize> {
        b.pixels.push(preprocess(rgb, size, size, size)?);
        Ok(b.pixels.len() - 1)
    };
    for s in samples {
        let mut q = Seq::new();
        match s {
            Sample::Caption {
                frame: f,
                caption,
                depth,
                semantic,
            } => {
                let fi = frame(&mut b, f)?;
                if weights.semantic > 0.0 {
                    // Its own sequence: the depth task scores the same rows of the caption's.
                    let mut s = Seq::new();
                    s.tokens(&[sp.bos]);
                    s.tokens(&look);
                    let at = s.image(&marker, fi, per_frame);
                    for (j, words) in semantic.iter().enumerate() {
                        // A token's words share its weight (one word: the whole of it).
                        let w = weights.semantic / (per_frame * words.len()) as f32;
                        for word in words {
                            let id = tok.encode(word)?[0];
                            s.targets(at + j, &[id], w, 0);
                            b.kinds
                                .push((Task::Semantic(categories.contains(&id)), None));
                        }
                    }
                    b.seqs.push(s);
                }
                q.tokens(&[sp.bos]);
                let at = q.image(&marker, fi, per_frame);
                if weights.depth > 0.0 {
                    for (j, band) in depth.iter().enumerate() {
                        let id = tok.encode(band)?;
                        q.targets(at + j, &id[..1], weights.depth / per_frame as f32, 0);
                        b.kinds.push((Task::Depth, None));
                    }
                }
                let mut words: Vec<u32> = Vec::new();
                let mut attrs = Vec::new();
                // (token index in `words`, first category token) of each landmark, in order.
                let mut landmarks: Vec<(usize, u32)> = Vec::new();
                for (i, (w, a)) in caption.words.iter().enumerate() {
                    let starts = *a == Attribute::Category
                        && (i == 0 || caption.words[i - 1].1 != Attribute::Category);
                    // A category's landmark is banded by the next distance word.
                    let band = (*a == Attribute::Category)
                        .then(|| {
                            caption.words[i..]
                                .iter()
                                .find(|(_, b)| *b == Attribute::Distance)
                                .and_then(|(d, _)| band_key(d))
                        })
                        .flatten();
                    for (j, id) in tok.encode(w)?.into_iter().enumerate() {
                        if starts && j == 0 {
                            landmarks.push((words.len(), id));
                        }
                        words.push(id);
                        attrs.push((Some(*a), band));
                    }
                }
                // The caption's targets start after the kinds pushed so far.
                for (l, &(at, _)) in landmarks.iter().enumerate() {
                    let size = caption.shares.get(l).map(|&share| size_key(share));
                    let target = LandmarkTarget {
                        unlisted: landmarks[l..].iter().map(|&(_, id)| id).collect(),
                        size,
                        view: match caption.views.get(l).map(|v| v.keys()) {
                            Some([all, tiny]) => {
                                [Some(all), (size == Some(SIZE_BANDS[0])).then_some(tiny)]
                            }
                            None => [None, None],
                        },
                    };
                    b.landmarks.insert(b.kinds.len() + at, target);
                }
                let mut input = caption_marker.clone();
                input.extend_from_slice(&words);
                let first = q.tokens(&input) + caption_marker.len() - 1;
                words.push(sp.eos);
                attrs.push((Some(Attribute::End), None));
                q.targets(first, &words, 1.0 / words.len() as f32, 0);
                b.kinds
                    .extend(attrs.into_iter().map(|(a, band)| (Task::Caption(band), a)));
            }
            Sample::Dynamics {
                before,
                after,
                action,
            } => {
                let f0 = frame(&mut b, before)?;
                let f1 = frame(&mut b, after)?;
                q.tokens(&[sp.bos]);
                q.image(&marker, f0, per_frame);
                q.image(&marker, f1, per_frame);
                let row = q.tokens(&[sp.actions]);
                q.targets(row, &[sp.action[action.index()]], 1.0, 0);
                b.kinds.push((Task::Dynamics, None));
            }
        }
        b.seqs.push(q);
    }
    for (ins, k) in texts {
        let mut q = Seq::new();
        let row = q.tokens(&[sp.bos]);
        q.tokens(ins);
        let lm = weights.lm / ins.len().max(1) as f32;
        q.targets(row, ins, lm, 0);
        b.kinds.extend(ins.iter().map(|_| (Task::Lm, None)));
        let mut copy = vec![sp.progress];
        copy.extend_from_slice(&ins[..*k]);
        let at = q.tokens(&copy);
        let mut target = ins[..*k].to_vec();
        target.push(sp.eos);
        q.targets(at, &target, 1.0 / target.len() as f32, 0);
        b.kinds.extend(target.iter().map(|_| (Task::Copy, None)));
        b.seqs.push(q);
    }
    Ok(b)
}

/// Per-task and per-attribute accuracy (argmax, teacher-forced: each word given the words
/// before it) and the inverse-dynamics accuracy over the 10 action tokens.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BaseEval {
    pub step: usize,
    /// Caption accuracy per attribute (fraction of that attribute's words predicted right), and
    /// of the category words of near, mid and far landmarks (`category_near`, `_mid`, `_far`).
    /// The measure is `category`. A diagnostic beside it, `category_unlisted` (and
    /// `category_near_unlisted`, `_mid_`, `_far_`): the share of landmarks whose first category
    /// token is predicted as that of any landmark the caption has not listed yet, which scores
    /// recognition without the nearest-first order (two far landmarks a few cm apart in depth
    /// make the strict score a coin flip). Another, `category_among` (and `_near_among`, ...):
    /// the first category token predicted right among the categories' first tokens only, which
    /// leaves out whether the caption goes on to one more landmark (predicting the doorways or
    /// the end instead is the commonest error on far landmarks). And the first category token's
    /// accuracy by the share of the frame the landmark covers (`category_tiny`, `_small`,
    /// `_large`: under 1/64, to 1/16, more), and by how much of it the frame shows
    /// (`category_whole`, `_cut`, `_hidden`, [`View`]; `category_tiny_whole`, ... for those
    /// under 1/64).
    pub caption: std::collections::BTreeMap<String, f64>,
    /// How many words each key of `caption` scored (landmarks, for the per-landmark keys).
    #[serde(default)]
    pub caption_words: std::collections::BTreeMap<String, usize>,
    pub caption_nll: f64,
    pub dynamics_accuracy: f64,
    pub dynamics_nll: f64,
    pub copy_accuracy: f64,
    /// Share of image tokens whose depth band is predicted right (when the task is on).
    #[serde(default)]
    pub depth_accuracy: f64,
    /// Share of the semantic task's targets predicted right (the argmax of the token's row),
    /// over all targets and over those that name a landmark (when the task is on). At
    /// [`SemanticRegions::Patch`] a target is a patch and the four of a token share one row, so
    /// a token whose patches show two labels gets at most one of them right: a lower number
    /// that does not compare with a `token` run's.
    #[serde(default)]
    pub semantic_accuracy: f64,
    #[serde(default)]
    pub semantic_landmark_accuracy: f64,
    pub samples: usize,
    /// Which draw of samples ([`Pretrainer::evaluate_on`]; 0: the run's own).
    #[serde(default)]
    pub draw: u64,
    pub split: String,
    /// What the model takes things for (teacher-forced, the most frequent cells first, right
    /// predictions kept too so that each class's accuracy can be read off): every listed
    /// landmark's first category token against the best token over the whole vocabulary, per
    /// distance band (`task` `near`, `mid`, `far`) and by how much of it the frame shows
    /// (`whole`, `cut`, `hidden`: [`View`]), and each frame pair's action against the best of
    /// the action tokens (`task` `dynamics`).
    #[serde(default)]
    pub confusions: Vec<Confusion>,
}

/// One cell of [`BaseEval::confusions`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Confusion {
    pub task: String,
    pub truth: String,
    pub predicted: String,
    pub count: usize,
}

impl BaseEval {
    /// The `n` most frequent wrong predictions of `task` (`near`, `mid`, `far`, `whole`,
    /// `cut`, `hidden` or `dynamics`, as in [`BaseEval::confusions`]) as `truth -> predicted
    /// count`, and the accuracy per true class (`class right/all`), fewest right first.
    pub fn confusion_summary(&self, task: &str, n: usize) -> String {
        let cells: Vec<&Confusion> = self.confusions.iter().filter(|c| c.task == task).collect();
        let errors: usize = cells
            .iter()
            .filter(|c| c.truth != c.predicted)
            .map(|c| c.count)
            .sum();
        let top: Vec<String> = cells
            .iter()
            .filter(|c| c.truth != c.predicted)
            .take(n)
            .map(|c| format!("{} -> {} {}", c.truth, c.predicted, c.count))
            .collect();
        let mut per: std::collections::BTreeMap<&str, (usize, usize)> = Default::default();
        for c in &cells {
            let e = per.entry(c.truth.as_str()).or_default();
            e.0 += (c.truth == c.predicted) as usize * c.count;
            e.1 += c.count;
        }
        let mut per: Vec<(&str, (usize, usize))> = per.into_iter().collect();
        per.sort_by(|a, b| {
            let r = |x: &(usize, usize)| x.0 as f64 / x.1.max(1) as f64;
            r(&a.1).total_cmp(&r(&b.1)).then(a.0.cmp(b.0))
        });
        let per: Vec<String> = per
            .iter()
            .map(|(t, (h, n))| format!("{t} {h}/{n}"))
            .collect();
        format!(
            "{task}: {errors} wrong: {}; right per class: {}",
            if top.is_empty() {
                "-".to_string()
            } else {
                top.join(", ")
            },
            per.join(", ")
        )
    }

    pub fn summary(&self) -> String {
        // A share in percent, or `-` where the samples held no such word (a band no landmark
        // of a small measurement fell in).
        let c = |k: &str| {
            self.caption
                .get(k)
                .map_or_else(|| "-".to_string(), |v| format!("{:.1}", v * 100.0))
        };
        let n = |k: &str| self.caption_words.get(k).copied().unwrap_or(0);
        format!(
            "base on {} ({} samples a task{}, step {}): caption room {}% category {}% (near / mid / far landmarks {} / {} / {}%; naming any landmark not yet listed {}%: {} / {} / {}%; among categories only {}%: {} / {} / {}%; landmarks under 1/64, 1/64 to 1/16, over 1/16 of the frame {} / {} / {}% of {} / {} / {}; seen whole, cut by the frame's edge, partly hidden {} / {} / {}% of {} / {} / {}, those under 1/64 {} / {} / {}% of {} / {} / {}) colour {}% side {}% distance {}% door {}%; inverse dynamics {:.1}%; prefix copy {:.1}%; depth bands {:.1}%; semantic tokens {:.1}% (landmark tokens {:.1}%)",
            self.split,
            self.samples,
            if self.draw == 0 {
                String::new()
            } else {
                format!(" of draw {}", self.draw)
            },
            self.step,
            c("room"),
            c("category"),
            c(CATEGORY_BANDS[0]),
            c(CATEGORY_BANDS[1]),
            c(CATEGORY_BANDS[2]),
            c(CATEGORY_ANY),
            c(UNLISTED_BANDS[0]),
            c(UNLISTED_BANDS[1]),
            c(UNLISTED_BANDS[2]),
            c(CATEGORY_AMONG),
            c(AMONG_BANDS[0]),
            c(AMONG_BANDS[1]),
            c(AMONG_BANDS[2]),
            c(SIZE_BANDS[0]),
            c(SIZE_BANDS[1]),
            c(SIZE_BANDS[2]),
            n(SIZE_BANDS[0]),
            n(SIZE_BANDS[1]),
            n(SIZE_BANDS[2]),
            c(VIEW_KEYS[0]),
            c(VIEW_KEYS[1]),
            c(VIEW_KEYS[2]),
            n(VIEW_KEYS[0]),
            n(VIEW_KEYS[1]),
            n(VIEW_KEYS[2]),
            c(TINY_VIEW_KEYS[0]),
            c(TINY_VIEW_KEYS[1]),
            c(TINY_VIEW_KEYS[2]),
            n(TINY_VIEW_KEYS[0]),
            n(TINY_VIEW_KEYS[1]),
            n(TINY_VIEW_KEYS[2]),
            c("colour"),
            c("side"),
            c("distance"),
            c("door"),
            self.dynamics_accuracy * 100.0,
            self.copy_accuracy * 100.0,
            self.depth_accuracy * 100.0,
            self.semantic_accuracy * 100.0,
            self.semantic_landmark_accuracy * 100.0
        )
    }
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct BaseState {
    step: usize,
    seconds: f64,
    /// The length of `log.jsonl` when this checkpoint was written: a resumed run cuts the log
    /// back to it, so that the steps it redoes are logged once (absent in older checkpoints).
    #[serde(default)]
    log_bytes: Option<u64>,
}

/// A stage-0 run.
pub struct Pretrainer {
    pub dir: PathBuf,
    pub cfg: BaseConfig,
    pub model: ModelConfig,
    pub tok: Tokenizer,
    pub base: TrainModule,
    state: BaseState,
    train: Houses,
    unseen: Houses,
    /// Stop after this many optimiser steps in this process (tests: simulate a kill).
    pub stop_after: Option<usize>,
    /// The run directory's lock (`crate::run::lock_run`), held while this pretrainer lives.
    _lock: std::fs::File,
}

/// The model directory a `--base` argument names: a base run (its `model/`) or a model
/// directory itself.
pub fn base_model_dir(dir: &Path) -> Result<ModelDir> {
    for d in [dir.join("model"), dir.to_path_buf()] {
        if let Ok(d) = ModelDir::open(d) {
            return Ok(d);
        }
    }
    Err(file_err(
        dir,
        "is neither a base run with a finished model/ nor a model directory (run `pthink pretrain` first, and let it finish)",
    ))
}

/// The weights file of the base a run starts from (`--init`), if it names one.
fn init_weights(cfg: &BaseConfig) -> Result<Option<PathBuf>> {
    cfg.init
        .as_deref()
        .map(|init| Ok(base_model_dir(init)?.weights_path(Module::PgVla, Precision::F32)))
        .transpose()
}

impl Pretrainer {
    pub fn create(dir: &Path, cfg: BaseConfig) -> Result<Pretrainer> {
        cfg.validate()?;
        // Before anything is written: a missing init leaves no run directory behind.
        let weights = init_weights(&cfg)?;
        crate::run::refuse_existing_run(dir)?;
        let lock = crate::run::lock_run(dir)?;
        crate::run::refuse_existing_run(dir)?;
        write_json(&dir.join("run.json"), &cfg)?;
        Pretrainer::open(dir, cfg, lock, weights.as_deref())
    }

    pub fn resume(dir: &Path) -> Result<Pretrainer> {
        let cfg: BaseConfig = read_json(&dir.join("run.json"))?;
        let lock = crate::run::lock_run(dir)?;
        let ck = dir.join("checkpoint");
        let checkpointed = ck.join("state.json").exists();
        // A finished run kept without its checkpoint (the committed bases).
        let finished = if checkpointed {
            None
        } else {
            ModelDir::open(dir.join("model")).ok()
        };
        // The weights the run goes on from: its checkpoint's, else its model's, else those it
        // started from. A run with weights of its own does not read its `--init`, which may be
        // gone by now (a kept run restored on a new machine).
        let weights = if checkpointed {
            Some(ck.join(safetensors_name("base")))
        } else if let Some(model) = &finished {
            Some(model.weights_path(Module::PgVla, Precision::F32))
        } else {
            init_weights(&cfg)?
        };
        let mut p = Pretrainer::open(dir, cfg, lock, weights.as_deref())?;
        if checkpointed {
            p.state = read_json(&ck.join("state.json"))?;
            if let Some(n) = p.state.log_bytes {
                run::cut_log(dir, n)?;
            }
        } else if finished.is_some() {
            p.state.step = p.cfg.schedule.steps;
        }
        Ok(p)
    }

    /// The pretrainer of `dir`, its base loaded from `weights` (random weights where `None`).
    fn open(
        dir: &Path,
        cfg: BaseConfig,
        lock: std::fs::File,
        weights: Option<&Path>,
    ) -> Result<Pretrainer> {
        let tok = sim_tokenizer()?;
        let model = preset(&cfg.preset, tok.vocab_size())?;
        let max_pos = model.max_sequence(Module::PgVla) + model.max_instruction_tokens;
        let base = TrainModule::new(
            &model.pgvla,
            cfg.seed.wrapping_mul(2).wrapping_add(7),
            max_pos,
        )?;
        let v = &model.pgvla.vision;
        let patches = v.image_size / v.patch_size;
        if cfg.semantic_regions == SemanticRegions::Patch && patches % model.pgvla.merge != 0 {
            return Err(TrainError::Config(format!(
                "semantic_regions `patch` needs whole tokens: preset `{}` merges its {patches} x {patches} patches {m} x {m}",
                cfg.preset,
                m = model.pgvla.merge
            )));
        }
        let size = v.image_size;
        let train = Houses::new(Split::Train, cfg.train_houses, size, 0)?;
        let unseen = Houses::new(Split::ValUnseen, cfg.train_houses, size, 0)?;
        if let Some(f) = weights {
            base.load(f)?;
        }
        Ok(Pretrainer {
            dir: dir.to_path_buf(),
            cfg,
            model,
            tok,
            base,
            state: BaseState::default(),
            train,
            unseen,
            stop_after: None,
            _lock: lock,
        })
    }

    fn log(&self, v: serde_json::Value) -> Result<()> {
        run::append_log(&self.dir, v)
    }

    fn texts(
        &self,
        houses: &Houses,
        rng: &mut ChaCha8Rng,
        n: usize,
    ) -> Result<Vec<(Vec<u32>, usize)>> {
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            let t = &houses.instructions[rng.random_range(0..houses.instructions.len())];
            let ids = self.tok.encode(t)?;
            let k = rng.random_range(0..=ids.len());
            out.push((ids, k));
        }
        Ok(out)
    }

    /// The loss of one batch and its per-target scores.
    fn pass(&self, built: &Built, mode: Mode, norm: usize) -> Result<(Tensor, batch::Scored)> {
        let vlm = &self.base.vlm;
        let frames = if built.pixels.is_empty() {
            None
        } else {
            Some(vlm.encode_frames(&Tensor::cat(&built.pixels, 0)?, mode)?)
        };
        let scored = batch::forward(vlm, &built.seqs, frames.as_ref(), mode)?;
        let loss = scored.weighted_nll(norm as f64)?;
        Ok((loss, scored))
    }

    /// Measures the base on val_unseen houses (or train houses with `seen`), on the run's
    /// `eval_samples` samples a task.
    pub fn evaluate(&self, seen: bool) -> Result<BaseEval> {
        self.evaluate_on(seen, self.cfg.eval_samples, 0)
    }

    /// [`Pretrainer::evaluate`] on `n` samples a task, of draw `draw`: draw 0 is the run's own
    /// (its first `eval_samples` samples are those the run logged), any other draw is another
    /// set of frames from the same houses, to tell a result from one draw's luck.
    pub fn evaluate_on(&self, seen: bool, n: usize, draw: u64) -> Result<BaseEval> {
        let houses = if seen { &self.train } else { &self.unseen };
        let tag = (0xE7A1_0000 + seen as u64) ^ (draw << 32);
        let task = CaptionTask::of(&self.cfg, &self.model);
        let all = samples(houses, (self.cfg.seed, tag), n, n, task);
        let mut rng = sample_rng(self.cfg.seed, tag + 7, 0);
        let texts = self.texts(houses, &mut rng, n.min(100))?;
        let mut hits: std::collections::BTreeMap<&str, (f64, f64)> = Default::default();
        let (mut cap_nll, mut cap_n, mut dyn_hit, mut dyn_nll, mut dyn_n) =
            (0.0, 0.0, 0.0, 0.0, 0.0);
        let (mut copy_hit, mut copy_n) = (0.0, 0.0);
        let (mut depth_hit, mut depth_n) = (0.0, 0.0);
        // (hits, tokens) over all semantic tokens and over landmark tokens.
        let mut sem = [(0.0, 0.0); 2];
        let mut confusions: std::collections::BTreeMap<(&str, u32, u32), usize> =
            Default::default();
        let categories: Vec<u32> = pthink_sim::house::Category::ALL
            .iter()
            .filter_map(|c| {
                let first = c.name().split(' ').next().unwrap_or_default();
                self.tok.token_to_id(first)
            })
            .collect();
        let chunk = 64;
        for (ci, part) in all.chunks(chunk).enumerate() {
            let tx = if ci == 0 { &texts[..] } else { &[][..] };
            let built = build(part, tx, &self.tok, &self.model, Weights::of(&self.cfg))?;
            let (_, scored) = self.pass(&built, Mode::Infer, built.seqs.len())?;
            let stats = scored.target_stats(&[])?;
            let best_action = scored.best_among(&self.tok.special.action)?;
            let best_category = scored.best_among(&categories)?;
            let best: Vec<u32> = scored.rows.argmax(1)?.to_vec1()?;
            for (i, ((nll, ok), (task, attr))) in stats.iter().zip(&built.kinds).enumerate() {
                match task {
                    Task::Caption(band) => {
                        if let Some(landmark) = built.landmarks.get(&i) {
                            // One cell by its distance band, one by its view.
                            let truth = scored.targets[i].token;
                            for key in [*band, landmark.view[0]].into_iter().flatten() {
                                let task = key.trim_start_matches("category_");
                                *confusions.entry((task, truth, best[i])).or_default() += 1;
                            }
                            let right = best_category[i] == scored.targets[i].token;
                            tally(
                                &mut hits,
                                [Some(CATEGORY_AMONG), band.and_then(among_key)],
                                right,
                            );
                            let any = landmark.unlisted.contains(&best[i]);
                            tally(&mut hits, [Some(CATEGORY_ANY), band.and_then(any_key)], any);
                            tally(&mut hits, [landmark.size, None], *ok);
                            tally(&mut hits, landmark.view, *ok);
                        }
                        cap_nll += nll;
                        cap_n += 1.0;
                        tally(&mut hits, [attr.map(|a| a.name()), *band], *ok);
                    }
                    Task::Dynamics => {
                        let truth = scored.targets[i].token;
                        *confusions
                            .entry(("dynamics", truth, best_action[i]))
                            .or_default() += 1;
                        dyn_hit += (best_action[i] == truth) as u8 as f64;
                        dyn_nll += nll;
                        dyn_n += 1.0;
                    }
                    Task::Copy => {
                        copy_hit += *ok as u8 as f64;
                        copy_n += 1.0;
                    }
                    Task::Depth => {
                        depth_hit += *ok as u8 as f64;
                        depth_n += 1.0;
                    }
                    Task::Semantic(landmark) => {
                        for s in &mut sem[..1 + *landmark as usize] {
                            s.0 += *ok as u8 as f64;
                            s.1 += 1.0;
                        }
                    }
                    Task::Lm => {}
                }
            }
        }
        let mut caption = std::collections::BTreeMap::new();
        let mut caption_words = std::collections::BTreeMap::new();
        for k in Attribute::ALL
            .iter()
            .map(|a| a.name())
            .chain(CATEGORY_BANDS)
            .chain([CATEGORY_ANY])
            .chain(UNLISTED_BANDS)
            .chain([CATEGORY_AMONG])
            .chain(AMONG_BANDS)
            .chain(SIZE_BANDS)
            .chain(VIEW_KEYS)
            .chain(TINY_VIEW_KEYS)
        {
            if let Some((h, n)) = hits.get(k) {
                caption.insert(k.to_string(), h / n.max(1.0));
                caption_words.insert(k.to_string(), *n as usize);
            }
        }
        // Special tokens (the end, the actions) decode to nothing: name them.
        let sp = &self.tok.special;
        let word = |t: u32| match self.tok.decode(&[t]) {
            Ok(w) if !w.is_empty() => w,
            _ if t == sp.eos => "<eos>".to_string(),
            _ => match sp.action.iter().position(|&a| a == t) {
                Some(k) => Action::from_index(k).map_or(format!("#{t}"), |a| a.to_string()),
                None => format!("#{t}"),
            },
        };
        let mut confusions: Vec<Confusion> = confusions
            .into_iter()
            .map(|((task, truth, predicted), count)| Confusion {
                task: task.to_string(),
                truth: word(truth),
                predicted: word(predicted),
                count,
            })
            .collect();
        // Most frequent first; the map's order breaks ties (deterministic).
        confusions.sort_by_key(|c| std::cmp::Reverse(c.count));
        Ok(BaseEval {
            confusions,
            step: self.state.step,
            caption,
            caption_words,
            caption_nll: cap_nll / f64::max(cap_n, 1.0),
            dynamics_accuracy: dyn_hit / f64::max(dyn_n, 1.0),
            dynamics_nll: dyn_nll / f64::max(dyn_n, 1.0),
            copy_accuracy: copy_hit / f64::max(copy_n, 1.0),
            depth_accuracy: depth_hit / f64::max(depth_n, 1.0),
            semantic_accuracy: sem[0].0 / f64::max(sem[0].1, 1.0),
            semantic_landmark_accuracy: sem[1].0 / f64::max(sem[1].1, 1.0),
            samples: n,
            draw,
            split: if seen {
                "train houses"
            } else {
                "val_unseen houses"
            }
            .into(),
        })
    }

    /// Trains from the saved step to the end; writes `model/` and `eval.json`.
    pub fn run(&mut self, obs: &mut dyn Observer) -> Result<()> {
        let sched = self.cfg.schedule.clone();
        let ck = self.dir.join("checkpoint");
        let mut opt = AdamW::new(self.base.vars())?;
        if self.state.step > 0 {
            opt.load(&ck.join(safetensors_name("adam")), self.state.step)?;
        }
        let from = self.state.step;
        obs.event(&Event::BaseStart {
            steps: sched.steps,
            from,
        });
        let mut budget = self.stop_after;
        // Training seconds so far, carried across resumes (counted at each checkpoint).
        let mut last = Instant::now();
        for step in from..sched.steps {
            if let Some(b) = budget.as_mut() {
                if *b == 0 {
                    return Ok(());
                }
                *b -= 1;
            }
            let ts = Instant::now();
            let c = &self.cfg;
            let all = samples(
                &self.train,
                (c.seed, step as u64 + 1),
                c.captions,
                c.dynamics,
                CaptionTask::of(c, &self.model),
            );
            let mut rng = sample_rng(c.seed, 0x7E47, step as u64);
            let texts = self.texts(&self.train, &mut rng, c.texts)?;
            let w = Weights::of(c);
            let parts = step_parts(&all, c.captions, &texts, &self.tok, &self.model, w)?;
            // Per sample, not per sequence: a caption's semantic sequence is part of its sample.
            let total = c.captions + c.dynamics + texts.len();
            let t_data = ts.elapsed().as_secs_f64();
            // The parts on every core at once, their gradients summed in part order.
            let (grads, l, _) = crate::stages::grads_in_parallel(&parts, |b| {
                let (loss, _) = self.pass(b, Mode::Train, total)?;
                Ok((loss, crate::stages::Metrics::new()))
            })?;
            let lr = sched.lr_at(step);
            let info = opt.step(&grads, lr, sched.weight_decay, sched.clip)?;
            self.state.step = step + 1;
            let mut metrics = crate::stages::Metrics::new();
            metrics.insert("loss".into(), l);
            metrics.insert("grad_norm".into(), info.grad_norm);
            self.log(serde_json::json!({"stage": "base", "step": step, "lr": lr, "loss": l,
                "grad_norm": info.grad_norm, "seconds": ts.elapsed().as_secs_f64(), "data_seconds": t_data}))?;
            obs.event(&Event::BaseStep {
                step,
                metrics: &metrics,
            });
            if (step + 1) % self.cfg.checkpoint_every == 0 || step + 1 == sched.steps {
                self.state.seconds += last.elapsed().as_secs_f64();
                last = Instant::now();
                self.checkpoint(&opt)?;
            }
            if (step + 1) % self.cfg.eval_every == 0 && step + 1 < sched.steps {
                let e = self.evaluate(false)?;
                obs.event(&Event::Info(e.summary()));
                self.log(serde_json::json!({"event": "eval", "eval": e}))?;
            }
        }
        let e = self.evaluate(false)?;
        obs.event(&Event::Info(e.summary()));
        self.log(serde_json::json!({"event": "eval", "eval": e}))?;
        write_json(&self.dir.join("eval.json"), &e)?;
        self.write_model(&self.dir.join("model"))?;
        self.log(serde_json::json!({"event": "done", "seconds": self.state.seconds}))?;
        Ok(())
    }

    fn checkpoint(&self, opt: &AdamW) -> Result<()> {
        let ck = self.dir.join("checkpoint");
        std::fs::create_dir_all(&ck).map_err(|e| file_err(&ck, e))?;
        self.base.save(&ck.join(safetensors_name("base")))?;
        opt.save(&ck.join(safetensors_name("adam")))?;
        let state = BaseState {
            log_bytes: run::log_len(&self.dir),
            ..self.state.clone()
        };
        write_json(&ck.join("state.json"), &state)
    }

    /// A runtime model directory whose two modules are the base (f32).
    pub fn write_model(&self, dir: &Path) -> Result<()> {
        run::write_model_dir(
            dir,
            &self.model,
            &self.tok,
            &self.base,
            &self.base,
            &[Precision::F32],
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_confusion_summary_lists_the_errors_and_each_class_right() {
        let cell = |task: &str, truth: &str, predicted: &str, count| Confusion {
            task: task.into(),
            truth: truth.into(),
            predicted: predicted.into(),
            count,
        };
        let e = BaseEval {
            confusions: vec![
                cell("far", "lamp", "door", 5),
                cell("far", "lamp", "lamp", 3),
                cell("far", "plant", "plant", 4),
                cell("far", "plant", "lamp", 1),
                cell("near", "sofa", "bed", 7),
            ],
            ..BaseEval::default()
        };
        assert_eq!(
            e.confusion_summary("far", 8),
            "far: 6 wrong: lamp -> door 5, plant -> lamp 1; right per class: lamp 3/8, plant 4/5"
        );
        assert_eq!(
            e.confusion_summary("far", 1),
            "far: 6 wrong: lamp -> door 5; right per class: lamp 3/8, plant 4/5"
        );
        assert_eq!(
            e.confusion_summary("mid", 8),
            "mid: 0 wrong: -; right per class: "
        );
    }

    /// A step's parts (the captions and frame pairs in halves, on the pool at once) give the
    /// loss and gradients of one pass per task, within float rounding.
    #[test]
    fn step_parts_equal_one_pass_per_task() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = BaseConfig::new("tiny", 3).unwrap();
        let p = Pretrainer::create(dir.path(), cfg.clone()).unwrap();
        let all = samples(&p.train, (3, 1), 6, 5, CaptionTask::of(&p.cfg, &p.model));
        let mut rng = sample_rng(3, 0x7E47, 0);
        let texts = p.texts(&p.train, &mut rng, 3).unwrap();
        let total = 6 + 5 + texts.len();
        let w = Weights::of(&cfg);
        let parts = step_parts(&all, 6, &texts, &p.tok, &p.model, w).unwrap();
        assert_eq!(parts.len(), 5);
        let (grads, loss, _) = crate::stages::grads_in_parallel(&parts, |b| {
            Ok((
                p.pass(b, Mode::Train, total)?.0,
                crate::stages::Metrics::new(),
            ))
        })
        .unwrap();
        // One pass per task, one backward.
        let (caps, dyns) = all.split_at(6);
        let mut terms = Vec::new();
        for b in [
            build(caps, &[], &p.tok, &p.model, w).unwrap(),
            build(dyns, &[], &p.tok, &p.model, w).unwrap(),
            build(&[], &texts, &p.tok, &p.model, w).unwrap(),
        ] {
            terms.push(p.pass(&b, Mode::Train, total).unwrap().0);
        }
        let one = Tensor::stack(&terms, 0).unwrap().sum_all().unwrap();
        let one_grads = one.backward().unwrap();
        let one = one.to_scalar::<f32>().unwrap() as f64;
        assert!(
            (loss - one).abs() < 1e-5 * one.abs().max(1.0),
            "{loss} vs {one}"
        );
        let max_abs = |t: &Tensor| t.abs()?.max_all()?.to_scalar::<f32>();
        let mut checked = 0;
        for (name, v) in p.base.vars() {
            // (The tower's last layer feeds nothing: the projector reads the one before.)
            let (Some(a), Some(b)) = (grads.get(v.as_tensor()), one_grads.get(v.as_tensor()))
            else {
                assert!(
                    grads.get(v.as_tensor()).is_none() && one_grads.get(v.as_tensor()).is_none(),
                    "{name}: a gradient in one of the two only"
                );
                continue;
            };
            let diff = max_abs(&(a - b).unwrap()).unwrap();
            let scale = max_abs(b).unwrap();
            assert!(
                diff <= 1e-4 * scale.max(1e-3),
                "{name}: {diff} against {scale}"
            );
            checked += 1;
        }
        assert!(checked > 10);
    }

    /// At `patch` each image token's row of the `<bos> look` sequence holds its patches' four
    /// words, each a quarter of the token's weight, so a frame's semantic weight is the same as
    /// at `token`, where each row holds one word.
    #[test]
    fn patch_regions_give_each_token_its_patches_words_at_a_quarter_weight() {
        let tok = sim_tokenizer().unwrap();
        let model = preset("tiny", tok.vocab_size()).unwrap();
        let houses = Houses::new(Split::Train, 4, model.pgvla.vision.image_size, 0).unwrap();
        let mut cfg = BaseConfig::new("tiny", 0).unwrap();
        let per_frame = model.pgvla.tokens_per_frame();
        let mut weights = Vec::new();
        for (regions, words) in [(SemanticRegions::Token, 1), (SemanticRegions::Patch, 4)] {
            cfg.semantic_regions = regions;
            let all = samples(&houses, (0, 1), 3, 0, CaptionTask::of(&cfg, &model));
            let b = build(&all, &[], &tok, &model, Weights::of(&cfg)).unwrap();
            let mut total = 0.0;
            for (s, seq) in all.iter().zip(b.seqs.chunks(2)) {
                let Sample::Caption { semantic, .. } = s else {
                    panic!("a caption sample expected")
                };
                let targets = &seq[0].targets;
                assert_eq!(targets.len(), per_frame * words, "{regions:?}");
                let first = targets[0].row;
                for (k, t) in targets.iter().enumerate() {
                    assert_eq!(t.row, first + k / words, "{regions:?}: target {k}");
                    let want = semantic[k / words][k % words];
                    assert_eq!(
                        t.token,
                        tok.encode(want).unwrap()[0],
                        "{regions:?}: target {k}"
                    );
                    total += t.weight as f64;
                }
            }
            weights.push(total);
        }
        assert!(
            (weights[0] - 3.0 * cfg.semantic_weight).abs() < 1e-5,
            "{weights:?}"
        );
        assert!((weights[0] - weights[1]).abs() < 1e-5, "{weights:?}");
    }

    /// A base run made before the landmark weight and the landmark order were settings reads
    /// as the weight and the order it used.
    #[test]
    fn old_base_runs_read_the_landmark_weight_they_used() {
        let cfg = BaseConfig::new("small", 0).unwrap();
        let mut json = serde_json::to_value(&cfg).unwrap();
        json.as_object_mut()
            .unwrap()
            .remove("semantic_landmark_weight");
        json.as_object_mut().unwrap().remove("landmark_order");
        json.as_object_mut().unwrap().remove("semantic_regions");
        let old: BaseConfig = serde_json::from_value(json).unwrap();
        assert_eq!(old.semantic_landmark_weight, 3);
        assert_ne!(
            cfg.semantic_landmark_weight, 3,
            "small's default is models/base5's 8"
        );
        assert_eq!(
            old,
            BaseConfig {
                semantic_landmark_weight: 3,
                ..cfg
            }
        );
    }

    /// A landmark of 10 pixels inside one 8-pixel patch: too small to name its 16-pixel token
    /// (10 x 8 against 246 floor pixels), but its patch names it (80 against 54), as one of the
    /// four words of the token that patch is merged into, in the patch's place.
    #[test]
    fn patch_regions_name_a_landmark_too_small_for_its_token() {
        use pthink_sim::house::{Category, House};
        let world = World::new(House::generate(3).unwrap());
        let mut labels = vec![Label::Floor; 64 * 64];
        // Patch (row 2, column 5): pixels 16..24 down, 40..48 across; token (1, 2).
        for (y, x) in (18..20).flat_map(|y| (41..46).map(move |x| (y, x))) {
            labels[y * 64 + x] = Label::Object(Category::ALL[0]);
        }
        let name = semantic_word(&world, Label::Object(Category::ALL[0]));
        let token = semantic_targets(&world, &labels, 64, 4, 1, 8);
        assert!(token.iter().all(|w| w == &["floor"]), "{token:?}");
        let patch = semantic_targets(&world, &labels, 64, 4, 2, 8);
        assert_eq!(patch.len(), 16);
        for (t, words) in patch.iter().enumerate() {
            // Within token 6 (row 1, column 2), the patch at row 0, column 1: its second word.
            let want: Vec<&str> = (0..4)
                .map(|k| if t == 6 && k == 1 { name } else { "floor" })
                .collect();
            assert_eq!(words, &want, "token {t}");
        }
    }

    /// Each landmark's first category target carries the categories of it and of every
    /// landmark listed after it, its own first.
    #[test]
    fn unlisted_sets_start_with_the_landmark_they_belong_to() {
        let tok = sim_tokenizer().unwrap();
        let model = preset("tiny", tok.vocab_size()).unwrap();
        let size = model.pgvla.vision.image_size;
        let houses = Houses::new(Split::ValUnseen, 4, size, 0).unwrap();
        let cfg = BaseConfig::new("tiny", 0).unwrap();
        let all = samples(&houses, (0, 1), 24, 0, CaptionTask::of(&cfg, &model));
        let built = build(&all, &[], &tok, &model, Weights::of(&cfg)).unwrap();
        let targets: Vec<u32> = built
            .seqs
            .iter()
            .flat_map(|q| q.targets.iter().map(|t| t.token))
            .collect();
        assert_eq!(targets.len(), built.kinds.len());
        let landmarks: usize = all
            .iter()
            .map(|s| match s {
                Sample::Caption { caption, .. } => caption
                    .words
                    .iter()
                    .enumerate()
                    .filter(|(i, (_, a))| {
                        *a == Attribute::Category
                            && (*i == 0 || caption.words[i - 1].1 != Attribute::Category)
                    })
                    .count(),
                Sample::Dynamics { .. } => 0,
            })
            .sum();
        assert!(landmarks > 10, "{landmarks}");
        assert_eq!(built.landmarks.len(), landmarks);
        let mut sizes = Vec::new();
        for (&i, landmark) in &built.landmarks {
            let later = &landmark.unlisted;
            assert_eq!(later[0], targets[i], "target {i}");
            assert!(landmark.size.is_some(), "target {i} has no size band");
            assert!(matches!(
                built.kinds[i],
                (Task::Caption(Some(_)), Some(Attribute::Category))
            ));
            sizes.push(later.len());
        }
        // Some caption lists more than one landmark.
        assert!(sizes.iter().any(|&n| n > 1), "{sizes:?}");
    }
}
