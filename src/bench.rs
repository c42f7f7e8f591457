//! `pthink bench episodes`: the same expert trajectories of val_unseen replayed through our
//! agent (frame cache, cross-step KV reuse, speculative PRM, 3-action chunks) and through a
//! NaVILA-style baseline (one VLA with twice our two modules' parameters, 8 sampled frames
//! re-encoded and re-prefilled every call, free-text actions, one action per call); an
//! ablation of each of our optimisations; and the machine's floor (memory bandwidth, matmul
//! peak) against which the achieved time per decision is set.

use anyhow::{Context, Result};
use candle_core::quantized::{GgmlDType, QMatMul, QTensor};
use candle_core::{Device, Module, Tensor};
use pthink_runtime::baseline::{baseline_config, Baseline, ANSWER_WORDS};
use pthink_runtime::weights::{self, random_store, Loader};
use pthink_runtime::{preset, Agent, ModelConfig, Precision, Tokenizer, Vlm};
use pthink_sim::{Camera, Dataset, DatasetConfig, Env, Split};
use serde::Serialize;
use std::sync::Arc;
use std::time::Instant;

#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub name: String,
    /// Measured, over the replayed actions (all of each episode unless `--max-actions`).
    pub s_per_episode: f64,
    pub calls_per_episode: f64,
    pub ms_per_call: f64,
    /// ms per call x the calls a whole episode takes: equal to `s_per_episode` when whole
    /// episodes are replayed; a projection when `--max-actions` cut them.
    pub projected_s_per_episode: f64,
    /// Calls a whole episode takes.
    pub whole_calls_per_episode: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Floor {
    /// Large-copy memory bandwidth, GB/s (bytes read + written).
    pub bandwidth_gbs: f64,
    pub f32_matmul_gflops: f64,
    pub int8_matmul_gflops: f64,
    /// Lower bound on one of our decisions (ms): each phase at max(FLOPs / peak, bytes / bandwidth).
    pub ours_ms_per_decision: f64,
    pub baseline_ms_per_decision: f64,
    pub ours_achieved_over_floor: f64,
    pub baseline_achieved_over_floor: f64,
}

/// One phase of our warm decision: its mean time over the timed calls of the first row, the
/// tokens it fed, and its floor (max(FLOPs / peak, weight bytes / bandwidth), summed over the
/// modules that run it; a decode phase reads its weights once a pass).
#[derive(Clone, Debug, Serialize)]
pub struct Phase {
    pub name: String,
    pub ms_per_call: f64,
    /// Tokens fed per call (frames for the vision phases: one per module).
    pub tokens_per_call: f64,
    pub floor_ms: f64,
    pub over_floor: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// The preset (random weights) or the trained model directory.
    pub preset: String,
    pub precision: String,
    pub episodes: usize,
    /// Actions replayed per episode (None: whole episodes).
    pub max_actions: Option<usize>,
    /// Expert actions in a whole episode, mean over the episodes.
    pub actions_per_episode: f64,
    pub cpu: String,
    /// candle's matmul threads (`RAYON_NUM_THREADS`) in this run, ours and the baseline's.
    pub threads: usize,
    /// Where the models ran (`cpu`, `cuda:N`, `metal:N`); the floor is this device's.
    pub device: String,
    pub ours_params_per_module: usize,
    pub baseline_params: usize,
    /// Per whole episode (projected when `max_actions` is set).
    pub ours_s_per_episode: f64,
    pub baseline_s_per_episode: f64,
    pub ratio: f64,
    pub ours: Row,
    pub baseline: Row,
    /// Our agent with one optimisation turned off at a time.
    pub ablations: Vec<Row>,
    pub floor: Floor,
    /// Our first row's decision, phase by phase, against each phase's floor.
    pub phases: Vec<Phase>,
    /// Peak resident memory (MB) of building and running every agent, before the floor is
    /// measured; where the OS reports it (Linux).
    pub peak_rss_mb: Option<f64>,
}

/// The matmul peak (GFLOP/s) that bounds `precision`'s compute, from [`measure_machine`]'s
/// f32 and int8 peaks. Int8 weights multiply many rows in f32 where that is faster (no tiled
/// int8 kernel on the CPU: `layers::untiled_dense`), so theirs is the faster of the two.
pub fn compute_peak(precision: Precision, f32_peak: f64, q_peak: f64) -> f64 {
    if precision == Precision::Int8 {
        q_peak.max(f32_peak)
    } else {
        f32_peak
    }
}

/// Prints `phases` as a table: time and tokens a call, floor and ratio.
pub fn print_phases(phases: &[Phase]) {
    println!(
        "{:<16} {:>12} {:>16} {:>12} {:>10}",
        "phase", "ms/call", "tokens/call", "floor ms", "x floor"
    );
    for p in phases {
        println!(
            "{:<16} {:>12.2} {:>16.1} {:>12.3} {:>9.1}x",
            p.name, p.ms_per_call, p.tokens_per_call, p.floor_ms, p.over_floor
        );
    }
    if !phases.is_empty() {
        println!(
            "(the PRM decode floor is one pass over its draft, what prefix decoding and an accepted draft cost; random weights reject the draft and decode greedily, a pass a token)"
        );
    }
}

/// A field of `/proc/self/status` in MB (`VmRSS`: resident now, `VmHWM`: peak); `None` where
/// there is no procfs.
pub fn memory_mb(field: &str) -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(field))?;
    let kb: f64 = line[field.len()..]
        .trim_start_matches(':')
        .split_whitespace()
        .next()?
        .parse()
        .ok()?;
    Some(kb / 1024.0)
}

fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}

struct Replay {
    instruction: String,
    /// The frame before each expert action (the first `max_actions` when cut).
    frames: Vec<Vec<u8>>,
    /// Expert actions in the whole episode.
    actions: usize,
}

fn replays(n: usize, size: u32, max_actions: Option<usize>) -> Result<Vec<Replay>> {
    let cfg = DatasetConfig {
        val_unseen_episodes: n,
        ..DatasetConfig::default()
    };
    let ds = Dataset::generate(Split::ValUnseen, &cfg)?;
    let mut out = Vec::new();
    for ep in &ds.episodes {
        let mut env = Env::new(ds.world(ep)?, ep, Camera::square(size));
        let mut frames = Vec::new();
        let actions = &ds.ground_truth[&ep.episode_id].actions;
        for &a in actions.iter().take(max_actions.unwrap_or(usize::MAX)) {
            frames.push(env.observe().data);
            env.step(a);
        }
        out.push(Replay {
            instruction: ep.instruction_text.clone(),
            frames,
            actions: actions.len(),
        });
    }
    Ok(out)
}

fn texts() -> Result<Vec<String>> {
    let cfg = DatasetConfig {
        train_episodes: 300,
        ..DatasetConfig::default()
    };
    let mut t: Vec<String> = Dataset::generate(Split::Train, &cfg)?
        .episodes
        .into_iter()
        .map(|e| e.instruction_text)
        .collect();
    t.extend(
        Dataset::generate(Split::ValUnseen, &cfg)?
            .episodes
            .into_iter()
            .map(|e| e.instruction_text),
    );
    t.push(ANSWER_WORDS.to_string());
    Ok(t)
}

/// A preset with seeded random weights.
fn agent(
    tok: &Tokenizer,
    cfg: &ModelConfig,
    precision: Precision,
    seed: u64,
    device: &Device,
) -> Result<Agent> {
    let prm = random_store(&cfg.prm, seed, precision)?;
    let pg = random_store(&cfg.pgvla, seed + 1, precision)?;
    Ok(Agent::from_stores(
        cfg.clone(),
        tok.clone(),
        &prm,
        &pg,
        precision,
        device,
    )?)
}

/// Replays every episode through our agent, calling it every `executed` actions.
/// First an untimed warm-up call (its own episode), which pays candle's one-off costs (the
/// repacking of int8 weights on their first multiply, first allocations).
fn run_ours(
    agent: &Arc<Agent>,
    reps: &[Replay],
    name: &str,
) -> Result<(Row, Vec<pthink_runtime::Timings>)> {
    let size = agent.image_size();
    let e = agent.options.executed;
    if let Some(r) = reps.first() {
        agent
            .start(&r.instruction)?
            .step(&r.frames[0], size, size)?;
    }
    let (mut secs, mut calls, mut timings) = (0.0, 0usize, Vec::new());
    for r in reps {
        let mut ep = agent.start(&r.instruction)?;
        for f in r.frames.iter().step_by(e) {
            let t = Instant::now();
            let out = ep.step(f, size, size)?;
            secs += t.elapsed().as_secs_f64();
            calls += 1;
            timings.push(out.timings);
        }
    }
    Ok((row(name, secs, calls, reps, e), timings))
}

/// The phases of our decision from the timed calls' `timings`, each against its floor at
/// `peak` GFLOP/s and `bw` GB/s.
pub fn phases(
    cfg: &ModelConfig,
    precision: Precision,
    timings: &[pthink_runtime::Timings],
    peak: f64,
    bw: f64,
) -> Vec<Phase> {
    let n = timings.len().max(1) as f64;
    let mean = |f: &dyn Fn(&pthink_runtime::Timings) -> f64| timings.iter().map(f).sum::<f64>() / n;
    let per = |p: f64| match precision {
        Precision::F32 => 4.0 * p,
        Precision::F16 => 2.0 * p,
        Precision::Int8 => 1.0625 * p,
    };
    let floor = |flops: f64, bytes: f64| (flops / (peak * 1e9)).max(bytes / (bw * 1e9)) * 1e3;
    let modules: Vec<&pthink_runtime::VlmConfig> = if cfg.use_progress {
        vec![&cfg.prm, &cfg.pgvla]
    } else {
        vec![&cfg.pgvla]
    };
    // Vision: one new frame per module (the streaming history).
    let (mut tower, mut projector) = (0.0, 0.0);
    for v in &modules {
        let c = weights::ParamCounts::of(v);
        let patches = (v.vision.image_size / v.vision.patch_size).pow(2) as f64;
        tower += floor(2.0 * c.vision as f64 * patches, per(c.vision as f64));
        projector += floor(
            2.0 * c.projector as f64 * v.tokens_per_frame() as f64,
            per(c.projector as f64),
        );
    }
    // A decoder phase: `tokens` through it in `passes` passes over a context of about the
    // window's frames, one row of logits a pass.
    let decoder = |m: pthink_runtime::Module, tokens: f64, passes: f64| {
        let v = cfg.vlm(m);
        let c = weights::ParamCounts::of(v);
        let vocab = (v.llm.vocab_size * v.llm.hidden_size) as f64;
        let l = &v.llm;
        let context = (40 + cfg.window_of(m) * (v.tokens_per_frame() + 1)) as f64;
        let attn = 4.0 * (l.num_hidden_layers * l.hidden_size) as f64 * tokens * context;
        let flops = 2.0 * (c.llm as f64 - vocab) * tokens + attn + 2.0 * vocab * passes;
        floor(flops, passes * per(c.llm as f64))
    };
    let mut out = Vec::new();
    let mut push = |name: &str, ms: f64, tokens: f64, floor_ms: f64| {
        out.push(Phase {
            name: name.into(),
            ms_per_call: ms,
            tokens_per_call: tokens,
            floor_ms,
            over_floor: ms / floor_ms.max(1e-12),
        })
    };
    let frames = modules.len() as f64;
    push(
        "vision tower",
        mean(&|t| t.vision_ms - t.projector_ms),
        frames,
        tower,
    );
    push("projector", mean(&|t| t.projector_ms), frames, projector);
    // Each decoder phase: its time, its tokens and its passes. The PRM decodes in one pass (its
    // draft scored by prefix decoding, or verified and accepted by speculative decoding; a
    // rejected draft costs more passes, which this floor does not count); the PG-VLA feeds its
    // suffix in one pass, then each action but the last (K passes).
    type Field = fn(&pthink_runtime::Timings) -> f64;
    let mut decoders: Vec<(&str, pthink_runtime::Module, Field, Field, f64)> = Vec::new();
    if cfg.use_progress {
        decoders.push((
            "PRM prefill",
            pthink_runtime::Module::Prm,
            |t| t.prm_prefill_ms,
            |t| t.prm_prefill_tokens as f64,
            1.0,
        ));
        decoders.push((
            "PRM decode",
            pthink_runtime::Module::Prm,
            |t| t.prm_decode_ms,
            |t| t.prm_decode_tokens as f64,
            1.0,
        ));
    }
    decoders.push((
        "PG-VLA prefill",
        pthink_runtime::Module::PgVla,
        |t| t.pgvla_prefill_ms,
        |t| t.pgvla_prefill_tokens as f64,
        1.0,
    ));
    decoders.push((
        "PG-VLA decode",
        pthink_runtime::Module::PgVla,
        |t| t.pgvla_decode_ms,
        |t| t.pgvla_decode_tokens as f64,
        cfg.chunk as f64,
    ));
    for (name, v, ms, tokens, passes) in decoders {
        let tokens = mean(&tokens);
        push(name, mean(&ms), tokens, decoder(v, tokens, passes));
    }
    out
}

/// A row from the measured seconds and calls, projected to whole episodes of `executed`
/// actions a call.
fn row(name: &str, secs: f64, calls: usize, reps: &[Replay], executed: usize) -> Row {
    let n = reps.len().max(1) as f64;
    let ms_per_call = secs * 1e3 / calls.max(1) as f64;
    let whole_calls: usize = reps.iter().map(|r| r.actions.div_ceil(executed)).sum();
    Row {
        name: name.into(),
        s_per_episode: secs / n,
        calls_per_episode: calls as f64 / n,
        ms_per_call,
        projected_s_per_episode: ms_per_call * whole_calls as f64 / 1e3 / n,
        whole_calls_per_episode: whole_calls as f64 / n,
    }
}

/// As [`run_ours`], after an untimed warm-up call.
fn run_baseline(b: &Baseline, reps: &[Replay]) -> Result<Row> {
    let size = b.config.vision.image_size;
    if let Some(r) = reps.first() {
        b.step(&mut b.start(&r.instruction)?, &r.frames[0], size, size)?;
    }
    let (mut secs, mut calls) = (0.0, 0usize);
    for r in reps {
        let mut ep = b.start(&r.instruction)?;
        for f in &r.frames {
            let t = Instant::now();
            b.step(&mut ep, f, size, size)?;
            secs += t.elapsed().as_secs_f64();
            calls += 1;
        }
    }
    Ok(row("navila-style baseline", secs, calls, reps, 1))
}

/// The fastest of 4 runs of `f`, in seconds, waiting for `dev` before and after each.
fn best_of_4(dev: &Device, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    let mut best = f64::INFINITY;
    for _ in 0..4 {
        dev.synchronize()?;
        let t = Instant::now();
        f()?;
        dev.synchronize()?;
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(best)
}

/// Bandwidth of a large copy (GB/s) and the f32 and int8 matmul peaks (GFLOP/s), on `dev` (a
/// GPU's own memory for its copy; each timing waits for the device to finish).
///
/// On the CPU these are the whole machine's, whatever this process's matmul threads
/// (`RAYON_NUM_THREADS`): with fewer threads than cores, the work is split into as many
/// independent parts as it takes to use every core, each on a thread of its own, so that an
/// agent run on one thread is measured against every core's floor.
pub fn measure_machine(dev: &Device) -> Result<(f64, f64, f64)> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = candle_core::utils::get_num_threads().max(1);
    // Independent parts run at once; 1 where candle's own threads already span the cores.
    let parts = if dev.is_cpu() {
        (cores / threads).max(1)
    } else {
        1
    };
    let n = 256 << 20;
    let best = if dev.is_cpu() {
        let src = vec![1u8; n];
        let mut dst = vec![0u8; n];
        let chunk = n.div_ceil(parts);
        best_of_4(dev, || {
            std::thread::scope(|s| {
                for (d, s_) in dst.chunks_mut(chunk).zip(src.chunks(chunk)) {
                    s.spawn(move || d.copy_from_slice(s_));
                }
            });
            std::hint::black_box(&dst);
            Ok(())
        })?
    } else {
        let src = Tensor::zeros(n / 4, candle_core::DType::F32, dev)?;
        best_of_4(dev, || {
            std::hint::black_box(src.copy()?);
            Ok(())
        })?
    };
    let bw = 2.0 * n as f64 / best / 1e9;
    let m = 1024;
    let a: Vec<Tensor> = (0..parts)
        .map(|_| Tensor::randn(0f32, 1.0, (m / parts, m), dev))
        .collect::<candle_core::Result<_>>()?;
    let b = Tensor::randn(0f32, 1.0, (m, m), dev)?;
    let best = best_of_4(dev, || {
        at_once(&a, |a| Ok(std::hint::black_box(a.matmul(&b)?)))
    })?;
    let f32_gflops = 2.0 * ((m / parts * parts) * m * m) as f64 / best / 1e9;
    let (rows, k, out) = (256, 2048, 2048);
    // Quantised on the CPU (as the weights are), then copied to the device.
    let w = Tensor::randn(0f32, 1.0, (out, k), &Device::Cpu)?;
    let q = QMatMul::from_qtensor(weights::io::q8_on(
        &QTensor::quantize(&w, GgmlDType::Q8_0)?,
        dev,
    )?)?;
    let x: Vec<Tensor> = (0..parts)
        .map(|_| Tensor::randn(0f32, 1.0, (rows / parts, k), dev))
        .collect::<candle_core::Result<_>>()?;
    let best = best_of_4(dev, || {
        at_once(&x, |x| Ok(std::hint::black_box(q.forward(x)?)))
    })?;
    let q_gflops = 2.0 * ((rows / parts * parts) * k * out) as f64 / best / 1e9;
    Ok((bw, f32_gflops, q_gflops))
}

/// `f` on each input at once, one thread each (inline for a single input).
fn at_once(
    inputs: &[Tensor],
    f: impl Fn(&Tensor) -> candle_core::Result<Tensor> + Sync,
) -> Result<()> {
    if let [x] = inputs {
        f(x)?;
        return Ok(());
    }
    std::thread::scope(|s| {
        let handles: Vec<_> = inputs.iter().map(|x| s.spawn(|| f(x))).collect();
        for h in handles {
            h.join()
                .map_err(|_| anyhow::anyhow!("a floor measurement thread panicked"))??;
        }
        Ok(())
    })
}

/// One forward pass of `tokens` through a module's decoder (or `patches` through its ViT):
/// FLOPs and the weight bytes it must read.
fn pass_cost(
    cfg: &pthink_runtime::VlmConfig,
    precision: Precision,
    tokens: usize,
    context: usize,
    vision_patches: usize,
) -> (f64, f64) {
    let n = weights::ParamCounts::of(cfg);
    let vocab = (cfg.llm.vocab_size * cfg.llm.hidden_size) as f64;
    let llm = n.llm as f64 - vocab; // embedding lookups are gathers, not matmuls
    let vis = (n.vision + n.projector) as f64;
    let per = |p: f64| match precision {
        Precision::F32 => 4.0 * p,
        Precision::F16 => 2.0 * p,
        Precision::Int8 => 1.0625 * p,
    };
    let l = &cfg.llm;
    let attn = 4.0 * (l.num_hidden_layers * l.hidden_size) as f64 * tokens as f64 * context as f64;
    let mut flops = 2.0 * llm * tokens as f64 + attn + 2.0 * vocab; // one row of logits
    let mut bytes = per(llm + vocab);
    if vision_patches > 0 {
        flops += 2.0 * vis * vision_patches as f64;
        bytes += per(vis);
    }
    (flops, bytes)
}

fn floor_ms(passes: &[(f64, f64)], peak_gflops: f64, bw_gbs: f64) -> f64 {
    passes
        .iter()
        .map(|&(f, b)| (f / (peak_gflops * 1e9)).max(b / (bw_gbs * 1e9)))
        .sum::<f64>()
        * 1e3
}

/// The agent a bench times: a preset with seeded random weights, or a trained model directory
/// (its weights decide how long the PRM's progress is, and whether its draft is accepted).
#[derive(Clone, Copy, Debug)]
pub enum Models<'a> {
    Preset(&'a str),
    Trained(&'a std::path::Path),
}

pub fn run(
    models: Models,
    precision: Precision,
    episodes: usize,
    max_actions: Option<usize>,
    device: &Device,
    mut progress: impl FnMut(&str),
) -> Result<Report> {
    if max_actions == Some(0) {
        anyhow::bail!("--max-actions 0 replays nothing (leave it out for whole episodes)");
    }
    progress("building our models");
    // One set of our weights; each row below runs a clone (shared weights) with its options.
    // Ours and the baseline are never in memory together: on x86 with AVX-512 VNNI, candle
    // keeps a repacked copy of every int8 weight it has multiplied with (k a multiple of
    // 256), so after their first calls nvila-2b's models hold their int8 weights twice, and
    // the 8B baseline alone then needs about 17 GB.
    let (base, preset_name) = match models {
        Models::Preset(name) => {
            let tok = Tokenizer::word_level(texts()?.iter().map(|s| s.as_str()))?;
            let mut cfg = preset(name, tok.vocab_size())?;
            // Random weights never emit <eos>: cap the progress at about half an R2R
            // instruction.
            cfg.max_progress_tokens = 24;
            (agent(&tok, &cfg, precision, 1, device)?, name.to_string())
        }
        Models::Trained(dir) => (
            Agent::load_on(dir, precision, device)
                .with_context(|| format!("loading the model directory {}", dir.display()))?,
            dir.display().to_string(),
        ),
    };
    let (tok, cfg) = (base.tokenizer.clone(), base.config.clone());
    let size = base.image_size();
    progress("rendering the expert trajectories");
    let reps = replays(episodes, size as u32, max_actions).context("replays")?;

    let mut rows = Vec::new();
    let mut first_timings = Vec::new();
    let variants: [(&str, bool, bool, usize, pthink_runtime::HistoryMode); 5] = [
        (
            "ours (all optimisations)",
            true,
            true,
            3,
            pthink_runtime::HistoryMode::Streaming,
        ),
        (
            "ours without frame/KV reuse",
            false,
            true,
            3,
            pthink_runtime::HistoryMode::Streaming,
        ),
        (
            "ours without speculative PRM",
            true,
            false,
            3,
            pthink_runtime::HistoryMode::Streaming,
        ),
        (
            "ours without chunks (E = 1)",
            true,
            true,
            1,
            pthink_runtime::HistoryMode::Streaming,
        ),
        (
            "ours with NaVILA's sampled history",
            true,
            true,
            3,
            pthink_runtime::HistoryMode::Sampled,
        ),
    ];
    for (name, cache, spec, e, hist) in variants {
        progress(name);
        let mut a = base.clone();
        a.options.cache = cache;
        a.options.speculative = spec;
        a.options.executed = e;
        a.config.history = hist;
        let (row, timings) = run_ours(&Arc::new(a), &reps, name)?;
        if rows.is_empty() {
            first_timings = timings;
        }
        rows.push(row);
    }
    drop(base);
    progress("building the navila-style baseline");
    // Random weights go straight into the model (no file bytes in between), so that at
    // nvila-2b (an 8B decoder) every weight exists once before candle's repacking.
    let bcfg = baseline_config(&cfg.prm, &preset_name);
    let baseline = Baseline::new(
        Vlm::load(
            &bcfg,
            &Loader::on(&random_store(&bcfg, 9, precision)?, device),
            8 * (bcfg.tokens_per_frame() + 1) + 512,
        )?,
        tok.clone(),
        bcfg.clone(),
    )?;
    progress("navila-style baseline");
    let brow = run_baseline(&baseline, &reps)?;
    let answer_tokens = baseline.answer_tokens;
    drop(baseline);
    // Before the floor's large buffers.
    let peak_rss_mb = memory_mb("VmHWM");
    progress("measuring the machine's floor");
    let (bw, f32_peak, q_peak) = measure_machine(device)?;
    let peak = compute_peak(precision, f32_peak, q_peak);
    // Our decision, warm: each module encodes one frame and prefills its tokens; the PRM
    // verifies its draft (instruction length + 1) in one pass; the PG-VLA prefills its
    // prompt and decodes 2 more action tokens one at a time.
    let tpf = cfg.prm.tokens_per_frame();
    let patches = (cfg.prm.vision.image_size / cfg.prm.vision.patch_size).pow(2);
    let ctx = 40 + cfg.window * (tpf + 1);
    let ctx_prm = 40 + cfg.window_of(pthink_runtime::Module::Prm) * (tpf + 1);
    let instr = 30;
    let ours_passes = vec![
        pass_cost(&cfg.prm, precision, tpf + 1, ctx_prm, patches),
        pass_cost(&cfg.prm, precision, instr + 1, ctx_prm, 0),
        pass_cost(&cfg.pgvla, precision, tpf + 1, ctx, patches),
        pass_cost(&cfg.pgvla, precision, instr / 2 + 2, ctx, 0),
        pass_cost(&cfg.pgvla, precision, 1, ctx, 0),
        pass_cost(&cfg.pgvla, precision, 1, ctx, 0),
    ];
    let btok = 40 + 8 * (bcfg.tokens_per_frame() + 1);
    let bpatches = 8 * (bcfg.vision.image_size / bcfg.vision.patch_size).pow(2);
    let mut b_passes = vec![pass_cost(&bcfg, precision, btok, btok, bpatches)];
    for _ in 0..answer_tokens {
        b_passes.push(pass_cost(&bcfg, precision, 1, btok, 0));
    }
    let ours_floor = floor_ms(&ours_passes, peak, bw);
    let b_floor = floor_ms(&b_passes, peak, bw);
    let ours = rows[0].clone();
    let phases = phases(&cfg, precision, &first_timings, peak, bw);
    Ok(Report {
        preset: preset_name,
        precision: precision.name().into(),
        episodes: reps.len(),
        max_actions,
        actions_per_episode: reps.iter().map(|r| r.actions).sum::<usize>() as f64
            / reps.len().max(1) as f64,
        cpu: cpu_name(),
        threads: candle_core::utils::get_num_threads(),
        device: pthink_runtime::device::name(device),
        ours_params_per_module: weights::parameter_count(&cfg.prm),
        baseline_params: weights::parameter_count(&bcfg),
        ours_s_per_episode: ours.projected_s_per_episode,
        baseline_s_per_episode: brow.projected_s_per_episode,
        ratio: brow.projected_s_per_episode / ours.projected_s_per_episode.max(1e-12),
        floor: Floor {
            bandwidth_gbs: bw,
            f32_matmul_gflops: f32_peak,
            int8_matmul_gflops: q_peak,
            ours_ms_per_decision: ours_floor,
            baseline_ms_per_decision: b_floor,
            ours_achieved_over_floor: ours.ms_per_call / ours_floor,
            baseline_achieved_over_floor: brow.ms_per_call / b_floor,
        },
        ours,
        baseline: brow,
        ablations: rows[1..].to_vec(),
        phases,
        peak_rss_mb,
    })
}
