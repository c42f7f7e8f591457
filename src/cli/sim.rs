//! `pthink sim`: generate splits, render episodes, write expert trajectories.

use super::{config, dataset, progress, spinner};
use crate::DataArgs;
use anyhow::{bail, Context, Result};
use pthink_sim::map::{top_down, Image};
use pthink_sim::{Action, Camera, Dataset, Episode, EpisodeRecord, Runner, Split};
use std::path::{Path, PathBuf};

pub(crate) fn generate(
    split: &str,
    out: &Path,
    episodes: Option<usize>,
    data: &DataArgs,
) -> Result<()> {
    let splits: Vec<Split> = if split == "all" {
        Split::ALL.to_vec()
    } else {
        vec![split.parse()?]
    };
    let mut cfg = config(data);
    for s in splits {
        if let Some(n) = episodes {
            cfg.set_episodes(s, n);
        }
        let bar = spinner(&format!("generating {s}"));
        let ds = Dataset::generate(s, &cfg)?;
        let files = pthink_sim::fs::write_split(out, &ds)?;
        bar.finish_and_clear();
        eprintln!(
            "{s}: {} episodes in {} houses -> {}",
            ds.episodes.len(),
            ds.scenes.len(),
            files[0].display()
        );
    }
    Ok(())
}

/// Writes `{id}_frames.png` (egocentric frames along the path) and `{id}_map.png`: the
/// expert's path, or the path of `actions` (an agent's, from `pthink eval --records`).
pub(crate) fn render_episode(
    ds: &Dataset,
    ep: &Episode,
    out: &Path,
    resolution: u32,
    frames: usize,
    actions: Option<&[Action]>,
) -> Result<Vec<PathBuf>> {
    if !(16..=1024).contains(&resolution) {
        bail!("--resolution must be between 16 and 1024, got {resolution}");
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let world = ds.world(ep)?;
    let mut env = pthink_sim::Env::new(world.clone(), ep, Camera::square(resolution));
    let mut poses = vec![env.pose()];
    let mut replay = actions.map(|a| a.iter());
    while !env.done() {
        let a = match replay.as_mut() {
            Some(r) => match r.next() {
                Some(&a) => a,
                None => break,
            },
            None => env.expert_action(),
        };
        env.step(a);
        poses.push(env.pose());
    }
    let k = frames.clamp(1, poses.len());
    let picks: Vec<usize> = (0..k)
        .map(|i| i * (poses.len() - 1) / (k - 1).max(1))
        .collect();
    let renderer = pthink_sim::Renderer::new(&world, Camera::square(resolution));
    let imgs: Vec<Image> = picks
        .iter()
        .map(|&i| Image::from_frame(&renderer.render(&world, &poses[i])))
        .collect();
    let strip = Image::hstack(&imgs, 4);
    let overlay = env.overlay();
    let map = top_down(&world, &overlay);
    let f1 = out.join(format!("{}_{}_frames.png", ds.split, ep.episode_id));
    let f2 = out.join(format!("{}_{}_map.png", ds.split, ep.episode_id));
    std::fs::write(&f1, strip.to_png()?).with_context(|| format!("writing {}", f1.display()))?;
    std::fs::write(&f2, map.to_png()?).with_context(|| format!("writing {}", f2.display()))?;
    Ok(vec![f1, f2])
}

/// The executed actions of episode `id` in a `pthink eval --records` file (one
/// [`EpisodeRecord`] a line).
fn recorded_actions(path: &Path, id: u64) -> Result<Vec<Action>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    for (n, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let r: EpisodeRecord = serde_json::from_str(line).with_context(|| {
            format!("{}: line {}: not an episode record", path.display(), n + 1)
        })?;
        if r.episode_id == id {
            return Ok(r.actions);
        }
    }
    bail!("{}: no record of episode {id}", path.display())
}

/// `pthink sim render`: a strip of frames along the expert path (or a recorded agent's) and
/// the top-down map.
pub(crate) fn render(
    split: Split,
    episode: u64,
    out: &Path,
    resolution: u32,
    frames: usize,
    records: Option<&Path>,
    data: &DataArgs,
) -> Result<()> {
    let ds = dataset(split, data, None)?;
    let ep = ds.episode(episode)?.clone();
    let actions = match records {
        Some(path) => Some(recorded_actions(path, episode)?),
        None => None,
    };
    for f in render_episode(&ds, &ep, out, resolution, frames, actions.as_deref())? {
        println!("{}", f.display());
    }
    Ok(())
}

/// `pthink sim trajectories`: expert trajectories in the trainer's offline layout.
pub(crate) fn trajectories(
    split: Split,
    episodes: usize,
    out: &Path,
    resolution: u32,
    chunk: usize,
    data: &DataArgs,
) -> Result<()> {
    if !(1..=8).contains(&chunk) {
        bail!("--chunk must be 1..=8, got {chunk}");
    }
    let ds = dataset(split, data, Some(episodes))?;
    let tok = pthink_trainer::run::sim_tokenizer()?;
    let mut runner = Runner::new(&ds, Camera::square(resolution));
    let bar = progress(ds.episodes.len().min(episodes), "expert trajectories");
    let mut trajs = Vec::new();
    for ep in ds.episodes.iter().take(episodes) {
        trajs.push(pthink_trainer::data::rollout(
            &mut runner,
            ep,
            &tok,
            chunk,
            chunk,
            500,
            pthink_trainer::data::Driver::Expert,
        )?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    pthink_trainer::data::write_offline(out, &trajs)?;
    println!(
        "{} trajectories ({} frames) in {}",
        trajs.len(),
        trajs.iter().map(|t| t.len()).sum::<usize>(),
        out.join("episodes.json").display()
    );
    Ok(())
}
