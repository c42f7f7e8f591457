//! Stage 0 and the batched pass: captions state what the scene holds, the batched decoder pass
//! (dense or as trees) equals one pass per prompt, a killed and resumed base run ends where an uninterrupted one
//! does, and the base's model directory starts a training run.

mod common;

use candle_core::Tensor;
use common::max_abs;
#[path = "../../sim/tests/common/mod.rs"]
mod sim_common;
use pthink_runtime::{preset, Mode, Piece, Tokenizer};
use pthink_sim::{House, Pose, World};
use pthink_trainer::base::{
    caption, semantic_word, semantic_words, Attribute, BaseConfig, LandmarkOrder, Pretrainer, View,
};
use pthink_trainer::batch::{self, Seq};
use pthink_trainer::module::TrainModule;
use pthink_trainer::run::Quiet;

fn words(c: &pthink_trainer::base::Caption, a: Attribute) -> Vec<String> {
    c.words
        .iter()
        .filter(|(_, x)| *x == a)
        .map(|(w, _)| w.clone())
        .collect()
}

/// Uniform draws in [0, 1) from a 64-bit LCG started at `seed` (the hand-run diagnostics').
fn uniform(seed: u64) -> impl FnMut() -> f32 {
    let mut rng = seed;
    move || {
        rng = rng
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (rng >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// A navigable pose in one of `worlds`, drawn with `next`: the world's index and the pose.
fn random_pose(worlds: &[World], next: &mut impl FnMut() -> f32) -> (usize, Pose) {
    loop {
        let i = (next() * worlds.len() as f32) as usize % worlds.len();
        let (wm, hm) = worlds[i].house.size_m();
        let (x, y) = (next() * wm, next() * hm);
        if worlds[i].is_navigable(x, y) {
            return (i, Pose::new(x, y, next() * std::f32::consts::TAU));
        }
    }
}

/// A pose `gap` metres in front of one side of the landmark, in its room, looking at it: the
/// first of its four sides where that is navigable.
fn facing(world: &World, o: &pthink_sim::house::Object, gap: f32) -> Option<Pose> {
    let (cx, cy) = o.centre();
    let half = ((o.x1 - o.x0).abs().max((o.y1 - o.y0).abs())) * 0.5;
    [(1.0f32, 0.0f32), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)]
        .into_iter()
        .find_map(|(dx, dy)| {
            let (x, y) = (cx + dx * (half + gap), cy + dy * (half + gap));
            (world.is_navigable(x, y) && world.room_at(x, y) == Some(o.room))
                .then(|| Pose::new(x, y, (-dy).atan2(-dx)))
        })
}

/// The caption of the view from `pose` in a 64 x 64 frame.
fn caption_at(world: &World, pose: &Pose) -> pthink_trainer::base::Caption {
    let r = pthink_sim::Renderer::new(world, pthink_sim::Camera::square(64));
    caption(
        world,
        pose,
        &r.render_dense(world, pose),
        LandmarkOrder::Nearest,
    )
}

#[test]
fn captions_list_the_landmarks_the_frame_shows_nearest_or_leftmost_first() {
    use pthink_sim::house::{Category, Colour};
    let mut house = sim_common::open_room(4.0, 4.0).house.clone();
    let mut put = |category, x0, y0, x1, y1| {
        let o = sim_common::landmark(category, Colour::Red, (x0, y0, x1, y1));
        house.objects.push(o)
    };
    // Facing +x from (1, 2): a wardrobe ahead 1.4 m away, a plant right behind it (its centre
    // in view with no wall between: captions before listed it), a chair on the left (+y).
    put(Category::Wardrobe, 2.4, 1.6, 3.0, 2.4);
    put(Category::Plant, 3.4, 1.8, 3.9, 2.2);
    put(Category::Chair, 2.5, 3.0, 3.0, 3.5);
    let first = house.objects.len() - 3;
    let world = World::new(house);
    let pose = Pose::new(1.0, 2.0, 0.0);
    let dense = pthink_sim::Renderer::new(&world, pthink_sim::Camera::square(64))
        .render_dense(&world, &pose);
    let c = caption(&world, &pose, &dense, LandmarkOrder::Nearest);
    assert_eq!(
        c.text(),
        "office wardrobe red ahead near chair red left mid",
        "the hidden plant is left out; the others nearest first by their pixels' depth"
    );
    let across = caption(&world, &pose, &dense, LandmarkOrder::LeftToRight);
    assert_eq!(
        across.text(),
        "office chair red left mid wardrobe red ahead near",
        "the same landmarks, leftmost first by their pixels' mean column"
    );
    assert_eq!(across.shares, vec![c.shares[1], c.shares[0]]);
    // Each listed landmark's share of the frame: its pixels (index + 1 in `objects`) over all.
    let share = |k: usize| {
        let n = dense
            .objects
            .iter()
            .filter(|&&o| o as usize == k + 1)
            .count();
        n as f32 / dense.objects.len() as f32
    };
    assert_eq!(c.shares, vec![share(first), share(first + 2)]);
    assert!(
        c.shares[0] > c.shares[1] && c.shares[1] > 0.0,
        "{:?}",
        c.shares
    );
}

#[test]
fn captions_say_whether_a_landmark_is_seen_whole_cut_or_partly_hidden() {
    use pthink_sim::house::{Category, Colour};
    let mut house = sim_common::open_room(6.0, 6.0).house.clone();
    let mut put = |category, colour, (x0, y0, x1, y1)| {
        house
            .objects
            .push(sim_common::landmark(category, colour, (x0, y0, x1, y1)))
    };
    // Facing +x from (0.5, 3): a plant 3 m ahead with nothing in front of it; a sofa on the
    // left reaching out of the field of view; a chair 3 m ahead on the right, an oven standing
    // in front of part of it.
    put(Category::Plant, Colour::Red, (3.3, 2.8, 3.7, 3.2));
    put(Category::Sofa, Colour::Blue, (1.8, 4.2, 2.4, 5.2));
    put(Category::Chair, Colour::Green, (3.3, 1.5, 3.8, 2.0));
    put(Category::Oven, Colour::Yellow, (2.2, 1.75, 2.5, 2.1));
    let world = World::new(house);
    let pose = Pose::new(0.5, 3.0, 0.0);
    let c = caption_at(&world, &pose);
    assert_eq!(
        c.text(),
        "office sofa blue left mid oven yellow right mid plant red ahead mid chair green right far"
    );
    assert_eq!(
        c.views,
        vec![View::Cut, View::Whole, View::Whole, View::Hidden],
        "{:?}",
        c.shares
    );
    // Without the oven the chair is whole, and the frame shows more of it.
    let mut open = world.house.clone();
    open.objects.pop();
    let d = caption_at(&World::new(open), &pose);
    assert_eq!(d.views, vec![View::Cut, View::Whole, View::Whole]);
    assert!(d.shares[2] > c.shares[3], "{:?} {:?}", d.shares, c.shares);
}

#[test]
fn captions_name_the_room_and_the_landmark_in_front() {
    let world = World::new(House::generate(3).unwrap());
    let house = world.house.clone();
    let mut checked = 0;
    for o in &house.objects {
        // Stand 1.1 m in front of the landmark, in its room, looking at it.
        if let Some(pose) = facing(&world, o, 1.1) {
            let c = caption_at(&world, &pose);
            let room = house.rooms[o.room].kind.name();
            assert_eq!(words(&c, Attribute::Room).join(" "), room, "{}", c.text());
            let cats = words(&c, Attribute::Category);
            assert!(
                cats.iter()
                    .any(|w| o.category.name().starts_with(w.as_str())),
                "the {} in front of the camera is missing from `{}`",
                o.label(),
                c.text()
            );
            // The landmark's words: category, colour, then "ahead" (the camera faces it).
            let cat: Vec<&str> = o.category.name().split_whitespace().collect();
            let ws: Vec<&str> = c.words.iter().map(|(w, _)| w.as_str()).collect();
            let at = ws
                .windows(cat.len() + 2)
                .position(|w| w[..cat.len()] == cat[..] && w[cat.len()] == o.colour.name())
                .unwrap_or_else(|| panic!("{} missing from `{}`", o.label(), c.text()));
            assert_eq!(ws[at + cat.len() + 1], "ahead", "`{}`", c.text());
            checked += 1;
        }
    }
    assert!(checked >= 3, "only {checked} landmarks could be checked");
    // Looking at nothing but a wall: a room and no landmark behind the camera.
    let o = &house.objects[0];
    let (cx, cy) = o.centre();
    let mut found = false;
    for (dx, dy) in [(1.0f32, 0.0f32), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)] {
        let half = ((o.x1 - o.x0).abs().max((o.y1 - o.y0).abs())) * 0.5;
        let (x, y) = (cx + dx * (half + 1.1), cy + dy * (half + 1.1));
        if world.is_navigable(x, y) {
            // Facing away from the landmark.
            let c = caption_at(&world, &Pose::new(x, y, dy.atan2(dx)));
            let t = c.text();
            let me = format!("{} {}", o.category.name(), o.colour.name());
            assert!(!t.contains(&me), "{me} is behind the camera: `{t}`");
            found = true;
            break;
        }
    }
    assert!(found);
}

#[test]
fn batched_pass_equals_one_pass_per_prompt() {
    let tok = Tokenizer::word_level(["go to the red table and stop"]).unwrap();
    let model = preset("tiny", tok.vocab_size()).unwrap();
    let m = TrainModule::new(&model.pgvla, 5, 256).unwrap();
    let vlm = &m.vlm;
    let sp = &tok.special;
    let ins = tok.encode("go to the red table and stop").unwrap();
    let px = Tensor::rand(-1f32, 1f32, (3, 3, 32, 32), &candle_core::Device::Cpu).unwrap();
    let frames = vlm.encode_frames(&px, Mode::Train).unwrap();
    let pf = model.pgvla.tokens_per_frame();
    // Sequence 1: prefix, frame 0, branch A, frame 1, branches B and C (packed); sequence 2:
    // short, without branches.
    let mut a = Seq::new();
    a.tokens(&[sp.bos]);
    a.tokens(&ins);
    a.tokens(&[sp.image]);
    a.frame(0, pf);
    let ra = a.branch(&[sp.actions, sp.action[0], sp.action[3]]);
    a.targets(ra, &[sp.action[0], sp.action[3], sp.action[9]], 1.0, 0);
    a.tokens(&[sp.image]);
    a.frame(1, pf);
    let rb = a.branch(&[sp.actions, sp.action[1]]);
    a.targets(rb, &[sp.action[1], sp.action[2]], 0.5, 1);
    // A third branch, short enough to share B's row in the tree layout.
    let rc = a.branch(&[sp.actions]);
    a.targets(rc, &[sp.action[5]], 1.0, 3);
    let mut b = Seq::new();
    b.tokens(&[sp.bos, sp.image]);
    b.frame(2, pf);
    let rs = b.tokens(&[sp.actions]);
    b.targets(rs, &[sp.action[4]], 2.0, 2);
    let seqs = [a, b];
    // The same log-probs from one unpacked, unbatched pass per prompt.
    let f = |i: usize| frames.get(i).unwrap();
    let lp = |pieces: &[Piece], rows: usize, targets: &[u32]| -> Vec<f32> {
        let h = vlm.forward(pieces, None, Mode::Train).unwrap();
        let n = h.dim(1).unwrap();
        let l = vlm
            .logits(&h.narrow(1, n - rows, rows).unwrap().squeeze(0).unwrap())
            .unwrap();
        let l = candle_nn::ops::log_softmax(&l, 1).unwrap();
        let v: Vec<Vec<f32>> = l.to_vec2().unwrap();
        targets
            .iter()
            .enumerate()
            .map(|(i, &t)| v[i][t as usize])
            .collect()
    };
    let mut pre = vec![sp.bos];
    pre.extend_from_slice(&ins);
    let (f0, f1, f2) = (f(0), f(1), f(2));
    let img = [sp.image];
    let mut want = lp(
        &[
            Piece::Tokens(&pre),
            Piece::Tokens(&img),
            Piece::Frame(&f0),
            Piece::Tokens(&[sp.actions, sp.action[0], sp.action[3]]),
        ],
        3,
        &[sp.action[0], sp.action[3], sp.action[9]],
    );
    // Branches B and C: the prompt up to frame 1, then each suffix alone.
    for (suffix, targets) in [
        (
            vec![sp.actions, sp.action[1]],
            vec![sp.action[1], sp.action[2]],
        ),
        (vec![sp.actions], vec![sp.action[5]]),
    ] {
        want.extend(lp(
            &[
                Piece::Tokens(&pre),
                Piece::Tokens(&img),
                Piece::Frame(&f0),
                Piece::Tokens(&img),
                Piece::Frame(&f1),
                Piece::Tokens(&suffix),
            ],
            targets.len(),
            &targets,
        ));
    }
    want.extend(lp(
        &[
            Piece::Tokens(&[sp.bos, sp.image]),
            Piece::Frame(&f2),
            Piece::Tokens(&[sp.actions]),
        ],
        1,
        &[sp.action[4]],
    ));
    // Both layouts of the batched pass give them, and the same gradients.
    let mut grads = Vec::new();
    for layout in [batch::Layout::Dense, batch::Layout::Tree] {
        let scored = batch::forward_as(vlm, &seqs, Some(&frames), Mode::Train, layout).unwrap();
        let got: Vec<f32> = scored.logprob.to_vec1().unwrap();
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert!(
                (g - w).abs() < 1e-4,
                "{layout:?}: batched {got:?} vs one by one {want:?}"
            );
        }
        // Every trainable variable gets a gradient through the batched pass.
        let loss = scored.weighted_nll(3.0).unwrap();
        let g = loss.backward().unwrap();
        let mut each = Vec::new();
        for (name, v) in m.vars() {
            if name.starts_with("progress_head") {
                continue;
            }
            let gv = g
                .get(v.as_tensor())
                .unwrap_or_else(|| panic!("{layout:?}: {name} received no gradient"));
            each.push((name, gv.flatten_all().unwrap().to_vec1::<f32>().unwrap()));
        }
        grads.push(each);
    }
    for ((name, dense), (_, tree)) in grads[0].iter().zip(&grads[1]) {
        let scale = dense.iter().fold(1e-3f32, |a, x| a.max(x.abs()));
        let diff = dense
            .iter()
            .zip(tree)
            .fold(0f32, |a, (x, y)| a.max((x - y).abs()));
        assert!(
            diff <= 1e-4 * scale,
            "{name}: the tree layout's gradient is {diff} from the dense one's (largest {scale})"
        );
    }
}

#[test]
fn every_semantic_word_is_one_token_of_its_own() {
    use pthink_sim::house::{Category, RoomKind};
    use pthink_sim::Label;
    let tok = pthink_trainer::run::sim_tokenizer().unwrap();
    let world = World::new(House::generate(3).unwrap());
    let mut labels: Vec<Label> = Category::ALL.iter().map(|c| Label::Object(*c)).collect();
    labels.extend([Label::Door, Label::Floor, Label::Ceiling]);
    let mut ids = std::collections::BTreeMap::new();
    for l in labels {
        let w = semantic_word(&world, l);
        let id = tok.encode(w).unwrap();
        assert_eq!(id.len(), 1, "`{w}` ({l:?}) is {} tokens", id.len());
        assert!(ids.insert(id[0], l).is_none(), "`{w}` names two labels");
    }
    // Walls name their room's kind; distinct kinds, distinct words, none shared with above.
    let mut kinds = std::collections::BTreeSet::new();
    for k in RoomKind::ALL {
        let first = k.name().split(' ').next().unwrap();
        let id = tok.encode(first).unwrap();
        assert_eq!(id.len(), 1);
        assert!(!ids.contains_key(&id[0]), "{k:?}'s wall word is a label's");
        kinds.insert(id[0]);
    }
    assert_eq!(kinds.len(), RoomKind::ALL.len());
}

#[test]
fn semantic_tokens_name_the_landmark_in_front() {
    let world = World::new(House::generate(3).unwrap());
    let r = pthink_sim::Renderer::new(&world, pthink_trainer::data::camera(64));
    let mut checked = 0;
    for o in &world.house.objects {
        if let Some(pose) = facing(&world, o, 0.9) {
            let d = r.render_dense(&world, &pose);
            let words = semantic_words(&world, &d.labels, 64, 4, 3);
            assert_eq!(words.len(), 16);
            let name = o.category.name().split(' ').next().unwrap();
            // The two centre columns of the 4x4 grid, below the top row (a lamp's shade is above
            // the camera, a bed below it).
            assert!(
                [5, 6, 9, 10, 13, 14].iter().any(|&i| words[i] == name),
                "no token names the {} in front: {words:?}",
                o.label()
            );
            // The top row shows the ceiling or a wall, never the floor.
            assert!(words[..4].iter().all(|w| *w != "floor"), "{words:?}");
            checked += 1;
        }
    }
    assert!(checked >= 3, "only {checked} landmarks could be checked");
}

/// Every variable of `a`'s base within 1e-6 of `b`'s.
fn assert_same_weights(a: &Pretrainer, b: &Pretrainer, when: &str) {
    for ((n, x), (_, y)) in a.base.vars().iter().zip(b.base.vars().iter()) {
        let d = max_abs(&(x.as_tensor() - y.as_tensor()).unwrap());
        assert!(d < 1e-6, "{n} differs by {d} {when}");
    }
}

/// A kept run restored on a new machine (`scripts/keep.sh --restore`) resumes from its own
/// checkpoint even when the base it started from (`--init`) is not there.
#[test]
fn a_base_run_resumes_without_the_base_it_started_from() {
    let dir = tempfile::tempdir().unwrap();
    let mut first = Pretrainer::create(
        &dir.path().join("first"),
        BaseConfig::new("tiny", 0).unwrap(),
    )
    .unwrap();
    first.run(&mut Quiet).unwrap();
    drop(first);
    let mut cfg = BaseConfig::new("tiny", 1).unwrap();
    cfg.init = Some(dir.path().join("first"));
    let mut whole = Pretrainer::create(&dir.path().join("whole"), cfg.clone()).unwrap();
    whole.run(&mut Quiet).unwrap();
    let mut killed = Pretrainer::create(&dir.path().join("killed"), cfg.clone()).unwrap();
    killed.stop_after = Some(3);
    killed.run(&mut Quiet).unwrap();
    drop(killed);
    std::fs::rename(dir.path().join("first"), dir.path().join("moved")).unwrap();
    let mut resumed = Pretrainer::resume(&dir.path().join("killed")).unwrap();
    resumed.run(&mut Quiet).unwrap();
    assert_same_weights(&whole, &resumed, "after a resume without the init");
    // A new run still needs its init, and says which.
    let err = Pretrainer::create(&dir.path().join("new"), cfg)
        .err()
        .expect("a missing init must be refused")
        .to_string();
    assert!(err.contains("first"), "{err}");
    assert!(
        !dir.path().join("new").exists(),
        "a refused run left its directory"
    );
}

#[test]
fn base_run_resumes_to_the_same_weights_and_reports_accuracy() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = BaseConfig::new("tiny", 0).unwrap();
    let mut full = Pretrainer::create(&dir.path().join("full"), cfg.clone()).unwrap();
    full.run(&mut Quiet).unwrap();
    let mut killed = Pretrainer::create(&dir.path().join("killed"), cfg).unwrap();
    killed.stop_after = Some(3);
    killed.run(&mut Quiet).unwrap();
    assert!(!dir.path().join("killed/model").exists());
    // While the first process lives, a second cannot take the run over.
    let err = Pretrainer::resume(&dir.path().join("killed"))
        .err()
        .expect("a run in use must be refused")
        .to_string();
    assert!(err.contains("in use") && err.contains("killed"), "{err}");
    drop(killed);
    let mut resumed = Pretrainer::resume(&dir.path().join("killed")).unwrap();
    resumed.run(&mut Quiet).unwrap();
    assert_same_weights(&full, &resumed, "after resume");
    // The steps redone after the checkpoint are logged once: the two logs list the same steps.
    let steps = |run: &str| -> Vec<u64> {
        std::fs::read_to_string(dir.path().join(run).join("log.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .filter(|v| v.get("loss").is_some())
            .map(|v| v["step"].as_u64().unwrap())
            .collect()
    };
    assert_eq!(steps("killed"), steps("full"));
    assert_eq!(steps("full"), (0..6).collect::<Vec<u64>>());
    // A finished run kept without its checkpoint (as models/base3 is) opens with its model's
    // weights, not its start's.
    drop(full);
    std::fs::remove_dir_all(dir.path().join("full/checkpoint")).unwrap();
    let kept = Pretrainer::resume(&dir.path().join("full")).unwrap();
    assert_same_weights(&kept, &resumed, "once the checkpoint is gone");
    assert_eq!(kept.evaluate(false).unwrap().step, 6);
    // Draw 0 is the run's own samples (what it wrote to eval.json at its end); another draw is
    // other frames, the same each time.
    let n = kept.cfg.eval_samples;
    let logged: pthink_trainer::base::BaseEval =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("full/eval.json")).unwrap())
            .unwrap();
    let own = serde_json::to_string(&logged).unwrap();
    let zero = serde_json::to_string(&kept.evaluate_on(false, n, 0).unwrap()).unwrap();
    let other = serde_json::to_string(&kept.evaluate_on(false, n, 1).unwrap()).unwrap();
    let again = serde_json::to_string(&kept.evaluate_on(false, n, 1).unwrap()).unwrap();
    assert_eq!(own, zero);
    assert_eq!(other, again);
    assert_ne!(own, other, "draw 1 measured the same samples as draw 0");
    let other: pthink_trainer::base::BaseEval = serde_json::from_str(&other).unwrap();
    assert_eq!(other.draw, 1);
    assert!(
        other.summary().contains("samples a task of draw 1"),
        "{}",
        other.summary()
    );
    let e: pthink_trainer::base::BaseEval =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("full/eval.json")).unwrap())
            .unwrap();
    assert!(e.caption.contains_key("room") && e.caption.contains_key("category"));
    // The category accuracy by the landmark's distance band: every category word has a band,
    // so the overall accuracy is a weighted mean of the bands' and lies between them.
    let bands: Vec<f64> = ["category_near", "category_mid", "category_far"]
        .iter()
        .filter_map(|k| e.caption.get(*k).copied())
        .collect();
    assert!(!bands.is_empty(), "{:?}", e.caption);
    let (lo, hi) = bands
        .iter()
        .fold((f64::MAX, f64::MIN), |(l, h), &v| (l.min(v), h.max(v)));
    let cat = e.caption["category"];
    assert!(lo - 1e-9 <= cat && cat <= hi + 1e-9, "{:?}", e.caption);
    // The order-free diagnostic is there, for every band that has landmarks.
    let v = e.caption.get("category_unlisted").copied();
    assert!(
        v.is_some_and(|v| (0.0..=1.0).contains(&v)),
        "{:?}",
        e.caption
    );
    for b in ["near", "mid", "far"] {
        assert_eq!(
            e.caption.contains_key(&format!("category_{b}")),
            e.caption.contains_key(&format!("category_{b}_unlisted")),
            "{:?}",
            e.caption
        );
    }
    // And by the share of the frame each landmark covers: every landmark falls in one band.
    let sizes: Vec<f64> = ["category_tiny", "category_small", "category_large"]
        .iter()
        .filter_map(|k| e.caption.get(*k).copied())
        .collect();
    assert!(
        !sizes.is_empty() && sizes.iter().all(|v| (0.0..=1.0).contains(v)),
        "{:?}",
        e.caption
    );
    // The size bands and the views each split the same landmarks (the tiny views those of the
    // tiny band), and the confusions count each landmark once per band and once per view.
    let n = |ks: &[&str]| -> usize {
        ks.iter()
            .map(|k| e.caption_words.get(*k).copied().unwrap_or(0))
            .sum()
    };
    let all = n(&["category_tiny", "category_small", "category_large"]);
    assert!(all > 0, "{:?}", e.caption_words);
    assert_eq!(
        n(&["category_whole", "category_cut", "category_hidden"]),
        all
    );
    assert_eq!(
        n(&[
            "category_tiny_whole",
            "category_tiny_cut",
            "category_tiny_hidden"
        ]),
        n(&["category_tiny"])
    );
    let cells = |tasks: &[&str]| -> usize {
        e.confusions
            .iter()
            .filter(|c| tasks.contains(&c.task.as_str()))
            .map(|c| c.count)
            .sum()
    };
    assert_eq!(cells(&["whole", "cut", "hidden"]), all);
    assert_eq!(cells(&["near", "mid", "far"]), all);
    assert!((0.0..=1.0).contains(&e.dynamics_accuracy));
    assert!((0.0..=1.0).contains(&e.semantic_accuracy));
    assert!(dir.path().join("full/model/pgvla.f32.safetensors").exists());
}

#[test]
#[ignore]
fn dump_caption_samples() {
    let world = World::new(House::generate(11).unwrap());
    let r = pthink_sim::Renderer::new(&world, pthink_sim::Camera::square(64));
    let mut rng = 1u64;
    let mut n = 0;
    std::fs::create_dir_all("/tmp/caps").unwrap();
    let (wm, hm) = world.house.size_m();
    while n < 8 {
        rng = rng
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let x = (rng >> 40) as f32 / (1u64 << 24) as f32 * wm;
        rng = rng
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let y = (rng >> 40) as f32 / (1u64 << 24) as f32 * hm;
        if !world.is_navigable(x, y) {
            continue;
        }
        let pose = Pose::new(x, y, (rng >> 20) as f32 * 0.001);
        let d = r.render_dense(&world, &pose);
        std::fs::write(format!("/tmp/caps/{n}.png"), d.frame.to_png().unwrap()).unwrap();
        println!(
            "{n}: {}",
            caption(&world, &pose, &d, LandmarkOrder::Nearest).text()
        );
        n += 1;
    }
}

/// How well can any model name the room from one frame? The best guess of the room kind from
/// what a frame shows of it (its walls' colour, to 16 levels, and texture, the floor pattern,
/// and the categories of the visible landmarks), fitted on train houses and scored on unseen
/// ones. Prints the ceiling; run by hand. (The first sim's walls were random per room; from
/// the floor and the landmarks alone the ceiling was 52.7%.)
#[test]
#[ignore]
fn room_caption_ceiling() {
    use std::collections::HashMap;
    let mut table: HashMap<String, HashMap<String, usize>> = HashMap::new();
    let key_of = |world: &World, pose: &Pose| -> Option<(String, String)> {
        let r = world.room_at(pose.x, pose.y)?;
        let room = &world.house.rooms[r];
        let c = caption_at(world, pose);
        let mut cats = words(&c, Attribute::Category);
        cats.sort();
        let w = room.wall_rgb.map(|c| c / 16);
        Some((
            format!(
                "{w:?} {:?} {:?} {}",
                room.wall_pattern,
                room.floor_pattern,
                cats.join(",")
            ),
            room.kind.name().to_string(),
        ))
    };
    let mut next = uniform(7);
    let mut sample = |seeds: std::ops::Range<u64>, n: usize| -> Vec<(String, String)> {
        let mut out = Vec::new();
        let worlds: Vec<World> = seeds
            .map(|s| World::new(House::generate(s).unwrap()))
            .collect();
        while out.len() < n {
            let (i, pose) = random_pose(&worlds, &mut next);
            if let Some(k) = key_of(&worlds[i], &pose) {
                out.push(k);
            }
        }
        out
    };
    for (k, room) in sample(0..240, 40_000) {
        *table.entry(k).or_default().entry(room).or_default() += 1;
    }
    let test = sample(500_000..500_012, 4000);
    let hits = test
        .iter()
        .filter(|(k, room)| {
            table
                .get(k)
                .and_then(|m| m.iter().max_by_key(|(_, c)| **c))
                .is_some_and(|(best, _)| best == room)
        })
        .count();
    println!(
        "room from its walls, floor and visible categories: {:.1}% of {} unseen-house frames",
        100.0 * hits as f64 / test.len() as f64,
        test.len()
    );
}

/// The alignment a PRM would get from the elapsed fraction of the path alone (k = L s / S, the
/// time prior's centre), at every third step of 200 val_seen expert paths: the reference for
/// SAPP's time-prior remedy. Prints the shares; run by hand.
#[test]
#[ignore]
fn time_oracle_alignment() {
    let ds = pthink_trainer::eval::dataset(pthink_sim::Split::ValSeen, 200).unwrap();
    let (mut n, mut inside, mut err) = (0usize, 0usize, 0.0f64);
    for ep in ds.episodes.iter().take(200) {
        let gt = &ds.ground_truth[&ep.episode_id];
        let subs = &gt.sub_instructions;
        let total = subs.last().unwrap().steps.1.max(1);
        let l = ep.instruction_tokens.len() as f64;
        for s in (0..total).step_by(3) {
            let (sub, k_true) = pthink_trainer::eval::true_progress(subs, s).unwrap();
            let k = (l * s as f64 / total as f64).round() as usize;
            inside += (k >= sub.tokens.0 && k <= sub.tokens.1) as usize;
            err += (k as f64 - k_true).abs();
            n += 1;
        }
    }
    println!(
        "time oracle on {n} points: inside {:.1}%, mean |k - k_true| {:.2} tokens",
        100.0 * inside as f64 / n as f64,
        err / n as f64
    );
}

/// How much of each landmark a caption names the frame shows: per distance band, the share of
/// captioned landmarks with no pixel of their category in the rendered frame and with fewer
/// than 4 (both none since captions list landmarks by their pixels; before, hidden ones
/// behind a nearer landmark were listed: the caption checked walls only), and the share that
/// some token of the dense semantic task names, at landmark weights 3, 8 and 16, and some
/// 8-pixel patch at weight 8 (`semantic_regions` = `patch`), on 4,000 frames from unseen
/// houses. Prints the shares; run by hand.
#[test]
#[ignore]
fn captioned_landmark_pixels() {
    use pthink_sim::house::Category;
    use pthink_sim::{Camera, Label, Renderer};
    let worlds: Vec<World> = (500_000..500_012)
        .map(|s| World::new(House::generate(s).unwrap()))
        .collect();
    let renderers: Vec<Renderer> = worlds
        .iter()
        .map(|w| Renderer::new(w, Camera::default()))
        .collect();
    let mut next = uniform(11);
    const WEIGHTS: [u32; 3] = [3, 8, 16];
    // band -> (landmarks, none, under 4, pixel counts, named by a token at each weight, then
    // by a patch at weight 8)
    type Band = (usize, usize, usize, Vec<usize>, [usize; 4]);
    let mut by_band: std::collections::BTreeMap<String, Band> = Default::default();
    let mut frames = 0;
    while frames < 4000 {
        let (i, pose) = random_pose(&worlds, &mut next);
        let w = &worlds[i];
        frames += 1;
        let dense = renderers[i].render_dense(w, &pose);
        let c = caption(w, &pose, &dense, LandmarkOrder::Nearest);
        let named: Vec<Vec<&str>> = WEIGHTS
            .iter()
            .map(|&k| semantic_words(w, &dense.labels, 64, 4, k))
            .chain([semantic_words(w, &dense.labels, 64, 8, 8)])
            .collect();
        // Group the caption's words into landmarks: category words, then colour, side, band.
        let mut cat = String::new();
        let mut landmark: Option<Category> = None;
        for (word, a) in &c.words {
            match a {
                Attribute::Category => {
                    if !cat.is_empty() {
                        cat.push(' ');
                    }
                    cat.push_str(word);
                }
                Attribute::Colour if !cat.is_empty() => {
                    landmark = Category::ALL.iter().copied().find(|k| k.name() == cat);
                    cat.clear();
                }
                Attribute::Distance => {
                    if let Some(k) = landmark.take() {
                        let px = dense
                            .labels
                            .iter()
                            .filter(|l| **l == Label::Object(k))
                            .count();
                        let e = by_band.entry(word.clone()).or_default();
                        e.0 += 1;
                        e.1 += usize::from(px == 0);
                        e.2 += usize::from(px < 4);
                        e.3.push(px);
                        let word = k.name().split(' ').next().unwrap();
                        for (n, words) in e.4.iter_mut().zip(&named) {
                            *n += usize::from(words.contains(&word));
                        }
                    }
                }
                _ => {}
            }
        }
    }
    for (band, (n, none, few, mut px, named)) in by_band {
        px.sort_unstable();
        let pct = |k: usize| 100.0 * k as f64 / n as f64;
        println!(
            "{band}: {n} captioned landmarks, {:.1}% show no pixel of their category, {:.1}% under 4; median {} px; named by a semantic token at weight 3 / 8 / 16: {:.1} / {:.1} / {:.1}%; by a patch at weight 8: {:.1}%",
            pct(none),
            pct(few),
            px[px.len() / 2],
            pct(named[0]),
            pct(named[1]),
            pct(named[2]),
            pct(named[3])
        );
    }
}
