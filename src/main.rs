//! `pthink`: the command line. It parses arguments and calls the crates; no logic of its own
//! beyond formatting.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use pthink_runtime::cache::KvCache;
use pthink_runtime::weights::{self as weights, io as wio, nvila};
use pthink_runtime::{Agent, ModelConfig, ModelDir, Module, Precision, Tokenizer, Vlm};
use pthink_sim::map::{top_down, Image};
use pthink_sim::{
    Camera, Dataset, DatasetConfig, Episode, Evaluation, ExpertPolicy, ForwardPolicy, Policy,
    RandomPolicy, Runner, Split, Summary,
};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

mod train;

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
    /// Writes a model directory with seeded random weights (for tests and benchmarks).
    Init {
        /// tiny, small or nvila-2b.
        #[arg(long)]
        preset: String,
        #[arg(long, default_value = "int8")]
        precision: Precision,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Re-encodes a model directory's weights at another precision.
    Quantize {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        precision: Precision,
        #[arg(long)]
        out: PathBuf,
    },
    /// Imports an HF/NVILA-layout checkpoint (llm/, vision_tower/, mm_projector/) as both modules.
    ImportNvila {
        #[arg(long)]
        from: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "f16")]
        precision: Precision,
    },
    /// Shows a model directory or a preset: configuration, parameter counts, bytes per
    /// precision, KV-cache memory, and whether it fits a browser's 4 GiB wasm32 memory.
    Info {
        #[arg(long, required_unless_present = "preset", conflicts_with = "preset")]
        model: Option<PathBuf>,
        /// A preset instead of a directory: tiny, small, nvila-2b (sim vocabulary).
        #[arg(long)]
        preset: Option<String>,
    },
    /// The HTTP service: POST /act for simulators and robots.
    Serve(ServeArgs),
    /// Stage 0: pretrains the base model (captions, inverse dynamics, text) that both modules
    /// of every variant start from (`train --base DIR`).
    Pretrain(train::PretrainArgs),
    /// Trains Progress-Think (SAPP, PGPP with DAgger, PPCF) or one of the paper's variants.
    Train(train::TrainArgs),
    /// Writes a run's model as the runtime's model directory (f16 and int8) and checks int8.
    Export(train::ExportArgs),
    /// Evaluates trained runs on val_unseen and rxr_val_unseen, with progress alignment and
    /// plots; prints the results table.
    Report(train::ReportArgs),
    /// Loss curves of a run (one PNG per stage) from its log.jsonl.
    Plot {
        #[arg(long)]
        run: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Time per episode: our agent against a NaVILA-style baseline on the same expert
    /// trajectories, an ablation of each optimisation, and the machine's floor.
    Episodes {
        #[arg(long, default_value = "small")]
        preset: String,
        #[arg(long, default_value = "int8")]
        precision: Precision,
        #[arg(long, default_value_t = 5)]
        episodes: usize,
        /// Replay only the first N expert actions of each episode and project time per episode
        /// from time per call (for presets where a whole episode takes hours)
        #[arg(long)]
        max_actions: Option<usize>,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Args)]
struct ServeArgs {
    /// Model directory (default: the bundled model in models/).
    #[arg(long)]
    model: Option<PathBuf>,
    #[arg(long, default_value = "int8")]
    precision: Precision,
    #[arg(long, default_value = "127.0.0.1:8080")]
    addr: String,
    /// Bearer token required on every route but /healthz (also PTHINK_API_KEY).
    #[arg(long, env = "PTHINK_API_KEY")]
    api_key: Option<String>,
    /// Inference workers (steps run at once).
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Steps that may wait for a worker before the server answers 503.
    #[arg(long, default_value_t = 64)]
    queue: usize,
    #[arg(long, default_value_t = 256)]
    max_sessions: usize,
    /// KV-cache memory all sessions may hold, MiB.
    #[arg(long, default_value_t = 2048)]
    max_cache_mib: usize,
    /// Seconds an idle episode is kept.
    #[arg(long, default_value_t = 600)]
    ttl_secs: u64,
    /// Seconds a request may take.
    #[arg(long, default_value_t = 120)]
    timeout_secs: u64,
    /// Largest request body, MiB.
    #[arg(long, default_value_t = 16)]
    body_limit_mib: usize,
    /// Actions executed per call (E, 1..=3).
    #[arg(long, default_value_t = 3)]
    executed: usize,
    /// Also serve this directory's static files, e.g. the browser demo: `--web wasm/web`
    /// (build it first with `bash wasm/build.sh`).
    #[arg(long)]
    web: Option<PathBuf>,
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
    /// Writes expert trajectories at the agent's decision points in the trainer's offline
    /// layout (episodes.json + PNG frames; see `pthink train --offline`).
    Trajectories {
        #[arg(long, default_value = "train")]
        split: Split,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        #[arg(long)]
        out: PathBuf,
        /// Frame size in pixels (square; the small preset reads 64).
        #[arg(long, default_value_t = 64)]
        resolution: u32,
        /// Actions per decision point (executed and labelled).
        #[arg(long, default_value_t = 3)]
        chunk: usize,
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

/// `expert`, `random`, `forward` or `model:DIR`.
#[derive(Clone, Debug)]
enum AgentSpec {
    Builtin(&'static str),
    Model(PathBuf),
}

impl std::str::FromStr for AgentSpec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "expert" => Ok(AgentSpec::Builtin("expert")),
            "random" => Ok(AgentSpec::Builtin("random")),
            "forward" => Ok(AgentSpec::Builtin("forward")),
            _ => match s.strip_prefix("model:") {
                Some(dir) if !dir.is_empty() => Ok(AgentSpec::Model(PathBuf::from(dir))),
                _ => Err(format!(
                    "unknown agent `{s}` (expected expert, random, forward or model:DIR)"
                )),
            },
        }
    }
}

#[derive(Args)]
struct EvalArgs {
    /// expert, random, forward, or model:DIR (a model directory).
    #[arg(long, required_unless_present = "remote")]
    agent: Option<AgentSpec>,
    /// Drive a running `pthink serve` over HTTP instead (e.g. http://127.0.0.1:8080).
    #[arg(long, conflicts_with = "agent")]
    remote: Option<String>,
    /// Bearer token for --remote (also PTHINK_API_KEY).
    #[arg(long, env = "PTHINK_API_KEY")]
    api_key: Option<String>,
    /// Weights to load for model:DIR.
    #[arg(long, default_value = "int8")]
    precision: Precision,
    /// Actions executed per model call (E, 1..=3).
    #[arg(long, default_value_t = 3)]
    executed: usize,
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
    /// The model to run (default: the bundled models/small).
    #[arg(long)]
    model: Option<PathBuf>,
    #[arg(long, default_value = "int8")]
    precision: Precision,
    #[arg(long)]
    json: bool,
    /// Where to write the report (default: out/demo).
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
}

/// glibc returns every freed block above its mmap threshold to the kernel, which then zeroes
/// fresh pages for the next one: candle's per-op buffers made that a third of a training
/// step's time (sys time, `clear_page_erms`). Keeping them in the heap removes it.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator thresholds; called before any other thread exists.
    unsafe {
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_MMAP_THRESHOLD: i32 = -3;
        libc::mallopt(M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(M_TRIM_THRESHOLD, i32::MAX);
    }
}

fn main() -> Result<()> {
    keep_freed_memory();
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
            SimCommand::Trajectories {
                split,
                episodes,
                out,
                resolution,
                chunk,
                data,
            } => {
                if !(1..=8).contains(&chunk) {
                    bail!("--chunk must be 1..=8, got {chunk}");
                }
                let ds = dataset(split, &data, Some(episodes))?;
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
                pthink_trainer::data::write_offline(&out, &trajs)?;
                println!(
                    "{} trajectories ({} frames) in {}",
                    trajs.len(),
                    trajs.iter().map(|t| t.len()).sum::<usize>(),
                    out.join("episodes.json").display()
                );
                Ok(())
            }
        },
        Command::Eval(args) => eval(args),
        Command::Demo(args) => demo(args),
        Command::Init {
            preset,
            precision,
            out,
            seed,
        } => init(&preset, precision, &out, seed),
        Command::Quantize {
            model,
            precision,
            out,
        } => quantize(&model, precision, &out),
        Command::ImportNvila {
            from,
            out,
            precision,
        } => import_nvila(&from, &out, precision),
        Command::Info { model, preset } => info(model.as_deref(), preset.as_deref()),
        Command::Serve(args) => serve(args),
        Command::Pretrain(args) => train::pretrain(args),
        Command::Train(args) => train::train(args),
        Command::Export(args) => train::export(args),
        Command::Report(args) => train::report(args),
        Command::Plot { run, out } => {
            for f in pthink_trainer::plots::loss_curves(&run, &out)? {
                println!("{}", f.display());
            }
            Ok(())
        }
        Command::Bench {
            command:
                BenchCommand::Episodes {
                    preset,
                    precision,
                    episodes,
                    max_actions,
                    json,
                },
        } => bench_episodes(&preset, precision, episodes, max_actions, json),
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
    evaluate_with(ds, policy, n, label, Camera::default())
}

fn evaluate_with(
    ds: &Dataset,
    policy: &mut dyn Policy,
    n: Option<usize>,
    label: &str,
    camera: Camera,
) -> Result<Evaluation> {
    let total = n.unwrap_or(ds.episodes.len()).min(ds.episodes.len());
    let bar = progress(total, label);
    let mut runner = Runner::new(ds, camera);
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
    let spec = match (&args.agent, &args.remote) {
        (_, Some(url)) => None.ok_or(url.clone()),
        (Some(a), None) => Ok(a.clone()),
        (None, None) => bail!("give --agent or --remote"),
    };
    let (mut p, name, camera): (Box<dyn Policy>, String, Camera) = match spec {
        Err(url) => {
            let remote = RemotePolicy::connect(&url, args.api_key.clone())?;
            let size = remote.image_size;
            (
                Box::new(remote),
                format!("remote:{url}"),
                Camera::square(size),
            )
        }
        Ok(AgentSpec::Builtin(n)) => {
            let kind = match n {
                "expert" => AgentKind::Expert,
                "random" => AgentKind::Random,
                _ => AgentKind::Forward,
            };
            (
                policy(kind, args.agent_seed),
                n.to_string(),
                Camera::default(),
            )
        }
        Ok(AgentSpec::Model(dir)) => {
            let mut agent = Agent::load(&dir, args.precision)
                .with_context(|| format!("loading the model in {}", dir.display()))?;
            agent.options.executed = args.executed;
            let size = agent.image_size() as u32;
            (
                Box::new(ModelPolicy::new(Arc::new(agent))),
                format!("model:{}", dir.display()),
                Camera::square(size),
            )
        }
    };
    let t0 = std::time::Instant::now();
    let ev = evaluate_with(
        &ds,
        p.as_mut(),
        args.episodes,
        &format!("eval {name} on {}", args.split),
        camera,
    )?;
    let secs = t0.elapsed().as_secs_f64();
    if args.json {
        let mut v = serde_json::to_value(&ev.summary)?;
        v["agent"] = name.clone().into();
        v["split"] = args.split.name().into();
        v["seconds_per_episode"] = (secs / ev.summary.episodes.max(1) as f64).into();
        println!("{v}");
    } else {
        print_table(&[(name, &ev.summary)], args.split);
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
    let overlay = env.overlay();
    let map = top_down(&world, &overlay);
    let f1 = out.join(format!("{}_{}_frames.png", ds.split, ep.episode_id));
    let f2 = out.join(format!("{}_{}_map.png", ds.split, ep.episode_id));
    std::fs::write(&f1, strip.to_png()?).with_context(|| format!("writing {}", f1.display()))?;
    std::fs::write(&f2, map.to_png()?).with_context(|| format!("writing {}", f2.display()))?;
    Ok(vec![f1, f2])
}

/// The bundled trained model, found next to the working directory or the executable.
fn bundled_model() -> Option<PathBuf> {
    let mut c = vec![PathBuf::from(BUNDLED_MODEL)];
    if let Ok(exe) = std::env::current_exe() {
        for a in exe.ancestors().skip(1).take(4) {
            c.push(a.join(BUNDLED_MODEL));
        }
    }
    c.push(Path::new(env!("CARGO_MANIFEST_DIR")).join(BUNDLED_MODEL));
    c.into_iter().find(|p| ModelDir::open(p).is_ok())
}

/// Plays one episode with the agent, recording the frame and the progress at each call.
fn demo_episode(
    agent: &Arc<Agent>,
    ds: &Dataset,
    ep: &Episode,
    out: &Path,
) -> Result<(String, pthink_sim::EpisodeMetrics)> {
    let world = ds.world(ep)?;
    let size = agent.image_size() as u32;
    let mut env = pthink_sim::Env::new(world.clone(), ep, Camera::square(size));
    let mut episode = agent.start(&ep.instruction_text)?;
    let mut rows = String::new();
    let mut k = 0;
    let shot = |env: &pthink_sim::Env| -> Image {
        let r = pthink_sim::Renderer::new(env.world(), Camera::square(96));
        Image::from_frame(&r.render(env.world(), &env.pose()))
    };
    while !env.done() {
        let f = env.observe();
        let o = episode.step(&f.data, f.width as usize, f.height as usize)?;
        if k < 40 {
            let name = format!("{}_{}_step{k:03}.png", ds.split, ep.episode_id);
            std::fs::write(out.join(&name), shot(&env).to_png()?)
                .with_context(|| format!("writing {name}"))?;
            let acts: Vec<&str> = o.actions.iter().map(|a| a.name.as_str()).collect();
            rows.push_str(&format!(
                "<tr><td>{k}</td><td><img src=\"{name}\"></td><td>{}</td><td>{}</td></tr>",
                html_escape(&o.progress.text),
                acts.join(", ")
            ));
        }
        k += 1;
        for a in &o.actions {
            let a = pthink_sim::Action::from_index(a.index)
                .with_context(|| format!("unknown action {}", a.name))?;
            if env.step(a) {
                break;
            }
        }
    }
    let m = env.metrics();
    let overlay = env.overlay();
    let map = format!("{}_{}_map.png", ds.split, ep.episode_id);
    std::fs::write(out.join(&map), top_down(&world, &overlay).to_png()?)
        .with_context(|| format!("writing {map}"))?;
    let html = format!(
        "<h2>episode {} - {}</h2><p>{}</p><p>NE {:.2} m, SPL {:.2}, {} actions, {k} calls</p><img src=\"{map}\" style=\"max-width:600px\"><table border=1 cellpadding=4><tr><th>call</th><th>frame</th><th>progress (PRM)</th><th>executed</th></tr>{rows}</table>",
        ep.episode_id,
        if m.success { "success" } else { "failure" },
        html_escape(&ep.instruction_text),
        m.ne,
        m.spl,
        m.steps
    );
    Ok((html, m))
}

fn demo_model(args: &DemoArgs, dir: &Path) -> Result<()> {
    let split = Split::ValUnseen;
    let agent = Arc::new(
        Agent::load(dir, args.precision)
            .with_context(|| format!("loading the model in {}", dir.display()))?,
    );
    let ds = Dataset::standard(split, args.episodes)?;
    let t0 = std::time::Instant::now();
    let ev = evaluate_with(
        &ds,
        &mut ModelPolicy::new(agent.clone()),
        Some(args.episodes),
        &format!("Progress-Think ({}) on {split}", dir.display()),
        Camera::square(agent.image_size() as u32),
    )?;
    let secs = t0.elapsed().as_secs_f64() / ev.summary.episodes.max(1) as f64;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let s = &ev.summary;
    let mut html = format!(
        "<!doctype html><meta charset=utf-8><title>pthink demo</title><body style=\"font-family:sans-serif\"><h1>pthink: Progress-Think ({}, {}) on {split}</h1><p>{} episodes: NE {:.2} m, OSR {:.1}, SR {:.1}, SPL {:.1}; {secs:.2} s per episode on this machine.</p>",
        dir.display(),
        args.precision,
        s.episodes,
        s.ne,
        s.osr,
        s.sr,
        s.spl
    );
    // A few episodes in detail: the first successes and failures.
    let mut shown = 0;
    for want in [true, false] {
        for (rec, ep) in ev.records.iter().zip(&ds.episodes) {
            if rec.metrics.success == want && shown < if want { 2 } else { 4 } {
                let (h, _) = demo_episode(&agent, &ds, ep, &args.out)?;
                html.push_str(&h);
                shown += 1;
            }
        }
    }
    let report = args.out.join("index.html");
    std::fs::write(&report, html).with_context(|| format!("writing {}", report.display()))?;
    if args.json {
        let mut v = serde_json::to_value(s)?;
        v["seconds_per_episode"] = secs.into();
        println!(
            "{}",
            serde_json::json!({"split": split.name(), "model": dir, "precision": args.precision.name(), "summary": v, "report": report})
        );
    } else {
        print_table(&[(format!("progress-think ({})", dir.display()), s)], split);
        println!("{secs:.2} s per episode");
        println!("report: {}", report.display());
    }
    Ok(())
}

fn demo(args: DemoArgs) -> Result<()> {
    if let Some(dir) = args.model.clone().or_else(bundled_model) {
        return demo_model(&args, &dir);
    }
    eprintln!("no trained model found (models/small); showing the expert and a random agent");
    let split = Split::ValUnseen;
    let ds = Dataset::standard(split, args.episodes)?;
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
    }
    Ok(())
}

fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// Adapts the runtime's agent to the simulator's episode runner.
struct ModelPolicy {
    agent: Arc<Agent>,
    episode: Option<pthink_runtime::Episode>,
}

impl ModelPolicy {
    fn new(agent: Arc<Agent>) -> ModelPolicy {
        ModelPolicy {
            agent,
            episode: None,
        }
    }
}

impl Policy for ModelPolicy {
    fn reset(&mut self, episode: &Episode) -> Result<(), pthink_sim::BoxError> {
        self.episode = Some(self.agent.start(&episode.instruction_text)?);
        Ok(())
    }

    fn act(
        &mut self,
        obs: &pthink_sim::Observation<'_>,
    ) -> Result<Vec<pthink_sim::Action>, pthink_sim::BoxError> {
        let ep = self.episode.as_mut().ok_or("act before reset")?;
        let f = obs.frame();
        let out = ep.step(&f.data, f.width as usize, f.height as usize)?;
        out.actions
            .iter()
            .map(|a| {
                pthink_sim::Action::from_name(&a.name).ok_or_else(|| {
                    format!("the model produced an unknown action `{}`", a.name).into()
                })
            })
            .collect()
    }
}

fn write_model_dir(out: &Path, cfg: &ModelConfig, tok: &Tokenizer) -> Result<ModelDir> {
    let d = ModelDir::create(out)?;
    d.write_config(cfg)?;
    d.write_tokenizer(tok)?;
    Ok(d)
}

fn init(preset: &str, precision: Precision, out: &Path, seed: u64) -> Result<()> {
    let bar = spinner("building the tokenizer from the simulator's instructions");
    let texts = pthink_trainer::data::sim_instruction_texts()?;
    let tok = Tokenizer::word_level(texts.iter().map(|s| s.as_str()))?;
    let cfg = pthink_runtime::preset(preset, tok.vocab_size())?;
    let d = write_model_dir(out, &cfg, &tok)?;
    for (k, (module, vcfg)) in [(Module::Prm, &cfg.prm), (Module::PgVla, &cfg.pgvla)]
        .into_iter()
        .enumerate()
    {
        bar.set_message(format!("{module}: random {precision} weights"));
        let bytes = weights::random_module_bytes(vcfg, seed.wrapping_add(k as u64), precision)?;
        d.write_weights(module, precision, &bytes)?;
    }
    bar.finish_and_clear();
    eprintln!(
        "wrote {} ({preset}, {precision}, seed {seed})",
        out.display()
    );
    Ok(())
}

fn quantize(model: &Path, precision: Precision, out: &Path) -> Result<()> {
    let src = ModelDir::open(model)?;
    let cfg = src.config()?;
    let dst = ModelDir::create(out)?;
    for (module, vcfg) in [(Module::Prm, &cfg.prm), (Module::PgVla, &cfg.pgvla)] {
        let from = src.most_precise(module)?;
        let path = src.weights_path(module, from);
        let bytes = src.read_weights(module, from)?;
        let store = wio::deserialize(&path.display().to_string(), &bytes, false)?;
        let encoded = weights::module_bytes(vcfg, &store, precision)?;
        dst.write_weights(module, precision, &encoded)?;
        eprintln!(
            "{module}: {} ({from}) -> {} ({precision})",
            path.display(),
            dst.weights_path(module, precision).display()
        );
    }
    if dst != src {
        for name in [ModelDir::CONFIG, ModelDir::TOKENIZER] {
            dst.write_raw(name, &src.read(name)?)?;
        }
    }
    Ok(())
}

fn import_nvila(from: &Path, out: &Path, precision: Precision) -> Result<()> {
    let bar = spinner("importing");
    let imported = nvila::import(from).with_context(|| format!("importing {}", from.display()))?;
    let mut cfg = pthink_runtime::preset("tiny", imported.config.llm.vocab_size)?;
    cfg.preset = "nvila-import".into();
    cfg.prm = imported.config.clone();
    cfg.pgvla = imported.config.clone();
    cfg.validate()?;
    let d = write_model_dir(out, &cfg, &imported.tokenizer)?;
    // Both modules start from the same NVILA checkpoint, as in the paper.
    let bytes = weights::module_bytes(&imported.config, &imported.store, precision)?;
    for module in Module::ALL {
        d.write_weights(module, precision, &bytes)?;
    }
    bar.finish_and_clear();
    eprintln!(
        "imported {} -> {} ({precision})",
        from.display(),
        out.display()
    );
    Ok(())
}

fn info(model: Option<&Path>, preset: Option<&str>) -> Result<()> {
    let cfg = match (model, preset) {
        (Some(m), _) => {
            let cfg = ModelDir::open(m)?.config()?;
            println!("model: {}  (preset {})", m.display(), cfg.preset);
            cfg
        }
        (None, Some(p)) => {
            let vocab = pthink_trainer::run::sim_tokenizer()?.vocab_size();
            let cfg = pthink_runtime::preset(p, vocab)?;
            println!("preset: {p} (vocabulary of the sim's tokenizer where the preset allows)");
            cfg
        }
        (None, None) => bail!("pass --model DIR or --preset NAME"),
    };
    println!(
        "chunk K = {}, history {:?}, window W = {} frames, progress <= {} tokens, progress in PG-VLA prompt: {}",
        cfg.chunk, cfg.history, cfg.window, cfg.max_progress_tokens, cfg.use_progress
    );
    // Both modules' int8 files, their tensors once loaded, and their KV caches.
    let (mut file, mut resident, mut kv) = (0, 0, 0);
    let mut bad = Vec::new();
    for (module, v) in [(Module::Prm, &cfg.prm), (Module::PgVla, &cfg.pgvla)] {
        let specs = weights::specs(v);
        let count = |p: &str| {
            specs
                .iter()
                .filter(|s| s.name.starts_with(p))
                .map(|s| s.numel())
                .sum::<usize>()
        };
        let (vis, proj, llm) = (
            count("vision_tower."),
            count("mm_projector."),
            count("llm."),
        );
        let total = vis + proj + llm;
        println!("\n{module}:");
        println!(
            "  vision   {} wide, {} layers ({} run, select_layer {}), {} heads, MLP {}, patch {}, {} px -> {} tokens/frame",
            v.vision.hidden_size,
            v.vision.num_hidden_layers,
            v.vision_layers_used(),
            v.vision.select_layer,
            v.vision.num_attention_heads,
            v.vision.intermediate_size,
            v.vision.patch_size,
            v.vision.image_size,
            v.tokens_per_frame()
        );
        println!(
            "  decoder  hidden {}, {} layers, {} heads, {} KV heads, FFN {}, vocab {}, rope_theta {}",
            v.llm.hidden_size,
            v.llm.num_hidden_layers,
            v.llm.num_attention_heads,
            v.llm.num_key_value_heads,
            v.llm.intermediate_size,
            v.llm.vocab_size,
            v.llm.rope_theta
        );
        println!(
            "  parameters: {} total = vision {} + projector {} + decoder {}",
            human(total),
            human(vis),
            human(proj),
            human(llm)
        );
        let sizes: Vec<String> = Precision::ALL
            .iter()
            .map(|&p| format!("{} {}", p, bytes_h(weights::module_size(v, p))))
            .collect();
        println!("  bytes: {}", sizes.join(", "));
        let module_kv = KvCache::bytes_for(&v.llm, cfg.max_sequence(v));
        println!(
            "  KV cache of one episode (f32, {} positions): {}",
            cfg.max_sequence(v),
            bytes_h(module_kv)
        );
        file += weights::module_size(v, Precision::Int8);
        resident += int8_resident_bytes(v);
        kv += module_kv;
        if let Some(model) = model {
            let d = ModelDir::at(model);
            for p in d.precisions(module) {
                let f = d.weights_path(module, p);
                let len = std::fs::metadata(&f).map(|m| m.len() as usize).unwrap_or(0);
                // The header and every tensor, checked by loading the module as the runtime
                // does: a truncated or mismatched file is reported here, not at serve time.
                let checked = d.read_weights(module, p).and_then(|bytes| {
                    let store =
                        wio::deserialize(&f.display().to_string(), &bytes, p == Precision::Int8)?;
                    Vlm::load(v, &weights::Loader::new(&store), cfg.max_sequence(v))?;
                    Ok(weights::specs(v).len())
                });
                match checked {
                    Ok(n) => println!(
                        "  file: {} ({}): {n} tensors, loads",
                        f.display(),
                        bytes_h(len)
                    ),
                    Err(e) => {
                        println!(
                            "  file: {} ({}): DOES NOT LOAD: {e}",
                            f.display(),
                            bytes_h(len)
                        );
                        bad.push(e.to_string());
                    }
                }
            }
        }
    }
    if !bad.is_empty() {
        bail!(
            "{} weights file(s) do not load:\n  {}",
            bad.len(),
            bad.join("\n  ")
        );
    }
    // The browser: int8 weights with f32 activations in one 4 GiB wasm32 address space.
    let (load, run) = (file + resident, resident + kv);
    let limit = 4usize << 30;
    println!(
        "\nwasm32 at int8 (estimate from the shapes): loading needs {} (the fetched files copied into \
         wasm memory + the tensors), an episode {} (tensors {} + KV caches {}); {} the 4 GiB limit",
        bytes_h(load),
        bytes_h(run),
        bytes_h(resident),
        bytes_h(kv),
        if load.max(run) < limit {
            "fits in"
        } else {
            "does NOT fit in"
        }
    );
    Ok(())
}

/// Bytes a module's tensors take once loaded at int8: Q8_0 blocks for the matrices, f32 for
/// the rest (norms, biases, patch embedding are upcast on load).
fn int8_resident_bytes(v: &pthink_runtime::VlmConfig) -> usize {
    weights::specs(v)
        .iter()
        .map(|s| {
            if s.quantizable() {
                s.numel() / 32 * 34
            } else {
                4 * s.numel()
            }
        })
        .sum()
}

fn human(n: usize) -> String {
    match n {
        n if n >= 1_000_000_000 => format!("{:.2}B", n as f64 / 1e9),
        n if n >= 1_000_000 => format!("{:.2}M", n as f64 / 1e6),
        n if n >= 1_000 => format!("{:.1}K", n as f64 / 1e3),
        n => n.to_string(),
    }
}

fn bytes_h(n: usize) -> String {
    match n {
        n if n >= 1 << 30 => format!("{:.2} GiB", n as f64 / (1u64 << 30) as f64),
        n if n >= 1 << 20 => format!("{:.1} MiB", n as f64 / (1u64 << 20) as f64),
        n => format!("{:.1} KiB", n as f64 / 1024.0),
    }
}

/// Default model directory: the bundled agent.
const BUNDLED_MODEL: &str = "models/small";

fn serve(args: ServeArgs) -> Result<()> {
    let dir = args
        .model
        .clone()
        .or_else(bundled_model)
        .unwrap_or_else(|| PathBuf::from(BUNDLED_MODEL));
    if ModelDir::open(&dir).is_err() {
        bail!(
            "no model at {} (pass --model DIR: a directory from `pthink export` or `pthink init`)",
            dir.display()
        );
    }
    let mut agent = Agent::load(&dir, args.precision)
        .with_context(|| format!("loading the model in {}", dir.display()))?;
    agent.options.executed = args.executed;
    let limits = pthink_server::Limits {
        workers: args.workers.max(1),
        queue: args.queue,
        max_sessions: args.max_sessions.max(1),
        max_cache_bytes: args.max_cache_mib << 20,
        ttl: std::time::Duration::from_secs(args.ttl_secs),
        request_timeout: std::time::Duration::from_secs(args.timeout_secs),
        body_limit: args.body_limit_mib << 20,
    };
    let mut state = pthink_server::AppState::new(Arc::new(agent), limits, args.api_key.clone());
    if let Some(web) = &args.web {
        if !web.join("index.html").exists() {
            bail!("--web {}: no index.html there", web.display());
        }
        if !web.join("pkg").exists() {
            bail!(
                "--web {}: no pkg/ (the wasm build); run `bash wasm/build.sh` first",
                web.display()
            );
        }
        state = state.with_web(web);
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(&args.addr)
            .await
            .with_context(|| format!("binding {}", args.addr))?;
        eprintln!(
            "pthink serve: {} ({}) on http://{}{}",
            dir.display(),
            args.precision,
            listener.local_addr()?,
            if args.api_key.is_some() {
                " (bearer token required)"
            } else {
                ""
            }
        );
        if let Some(web) = &args.web {
            eprintln!(
                "browser demo: http://{}/ (static files of {})",
                listener.local_addr()?,
                web.display()
            );
        }
        let shutdown = async {
            #[cfg(unix)]
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(mut term) => {
                    tokio::select! {
                        _ = tokio::signal::ctrl_c() => {}
                        _ = term.recv() => {}
                    }
                }
                Err(_) => {
                    let _ = tokio::signal::ctrl_c().await;
                }
            }
            #[cfg(not(unix))]
            let _ = tokio::signal::ctrl_c().await;
            eprintln!("shutting down: draining requests in flight");
        };
        pthink_server::serve(listener, state, shutdown).await?;
        Ok(())
    })
}

/// Drives a remote `pthink serve` through its HTTP API.
struct RemotePolicy {
    base: String,
    key: Option<String>,
    image_size: u32,
    episode: Option<String>,
    instruction: String,
}

impl RemotePolicy {
    fn connect(url: &str, key: Option<String>) -> Result<RemotePolicy> {
        let base = url.trim_end_matches('/').to_string();
        let mut req = ureq::get(&format!("{base}/v1/model"));
        if let Some(k) = &key {
            req = req.set("authorization", &format!("Bearer {k}"));
        }
        let model: serde_json::Value = req
            .call()
            .map_err(|e| anyhow::anyhow!("GET {base}/v1/model: {e}"))?
            .into_json()?;
        let image_size = model["image_size"]
            .as_u64()
            .ok_or_else(|| anyhow::anyhow!("{base}/v1/model has no image_size"))?
            as u32;
        Ok(RemotePolicy {
            base,
            key,
            image_size,
            episode: None,
            instruction: String::new(),
        })
    }

    fn request(&self, method: &str, path: &str) -> ureq::Request {
        let mut r = ureq::request(method, &format!("{}{path}", self.base));
        if let Some(k) = &self.key {
            r = r.set("authorization", &format!("Bearer {k}"));
        }
        r
    }
}

impl Policy for RemotePolicy {
    fn reset(&mut self, episode: &Episode) -> Result<(), pthink_sim::BoxError> {
        if let Some(id) = self.episode.take() {
            let _ = self.request("DELETE", &format!("/v1/episodes/{id}")).call();
        }
        self.instruction = episode.instruction_text.clone();
        Ok(())
    }

    fn act(
        &mut self,
        obs: &pthink_sim::Observation<'_>,
    ) -> Result<Vec<pthink_sim::Action>, pthink_sim::BoxError> {
        use base64::Engine as _;
        let f = obs.frame();
        let mut body = serde_json::json!({"image": {
            "format": "rgb8", "width": f.width, "height": f.height,
            "data": base64::engine::general_purpose::STANDARD.encode(&f.data),
        }});
        match &self.episode {
            Some(id) => body["episode_id"] = id.clone().into(),
            None => body["instruction"] = self.instruction.clone().into(),
        }
        let resp: serde_json::Value = match self.request("POST", "/act").send_json(body) {
            Ok(r) => r.into_json()?,
            Err(ureq::Error::Status(code, r)) => {
                return Err(
                    format!("POST /act: {code}: {}", r.into_string().unwrap_or_default()).into(),
                )
            }
            Err(e) => return Err(format!("POST /act: {e}").into()),
        };
        self.episode = resp["episode_id"].as_str().map(|s| s.to_string());
        let actions = resp["actions"]
            .as_array()
            .ok_or("POST /act: no actions in the answer")?;
        actions
            .iter()
            .map(|a| {
                let name = a["name"].as_str().unwrap_or("");
                pthink_sim::Action::from_name(name)
                    .ok_or_else(|| format!("unknown action `{name}`").into())
            })
            .collect()
    }
}

fn bench_episodes(
    preset: &str,
    precision: Precision,
    episodes: usize,
    max_actions: Option<usize>,
    json: bool,
) -> Result<()> {
    let bar = spinner("bench");
    let t0 = std::time::Instant::now();
    let r = pthink::bench::run(preset, precision, episodes, max_actions, |m| {
        if bar.is_hidden() {
            // Not a terminal (a log file): one line a phase, with the time and memory so far.
            let rss = pthink::bench::memory_mb("VmRSS")
                .map(|mb| format!(", {:.0} MB resident", mb))
                .unwrap_or_default();
            eprintln!("bench [{:.0} s{rss}] {m}", t0.elapsed().as_secs_f64());
        } else {
            bar.set_message(m.to_string())
        }
    })?;
    bar.finish_and_clear();
    if json {
        println!("{}", serde_json::to_string(&r)?);
        return Ok(());
    }
    println!(
        "bench episodes: preset {} ({}), {} val_unseen episodes (expert trajectories replayed), CPU: {}",
        r.preset, r.precision, r.episodes, r.cpu
    );
    if let Some(n) = r.max_actions {
        println!(
            "only the first {n} of each episode's actions replayed ({:.1} in a whole episode): \
             s/episode is projected as ms/call x the calls of the whole episode",
            r.actions_per_episode
        );
    }
    println!(
        "ours: PRM + PG-VLA, {} parameters each; baseline: one VLA of {} parameters ({:.2}x ours together)\n",
        human(r.ours_params_per_module),
        human(r.baseline_params),
        r.baseline_params as f64 / (2 * r.ours_params_per_module) as f64
    );
    println!(
        "{:<38} {:>12} {:>12} {:>12} {:>10}",
        "agent", "s/episode", "calls/ep", "ms/call", "vs ours"
    );
    let rows: Vec<&pthink::bench::Row> = std::iter::once(&r.ours)
        .chain(&r.ablations)
        .chain(std::iter::once(&r.baseline))
        .collect();
    for row in rows {
        println!(
            "{:<38} {:>12.3} {:>12.1} {:>12.2} {:>9.2}x",
            row.name,
            row.projected_s_per_episode,
            row.whole_calls_per_episode,
            row.ms_per_call,
            row.projected_s_per_episode / r.ours_s_per_episode
        );
    }
    println!("\nbaseline / ours time per episode: {:.2}x", r.ratio);
    let f = &r.floor;
    println!(
        "floor: copy bandwidth {:.1} GB/s, f32 matmul {:.1} GFLOP/s, int8 matmul {:.1} GFLOP/s",
        f.bandwidth_gbs, f.f32_matmul_gflops, f.int8_matmul_gflops
    );
    println!(
        "fastest possible decision: ours {:.2} ms (achieved {:.1}x of it), baseline {:.2} ms (achieved {:.1}x)",
        f.ours_ms_per_decision, f.ours_achieved_over_floor, f.baseline_ms_per_decision, f.baseline_achieved_over_floor
    );
    if let Some(mb) = r.peak_rss_mb {
        println!("peak resident memory: {mb:.0} MB (every model of the run built and run)");
    }
    Ok(())
}
