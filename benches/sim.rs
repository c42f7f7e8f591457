//! Simulator throughput: egocentric frames per second at 64x64 and 224x224, and expert
//! episodes per second (geodesic field + expert rollout, no rendering).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use pthink_sim::{Camera, Dataset, DatasetConfig, Env, Renderer, Split};
use std::hint::black_box;

fn dataset() -> Dataset {
    let cfg = DatasetConfig {
        val_unseen_episodes: 20,
        ..DatasetConfig::default()
    };
    Dataset::generate(Split::ValUnseen, &cfg).expect("generate val_unseen")
}

fn render(c: &mut Criterion) {
    let ds = dataset();
    let ep = &ds.episodes[0];
    let world = ds.world(ep).expect("world");
    let gt = &ds.ground_truth[&ep.episode_id];
    // Poses along the expert path: a realistic mix of views.
    let mut env = Env::new(world.clone(), ep, Camera::default());
    let mut poses = vec![env.pose()];
    for &a in &gt.actions {
        env.step(a);
        poses.push(env.pose());
    }
    let mut group = c.benchmark_group("render");
    group.throughput(Throughput::Elements(1));
    for size in [64u32, 224] {
        let renderer = Renderer::new(&world, Camera::square(size));
        let mut buf = vec![0u8; (size * size * 3) as usize];
        let mut i = 0;
        group.bench_function(format!("frame_{size}x{size}"), |b| {
            b.iter(|| {
                renderer.render_into(&world, &poses[i % poses.len()], &mut buf);
                i += 1;
                black_box(&buf);
            })
        });
    }
    group.finish();
}

fn expert(c: &mut Criterion) {
    let ds = dataset();
    let mut group = c.benchmark_group("expert");
    group.throughput(Throughput::Elements(1));
    let mut k = 0;
    group.bench_function("episode", |b| {
        b.iter(|| {
            let ep = &ds.episodes[k % ds.episodes.len()];
            k += 1;
            let mut runner = pthink_sim::Runner::new(&ds, Camera::default());
            let rec = runner
                .run_episode(ep, &mut pthink_sim::ExpertPolicy)
                .expect("expert episode");
            black_box(rec)
        })
    });
    group.finish();
}

criterion_group!(benches, render, expert);
criterion_main!(benches);
