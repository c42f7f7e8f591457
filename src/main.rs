//! `pthink`: the command line. It parses arguments and calls the crates; no logic of its own
//! beyond formatting.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use pthink_sim::map::{top_down, Image, MapOverlay};
use pthink_sim::{
    Camera, Dataset, DatasetConfig, Episode, Evaluation, ExpertPolicy, ForwardPolicy, Policy,
    RandomPolicy, Runner, Split, Summary,
};
use std::io::Write;
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(
    name = "pthink",
    version,
    about = "Progress-Think vision-language navigation: simulator, runtime, trainer, server"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The navigation environment: generate splits, render episodes.
    Sim {
        #[command(subcommand)]
        command: SimCommand,
    },
    /// Closed-loop evaluation on a split: NE/OSR/SR/SPL.
    Eval(EvalArgs),
    /// The first-minute demo: runs agents on val_unseen and writes an HTML report.
    Demo(DemoArgs),
}

#[derive(Subcommand)]
enum SimCommand {
    /// Generates a split (or all four) in the R2R-CE file layout.
    Generate {
        /// train, val_seen, val_unseen, rxr_val_unseen or all.
        #[arg(long)]
        split: String,
        #[arg(long)]
        out: PathBuf,
        /// Episodes in the split (default: the split's default size).
        #[arg(long)]
        episodes: Option<usize>,
        #[command(flatten)]
        data: DataArgs,
    },
    /// Renders an episode along the expert path: a PNG strip of egocentric frames and the
    /// top-down map.
    Render {
        #[arg(long)]
        split: Split,
        #[arg(long)]
        episode: u64,
        #[arg(long)]
        out: PathBuf,
        /// Frame size in pixels (square).
        #[arg(long, default_value_t = 128)]
        resolution: u32,
        /// Frames in the strip.
        #[arg(long, default_value_t = 10)]
        frames: usize,
        #[command(flatten)]
        data: DataArgs,
    },
}

#[derive(Args, Clone)]
struct DataArgs {
    /// Read episodes from this directory (written by `pthink sim generate`) instead of
    /// generating them in memory.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Data-set seed for in-memory generation.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Houses in train/val_seen (in-memory generation).
    #[arg(long)]
    train_houses: Option<usize>,
    /// Houses in val_unseen/rxr_val_unseen (in-memory generation).
    #[arg(long)]
    unseen_houses: Option<usize>,
}

#[derive(Clone, Copy, ValueEnum)]
enum AgentKind {
    Expert,
    Random,
    Forward,
}

#[derive(Args)]
struct EvalArgs {
    #[arg(long, value_enum)]
    agent: AgentKind,
    #[arg(long, default_value = "val_unseen")]
    split: Split,
    /// Evaluate the first N episodes of the split.
    #[arg(long)]
    episodes: Option<usize>,
    /// Print one JSON object on stdout instead of a table.
    #[arg(long)]
    json: bool,
    /// Seed of the random agent.
    #[arg(long, default_value_t = 0)]
    agent_seed: u64,
    #[command(flatten)]
    data: DataArgs,
}

#[derive(Args)]
struct DemoArgs {
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    #[arg(long)]
    json: bool,
    /// Where to write the report (default: out/demo).
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Sim { command } => match command {
            SimCommand::Generate {
                split,
                out,
                episodes,
                data,
            } => generate(&split, &out, episodes, &data),
            SimCommand::Render {
                split,
                episode,
                out,
                resolution,
                frames,
                data,
            } => {
                let ds = dataset(split, &data, None)?;
                let ep = ds.episode(episode)?.clone();
                let files = render_episode(&ds, &ep, &out, resolution, frames)?;
                for f in files {
                    println!("{}", f.display());
                }
                Ok(())
            }
        },
        Command::Eval(args) => eval(args),
        Command::Demo(args) => demo(args),
    }
}

fn config(data: &DataArgs) -> DatasetConfig {
    let mut cfg = DatasetConfig {
        seed: data.seed,
        ..DatasetConfig::default()
    };
    if let Some(n) = data.train_houses {
        cfg.train_houses = n;
    }
    if let Some(n) = data.unseen_houses {
        cfg.unseen_houses = n;
    }
    cfg
}

/// The split from `--data`, or generated in memory (only the first `at_least` episodes when
/// that is all that is needed).
fn dataset(split: Split, data: &DataArgs, at_least: Option<usize>) -> Result<Dataset> {
    if let Some(dir) = &data.data {
        return pthink_sim::fs::load_split(dir, split)
            .with_context(|| format!("loading split {split} from {}", dir.display()));
    }
    let mut cfg = config(data);
    if let Some(n) = at_least {
        cfg.set_episodes(split, n.min(cfg.episodes(split)).max(1));
    }
    Ok(Dataset::generate(split, &cfg)?)
}

fn generate(split: &str, out: &Path, episodes: Option<usize>, data: &DataArgs) -> Result<()> {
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

fn spinner(msg: &str) -> ProgressBar {
    let bar = ProgressBar::new_spinner();
    bar.set_message(msg.to_string());
    bar.enable_steady_tick(std::time::Duration::from_millis(120));
    bar
}

fn progress(n: usize, msg: &str) -> ProgressBar {
    let bar = ProgressBar::new(n as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{msg} [{bar:30}] {pos}/{len} episodes, {elapsed} (eta {eta})",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.set_message(msg.to_string());
    bar
}

fn evaluate(
    ds: &Dataset,
    policy: &mut dyn Policy,
    n: Option<usize>,
    label: &str,
) -> Result<Evaluation> {
    let total = n.unwrap_or(ds.episodes.len()).min(ds.episodes.len());
    let bar = progress(total, label);
    let mut runner = Runner::new(ds, Camera::default());
    let ev = runner.run(policy, Some(total), |_| bar.inc(1))?;
    bar.finish_and_clear();
    Ok(ev)
}

fn policy(kind: AgentKind, seed: u64) -> Box<dyn Policy> {
    match kind {
        AgentKind::Expert => Box::new(ExpertPolicy),
        AgentKind::Random => Box::new(RandomPolicy::new(seed)),
        AgentKind::Forward => Box::new(ForwardPolicy),
    }
}

fn eval(args: EvalArgs) -> Result<()> {
    let ds = dataset(args.split, &args.data, args.episodes)?;
    let mut p = policy(args.agent, args.agent_seed);
    let name = match args.agent {
        AgentKind::Expert => "expert",
        AgentKind::Random => "random",
        AgentKind::Forward => "forward",
    };
    let t0 = std::time::Instant::now();
    let ev = evaluate(
        &ds,
        p.as_mut(),
        args.episodes,
        &format!("eval {name} on {}", args.split),
    )?;
    let secs = t0.elapsed().as_secs_f64();
    if args.json {
        let mut v = serde_json::to_value(&ev.summary)?;
        v["agent"] = name.into();
        v["split"] = args.split.name().into();
        v["seconds_per_episode"] = (secs / ev.summary.episodes.max(1) as f64).into();
        println!("{v}");
    } else {
        print_table(&[(name.to_string(), &ev.summary)], args.split);
    }
    Ok(())
}

fn print_table(rows: &[(String, &Summary)], split: Split) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{split}");
    let _ = writeln!(
        out,
        "{:<12} {:>8} {:>7} {:>7} {:>7} {:>7} {:>7} {:>8} {:>7}",
        "agent", "episodes", "NE", "OSR", "SR", "SPL", "nDTW", "length", "steps"
    );
    for (name, s) in rows {
        let _ = writeln!(
            out,
            "{:<12} {:>8} {:>7.2} {:>7.1} {:>7.1} {:>7.1} {:>7.1} {:>8.2} {:>7.1}",
            name, s.episodes, s.ne, s.osr, s.sr, s.spl, s.ndtw, s.path_length, s.steps
        );
    }
}

/// Writes `{id}_frames.png` (egocentric frames along the expert path) and `{id}_map.png`.
fn render_episode(
    ds: &Dataset,
    ep: &Episode,
    out: &Path,
    resolution: u32,
    frames: usize,
) -> Result<Vec<PathBuf>> {
    if !(16..=1024).contains(&resolution) {
        bail!("--resolution must be between 16 and 1024, got {resolution}");
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let world = ds.world(ep)?;
    let mut env = pthink_sim::Env::new(world.clone(), ep, Camera::square(resolution));
    let mut poses = vec![env.pose()];
    while !env.done() {
        let a = env.expert_action();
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
    let overlay = MapOverlay {
        reference_path: ep.reference_path.clone(),
        agent_path: env.positions().to_vec(),
        start: Some(ep.start),
        agent: Some(env.pose()),
        goal: Some(ep.goal),
        goal_radius: ep.goal_radius,
    };
    let map = top_down(&world, &overlay);
    let f1 = out.join(format!("{}_{}_frames.png", ds.split, ep.episode_id));
    let f2 = out.join(format!("{}_{}_map.png", ds.split, ep.episode_id));
    std::fs::write(&f1, strip.to_png()?).with_context(|| format!("writing {}", f1.display()))?;
    std::fs::write(&f2, map.to_png()?).with_context(|| format!("writing {}", f2.display()))?;
    Ok(vec![f1, f2])
}

fn demo(args: DemoArgs) -> Result<()> {
    let split = Split::ValUnseen;
    let data = DataArgs {
        data: None,
        seed: 0,
        train_houses: None,
        unseen_houses: None,
    };
    let ds = dataset(split, &data, Some(args.episodes))?;
    let mut rows = Vec::new();
    for kind in [AgentKind::Expert, AgentKind::Random] {
        let name = match kind {
            AgentKind::Expert => "expert",
            AgentKind::Random => "random",
            AgentKind::Forward => "forward",
        };
        let t0 = std::time::Instant::now();
        let ev = evaluate(
            &ds,
            policy(kind, 0).as_mut(),
            Some(args.episodes),
            &format!("{name} on {split}"),
        )?;
        rows.push((name.to_string(), ev.summary, t0.elapsed().as_secs_f64()));
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut html = String::from("<!doctype html><meta charset=utf-8><title>pthink demo</title><body style=\"font-family:sans-serif\"><h1>pthink: expert on val_unseen</h1>");
    for ep in ds.episodes.iter().take(3) {
        let files = render_episode(&ds, ep, &args.out, 128, 8)?;
        html.push_str(&format!(
            "<h2>episode {}</h2><p>{}</p><img src=\"{}\"><br><img src=\"{}\" style=\"max-width:600px\">",
            ep.episode_id,
            html_escape(&ep.instruction_text),
            files[0].file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default(),
            files[1].file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default(),
        ));
    }
    let report = args.out.join("index.html");
    std::fs::write(&report, html).with_context(|| format!("writing {}", report.display()))?;
    if args.json {
        let v: Vec<serde_json::Value> = rows
            .iter()
            .map(|(n, s, t)| {
                let mut v = serde_json::to_value(s).unwrap_or_default();
                v["agent"] = n.as_str().into();
                v["seconds_per_episode"] = (t / s.episodes.max(1) as f64).into();
                v
            })
            .collect();
        println!(
            "{}",
            serde_json::json!({"split": split.name(), "agents": v, "report": report})
        );
    } else {
        print_table(
            &rows
                .iter()
                .map(|(n, s, _)| (n.clone(), s))
                .collect::<Vec<_>>(),
            split,
        );
        println!("report: {}", report.display());
        println!("(the trained Progress-Think agent joins this demo once the trainer ships it; see README)");
    }
    Ok(())
}

fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}
