//! `pthink train`, `pthink export`, `pthink report`: argument parsing and progress bars over
//! the trainer crate.

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::ProgressBar;
use pthink_runtime::{Agent, ModelDir, Precision};
use pthink_sim::Split;
use pthink_trainer::config::{Stage, TrainConfig, Variant};
use pthink_trainer::run::{Event, Observer, RunSpec, Trainer};
use pthink_trainer::{eval, export as texport, plots};
use std::path::PathBuf;
use std::sync::Arc;

#[derive(Args)]
pub struct TrainArgs {
    /// tiny (tests, seconds), small (this machine's default, 64-pixel frames), small128 (the
    /// same model on 128-pixel frames), small128w (small128 with a 192-wide tower), small64t
    /// (small with 64 image tokens a frame: no 2x2 merge), small128p8 (128-pixel frames,
    /// 8-pixel patches merged 4x4) or small256 (small with a 256-wide decoder).
    #[arg(long, default_value = "small")]
    preset: String,
    /// no-progress, numeric-progress, instruction-reasoning, sapp-prefix, sapp-prefix-mono,
    /// ppcf-ar-fr or full.
    #[arg(long, default_value = "full")]
    variant: String,
    /// Run directory (created; with --resume, continued).
    #[arg(long)]
    out: PathBuf,
    /// Stages to run, e.g. `1,2` (default: all of the variant's).
    #[arg(long, value_delimiter = ',')]
    stages: Option<Vec<usize>>,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Caps every stage at N optimiser steps.
    #[arg(long)]
    max_steps: Option<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Start both modules from a base model (stage 0): a `pthink pretrain` run directory or its
    /// model/.
    #[arg(long)]
    base: Option<PathBuf>,
    /// Train the vision tower too (default: frozen, its features computed once per frame).
    #[arg(long)]
    train_vision: bool,
    /// Start from the weights of a model directory (e.g. another run's after_pgpp/).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Train on offline trajectories (episodes.json + PNG frames) instead of the simulator's.
    #[arg(long)]
    offline: Option<PathBuf>,
    /// Start from another run's expert data (its `checkpoint/experts.bin`, or the run
    /// directory): used when it was made from the same split, camera, chunk and frozen tower,
    /// else the expert is rolled out as usual. Its stage-2 labels come too when its frozen PRM
    /// is this run's.
    #[arg(long)]
    experts_from: Option<PathBuf>,
    /// Named SAPP remedy: the empty progress is the target at the first decision point.
    #[arg(long)]
    start_anchor: bool,
    /// Named SAPP remedy: weight of the time prior on p(k) centred on L t / T (0: off).
    #[arg(long)]
    time_prior: Option<f64>,
    /// Named decoding: the progress is the instruction prefix the PRM finds most likely
    /// (argmin_k CE_k, one teacher-forced pass) instead of its free-running greedy text.
    #[arg(long)]
    prefix_progress: bool,
    /// Any other setting, as dotted-path=JSON (e.g. `pgpp.steps=800`, `dagger_rounds=0`).
    #[arg(long = "set")]
    sets: Vec<String>,
    /// Measure stage-2 decision points per second, the old per-trajectory path (tower trained,
    /// 8 points a step) against the batched one with the frozen, cached tower, then exit.
    /// --out is a scratch directory.
    #[arg(long)]
    bench: bool,
    /// Optimiser steps timed on each path by --bench.
    #[arg(long, default_value_t = 20)]
    bench_steps: usize,
}

#[derive(Args)]
pub struct PretrainArgs {
    /// tiny (tests, seconds), small, small128 (128-pixel frames, 16-pixel patches),
    /// small128w (small128 with a 192-wide tower), small64t (64 image tokens a frame),
    /// small128p8 (128-pixel frames, 8-pixel patches merged 4x4) or small256 (small with a
    /// 256-wide decoder).
    #[arg(long, default_value = "small")]
    preset: String,
    /// Run directory (created; with --resume, continued).
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Caps the run at N optimiser steps.
    #[arg(long)]
    max_steps: Option<usize>,
    /// Continue pretraining from this base (a base run or a model directory), e.g. to add a
    /// task to a finished base; the schedule starts again.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Any other setting, as dotted-path=JSON (e.g. `schedule.steps=2000`, `captions=16`).
    #[arg(long = "set")]
    sets: Vec<String>,
}

#[derive(Args)]
pub struct ExportArgs {
    /// Run directory.
    #[arg(long)]
    run: PathBuf,
    /// Model directory to write.
    #[arg(long)]
    out: PathBuf,
    /// val_unseen episodes for the int8-vs-f32 check.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
pub struct ReportArgs {
    /// Run directories (or model directories) to evaluate, `NAME=DIR` or `DIR`.
    #[arg(long = "run", required_unless_present = "base")]
    runs: Vec<String>,
    /// A base run (`pthink pretrain`): caption accuracy per attribute and inverse-dynamics
    /// accuracy of its last checkpoint, on val_unseen houses and on train houses.
    #[arg(long)]
    base: Option<PathBuf>,
    /// Samples a task the base is measured on (default: the run's own `eval_samples`, 200 at
    /// `small`); more make the per-band and per-class figures less noisy.
    #[arg(long)]
    base_samples: Option<usize>,
    /// Which draw of samples the base is measured on: 0 is the run's own (what its log and
    /// earlier reports used), another number another set of frames from the same houses.
    #[arg(long, default_value_t = 0)]
    base_draw: u64,
    /// The split the closed-loop episodes, the alignment and the probe come from: val_unseen
    /// (what results report) or val_seen (what choices are made on).
    #[arg(long, default_value = "val_unseen")]
    split: String,
    /// Episodes of the split.
    #[arg(long, default_value_t = 200)]
    episodes: usize,
    /// Episodes of rxr_val_unseen (0: skip).
    #[arg(long, default_value_t = 100)]
    rxr_episodes: usize,
    /// Episodes of the split whose expert trajectories score progress alignment and the policy
    /// probe (the PG-VLA's NLL with real and with black frames; 0: skip both).
    #[arg(long, default_value_t = 30)]
    alignment_episodes: usize,
    /// Train episodes the policy probe's blind priors are fitted on.
    #[arg(long, default_value_t = 2000)]
    prior_episodes: usize,
    #[arg(long, default_value = "int8")]
    precision: Precision,
    /// Where the JSON reports and plots go.
    #[arg(long, default_value = "out/report")]
    out: PathBuf,
    /// How the agents step in the closed-loop episodes (recorded in each JSON report).
    #[command(flatten)]
    step: crate::StepArgs,
}

fn set_path(v: &mut serde_json::Value, path: &str, value: &str) -> Result<()> {
    let parsed: serde_json::Value =
        serde_json::from_str(value).unwrap_or_else(|_| serde_json::Value::String(value.into()));
    let mut cur = v;
    let parts: Vec<&str> = path.split('.').collect();
    for (i, p) in parts.iter().enumerate() {
        let obj = cur
            .as_object_mut()
            .with_context(|| format!("--set {path}: `{p}` is not inside an object"))?;
        if !obj.contains_key(*p) {
            bail!(
                "--set {path}: no setting `{p}` (settings: {})",
                obj.keys().cloned().collect::<Vec<_>>().join(", ")
            );
        }
        if i + 1 == parts.len() {
            obj.insert(p.to_string(), parsed.clone());
            return Ok(());
        }
        cur = obj.get_mut(*p).expect("checked");
    }
    Ok(())
}

struct Bars {
    bar: Option<ProgressBar>,
}

impl Observer for Bars {
    fn event(&mut self, e: &Event) {
        match e {
            Event::StageStart { stage, steps, from } => self.start(
                &format!("{} {}", stage.number(), stage.name()),
                *steps,
                *from,
            ),
            Event::BaseStart { steps, from } => self.start("0 base", *steps, *from),
            Event::Step { metrics, .. } | Event::BaseStep { metrics, .. } => {
                if let Some(b) = &self.bar {
                    b.inc(1);
                    let mut msg = String::new();
                    for k in ["loss", "k_hat_frac", "acc_first", "reward", "mse"] {
                        if let Some(v) = metrics.get(k) {
                            msg.push_str(&format!("{k} {v:.3} "));
                        }
                    }
                    b.set_message(msg);
                }
            }
            // A hidden bar (output not a terminal, e.g. a log file) prints nothing, so the
            // line goes to stderr itself.
            Event::Info(s) => match &self.bar {
                Some(b) if !b.is_hidden() => b.println(s),
                _ => eprintln!("{s}"),
            },
            Event::StageEnd { stage, seconds } => {
                if let Some(b) = self.bar.take() {
                    b.finish_and_clear();
                }
                eprintln!(
                    "stage {} ({}) done in {:.1} min",
                    stage.number(),
                    stage.name(),
                    seconds / 60.0
                );
            }
        }
    }
}

impl Bars {
    fn start(&mut self, prefix: &str, steps: usize, from: usize) {
        let b = super::bar(
            steps,
            "stage {prefix} [{bar:30}] {pos}/{len} steps, {elapsed} (eta {eta}) {msg}",
        );
        b.set_prefix(prefix.to_string());
        b.set_position(from as u64);
        b.reset_eta();
        self.bar = Some(b);
    }
}

fn apply_sets<T: serde::Serialize + serde::de::DeserializeOwned>(
    cfg: T,
    sets: &[String],
) -> Result<T> {
    if sets.is_empty() {
        return Ok(cfg);
    }
    let mut v = serde_json::to_value(&cfg)?;
    for s in sets {
        let (k, val) = s
            .split_once('=')
            .with_context(|| format!("--set `{s}`: expected key=value"))?;
        set_path(&mut v, k, val)?;
    }
    serde_json::from_value(v).context("--set gave a setting a value of the wrong type")
}

/// `pthink pretrain`: stage 0, the base model both modules start from.
pub fn pretrain(a: PretrainArgs) -> Result<()> {
    use pthink_trainer::base::{BaseConfig, Pretrainer};
    let t0 = std::time::Instant::now();
    if a.resume && a.init.is_some() {
        anyhow::bail!("--init starts a new base run; --resume continues {} from its own checkpoint (drop one of them)", a.out.display());
    }
    if a.resume {
        refuse_on_resume(
            &a.out,
            &[
                ("--max-steps", a.max_steps.is_some()),
                ("--set", !a.sets.is_empty()),
            ],
        )?;
    }
    let mut p = if a.resume {
        Pretrainer::resume(&a.out)
            .with_context(|| format!("resuming the base run in {}", a.out.display()))?
    } else {
        let mut cfg = apply_sets(BaseConfig::new(&a.preset, a.seed)?, &a.sets)?;
        cfg.init = a.init.clone();
        if let Some(n) = a.max_steps {
            cfg.schedule.steps = cfg.schedule.steps.min(n);
            cfg.schedule.warmup = cfg.schedule.warmup.min(n.max(1));
        }
        eprintln!(
            "pretraining the {} base (seed {}, {} train houses, {} steps{}) -> {}",
            cfg.preset,
            cfg.seed,
            cfg.train_houses,
            cfg.schedule.steps,
            cfg.init
                .as_ref()
                .map(|i| format!(", from {}", i.display()))
                .unwrap_or_default(),
            a.out.display()
        );
        Pretrainer::create(&a.out, cfg)?
    };
    p.run(&mut Bars { bar: None })?;
    finished(t0, "base model", &a.out);
    Ok(())
}

/// The closing line of a run: its wall time and where its model is.
fn finished(t0: std::time::Instant, what: &str, out: &std::path::Path) {
    eprintln!(
        "done in {:.1} min; {what}: {}",
        t0.elapsed().as_secs_f64() / 60.0,
        out.join("model").display()
    );
}

/// A resumed run keeps the settings it was created with: refuses the flags that would set
/// them, by name, instead of ignoring them.
fn refuse_on_resume(out: &std::path::Path, given: &[(&str, bool)]) -> Result<()> {
    let flags: Vec<&str> = given.iter().filter(|(_, g)| *g).map(|(f, _)| *f).collect();
    if !flags.is_empty() {
        anyhow::bail!(
            "--resume continues {} with the settings it was created with (its run.json); {} would change them and is not applied: drop it, or start a new run",
            out.display(),
            flags.join(", ")
        );
    }
    Ok(())
}

pub fn train(a: TrainArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    if a.resume {
        refuse_on_resume(
            &a.out,
            &[
                ("--max-steps", a.max_steps.is_some()),
                ("--stages", a.stages.is_some()),
                ("--base", a.base.is_some()),
                ("--init", a.init.is_some()),
                ("--offline", a.offline.is_some()),
                ("--experts-from", a.experts_from.is_some()),
                ("--time-prior", a.time_prior.is_some()),
                ("--set", !a.sets.is_empty()),
                ("--train-vision", a.train_vision),
                ("--start-anchor", a.start_anchor),
                ("--prefix-progress", a.prefix_progress),
            ],
        )?;
    }
    let mut trainer = if a.resume {
        Trainer::resume(&a.out)
            .with_context(|| format!("resuming the run in {}", a.out.display()))?
    } else {
        let variant: Variant = a.variant.parse()?;
        let mut cfg = TrainConfig::new(&a.preset, variant, a.seed)?;
        cfg.start_anchor = a.start_anchor;
        cfg.train_vision |= a.train_vision;
        if let Some(w) = a.time_prior {
            cfg.time_prior = w;
        }
        if a.prefix_progress {
            cfg.progress_decode = pthink_runtime::ProgressDecode::Prefix;
        }
        cfg = apply_sets(cfg, &a.sets)?;
        if let Some(n) = a.max_steps {
            cfg.cap_steps(n);
        }
        let stages = match &a.stages {
            Some(v) => v
                .iter()
                .map(|&n| Stage::from_number(n))
                .collect::<Result<Vec<_>, _>>()?,
            None => variant.stages(),
        };
        eprintln!(
            "training {} ({} preset, seed {}), stages {:?} -> {}",
            variant,
            cfg.preset,
            cfg.seed,
            stages.iter().map(|s| s.number()).collect::<Vec<_>>(),
            a.out.display()
        );
        Trainer::create(
            &a.out,
            RunSpec {
                train: cfg,
                stages,
                offline: a.offline.clone(),
                init: a.init.clone(),
                base: a.base.clone(),
                experts_from: a.experts_from.as_ref().map(|p| {
                    if p.is_dir() {
                        p.join("checkpoint").join("experts.bin")
                    } else {
                        p.clone()
                    }
                }),
            },
        )?
    };
    if a.bench {
        let b = trainer.bench_pgpp(a.bench_steps)?;
        println!("{}", serde_json::to_string_pretty(&b)?);
        eprintln!(
            "stage-2 decision points per second ({} threads, {} steps each): before {:.1} ({:.0} points in {:.1} s), after {:.1} ({:.0} points in {:.1} s): {:.1}x",
            b.threads,
            b.steps,
            b.before_points_per_second,
            b.before_points,
            b.before_seconds,
            b.after_points_per_second,
            b.after_points,
            b.after_seconds,
            b.speedup
        );
        return Ok(());
    }
    trainer.run(&mut Bars { bar: None })?;
    finished(t0, "model", &a.out);
    Ok(())
}

pub fn export(a: ExportArgs) -> Result<()> {
    let rep = texport::export(&a.run, &a.out, a.episodes)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        for (f, b) in &rep.files {
            println!("{:>10} B  {}", b, a.out.join(f).display());
        }
        println!(
            "int8 vs f32 on {} decision points of val_unseen expert trajectories: first action {:.1}% equal, whole chunk {:.1}%",
            rep.compared, rep.first_action_agreement, rep.chunk_agreement
        );
        println!(
            "val_unseen, {} episodes: SR f32 {:.1} / int8 {:.1}, SPL f32 {:.1} / int8 {:.1}",
            rep.episodes, rep.sr_f32, rep.sr_int8, rep.spl_f32, rep.spl_int8
        );
    }
    Ok(())
}

pub fn report(a: ReportArgs) -> Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    if let Some(b) = &a.base {
        let p = pthink_trainer::base::Pretrainer::resume(b)
            .with_context(|| format!("opening the base run {}", b.display()))?;
        let n = a.base_samples.unwrap_or(p.cfg.eval_samples);
        if n == 0 {
            anyhow::bail!("--base-samples 0: the base needs at least one sample a task");
        }
        let unseen = p.evaluate_on(false, n, a.base_draw)?;
        let seen = p.evaluate_on(true, n, a.base_draw)?;
        for e in [&unseen, &seen] {
            println!("{}", e.summary());
            for task in ["near", "mid", "far", "whole", "cut", "hidden", "dynamics"] {
                println!("  {}", e.confusion_summary(task, 8));
            }
        }
        let path = a.out.join("base.json");
        std::fs::write(&path, serde_json::to_string_pretty(&[&unseen, &seen])?)
            .with_context(|| format!("writing {}", path.display()))?;
        if a.runs.is_empty() {
            return Ok(());
        }
    }
    let split: Split = a.split.parse()?;
    if !matches!(split, Split::ValUnseen | Split::ValSeen) {
        anyhow::bail!(
            "--split {}: reports are made on val_unseen or val_seen",
            a.split
        );
    }
    let mut rows = Vec::new();
    let mut for_plot = Vec::new();
    for r in &a.runs {
        let (name, dir) = match r.split_once('=') {
            Some((n, d)) => (n.to_string(), PathBuf::from(d)),
            None => (
                PathBuf::from(r)
                    .file_name()
                    .map(|f| f.to_string_lossy().into_owned())
                    .unwrap_or_else(|| r.clone()),
                PathBuf::from(r),
            ),
        };
        let mdir = if ModelDir::has(&dir, Precision::F32) || ModelDir::has(&dir, a.precision) {
            dir.clone()
        } else {
            texport::run_model_dir(&dir)?
        };
        let mdir = if ModelDir::has(&mdir, a.precision) {
            mdir
        } else {
            // A run's f32 model: quantise on the fly by exporting next to the report.
            let tmp = a.out.join(format!("{name}_model"));
            if a.precision != Precision::F32 {
                texport::export(&dir, &tmp, 0)?;
                tmp
            } else {
                mdir
            }
        };
        let mut agent = Agent::load(&mdir, a.precision)
            .with_context(|| format!("loading {}", mdir.display()))?;
        a.step.apply(&mut agent.options);
        let agent = Arc::new(agent);
        let bar = super::bar(
            a.episodes + a.rxr_episodes,
            "{prefix} [{bar:30}] {pos}/{len} episodes, {elapsed} (eta {eta})",
        );
        bar.set_prefix(name.clone());
        let mut val = eval::evaluate(&agent, split, a.episodes, &mut |_| bar.inc(1))?;
        let rxr = if a.rxr_episodes > 0 {
            Some(eval::evaluate(
                &agent,
                Split::RxrValUnseen,
                a.rxr_episodes,
                &mut |_| bar.inc(1),
            )?)
        } else {
            None
        };
        bar.finish_and_clear();
        if agent.config.use_progress && a.alignment_episodes > 0 {
            let al = eval::alignment(&agent, split, a.alignment_episodes)?;
            if !al.examples.is_empty()
                && agent.config.progress == pthink_runtime::ProgressKind::Text
            {
                plots::progress_curve(&al, &a.out.join(format!("{name}_progress.png")))?;
            }
            val.alignment = Some(al);
        }
        if a.alignment_episodes > 0 {
            val.policy = Some(eval::policy_probe(
                &agent,
                split,
                a.alignment_episodes,
                a.prior_episodes,
            )?);
        }
        let j = a.out.join(format!("{name}.json"));
        std::fs::write(
            &j,
            serde_json::to_string_pretty(
                &serde_json::json!({split.name(): val, "rxr_val_unseen": rxr,
                    "agent_options": agent.options}),
            )?,
        )
        .with_context(|| format!("writing {}", j.display()))?;
        if dir.join("log.jsonl").exists() {
            plots::loss_curves(&dir, &a.out.join(format!("{name}_loss")))?;
        }
        rows.push((name.clone(), val.clone(), rxr));
        for_plot.push((name, val));
    }
    if a.episodes > 0 {
        plots::granularity(&for_plot, &a.out)?;
    }
    println!("| variant | NE | OSR | SR | SPL | RxR SR | RxR SPL | |k_hat-k_true| | inside %: all (t < W / t >= W) | policy NLL: frames / black / prior / step prior | NLL with true / empty progress | NLL with own / other instruction | s/episode |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for (n, v, r) in &rows {
        let s = &v.summary;
        let (rs, rp) = r.as_ref().map_or(("-".into(), "-".into()), |r| {
            (
                format!("{:.1}", r.summary.sr),
                format!("{:.1}", r.summary.spl),
            )
        });
        let (ae, ins) = v.alignment.as_ref().map_or(("-".into(), "-".into()), |al| {
            (
                format!("{:.1}", al.mean_abs_error_tokens),
                format!(
                    "{:.1} ({:.1} / {:.1})",
                    al.inside_share, al.inside_share_early, al.inside_share_late
                ),
            )
        });
        let probe = v.policy.as_ref().map_or("-".into(), |p| {
            format!(
                "{:.2} / {:.2} / {:.2} / {:.2}",
                p.nll, p.nll_black_frames, p.prior_nll, p.prior_step_nll
            )
        });
        let oracle = v.policy.as_ref().map_or("-".into(), |p| {
            match (p.nll_true_progress, p.nll_empty_progress) {
                (Some(t), Some(e)) => format!("{t:.2} / {e:.2}"),
                _ => "-".into(),
            }
        });
        let other = v.policy.as_ref().map_or("-".into(), |p| {
            match (p.nll_same_instruction, p.nll_other_instruction) {
                (Some(s), Some(o)) => format!("{s:.2} / {o:.2}"),
                _ => "-".into(),
            }
        });
        let closed = if s.episodes == 0 {
            "- | - | - | - ".to_string()
        } else {
            format!("{:.2} | {:.1} | {:.1} | {:.1} ", s.ne, s.osr, s.sr, s.spl)
        };
        println!(
            "| {n} | {closed}| {rs} | {rp} | {ae} | {ins} | {probe} | {oracle} | {other} | {:.2} |",
            v.seconds_per_episode
        );
    }
    for (n, v, _) in &rows {
        if let Some(al) = &v.alignment {
            let (si, c, o) = (&al.step_index, &al.clock, &al.off_clock);
            println!(
                "{n}: PRM {:.1}% inside, Spearman {:.2}, on {} expert decision points; frame-blind: \
                 step index {:.1}% ({:.2}), clock that knows the path's length {:.1}% ({:.2}); \
                 at the {} points where the clock misses: PRM {:.1}% inside (error {:.2} tokens \
                 against the clock's {:.2}), step index {:.1}%",
                al.inside_share, al.spearman, al.samples, si.inside_share, si.spearman,
                c.inside_share, c.spearman, o.samples, o.inside_share, o.mean_abs_error_tokens,
                o.clock_mean_abs_error_tokens, o.step_index_inside_share
            );
        }
    }
    println!("reports and plots: {}", a.out.display());
    Ok(())
}

/// `pthink plot`: a run's loss curves.
pub fn plot(run: &std::path::Path, out: &std::path::Path) -> Result<()> {
    for f in pthink_trainer::plots::loss_curves(run, out)? {
        println!("{}", f.display());
    }
    Ok(())
}
