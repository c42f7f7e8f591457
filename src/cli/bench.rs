//! `pthink bench episodes`: our agent against the NaVILA-style baseline.

use super::{human, spinner};
use anyhow::Result;
use pthink_runtime::Precision;

pub(crate) fn bench_episodes(
    models: pthink::bench::Models,
    precision: Precision,
    episodes: usize,
    max_actions: Option<usize>,
    json: bool,
    device: &pthink_runtime::device::Device,
) -> Result<()> {
    let bar = spinner("bench");
    let t0 = std::time::Instant::now();
    let r = pthink::bench::run(models, precision, episodes, max_actions, device, |m| {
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
        "bench episodes: {} ({}), {} val_unseen episodes (expert trajectories replayed), device {}, CPU: {}, {} matmul thread(s)",
        r.preset, r.precision, r.episodes, r.device, r.cpu, r.threads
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
    println!("\nour decision by phase (first row, mean of its timed calls):");
    pthink::bench::print_phases(&r.phases);
    if let Some(mb) = r.peak_rss_mb {
        println!("peak resident memory: {mb:.0} MB (every model of the run built and run)");
    }
    Ok(())
}
