//! One nvila-2b agent step with int8 weights: cold (first frame) and warm (the next ones),
//! split into its phases (vision tower, projector, each module's prefill and decode) with the
//! tokens each phase fed; then the warm steps' phases against their floors (the machine's copy
//! bandwidth and matmul peak, `pthink::bench::compute_peak`, measured after the steps, as
//! `pthink bench episodes` does).
//! Gated: it runs only with
//! `PTHINK_BENCH_NVILA=DIR`, a directory made by
//! `pthink init --preset nvila-2b --precision int8 --out DIR` (minutes on 2 cores), e.g.
//! `PTHINK_BENCH_NVILA=/tmp/nvila cargo bench --bench nvila_step`.

use pthink_runtime::{Agent, Precision};
use pthink_sim::{Camera, Dataset, DatasetConfig, Env, Split};
use std::sync::Arc;

fn main() {
    let Ok(dir) = std::env::var("PTHINK_BENCH_NVILA") else {
        eprintln!("nvila_step: set PTHINK_BENCH_NVILA=DIR (see the file's header) to run");
        return;
    };
    let steps: usize = std::env::var("PTHINK_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    let t0 = std::time::Instant::now();
    let mut agent = Agent::load(std::path::Path::new(&dir), Precision::Int8)
        .expect("nvila-2b int8 model directory");
    // Random weights never emit <eos>: cap the progress text as the criterion benches do.
    agent.config.max_progress_tokens = 24;
    let agent = Arc::new(agent);
    println!("load: {:.1} s", t0.elapsed().as_secs_f64());
    let cfg = DatasetConfig {
        val_unseen_episodes: 1,
        ..DatasetConfig::default()
    };
    let ds = Dataset::generate(Split::ValUnseen, &cfg).expect("val_unseen");
    let ep = &ds.episodes[0];
    let size = agent.image_size();
    let mut env = Env::new(
        ds.world(ep).expect("world"),
        ep,
        Camera::square(size as u32),
    );
    let mut episode = agent.start(&ep.instruction_text).expect("start");
    println!(
        "step  tower_s  projector_s  prm_prefill_s (tokens)  prm_decode_s (tokens)  pgvla_prefill_s (tokens)  pgvla_decode_s (tokens)  total_s"
    );
    let mut warm = Vec::new();
    for s in 0..steps {
        let frame = env.observe();
        let out = episode.step(&frame.data, size, size).expect("step");
        let t = &out.timings;
        println!(
            "{:>4} {:>8.2} {:>12.2} {:>14.2} ({:>5}) {:>13.2} ({:>5}) {:>16.2} ({:>5}) {:>15.2} ({:>5}) {:>8.2}",
            s + 1,
            (t.vision_ms - t.projector_ms) / 1e3,
            t.projector_ms / 1e3,
            t.prm_prefill_ms / 1e3,
            t.prm_prefill_tokens,
            t.prm_decode_ms / 1e3,
            t.prm_decode_tokens,
            t.pgvla_prefill_ms / 1e3,
            t.pgvla_prefill_tokens,
            t.pgvla_decode_ms / 1e3,
            t.pgvla_decode_tokens,
            t.total_ms / 1e3
        );
        if s > 0 {
            warm.push(out.timings.clone());
        }
        pthink_bridge::execute(&mut env, &out).expect("the model's actions");
    }
    if warm.is_empty() {
        return;
    }
    let dev = candle_core::Device::Cpu;
    let (bw, f32_peak, q_peak) = pthink::bench::measure_machine(&dev).expect("the machine's floor");
    let peak = pthink::bench::compute_peak(Precision::Int8, f32_peak, q_peak);
    println!(
        "\nwarm steps (2 to {steps}) by phase, mean; floor at {bw:.1} GB/s and {peak:.1} GFLOP/s (matmul: int8 {q_peak:.1}, f32 {f32_peak:.1}):"
    );
    let phases = pthink::bench::phases(&agent.config, Precision::Int8, &warm, peak, bw);
    pthink::bench::print_phases(&phases);
    let (ms, floor): (f64, f64) = phases
        .iter()
        .fold((0.0, 0.0), |(a, b), p| (a + p.ms_per_call, b + p.floor_ms));
    println!(
        "all phases: {:.2} s against a floor of {:.2} s ({:.1}x)",
        ms / 1e3,
        floor / 1e3,
        ms / floor.max(1e-12)
    );
}
