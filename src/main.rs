//! `pthink`: the command line. This file parses the arguments and dispatches; each command's
//! work is in its room under `cli/` (sim, eval, demo, model, serve, bench, train), which calls
//! the crates.

use anyhow::Result;
use clap::{Args, Parser, Subcommand, ValueEnum};
use pthink_runtime::Precision;
use pthink_sim::Split;
use std::path::PathBuf;

mod cli;

/// `--device`: where the models run (`cpu`, `cuda[:N]`, `metal[:N]`; CUDA and Metal need a
/// build with `--features cuda` or `--features metal`).
#[derive(Args, Clone)]
struct DeviceArg {
    #[arg(long = "device", default_value = "cpu", value_parser = parse_device)]
    device: pthink_runtime::device::Device,
}

/// How an agent steps (`AgentOptions`), shared by `serve`, `eval` and `report`.
#[derive(Args, Clone)]
struct StepArgs {
    /// Actions executed per model call (E, 1..=3).
    #[arg(long, default_value_t = 3)]
    executed: usize,
    /// Break two-cycles of turns: after a call that turned one way and one that turned
    /// straight back, the next may not start by turning the first way again (greedy decoding
    /// from the same view would repeat the loop; docs/METHOD.md, "Inference").
    #[arg(long)]
    break_cycles: bool,
    /// Back off a wall: after a call of only forward moves that left the frame as it was,
    /// the next call may not start by moving forward (docs/METHOD.md, "Inference").
    #[arg(long)]
    unstick: bool,
}

impl StepArgs {
    fn apply(&self, o: &mut pthink_runtime::AgentOptions) {
        o.executed = self.executed;
        o.break_cycles = self.break_cycles;
        o.unstick = self.unstick;
    }
}

/// The model a command runs: which directory, at which precision, on which device.
#[derive(Args, Clone)]
struct LoadArgs {
    /// Model directory (default: the bundled models/small).
    #[arg(long)]
    model: Option<PathBuf>,
    #[arg(long, default_value = "int8")]
    precision: Precision,
    #[command(flatten)]
    device: DeviceArg,
}

fn parse_device(s: &str) -> Result<pthink_runtime::device::Device, String> {
    pthink_runtime::device::parse(s).map_err(|e| e.to_string())
}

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
        /// tiny, small, small128, small128w, small64t, small128p8 or nvila-2b.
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
        /// A preset instead of a directory: tiny, small, small128, small128w, small64t, small128p8, nvila-2b (sim vocabulary).
        #[arg(long)]
        preset: Option<String>,
    },
    /// The HTTP service: POST /act for simulators and robots.
    Serve(ServeArgs),
    /// Stage 0: pretrains the base model (captions, inverse dynamics, text) that both modules
    /// of every variant start from (`train --base DIR`).
    Pretrain(cli::train::PretrainArgs),
    /// Trains Progress-Think (SAPP, PGPP with DAgger, PPCF) or one of the paper's variants.
    Train(cli::train::TrainArgs),
    /// Writes a run's model as the runtime's model directory (f16 and int8) and checks int8.
    Export(cli::train::ExportArgs),
    /// Evaluates trained runs on val_unseen and rxr_val_unseen, with progress alignment and
    /// plots; prints the results table.
    Report(cli::train::ReportArgs),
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
        /// A preset with seeded random weights
        #[arg(long, default_value = "small")]
        preset: String,
        /// Time a trained model directory instead of a preset's random weights (its PRM's
        /// progress, unlike random weights', is a prefix of the instruction)
        #[arg(long, conflicts_with = "preset")]
        model: Option<PathBuf>,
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
        #[command(flatten)]
        device: DeviceArg,
    },
}

#[derive(Args)]
struct ServeArgs {
    #[command(flatten)]
    load: LoadArgs,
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
    #[command(flatten)]
    step: StepArgs,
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
        /// Render the path of this episode's record in a `pthink eval --records` file (the
        /// agent's executed actions) instead of the expert's; the map shows both paths.
        #[arg(long)]
        records: Option<PathBuf>,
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
    #[command(flatten)]
    device: DeviceArg,
    #[command(flatten)]
    step: StepArgs,
    #[arg(long, default_value = "val_unseen")]
    split: Split,
    /// Evaluate the first N episodes of the split.
    #[arg(long)]
    episodes: Option<usize>,
    /// Print one JSON object on stdout instead of a table.
    #[arg(long)]
    json: bool,
    /// Diagnostic for model agents whose policy reads progress: the policy reads the
    /// ground-truth progress of where the agent stands instead of the PRM's (the instruction's
    /// first k_true tokens at the nearest expert step). What a perfect PRM would buy.
    #[arg(long)]
    oracle_progress: bool,
    /// Also write one JSON line per episode (id, scene, metrics, executed actions, model
    /// calls) to this file, for failure analysis.
    #[arg(long)]
    records: Option<std::path::PathBuf>,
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
    #[command(flatten)]
    load: LoadArgs,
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

/// Sets candle's matmul threads (`RAYON_NUM_THREADS`) for `command`, unless the user did.
/// Set either way, because without it candle 0.11 works that number out again at every f32
/// matmul by reading and parsing `/proc/cpuinfo`: on an AMD EPYC VM that made a test of small
/// agents 3.5x slower (docs/BENCHMARKS.md, "nvila-2b phase by phase").
/// - Commands that run many episodes or samples at once (train, pretrain, eval, demo, report,
///   export) get their speed from running them on every core (`pthink_trainer::parallel`),
///   so each matmul gets one thread.
/// - `serve` and `bench` run one decision at a time: the threads that suit their model's width
///   ([`pthink_runtime::device::cpu_threads`]; one at `small`, every physical core at nvila-2b).
/// - Everything else: one per physical core, candle's own choice.
fn matmul_threads(command: &Command) {
    if std::env::var_os("RAYON_NUM_THREADS").is_some() {
        return;
    }
    let cores = num_cpus::get_physical().max(1);
    let for_model = |cfg: Option<pthink_runtime::ModelConfig>| {
        // A model that cannot be read is the command's own error to report.
        cfg.map_or(cores, |c| pthink_runtime::device::cpu_threads(&c, cores))
    };
    let dir_config = |dir: Option<&std::path::Path>| {
        let dir = dir.map(PathBuf::from).or_else(cli::bundled_model)?;
        pthink_runtime::ModelDir::at(dir).config().ok()
    };
    let n = match command {
        Command::Pretrain(_)
        | Command::Train(_)
        | Command::Eval(_)
        | Command::Demo(_)
        | Command::Report(_)
        | Command::Export(_) => 1,
        Command::Serve(args) => for_model(dir_config(args.load.model.as_deref())),
        Command::Bench {
            command: BenchCommand::Episodes { preset, model, .. },
        } => for_model(match model {
            Some(dir) => dir_config(Some(dir)),
            // The preset's widths do not depend on the vocabulary.
            None => pthink_runtime::preset(preset, 1024).ok(),
        }),
        _ => cores,
    };
    // Called before any other thread exists (nothing has touched rayon or candle yet).
    std::env::set_var("RAYON_NUM_THREADS", n.to_string());
}

fn main() -> Result<()> {
    keep_freed_memory();
    let cli = Cli::parse();
    matmul_threads(&cli.command);
    match cli.command {
        Command::Sim { command } => match command {
            SimCommand::Generate {
                split,
                out,
                episodes,
                data,
            } => cli::sim::generate(&split, &out, episodes, &data),
            SimCommand::Render {
                split,
                episode,
                out,
                resolution,
                frames,
                records,
                data,
            } => cli::sim::render(
                split,
                episode,
                &out,
                resolution,
                frames,
                records.as_deref(),
                &data,
            ),
            SimCommand::Trajectories {
                split,
                episodes,
                out,
                resolution,
                chunk,
                data,
            } => cli::sim::trajectories(split, episodes, &out, resolution, chunk, &data),
        },
        Command::Eval(args) => cli::eval::eval(args),
        Command::Demo(args) => cli::demo::demo(args),
        Command::Init {
            preset,
            precision,
            out,
            seed,
        } => cli::model::init(&preset, precision, &out, seed),
        Command::Quantize {
            model,
            precision,
            out,
        } => cli::model::quantize(&model, precision, &out),
        Command::ImportNvila {
            from,
            out,
            precision,
        } => cli::model::import_nvila(&from, &out, precision),
        Command::Info { model, preset } => cli::model::info(model.as_deref(), preset.as_deref()),
        Command::Serve(args) => cli::serve::serve(args),
        Command::Pretrain(args) => cli::train::pretrain(args),
        Command::Train(args) => cli::train::train(args),
        Command::Export(args) => cli::train::export(args),
        Command::Report(args) => cli::train::report(args),
        Command::Plot { run, out } => cli::train::plot(&run, &out),
        Command::Bench {
            command:
                BenchCommand::Episodes {
                    preset,
                    model,
                    precision,
                    episodes,
                    max_actions,
                    json,
                    device,
                },
        } => cli::bench::bench_episodes(
            match &model {
                Some(dir) => pthink::bench::Models::Trained(dir),
                None => pthink::bench::Models::Preset(&preset),
            },
            precision,
            episodes,
            max_actions,
            json,
            &device.device,
        ),
    }
}
