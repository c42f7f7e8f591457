//! One agent step at `tiny` and `small` for f32, f16 and int8: the whole step, and its
//! vision / PRM / PG-VLA parts, cold (the first step of an episode) and warm (step 20).
//! Frames are the simulator's, along an expert path. Random weights never emit <eos>, so the
//! progress text is capped at 24 tokens (about half an R2R instruction) to keep the PRM's
//! share realistic. The nvila-2b step is `benches/nvila_step.rs` (too slow for criterion's
//! ten samples on 2 cores).

use criterion::{criterion_group, criterion_main, Criterion};
use pthink_runtime::weights::random_module_bytes;
use pthink_runtime::{preset, Agent, Precision, Tokenizer};
use pthink_sim::{Camera, Dataset, DatasetConfig, Env, Split};
use std::sync::Arc;
use std::time::Duration;

struct Scenario {
    instruction: String,
    frames: Vec<Vec<u8>>,
}

fn scenario(size: u32) -> Scenario {
    let cfg = DatasetConfig {
        val_unseen_episodes: 1,
        ..DatasetConfig::default()
    };
    let ds = Dataset::generate(Split::ValUnseen, &cfg).expect("val_unseen");
    let ep = &ds.episodes[0];
    let mut env = Env::new(ds.world(ep).expect("world"), ep, Camera::square(size));
    let mut frames = vec![env.observe().data];
    // Revisit the path until there are enough decision points.
    let actions = ds.ground_truth[&ep.episode_id].actions.clone();
    while frames.len() < 24 {
        for &a in &actions {
            if a == pthink_sim::Action::Stop {
                env = Env::new(ds.world(ep).expect("world"), ep, Camera::square(size));
            } else {
                env.step(a);
            }
            frames.push(env.observe().data);
        }
    }
    Scenario {
        instruction: ep.instruction_text.clone(),
        frames,
    }
}

fn agent(name: &str, precision: Precision, texts: &[&str]) -> Arc<Agent> {
    let tok = Tokenizer::word_level(texts.iter().copied()).expect("tokenizer");
    let mut cfg = preset(name, tok.vocab_size()).expect("preset");
    cfg.max_progress_tokens = 24;
    let prm = random_module_bytes(&cfg.prm, 1, precision).expect("prm");
    let pg = random_module_bytes(&cfg.pgvla, 2, precision).expect("pgvla");
    let cfg_json = serde_json::to_vec(&cfg).expect("config");
    Arc::new(
        Agent::from_bytes(
            ("config.json", &cfg_json),
            ("tokenizer.json", tok.to_json().as_bytes()),
            ("prm", &prm),
            ("pgvla", &pg),
            precision,
        )
        .expect("agent"),
    )
}

#[derive(Clone, Copy)]
enum Part {
    Step,
    Vision,
    Prm,
    PgVla,
}

/// Times step `at` (0 = cold) of fresh episodes; returns the chosen part's time.
fn time_step(agent: &Arc<Agent>, sc: &Scenario, at: usize, part: Part, iters: u64) -> Duration {
    let size = agent.image_size();
    let mut total = Duration::ZERO;
    for _ in 0..iters {
        let mut ep = agent.start(&sc.instruction).expect("start");
        for f in &sc.frames[..at] {
            ep.step(f, size, size).expect("step");
        }
        let t0 = std::time::Instant::now();
        let out = ep.step(&sc.frames[at], size, size).expect("step");
        let wall = t0.elapsed();
        let ms = |v: f64| Duration::from_secs_f64(v / 1e3);
        total += match part {
            Part::Step => wall,
            Part::Vision => ms(out.timings.vision_ms),
            Part::Prm => ms(out.timings.prm_ms),
            Part::PgVla => ms(out.timings.pgvla_ms),
        };
    }
    total
}

fn steps(c: &mut Criterion) {
    for name in ["tiny", "small"] {
        let sc = scenario(if name == "tiny" { 32 } else { 64 });
        let texts = [sc.instruction.as_str()];
        for precision in Precision::ALL {
            let a = agent(name, precision, &texts);
            let mut g = c.benchmark_group(format!("agent_step/{name}/{precision}"));
            g.sample_size(10)
                .warm_up_time(Duration::from_millis(500))
                .measurement_time(Duration::from_secs(2));
            for (label, at) in [("cold", 0), ("warm20", 19)] {
                for (pname, part) in [
                    ("step", Part::Step),
                    ("vision", Part::Vision),
                    ("prm", Part::Prm),
                    ("pgvla", Part::PgVla),
                ] {
                    g.bench_function(format!("{label}/{pname}"), |b| {
                        b.iter_custom(|iters| time_step(&a, &sc, at, part, iters))
                    });
                }
            }
            g.finish();
        }
    }
}

criterion_group!(benches, steps);
criterion_main!(benches);
