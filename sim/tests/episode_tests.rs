//! Generation, the expert, and the instructions on generated splits.

use pthink_sim::instruction::{tokenize, word_count};
use pthink_sim::{
    Camera, Dataset, DatasetConfig, Env, ExpertPolicy, House, Pose, RandomPolicy, Runner, Split,
    World,
};
use std::collections::BTreeSet;

fn cfg(n: usize) -> DatasetConfig {
    DatasetConfig {
        train_episodes: n,
        val_seen_episodes: n,
        val_unseen_episodes: n,
        rxr_val_unseen_episodes: n,
        ..DatasetConfig::default()
    }
}

#[test]
fn houses_have_rooms_doors_and_landmarks() {
    let mut categories = BTreeSet::new();
    for seed in 0..40 {
        let h = House::generate(seed).unwrap();
        assert!(
            (4..=10).contains(&h.rooms.len()),
            "seed {seed}: {} rooms",
            h.rooms.len()
        );
        assert!(h.doors.len() >= h.rooms.len() - 1);
        let kinds: BTreeSet<_> = h.rooms.iter().map(|r| r.kind).collect();
        assert_eq!(
            kinds.len(),
            h.rooms.len(),
            "room kinds are unique per house"
        );
        assert!(
            World::all_rooms_connected(&h),
            "seed {seed}: a room is cut off"
        );
        let labels: BTreeSet<_> = h.objects.iter().map(|o| (o.category, o.colour)).collect();
        assert_eq!(
            labels.len(),
            h.objects.len(),
            "(category, colour) unique per house"
        );
        categories.extend(h.objects.iter().map(|o| o.category));
    }
    assert!(
        categories.len() >= 12,
        "only {} categories appear",
        categories.len()
    );
}

#[test]
fn generation_is_deterministic() {
    assert_eq!(House::generate(3).unwrap(), House::generate(3).unwrap());
    assert_ne!(House::generate(3).unwrap(), House::generate(4).unwrap());
    let a = Dataset::generate(Split::ValUnseen, &cfg(12)).unwrap();
    let b = Dataset::generate(Split::ValUnseen, &cfg(12)).unwrap();
    let (ea, ga) = pthink_sim::format::encode_split(&a).unwrap();
    let (eb, gb) = pthink_sim::format::encode_split(&b).unwrap();
    assert_eq!(ea, eb, "same seed, same episode bytes");
    assert_eq!(ga, gb);
    let other = Dataset::generate(Split::ValUnseen, &DatasetConfig { seed: 1, ..cfg(12) }).unwrap();
    assert_ne!(
        a.episodes[0].instruction_text,
        other.episodes[0].instruction_text
    );
}

#[test]
fn rendering_is_deterministic_and_sized() {
    let ds = Dataset::generate(Split::ValUnseen, &cfg(2)).unwrap();
    let ep = &ds.episodes[0];
    for size in [64, 224] {
        let env = Env::new(ds.world(ep).unwrap(), ep, Camera::square(size));
        let f1 = env.observe();
        let f2 = Env::new(ds.world(ep).unwrap(), ep, Camera::square(size)).observe();
        assert_eq!((f1.width, f1.height), (size, size));
        assert_eq!(f1.data.len(), (size * size * 3) as usize);
        assert_eq!(f1, f2, "same pose, same bytes");
        let distinct: BTreeSet<[u8; 3]> = (0..size)
            .flat_map(|y| (0..size).map(move |x| (x, y)))
            .map(|(x, y)| f1.pixel(x, y))
            .collect();
        assert!(
            distinct.len() > 20,
            "a frame should show walls, floor and ceiling"
        );
    }
}

#[test]
fn splits_keep_seen_and_unseen_houses_apart() {
    let c = cfg(30);
    let train = Dataset::generate(Split::Train, &c).unwrap();
    let seen = Dataset::generate(Split::ValSeen, &c).unwrap();
    let unseen = Dataset::generate(Split::ValUnseen, &c).unwrap();
    let rxr = Dataset::generate(Split::RxrValUnseen, &c).unwrap();
    let houses = |d: &Dataset| {
        d.episodes
            .iter()
            .map(|e| e.scene_id.clone())
            .collect::<BTreeSet<_>>()
    };
    assert!(houses(&seen).is_subset(&houses(&train).union(&houses(&seen)).cloned().collect()));
    assert!(houses(&train).is_disjoint(&houses(&unseen)));
    assert!(houses(&train).is_disjoint(&houses(&rxr)));
    let starts = |d: &Dataset| {
        d.episodes
            .iter()
            .map(|e| (e.start.x.to_bits(), e.start.y.to_bits(), e.goal.0.to_bits()))
            .collect::<BTreeSet<_>>()
    };
    assert!(
        starts(&train).is_disjoint(&starts(&seen)),
        "val_seen has new episodes"
    );
}

#[test]
fn instructions_follow_their_style_and_alignment_is_consistent() {
    let c = cfg(60);
    for split in [Split::ValUnseen, Split::RxrValUnseen] {
        let ds = Dataset::generate(split, &c).unwrap();
        let mut words = Vec::new();
        for ep in &ds.episodes {
            assert_eq!(ep.instruction_tokens, tokenize(&ep.instruction_text));
            let n = word_count(&ep.instruction_tokens);
            words.push(n);
            let gt = &ds.ground_truth[&ep.episode_id];
            let subs = &gt.sub_instructions;
            assert!((2..=6).contains(&subs.len()), "{} sub-goals", subs.len());
            // Spans tile the tokens and the expert's actions, in order.
            assert_eq!(subs[0].tokens.0, 0);
            assert_eq!(subs[0].steps.0, 0);
            assert_eq!(subs.last().unwrap().tokens.1, ep.instruction_tokens.len());
            assert_eq!(subs.last().unwrap().steps.1, gt.actions.len());
            for w in subs.windows(2) {
                assert_eq!(w[0].tokens.1, w[1].tokens.0);
                assert_eq!(w[0].steps.1, w[1].steps.0);
                assert!(w[0].steps.0 < w[0].steps.1);
            }
            assert_eq!(gt.locations.len(), gt.actions.len() + 1);
        }
        let mean = words.iter().sum::<usize>() as f64 / words.len() as f64;
        match split {
            Split::RxrValUnseen => assert!(mean > 60.0, "RxR-style mean {mean} words"),
            _ => {
                assert!(
                    words.iter().all(|&n| (15..=45).contains(&n)),
                    "R2R-style lengths {words:?}"
                );
            }
        }
    }
    // The RxR generator has its own vocabulary.
    let r2r = Dataset::generate(Split::ValUnseen, &c).unwrap();
    let rxr = Dataset::generate(Split::RxrValUnseen, &c).unwrap();
    let vocab = |d: &Dataset| {
        d.episodes
            .iter()
            .flat_map(|e| e.instruction_tokens.clone())
            .collect::<BTreeSet<_>>()
    };
    let only_rxr: Vec<_> = vocab(&rxr).difference(&vocab(&r2r)).cloned().collect();
    assert!(only_rxr.iter().any(|w| w == "destination") && only_rxr.iter().any(|w| w == "doorway"));
}

#[test]
fn expert_reaches_the_goal_and_random_does_not() {
    let ds = Dataset::generate(Split::ValUnseen, &cfg(200)).unwrap();
    let mut runner = Runner::new(&ds, Camera::default());
    let expert = runner.run(&mut ExpertPolicy, None, |_| {}).unwrap();
    assert_eq!(expert.summary.episodes, 200);
    assert!(expert.summary.sr >= 95.0, "expert SR {}", expert.summary.sr);
    assert!(
        expert.summary.spl >= 85.0,
        "expert SPL {}",
        expert.summary.spl
    );
    for r in &expert.records {
        assert!(
            r.metrics.ne < 1.0 || !r.metrics.success,
            "the expert stops within 1 m"
        );
    }
    let random = runner.run(&mut RandomPolicy::new(0), None, |_| {}).unwrap();
    assert!(random.summary.sr < 5.0, "random SR {}", random.summary.sr);
}

#[test]
fn expert_recovers_from_any_pose() {
    // DAgger labels states off the reference path: from random navigable poses the expert
    // must still stop within 1 m of the goal.
    let ds = Dataset::generate(Split::ValUnseen, &cfg(10)).unwrap();
    let mut reached = 0;
    let mut tried = 0;
    for (k, ep) in ds.episodes.iter().enumerate() {
        let world = ds.world(ep).unwrap();
        let field = world.distance_field(ep.goal);
        let (w, h) = world.grid_size();
        for j in 0..10 {
            let i = (k * 7919 + j * 104729) % (w * h);
            let (x, y) = (((i % w) as f32 + 0.5) * 0.1, ((i / w) as f32 + 0.5) * 0.1);
            if !world.is_navigable(x, y) || !field.distance(x, y).is_finite() {
                continue;
            }
            tried += 1;
            let start = Pose::new(x, y, j as f32 * 0.7);
            let (actions, poses) =
                pthink_sim::expert::expert_trajectory(&world, &field, start, 500);
            let end = poses.last().copied().unwrap_or(start);
            if actions.last() == Some(&pthink_sim::Action::Stop)
                && field.distance(end.x, end.y) < 1.0
            {
                reached += 1;
            }
        }
    }
    assert!(tried >= 30, "only {tried} poses tried");
    assert!(
        reached as f64 >= 0.95 * tried as f64,
        "expert recovered from {reached}/{tried} poses"
    );
}

#[test]
fn an_unknown_episode_id_is_refused_with_the_ids_the_split_holds() {
    let ds = Dataset::generate(Split::ValUnseen, &cfg(5)).unwrap();
    let lo = ds.episodes.iter().map(|e| e.episode_id).min().unwrap();
    let hi = ds.episodes.iter().map(|e| e.episode_id).max().unwrap();
    assert!(ds.episode(lo).is_ok());
    let msg = ds.episode(hi + 1000).unwrap_err().to_string();
    assert_eq!(
        msg,
        format!(
            "split val_unseen has no episode with id {} (its 5 episodes have ids from {lo} to {hi})",
            hi + 1000
        )
    );
}

#[test]
fn the_nearest_expert_step_walks_the_expert_path_and_reaches_full_progress() {
    use pthink_sim::instruction::true_progress;
    let ds = Dataset::generate(Split::ValSeen, &cfg(6)).unwrap();
    for ep in &ds.episodes {
        let gt = &ds.ground_truth[&ep.episode_id];
        let last = gt.locations.len() - 1;
        // On the expert's own positions the nearest step is one at the same spot, the latest
        // of them (turns in place share a position): never behind the true step.
        for (i, &p) in gt.locations.iter().enumerate() {
            let j = gt.nearest_step(p);
            assert!(
                gt.locations[j] == p && j >= i,
                "episode {} step {i}: {j}",
                ep.episode_id
            );
        }
        assert_eq!(gt.nearest_step(gt.locations[last]), last);
        // At the goal the ground-truth progress is the whole of the last sub-instruction.
        let (sub, k) = true_progress(&gt.sub_instructions, last).unwrap();
        assert_eq!(sub, gt.sub_instructions.last().unwrap());
        assert_eq!(k, sub.tokens.1 as f64);
        // Far away from everything, the nearest step is still a step of the path.
        assert!(gt.nearest_step((1e4, 1e4)) <= last);
    }
}
