//! Files in the R2R-CE layout: `{split}.json.gz` (episodes, Habitat coordinates, instruction
//! tokens as indices into `instruction_vocab.word_list`), `{split}_gt.json.gz` (ground truth:
//! expert locations and actions, sub-instruction alignment) and `scenes/{house}.json.gz`.
//! Everything here works on bytes, so it runs on wasm32; reading directories lives in `fs`.
//! Malformed input is rejected with an error naming the file, the episode and the field.

use crate::action::{
    from_habitat, heading_to_quaternion, quaternion_to_heading, to_habitat, Action, Pose,
};
use crate::episode::{Dataset, Episode, GroundTruth, Split};
use crate::house::House;
use crate::instruction::SubInstruction;
use crate::SimError;
use flate2::read::GzDecoder;
use flate2::write::GzEncoder;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::collections::BTreeMap;
use std::io::{Read, Write};

#[derive(Serialize, Deserialize)]
struct RawInfo {
    geodesic_distance: f32,
    /// pthink's exact start heading (radians, CCW from +x on the floor plane). Optional: files
    /// without it use `start_rotation`; a quaternion alone does not round-trip a float heading
    /// bit for bit, and trajectories must replay exactly.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    heading: Option<f32>,
}

#[derive(Serialize, Deserialize)]
struct RawGoal {
    position: [f32; 3],
    radius: f32,
}

#[derive(Serialize, Deserialize)]
struct RawInstruction {
    instruction_text: String,
    instruction_tokens: Vec<u32>,
}

#[derive(Serialize, Deserialize)]
struct RawEpisode {
    episode_id: u64,
    trajectory_id: u64,
    scene_id: String,
    start_position: [f32; 3],
    start_rotation: [f32; 4],
    info: RawInfo,
    goals: Vec<RawGoal>,
    reference_path: Vec<[f32; 3]>,
    instruction: RawInstruction,
}

#[derive(Serialize, Deserialize)]
struct RawVocab {
    word_list: Vec<String>,
}

#[derive(Serialize)]
struct RawSplitOut<'a> {
    episodes: Vec<RawEpisode>,
    instruction_vocab: RawVocab,
    pthink: Meta<'a>,
}

#[derive(Serialize, Deserialize)]
struct Meta<'a> {
    format_version: u32,
    split: &'a str,
}

#[derive(Serialize, Deserialize)]
struct RawSpan {
    tokens: [usize; 2],
    steps: [usize; 2],
}

#[derive(Serialize, Deserialize)]
struct RawGt {
    locations: Vec<[f32; 3]>,
    actions: Vec<String>,
    forward_steps: usize,
    sub_instructions: Vec<RawSpan>,
}

pub(crate) fn gzip(bytes: &[u8]) -> Result<Vec<u8>, SimError> {
    let mut enc = GzEncoder::new(Vec::new(), flate2::Compression::default());
    enc.write_all(bytes)
        .and_then(|_| enc.finish())
        .map_err(|e| SimError::Config(format!("gzip: {e}")))
}

fn gunzip(file: &str, bytes: &[u8]) -> Result<Vec<u8>, SimError> {
    if bytes.len() < 2 || bytes[0] != 0x1f || bytes[1] != 0x8b {
        return Err(SimError::File {
            file: file.to_string(),
            message: "not a gzip file (expected gzip-compressed JSON)".into(),
        });
    }
    let mut out = Vec::new();
    GzDecoder::new(bytes)
        .read_to_end(&mut out)
        .map_err(|e| SimError::File {
            file: file.to_string(),
            message: format!("corrupt or truncated gzip data: {e}"),
        })?;
    Ok(out)
}

fn parse_json(file: &str, bytes: &[u8]) -> Result<Value, SimError> {
    let raw = gunzip(file, bytes)?;
    serde_json::from_slice(&raw).map_err(|e| SimError::File {
        file: file.to_string(),
        message: format!("invalid JSON: {e}"),
    })
}

fn field_err(file: &str, episode: &str, field: &str, message: impl Into<String>) -> SimError {
    SimError::Field {
        file: file.to_string(),
        episode: episode.to_string(),
        field: field.to_string(),
        message: message.into(),
    }
}

/// serde reports a missing field at its parent's path; name the field itself.
fn missing_field_path(path: &str, message: &str) -> String {
    let missing = message
        .strip_prefix("missing field `")
        .and_then(|rest| rest.split('`').next());
    match (path, missing) {
        (".", Some(f)) => f.to_string(),
        (p, Some(f)) => format!("{p}.{f}"),
        (".", None) => "(entry)".to_string(),
        (p, None) => p.to_string(),
    }
}

fn finite3(file: &str, ep: &str, field: &str, p: [f32; 3]) -> Result<(f32, f32), SimError> {
    if p.iter().all(|v| v.is_finite()) {
        Ok(from_habitat(p))
    } else {
        Err(field_err(
            file,
            ep,
            field,
            format!("not a finite position: {p:?}"),
        ))
    }
}

/// Serialises a split: (episodes file, ground-truth file), both gzip JSON.
pub fn encode_split(dataset: &Dataset) -> Result<(Vec<u8>, Vec<u8>), SimError> {
    let mut vocab: BTreeMap<&str, u32> = BTreeMap::new();
    for e in &dataset.episodes {
        for t in &e.instruction_tokens {
            let n = vocab.len() as u32;
            vocab.entry(t.as_str()).or_insert(n);
        }
    }
    // Indices in first-seen order, as the word list below.
    let mut word_list = vec![String::new(); vocab.len()];
    for (w, &i) in &vocab {
        word_list[i as usize] = w.to_string();
    }
    let episodes = dataset
        .episodes
        .iter()
        .map(|e| RawEpisode {
            episode_id: e.episode_id,
            trajectory_id: e.trajectory_id,
            scene_id: e.scene_id.clone(),
            start_position: to_habitat(e.start.x, e.start.y),
            start_rotation: heading_to_quaternion(e.start.heading),
            info: RawInfo {
                geodesic_distance: e.geodesic_distance,
                heading: Some(e.start.heading),
            },
            goals: vec![RawGoal {
                position: to_habitat(e.goal.0, e.goal.1),
                radius: e.goal_radius,
            }],
            reference_path: e
                .reference_path
                .iter()
                .map(|p| to_habitat(p.0, p.1))
                .collect(),
            instruction: RawInstruction {
                instruction_text: e.instruction_text.clone(),
                instruction_tokens: e
                    .instruction_tokens
                    .iter()
                    .map(|t| vocab[t.as_str()])
                    .collect(),
            },
        })
        .collect();
    let out = RawSplitOut {
        episodes,
        instruction_vocab: RawVocab { word_list },
        pthink: Meta {
            format_version: 1,
            split: dataset.split.name(),
        },
    };
    let eps = serde_json::to_vec(&out).map_err(|e| SimError::Config(e.to_string()))?;
    let gt: BTreeMap<String, RawGt> = dataset
        .ground_truth
        .iter()
        .map(|(id, g)| {
            (
                id.to_string(),
                RawGt {
                    locations: g.locations.iter().map(|p| to_habitat(p.0, p.1)).collect(),
                    actions: g.actions.iter().map(|a| a.name().to_string()).collect(),
                    forward_steps: g.actions.iter().filter(|a| a.is_forward()).count(),
                    sub_instructions: g
                        .sub_instructions
                        .iter()
                        .map(|s| RawSpan {
                            tokens: [s.tokens.0, s.tokens.1],
                            steps: [s.steps.0, s.steps.1],
                        })
                        .collect(),
                },
            )
        })
        .collect();
    let gtb = serde_json::to_vec(&gt).map_err(|e| SimError::Config(e.to_string()))?;
    Ok((gzip(&eps)?, gzip(&gtb)?))
}

/// Parses an episodes file (`file` names it in errors).
pub fn decode_episodes(file: &str, bytes: &[u8]) -> Result<Vec<Episode>, SimError> {
    let root = parse_json(file, bytes)?;
    let top = |field: &str, message: &str| SimError::File {
        file: file.to_string(),
        message: format!("top-level field `{field}`: {message}"),
    };
    let Some(obj) = root.as_object() else {
        return Err(SimError::File {
            file: file.to_string(),
            message: "expected a JSON object with `episodes`".into(),
        });
    };
    let episodes = obj
        .get("episodes")
        .ok_or_else(|| top("episodes", "missing"))?
        .as_array()
        .ok_or_else(|| top("episodes", "not an array"))?;
    let words: Vec<String> = match obj.get("instruction_vocab") {
        None => return Err(top("instruction_vocab", "missing")),
        Some(v) => {
            serde_json::from_value::<RawVocab>(v.clone())
                .map_err(|e| top("instruction_vocab", &e.to_string()))?
                .word_list
        }
    };
    let mut out = Vec::with_capacity(episodes.len());
    let mut seen = std::collections::BTreeSet::new();
    for (i, v) in episodes.iter().enumerate() {
        let name = v
            .get("episode_id")
            .and_then(|id| id.as_u64())
            .map(|id| id.to_string())
            .unwrap_or_else(|| format!("#{i} (index)"));
        let raw: RawEpisode = serde_path_to_error::deserialize(v).map_err(|e| {
            let (path, inner) = (e.path().to_string(), e.into_inner().to_string());
            field_err(file, &name, &missing_field_path(&path, &inner), inner)
        })?;
        let ep = validate_episode(file, &name, raw, &words)?;
        if !seen.insert(ep.episode_id) {
            return Err(field_err(file, &name, "episode_id", "duplicate episode id"));
        }
        out.push(ep);
    }
    Ok(out)
}

fn validate_episode(
    file: &str,
    name: &str,
    raw: RawEpisode,
    words: &[String],
) -> Result<Episode, SimError> {
    let (sx, sy) = finite3(file, name, "start_position", raw.start_position)?;
    let heading = quaternion_to_heading(raw.start_rotation).ok_or_else(|| {
        field_err(
            file,
            name,
            "start_rotation",
            format!(
                "{:?} is not a unit quaternion [x, y, z, w] about the y axis",
                raw.start_rotation
            ),
        )
    })?;
    let heading = match raw.info.heading {
        None => heading,
        Some(h) if h.is_finite() && crate::action::wrap_angle(h - heading).abs() < 1e-3 => h,
        Some(h) => {
            return Err(field_err(
                file,
                name,
                "info.heading",
                format!("{h} disagrees with start_rotation (heading {heading})"),
            ))
        }
    };
    let goal = raw
        .goals
        .first()
        .ok_or_else(|| field_err(file, name, "goals", "empty (an episode needs a goal)"))?;
    let g = finite3(file, name, "goals[0].position", goal.position)?;
    if !(goal.radius.is_finite() && goal.radius > 0.0) {
        return Err(field_err(
            file,
            name,
            "goals[0].radius",
            format!("must be positive, got {}", goal.radius),
        ));
    }
    if !(raw.info.geodesic_distance.is_finite() && raw.info.geodesic_distance >= 0.0) {
        return Err(field_err(
            file,
            name,
            "info.geodesic_distance",
            format!(
                "must be a non-negative distance, got {}",
                raw.info.geodesic_distance
            ),
        ));
    }
    if raw.instruction.instruction_text.trim().is_empty() {
        return Err(field_err(
            file,
            name,
            "instruction.instruction_text",
            "empty",
        ));
    }
    let mut tokens = Vec::with_capacity(raw.instruction.instruction_tokens.len());
    for (k, &t) in raw.instruction.instruction_tokens.iter().enumerate() {
        let w = words.get(t as usize).ok_or_else(|| {
            field_err(
                file,
                name,
                &format!("instruction.instruction_tokens[{k}]"),
                format!(
                    "token {t} is outside the vocabulary ({} words)",
                    words.len()
                ),
            )
        })?;
        tokens.push(w.clone());
    }
    let mut path = Vec::with_capacity(raw.reference_path.len());
    for (k, p) in raw.reference_path.iter().enumerate() {
        path.push(finite3(file, name, &format!("reference_path[{k}]"), *p)?);
    }
    if raw.scene_id.trim().is_empty() {
        return Err(field_err(file, name, "scene_id", "empty"));
    }
    Ok(Episode {
        episode_id: raw.episode_id,
        trajectory_id: raw.trajectory_id,
        scene_id: raw.scene_id,
        start: Pose::new(sx, sy, heading),
        goal: g,
        goal_radius: goal.radius,
        geodesic_distance: raw.info.geodesic_distance,
        instruction_text: raw.instruction.instruction_text,
        instruction_tokens: tokens,
        reference_path: path,
    })
}

/// Parses a ground-truth file against its episodes: every episode needs an entry, spans must
/// lie inside the instruction and the expert's actions.
pub fn decode_ground_truth(
    file: &str,
    bytes: &[u8],
    episodes: &[Episode],
) -> Result<BTreeMap<u64, GroundTruth>, SimError> {
    let root = parse_json(file, bytes)?;
    let Some(obj) = root.as_object() else {
        return Err(SimError::File {
            file: file.to_string(),
            message: "expected a JSON object keyed by episode id".into(),
        });
    };
    let mut out = BTreeMap::new();
    for ep in episodes {
        let name = ep.episode_id.to_string();
        let v = obj
            .get(&name)
            .ok_or_else(|| field_err(file, &name, "(entry)", "no ground truth for this episode"))?;
        let raw: RawGt = serde_path_to_error::deserialize(v).map_err(|e| {
            let (path, inner) = (e.path().to_string(), e.into_inner().to_string());
            field_err(file, &name, &missing_field_path(&path, &inner), inner)
        })?;
        let mut actions = Vec::with_capacity(raw.actions.len());
        for (k, a) in raw.actions.iter().enumerate() {
            actions.push(Action::from_name(a).ok_or_else(|| {
                field_err(
                    file,
                    &name,
                    &format!("actions[{k}]"),
                    format!("unknown action `{a}`"),
                )
            })?);
        }
        if raw.locations.len() != actions.len() + 1 {
            return Err(field_err(
                file,
                &name,
                "locations",
                format!(
                    "{} locations for {} actions (need one more than actions)",
                    raw.locations.len(),
                    actions.len()
                ),
            ));
        }
        let mut locations = Vec::with_capacity(raw.locations.len());
        for (k, p) in raw.locations.iter().enumerate() {
            locations.push(finite3(file, &name, &format!("locations[{k}]"), *p)?);
        }
        let mut subs = Vec::with_capacity(raw.sub_instructions.len());
        for (k, s) in raw.sub_instructions.iter().enumerate() {
            let ok_t = s.tokens[0] < s.tokens[1] && s.tokens[1] <= ep.instruction_tokens.len();
            let ok_s = s.steps[0] <= s.steps[1] && s.steps[1] <= actions.len();
            if !ok_t || !ok_s {
                return Err(field_err(
                    file,
                    &name,
                    &format!("sub_instructions[{k}]"),
                    format!(
                        "span tokens {:?} / steps {:?} outside the instruction ({} tokens) or the actions ({})",
                        s.tokens,
                        s.steps,
                        ep.instruction_tokens.len(),
                        actions.len()
                    ),
                ));
            }
            subs.push(SubInstruction {
                tokens: (s.tokens[0], s.tokens[1]),
                steps: (s.steps[0], s.steps[1]),
            });
        }
        out.insert(
            ep.episode_id,
            GroundTruth {
                episode_id: ep.episode_id,
                locations,
                actions,
                sub_instructions: subs,
            },
        );
    }
    Ok(out)
}

/// Serialises a scene (gzip JSON).
pub fn encode_scene(house: &House) -> Result<Vec<u8>, SimError> {
    let json = serde_json::to_vec(house).map_err(|e| SimError::Config(e.to_string()))?;
    gzip(&json)
}

/// Parses and checks a scene file.
pub fn decode_scene(file: &str, bytes: &[u8]) -> Result<House, SimError> {
    let root = parse_json(file, bytes)?;
    let house: House = serde_path_to_error::deserialize(&root).map_err(|e| SimError::File {
        file: file.to_string(),
        message: format!("field `{}`: {}", e.path(), e.inner()),
    })?;
    let bad = |field: String, message: String| SimError::File {
        file: file.to_string(),
        message: format!("field `{field}`: {message}"),
    };
    if house.width < 10 || house.height < 10 || house.width > 4000 || house.height > 4000 {
        return Err(bad(
            "width/height".into(),
            format!(
                "{}x{} cells is not a plausible house",
                house.width, house.height
            ),
        ));
    }
    if house.rooms.is_empty() {
        return Err(bad("rooms".into(), "empty".into()));
    }
    for (i, r) in house.rooms.iter().enumerate() {
        if r.x0 + 2 > r.x1 || r.y0 + 2 > r.y1 || r.x1 > house.width || r.y1 > house.height {
            return Err(bad(
                format!("rooms[{i}]"),
                "walls out of order or outside the house".into(),
            ));
        }
    }
    for (i, d) in house.doors.iter().enumerate() {
        if d.rooms.iter().any(|&r| r >= house.rooms.len()) || d.from >= d.to {
            return Err(bad(
                format!("doors[{i}]"),
                "unknown room or empty gap".into(),
            ));
        }
    }
    for (i, o) in house.objects.iter().enumerate() {
        let finite = [o.x0, o.y0, o.x1, o.y1].iter().all(|v| v.is_finite());
        if o.room >= house.rooms.len() || !finite || o.x0 > o.x1 || o.y0 > o.y1 || o.facing > 3 {
            return Err(bad(
                format!("objects[{i}]"),
                "unknown room, bad footprint or bad facing".into(),
            ));
        }
    }
    Ok(house)
}

/// Parses a whole split from its three kinds of file. `scene` returns the bytes of a scene id.
pub fn decode_split(
    split: Split,
    episodes_file: (&str, &[u8]),
    gt_file: (&str, &[u8]),
    mut scene: impl FnMut(&str) -> Result<(String, Vec<u8>), SimError>,
) -> Result<Dataset, SimError> {
    let episodes = decode_episodes(episodes_file.0, episodes_file.1)?;
    let ground_truth = decode_ground_truth(gt_file.0, gt_file.1, &episodes)?;
    let mut scenes = BTreeMap::new();
    for e in &episodes {
        if !scenes.contains_key(&e.scene_id) {
            let (name, bytes) = scene(&e.scene_id)?;
            scenes.insert(e.scene_id.clone(), decode_scene(&name, &bytes)?);
        }
    }
    Ok(Dataset {
        split,
        episodes,
        ground_truth,
        scenes,
    })
}
