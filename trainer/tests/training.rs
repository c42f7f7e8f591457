//! The stages on the tiny preset: every trainable variable receives a gradient, each stage's
//! loss goes down on a fixed batch, training prompts equal the runtime's, a killed and resumed
//! run ends with the same parameters as one that never stopped, and the offline layout
//! round-trips.

mod common;

use candle_core::backprop::GradStore;
use candle_core::Tensor;
use common::max_abs;
use pthink_runtime::decode::Sampler;
use pthink_runtime::{preset, Mode, Tokenizer};
use pthink_sim::{Dataset, DatasetConfig, Runner, Split};
use pthink_trainer::config::{TrainConfig, Variant};
use pthink_trainer::data::{self, Driver, Trajectory};
use pthink_trainer::module::{self, TrainModule};
use pthink_trainer::optim::AdamW;
use pthink_trainer::run::{Quiet, RunSpec, Trainer};
use pthink_trainer::stages::{self, Ctx};
use pthink_trainer::Stage;
use std::sync::Arc;

struct Setup {
    tok: Tokenizer,
    model: pthink_runtime::ModelConfig,
    cfg: TrainConfig,
    trajs: Vec<Trajectory>,
}

fn setup() -> Setup {
    let mut dc = DatasetConfig::default();
    dc.set_episodes(Split::Train, 4);
    let ds = Dataset::generate(Split::Train, &dc).unwrap();
    let tok =
        Tokenizer::word_level(ds.episodes.iter().map(|e| e.instruction_text.as_str())).unwrap();
    let model = preset("tiny", tok.vocab_size()).unwrap();
    let cfg = TrainConfig::new("tiny", Variant::Full, 0).unwrap();
    let mut runner = Runner::new(&ds, data::camera(model.prm.vision.image_size));
    let trajs = ds
        .episodes
        .iter()
        .map(|e| data::rollout(&mut runner, e, &tok, 3, 3, 12, Driver::Expert).unwrap())
        .collect();
    Setup {
        tok,
        model,
        cfg,
        trajs,
    }
}

impl Setup {
    fn ctx(&self) -> Ctx<'_> {
        Ctx {
            model: &self.model,
            tok: &self.tok,
            cfg: &self.cfg,
        }
    }
}

fn modules(s: &Setup) -> (TrainModule, TrainModule) {
    let max = s.model.max_sequence(pthink_runtime::Module::Prm) + 64;
    (
        TrainModule::new(&s.model.prm, 1, max).unwrap(),
        TrainModule::new(&s.model.pgvla, 2, max).unwrap(),
    )
}

fn assert_all_grads(name: &str, m: &TrainModule, g: &candle_core::backprop::GradStore) {
    let missing: Vec<String> = m
        .vars()
        .into_iter()
        .filter(|(_, v)| match g.get(v.as_tensor()) {
            Some(t) => {
                t.abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    == 0.0
            }
            None => true,
        })
        .map(|(n, _)| n)
        .collect();
    assert!(
        missing.is_empty(),
        "{name}: variables without gradient: {missing:?}"
    );
}

#[test]
fn every_trainable_variable_receives_a_gradient() {
    let s = setup();
    let (prm, pg) = modules(&s);
    let ctx = s.ctx();
    let mut t = s.trajs[0].clone();
    let steps: Vec<usize> = (0..t.len().min(3)).collect();
    let (loss, _) = stages::sapp(&prm.vlm, &t, &steps, &ctx, true).unwrap();
    assert_all_grads("SAPP (PRM)", &prm, &loss.backward().unwrap());
    stages::label_progress(&prm.snapshot().unwrap(), &mut t, &steps, &ctx).unwrap();
    let (loss, _) = stages::pgpp(&pg.vlm, &t, &steps, &ctx).unwrap();
    assert_all_grads("PGPP (PG-VLA)", &pg, &loss.backward().unwrap());
    let mut sampler = Sampler::new(3, 1.0, 1.0);
    let g = stages::ppcf_sample(
        &prm.snapshot().unwrap(),
        &pg.snapshot().unwrap(),
        &t,
        0,
        &ctx,
        &mut sampler,
        true,
    )
    .unwrap();
    let lp = stages::ppcf_logprobs(&prm.vlm, &pg.vlm, &t, &g, &ctx).unwrap();
    let grads = lp.sum_all().unwrap().backward().unwrap();
    assert_all_grads("PPCF (PRM)", &prm, &grads);
    assert_all_grads("PPCF (PG-VLA)", &pg, &grads);
}

fn descend(m: &[&TrainModule], steps: usize, mut f: impl FnMut() -> Tensor) -> (f32, f32) {
    let mut opts: Vec<AdamW> = m.iter().map(|m| AdamW::new(m.vars()).unwrap()).collect();
    let first = f().to_scalar::<f32>().unwrap();
    for _ in 0..steps {
        let loss = f();
        let g = loss.backward().unwrap();
        for o in &mut opts {
            o.step(&g, 3e-3, 0.0, 1.0).unwrap();
        }
    }
    (first, f().to_scalar::<f32>().unwrap())
}

#[test]
fn each_stage_lowers_its_loss_on_a_fixed_batch() {
    let s = setup();
    let (prm, pg) = modules(&s);
    let ctx = s.ctx();
    let mut t = s.trajs[1].clone();
    let steps: Vec<usize> = (0..t.len().min(3)).collect();
    let (a, b) = descend(&[&prm], 8, || {
        stages::sapp(&prm.vlm, &t, &steps, &ctx, true).unwrap().0
    });
    assert!(b < a, "SAPP loss {a} -> {b}");
    stages::label_progress(&prm.snapshot().unwrap(), &mut t, &steps, &ctx).unwrap();
    let (a, b) = descend(&[&pg], 8, || {
        stages::pgpp(&pg.vlm, &t, &steps, &ctx).unwrap().0
    });
    assert!(b < a, "PGPP loss {a} -> {b}");
    // PPCF: find a group with distinct rewards, then the surrogate on it must go below 0 (its
    // value at rho = 1, since advantages have mean 0).
    let mut sampler = Sampler::new(11, 1.0, 1.0);
    let g = (0..50)
        .map(|_| {
            stages::ppcf_sample(
                &prm.snapshot().unwrap(),
                &pg.snapshot().unwrap(),
                &t,
                0,
                &ctx,
                &mut sampler,
                true,
            )
            .unwrap()
        })
        .find(|g| g.advantages.iter().any(|a| a.abs() > 1e-3))
        .expect("a group with distinct rewards");
    let old: Vec<f32> = stages::ppcf_logprobs(&prm.vlm, &pg.vlm, &t, &g, &ctx)
        .unwrap()
        .to_vec1()
        .unwrap();
    let old = Tensor::from_vec(old.clone(), old.len(), &candle_core::Device::Cpu).unwrap();
    let (a, b) = descend(&[&prm, &pg], 4, || {
        let lp = stages::ppcf_logprobs(&prm.vlm, &pg.vlm, &t, &g, &ctx).unwrap();
        pthink_trainer::losses::surrogate(&(lp - &old).unwrap(), &g.advantages, 0.28).unwrap()
    });
    assert!(a.abs() < 1e-4, "surrogate at rho = 1 is {a}");
    assert!(b < a - 1e-3, "PPCF surrogate {a} -> {b}");
}

#[test]
fn training_prompts_equal_the_runtime_agents() {
    prompts_equal_the_runtime_agents(setup());
}

#[test]
fn training_prompts_equal_the_runtime_agents_with_a_longer_prm_window() {
    // The PRM reads 6 frames, the policy 3: each module's history shifts at its own steps,
    // in the trainer as in the agent (greedy and prefix-decoded progress).
    for decode in [
        pthink_runtime::ProgressDecode::Greedy,
        pthink_runtime::ProgressDecode::Prefix,
    ] {
        let mut s = windows_apart_setup();
        s.model.progress_decode = decode;
        assert!(s.trajs[2].len() > 7, "{}", s.trajs[2].len());
        prompts_equal_the_runtime_agents(s);
    }
}

#[test]
fn training_prompts_equal_the_runtime_agents_with_the_fixed_progress_slot() {
    prompts_equal_the_runtime_agents(slot_setup());
}

/// A setup whose PRM reads 6 frames and whose policy reads 3, so that each module's history
/// shifts at its own steps.
fn windows_apart_setup() -> Setup {
    let mut s = setup();
    s.model.window = 3;
    s.model.prm_window = Some(6);
    s
}

/// A setup whose policy prompts use the fixed progress slot, with prefix-decoded progress
/// (non-empty, of many lengths, so that the gaps differ from point to point).
fn slot_setup() -> Setup {
    let mut s = setup();
    s.model.progress_slot = true;
    s.model.progress_decode = pthink_runtime::ProgressDecode::Prefix;
    s
}

fn prompts_equal_the_runtime_agents(s: Setup) {
    let (prm, pg) = modules(&s);
    let ctx = s.ctx();
    let agent = module::agent(&s.model, &s.tok, &prm, &pg).unwrap();
    let mut t = s.trajs[2].clone();
    let steps: Vec<usize> = (0..t.len()).collect();
    stages::label_progress(&prm.snapshot().unwrap(), &mut t, &steps, &ctx).unwrap();
    let mut ep = agent.start(&t.instruction_text).unwrap();
    let sp = &s.tok.special;
    for (i, f) in t.frames.iter().enumerate() {
        let out = ep.step(f, t.frame_size.0, t.frame_size.1).unwrap();
        assert_eq!(
            out.progress.ids,
            t.progress[i].clone().unwrap(),
            "progress at decision point {i}"
        );
        // The trainer's teacher-forced first-action distribution over the 10 actions.
        let bank = pthink_trainer::prompt::FrameBank::encode(
            &pg.vlm,
            &t,
            pthink_trainer::prompt::history(&s.model, pthink_runtime::Module::PgVla, i),
            pthink_runtime::Mode::Train,
        )
        .unwrap();
        let pre = pthink_trainer::prompt::prefix(sp, &t.instruction);
        let suffix = stages::policy_suffix(&ctx, &out.progress.ids);
        let h = pthink_trainer::prompt::Prompt::new(&bank, &pre, sp.image)
            .forward_after_gap(
                &pg.vlm,
                &pthink_trainer::prompt::history(&s.model, pthink_runtime::Module::PgVla, i),
                s.model.policy_gap(out.progress.ids.len()),
                &suffix,
                pthink_runtime::Mode::Train,
            )
            .unwrap();
        let logits: Vec<f32> = pg
            .vlm
            .logits(&h.narrow(1, h.dim(1).unwrap() - 1, 1).unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let r: Vec<f32> = sp.action.iter().map(|&a| logits[a as usize]).collect();
        let lp = pthink_runtime::decode::log_softmax(&r, 1.0);
        let best = pthink_runtime::decode::argmax(&r);
        assert_eq!(
            best, out.chunk[0].index,
            "first action at decision point {i}"
        );
        assert!(
            (lp[best].exp() - out.chunk[0].prob).abs() < 1e-4,
            "prob {} vs {}",
            lp[best].exp(),
            out.chunk[0].prob
        );
    }
}

fn tiny_spec(dir_cfg: impl FnOnce(&mut TrainConfig)) -> RunSpec {
    let mut c = TrainConfig::new("tiny", Variant::Full, 7).unwrap();
    c.eval_episodes = 0;
    dir_cfg(&mut c);
    RunSpec {
        train: c,
        stages: vec![Stage::Sapp, Stage::Pgpp, Stage::Ppcf],
        offline: None,
        init: None,
        base: None,
        experts_from: None,
    }
}

/// The events named `name` in a run's `log.jsonl`, in order.
fn log_events(dir: &std::path::Path, name: &str) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["event"] == name)
        .collect()
}

/// A tiny run in `dir` killed in stage 2 after its DAgger round (6 SAPP steps, then 5 of
/// PGPP; the last checkpoint is after PGPP step 4, so one step is lost and redone on resume).
/// The trainer is returned alive: it still holds the run's lock.
fn killed_after_dagger(dir: &std::path::Path) -> Trainer {
    let mut t = Trainer::create(dir, tiny_spec(|_| {})).unwrap();
    t.stop_after = Some(11);
    t.run(&mut Quiet).unwrap();
    t
}

#[test]
fn a_killed_and_resumed_run_ends_with_the_same_parameters() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let mut t = Trainer::create(a.path(), tiny_spec(|_| {})).unwrap();
    t.run(&mut Quiet).unwrap();
    let t = killed_after_dagger(b.path());
    assert!(
        !b.path().join("model").exists(),
        "the interrupted run must not have finished"
    );
    // While the first trainer lives, a second cannot write the run (neither resume it nor
    // create one in its directory).
    let err = Trainer::resume(b.path())
        .err()
        .expect("a run in use must be refused")
        .to_string();
    assert!(err.contains("in use"), "{err}");
    drop(t);
    let mut t = Trainer::resume(b.path()).unwrap();
    t.run(&mut Quiet).unwrap();
    // The resumed stage 2 read the expert data's progress labels instead of recomputing them
    // (checkpoint/labels.bin); the parameters below show that they were the same.
    let labels = log_events(b.path(), "labels");
    assert_eq!(labels.len(), 2, "{labels:?}");
    assert_eq!(labels[0]["loaded_points"], 0);
    assert!(labels[1]["loaded_points"].as_u64().unwrap() > 0);
    assert_eq!(labels[1]["trajectories"], 0);
    // And its expert trajectories from checkpoint/experts.bin, written by the first attempt.
    let experts = log_events(b.path(), "experts");
    assert_eq!(experts.len(), 2, "{experts:?}");
    assert!(experts[0]["read"].is_null(), "{experts:?}");
    assert!(
        experts[1]["read"]
            .as_str()
            .is_some_and(|p| p.ends_with("experts.bin")),
        "{experts:?}"
    );
    // Every step is logged once: the line of the step that was lost and redone was cut.
    let steps = |dir: &std::path::Path| -> Vec<(String, u64)> {
        std::fs::read_to_string(dir.join("log.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .filter(|v| v["step"].is_u64() && v["event"].is_null())
            .map(|v| {
                (
                    v["stage"].as_str().unwrap().to_string(),
                    v["step"].as_u64().unwrap(),
                )
            })
            .collect()
    };
    assert_eq!(steps(b.path()), steps(a.path()));
    for f in ["prm.f32.safetensors", "pgvla.f32.safetensors"] {
        let x = std::fs::read(a.path().join("model").join(f)).unwrap();
        let y = std::fs::read(b.path().join("model").join(f)).unwrap();
        assert!(
            x == y,
            "{f} differs between the uninterrupted and the resumed run"
        );
    }
    // And a different seed gives different parameters (the check above can fail).
    let c = tempfile::tempdir().unwrap();
    let mut t = Trainer::create(c.path(), tiny_spec(|c| c.seed = 8)).unwrap();
    t.run(&mut Quiet).unwrap();
    let x = std::fs::read(a.path().join("model/prm.f32.safetensors")).unwrap();
    let z = std::fs::read(c.path().join("model/prm.f32.safetensors")).unwrap();
    assert!(x != z);
    // A second create in the same directory is refused with a clear message.
    let e = Trainer::create(a.path(), tiny_spec(|_| {}))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("--resume"), "{e}");
}

#[test]
fn offline_layout_round_trips_and_names_bad_fields() {
    let s = setup();
    let d = tempfile::tempdir().unwrap();
    data::write_offline(d.path(), &s.trajs[..2]).unwrap();
    let back = data::read_offline(d.path(), &s.tok, 3).unwrap();
    assert_eq!(back.len(), 2);
    for (a, b) in s.trajs.iter().zip(&back) {
        assert_eq!(a.frames, b.frames);
        assert_eq!(a.labels, b.labels);
        assert_eq!(a.instruction, b.instruction);
    }
    let p = d.path().join("episodes.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    v[1]["labels"][2][1] = "jump".into();
    std::fs::write(&p, v.to_string()).unwrap();
    let e = data::read_offline(d.path(), &s.tok, 3)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("episodes.json") && e.contains("labels[2][1]") && e.contains("jump"),
        "{e}"
    );
    let _ = Arc::new(());
}

#[test]
fn policy_probe_scores_every_expert_decision_point() {
    let tok = pthink_trainer::run::sim_tokenizer().unwrap();
    let model = preset("tiny", tok.vocab_size()).unwrap();
    let max = model.max_sequence(pthink_runtime::Module::Prm) + 64;
    let prm = TrainModule::new(&model.prm, 1, max).unwrap();
    let pg = TrainModule::new(&model.pgvla, 2, max).unwrap();
    let agent = module::agent(&model, &tok, &prm, &pg).unwrap();
    // 13 episodes: val_unseen deals its episodes round the houses, so the first and the last
    // of them share a house and the other 11 have no neighbour for the other-instruction probe.
    let n = 13;
    let p = pthink_trainer::eval::policy_probe(&agent, Split::ValUnseen, n, 10).unwrap();
    // The same expert trajectories, counted independently.
    let ds = Dataset::standard(Split::ValUnseen, n).unwrap();
    let mut runner = Runner::new(&ds, data::camera(model.pgvla.vision.image_size));
    let lens: Vec<usize> = ds
        .episodes
        .iter()
        .take(n)
        .map(|e| {
            data::rollout(&mut runner, e, &tok, 3, 3, 200, Driver::Expert)
                .unwrap()
                .len()
        })
        .collect();
    let points: usize = lens.iter().sum();
    assert_eq!(p.samples, points);
    // A random policy is near uniform over the vocabulary at each of the 3 actions (the NLL is
    // over the whole vocabulary, as trained); the fitted prior is far better.
    let uniform = 3.0 * (tok.vocab_size() as f64).ln();
    assert!((p.nll - uniform).abs() < 0.5, "{p:?} vs {uniform}");
    assert!(p.prior_nll < p.nll - 1.0, "{p:?}");
    assert!(p.nll_black_frames.is_finite() && p.prior_step_nll.is_finite());
    assert!((0.0..=100.0).contains(&p.acc_first_majority));
    // The tiny preset's policy reads progress text: both counterfactual prompts are scored.
    assert!(model.use_progress);
    for v in [p.nll_true_progress, p.nll_empty_progress] {
        let v = v.expect("a progress-reading policy gets both counterfactual NLLs");
        // Within a nat: an untrained decoder's logits are near flat, not flat.
        assert!((v - uniform).abs() < 1.0, "{v} vs {uniform}");
    }
    // The other-instruction probe scores exactly the points of episodes that have another
    // episode of their house among the scored ones.
    let paired: Vec<usize> = (0..n)
        .filter(|&i| {
            let e = &ds.episodes[i];
            ds.episodes[..n]
                .iter()
                .any(|o| o.scene_id == e.scene_id && o.instruction_text != e.instruction_text)
        })
        .collect();
    assert_eq!(paired, [0, n - 1], "the split's layout changed");
    assert_eq!(p.other_samples, lens[0] + lens[n - 1]);
    let same = p.nll_same_instruction.expect("scored");
    let other = p.nll_other_instruction.expect("scored");
    assert!((other - uniform).abs() < 1.0 && (same - uniform).abs() < 1.0);
    assert!(
        other != same,
        "another instruction changes the prompt: {other} vs {same}"
    );
}

#[test]
fn batched_sapp_equals_one_pass_per_decision_point() {
    batched_sapp_case(setup());
}

#[test]
fn batched_sapp_reads_the_prms_own_window() {
    batched_sapp_case(windows_apart_setup());
}

fn batched_sapp_case(s: Setup) {
    let (prm, _) = modules(&s);
    let mut cfg = s.cfg.clone();
    cfg.start_anchor = true;
    cfg.time_prior = 2.0;
    let ctx = Ctx {
        model: &s.model,
        tok: &s.tok,
        cfg: &cfg,
    };
    // Every point of the longest trajectory (both anchors, histories past the window), a few
    // of the others'.
    let longest = (0..s.trajs.len())
        .max_by_key(|&i| s.trajs[i].len())
        .unwrap();
    assert!(s.trajs[longest].len() > s.model.window);
    let items: Vec<(&Trajectory, Vec<usize>)> = s
        .trajs
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let steps: Vec<usize> = if i == longest {
                (0..t.len()).collect()
            } else {
                (0..t.len()).filter(|j| (j + i) % 3 == 0).collect()
            };
            (t, steps)
        })
        .collect();
    let mut reference: Option<Tensor> = None;
    let mut mr = std::collections::BTreeMap::new();
    for (t, steps) in &items {
        let (l, m) = stages::sapp(&prm.vlm, t, steps, &ctx, true).unwrap();
        reference = Some(match reference {
            None => l,
            Some(r) => (r + l).unwrap(),
        });
        for (k, v) in m {
            *mr.entry(k).or_insert(0.0) += v;
        }
    }
    let reference = reference.unwrap();
    let (batched, mb) = stages::sapp_batch(&prm.vlm, &items, &ctx, true, 1.0).unwrap();
    let (r, b) = (
        reference.to_scalar::<f32>().unwrap(),
        batched.to_scalar::<f32>().unwrap(),
    );
    assert!(
        (r - b).abs() <= 1e-4 * r.abs(),
        "batched {b} vs per point {r}"
    );
    for key in ["samples", "anchor_final", "anchor_start"] {
        assert_eq!(mb[key], mr[key], "{key}");
    }
    for key in ["prefix", "time_prior", "mono", "k_hat_frac"] {
        assert!(
            (mb[key] - mr[key]).abs() <= 1e-3 * mr[key].abs().max(1.0),
            "{key}"
        );
    }
    let (gr, gb) = (reference.backward().unwrap(), batched.backward().unwrap());
    assert_grads_match(&prm, &gb, &gr);
}

#[test]
fn packed_pgpp_equals_one_pass_per_decision_point() {
    packed_pgpp_case(setup());
}

#[test]
fn packed_pgpp_equals_one_pass_per_decision_point_with_the_fixed_progress_slot() {
    packed_pgpp_case(slot_setup());
}

fn packed_pgpp_case(s: Setup) {
    let (prm, pg) = modules(&s);
    let ctx = s.ctx();
    let frozen = prm.snapshot().unwrap();
    let mut packed_points = 0;
    for traj in &s.trajs {
        let mut t = traj.clone();
        let steps: Vec<usize> = (0..t.len()).collect();
        stages::label_progress(&frozen, &mut t, &steps, &ctx).unwrap();
        packed_points += steps
            .iter()
            .filter(|&&i| {
                pthink_trainer::prompt::packable(&s.model, pthink_runtime::Module::PgVla, i)
            })
            .count();
        let (a, ma) = stages::pgpp(&pg.vlm, &t, &steps, &ctx).unwrap();
        let (b, mb) = stages::pgpp_unpacked(&pg.vlm, &t, &steps, &ctx).unwrap();
        let (a_v, b_v) = (a.to_scalar::<f32>().unwrap(), b.to_scalar::<f32>().unwrap());
        assert!((a_v - b_v).abs() <= 1e-4 * b_v.abs(), "{a_v} vs {b_v}");
        assert_eq!(ma["acc_first"], mb["acc_first"]);
        assert_eq!(ma["samples"], mb["samples"]);
        let (ga, gb) = (a.backward().unwrap(), b.backward().unwrap());
        assert_grads_match(&pg, &ga, &gb);
    }
    // The packed path was taken (and, past the window, the unpacked one alongside it).
    assert!(packed_points > 4, "{packed_points}");
}

#[test]
fn batched_pgpp_equals_one_pass_per_decision_point() {
    batched_pgpp_case(setup());
}

#[test]
fn batched_pgpp_equals_one_pass_per_decision_point_with_the_fixed_progress_slot() {
    batched_pgpp_case(slot_setup());
}

fn batched_pgpp_case(s: Setup) {
    let (prm, pg) = modules(&s);
    let ctx = s.ctx();
    let frozen = prm.snapshot().unwrap();
    let mut labelled = Vec::new();
    let mut reference = 0f32;
    // Instruction reasoning's loss, counted once per decision point, at weight 0.5.
    let mut aux_reference = 0f32;
    let mut aux_nll = 0.0;
    let mut acc = 0.0;
    let mut points = 0.0;
    for traj in &s.trajs {
        let mut t = traj.clone();
        let steps: Vec<usize> = (0..t.len()).collect();
        stages::label_progress(&frozen, &mut t, &steps, &ctx).unwrap();
        let (b, mb) = stages::pgpp_unpacked(&pg.vlm, &t, &steps, &ctx).unwrap();
        reference += b.to_scalar::<f32>().unwrap();
        let (a, ma) = stages::instruction_reasoning(&pg.vlm, &t, &ctx).unwrap();
        aux_reference += a.to_scalar::<f32>().unwrap() * 0.5 * steps.len() as f32;
        aux_nll += ma["aux_nll"] * steps.len() as f64;
        acc += mb["acc_first"];
        points += mb["samples"];
        labelled.push((t, steps));
    }
    // Past the window (12 decision points, W = 8) some histories no longer start at frame 0.
    assert!(labelled.iter().any(|(t, _)| t.len() > s.model.window));
    let items: Vec<(&Trajectory, Vec<usize>)> =
        labelled.iter().map(|(t, st)| (t, st.clone())).collect();
    let (loss, m) = stages::pgpp_batch(&pg.vlm, &items, &ctx, 1.0, None, points).unwrap();
    assert_eq!(m["samples"], points);
    assert_eq!(m["acc_first"], acc);
    let got = loss.to_scalar::<f32>().unwrap() * points as f32;
    assert!(
        (got - reference).abs() <= 1e-4 * reference.abs(),
        "batched {got} vs one pass per point {reference}"
    );
    // The instruction-reasoning sequences ride in the same pass, adding their loss only.
    let (with_aux, ma) = stages::pgpp_batch(&pg.vlm, &items, &ctx, 1.0, Some(0.5), points).unwrap();
    assert_eq!(ma["samples"], points);
    assert_eq!(ma["acc_first"], acc);
    assert!(
        (ma["aux_nll"] - aux_nll).abs() <= 1e-4 * aux_nll,
        "{} vs {aux_nll}",
        ma["aux_nll"]
    );
    let both = reference + aux_reference;
    let got = with_aux.to_scalar::<f32>().unwrap() * points as f32;
    assert!(aux_reference > 0.0);
    assert!(
        (got - both).abs() <= 1e-4 * both,
        "batched with the auxiliary task {got} vs {both}"
    );
    // With frozen-tower features the batch gives the same loss as from pixels.
    let mut with_features: Vec<(Trajectory, Vec<usize>)> = labelled.clone();
    for (t, _) in with_features.iter_mut() {
        data::compute_features(&pg.vlm, &mut [t]).unwrap();
        assert!(t.features.is_some());
    }
    let items: Vec<(&Trajectory, Vec<usize>)> = with_features
        .iter()
        .map(|(t, st)| (t, st.clone()))
        .collect();
    let (cached, _) = stages::pgpp_batch(&pg.vlm, &items, &ctx, 1.0, None, points).unwrap();
    let c = cached.to_scalar::<f32>().unwrap() * points as f32;
    // f16 features: within half a percent.
    assert!(
        (c - reference).abs() <= 5e-3 * reference.abs(),
        "{c} vs {reference}"
    );
    // Inflection weighting moves the loss towards the inflection points' NLL.
    let (weighted, mw) = stages::pgpp_batch(&pg.vlm, &items, &ctx, 3.2, None, points).unwrap();
    assert!(mw["inflections"] > 0.0);
    assert_ne!(
        weighted.to_scalar::<f32>().unwrap(),
        cached.to_scalar::<f32>().unwrap()
    );
}

/// Every variable of `m` has a gradient in both stores or in neither, and where it has, `got`
/// is within 1e-3 of the largest element of `reference`'s.
fn assert_grads_match(m: &TrainModule, got: &GradStore, reference: &GradStore) {
    for (name, v) in m.vars() {
        let (x, y) = (got.get(v.as_tensor()), reference.get(v.as_tensor()));
        let (Some(x), Some(y)) = (x, y) else {
            assert!(
                x.is_none() && y.is_none(),
                "{name}: gradient in one pass only"
            );
            continue;
        };
        let d = max_abs(&(x - y).unwrap());
        let scale = max_abs(y);
        assert!(d <= 1e-3 * scale.max(1e-6), "{name}: {d} (max {scale})");
    }
}

#[test]
fn sharded_pgpp_equals_one_pass_in_loss_and_gradients_on_any_thread_count() {
    let s = setup();
    let (prm, pg) = modules(&s);
    let ctx = s.ctx();
    let frozen = prm.snapshot().unwrap();
    let mut labelled: Vec<Trajectory> = s.trajs.clone();
    let mut refs: Vec<&mut Trajectory> = labelled.iter_mut().collect();
    stages::label_progress_batch(&frozen, &mut refs, &ctx, 64).unwrap();
    assert!(labelled.len() >= 3, "{}", labelled.len());
    let items: Vec<(&Trajectory, Vec<usize>)> = labelled
        .iter()
        .map(|t| (t, (0..t.len()).collect()))
        .collect();
    let run = |shards: usize, threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads);
        let pool = pool.build().unwrap();
        pool.install(|| stages::pgpp_sharded(&pg.vlm, &items, &ctx, 3.2, None, shards).unwrap())
    };
    let (g1, l1, m1) = run(1, 1);
    let (g3, l3, m3) = run(3, 2);
    assert_eq!(
        (m1["samples"], m1["inflections"]),
        (m3["samples"], m3["inflections"])
    );
    assert!(
        (l1 - l3).abs() <= 1e-5 * l1.abs(),
        "one pass {l1} vs 3 shards {l3}"
    );
    let vars = pg.vars();
    let mut compared = 0;
    for (name, v) in &vars {
        let (a, b) = (g1.get(v.as_tensor()), g3.get(v.as_tensor()));
        assert_eq!(a.is_some(), b.is_some(), "{name}");
        let (Some(a), Some(b)) = (a, b) else { continue };
        let (diff, scale) = (max_abs(&(a - b).unwrap()), max_abs(a));
        assert!(
            diff <= 1e-4 * scale + 1e-7,
            "{name}: gradients differ by {diff} (max {scale})"
        );
        compared += 1;
    }
    assert!(compared * 2 > vars.len(), "{compared} of {}", vars.len());
    // The same shards on one thread and on two: the same bits.
    let (ga, la, _) = run(2, 1);
    let (gb, lb, _) = run(2, 2);
    assert_eq!(la.to_bits(), lb.to_bits());
    for (name, v) in &vars {
        if let (Some(a), Some(b)) = (ga.get(v.as_tensor()), gb.get(v.as_tensor())) {
            assert_eq!(max_abs(&(a - b).unwrap()), 0.0, "{name}");
        }
    }
}

#[test]
fn batched_prefix_labels_equal_the_runtime_agents() {
    batched_prefix_labels_case(setup());
}

#[test]
fn batched_prefix_labels_read_the_prms_own_window() {
    let s = windows_apart_setup();
    assert!(s.trajs.iter().any(|t| t.len() > 6));
    batched_prefix_labels_case(s);
}

fn batched_prefix_labels_case(mut s: Setup) {
    s.model.progress_decode = pthink_runtime::ProgressDecode::Prefix;
    let (prm, pg) = modules(&s);
    let ctx = s.ctx();
    let frozen = prm.snapshot().unwrap();
    // Every point's batched scores equal its own single pass (packed and windowed points).
    let items: Vec<(&Trajectory, Vec<usize>)> = s
        .trajs
        .iter()
        .map(|t| (t, (0..t.len()).collect()))
        .collect();
    assert!(s.trajs.iter().any(|t| t.len() > s.model.window));
    let sp = &s.tok.special;
    let scores = stages::prefix_scores(&frozen, &items, &ctx).unwrap();
    assert_eq!(scores.len(), s.trajs.iter().map(|t| t.len()).sum::<usize>());
    for (i, t, ll) in &scores {
        let traj = &s.trajs[*i];
        let hist = pthink_trainer::prompt::history(&s.model, pthink_runtime::Module::Prm, *t);
        let bank =
            pthink_trainer::prompt::FrameBank::encode(&frozen, traj, hist.clone(), Mode::Infer)
                .unwrap();
        let pre = pthink_trainer::prompt::prefix(sp, &traj.instruction);
        let mut suffix = vec![sp.progress];
        suffix.extend_from_slice(&traj.instruction);
        let h = pthink_trainer::prompt::Prompt::new(&bank, &pre, sp.image)
            .forward(&frozen, &hist, &suffix, Mode::Infer)
            .unwrap();
        let n = h.dim(1).unwrap();
        let l = traj.instruction.len();
        let rows = frozen
            .logits(&h.narrow(1, n - l - 1, l + 1).unwrap())
            .unwrap();
        let one = pthink_runtime::decode::prefix_loglik(
            &rows.squeeze(0).unwrap(),
            &traj.instruction,
            sp.eos,
        )
        .unwrap();
        assert_eq!(ll.len(), l);
        for (a, b) in ll.iter().zip(&one) {
            assert!(
                (a - b).abs() <= 1e-4 * b.abs().max(1.0),
                "trajectory {i}, point {t}: {a} vs {b}"
            );
        }
    }
    // The labels, in batches of 5 sequences, equal the agent's progress step by step.
    let mut trajs = s.trajs.clone();
    let mut refs: Vec<&mut Trajectory> = trajs.iter_mut().collect();
    stages::label_progress_batch(&frozen, &mut refs, &ctx, 5).unwrap();
    let agent = module::agent(&s.model, &s.tok, &prm, &pg).unwrap();
    for t in &trajs {
        let mut ep = agent.start(&t.instruction_text).unwrap();
        for (i, f) in t.frames.iter().enumerate() {
            let out = ep.step(f, t.frame_size.0, t.frame_size.1).unwrap();
            let label = t.progress[i].clone().unwrap();
            assert_eq!(out.progress.ids, label, "progress at decision point {i}");
            assert!(!label.is_empty() && t.instruction.starts_with(&label));
        }
    }
}

/// A new run in `dir` from `spec`, stopped after `steps` optimiser steps (its trainer dropped,
/// so that its directory is free again).
fn run_for(dir: &std::path::Path, spec: RunSpec, steps: usize) {
    let mut t = Trainer::create(dir, spec).unwrap();
    t.stop_after = Some(steps);
    t.run(&mut Quiet).unwrap();
}

#[test]
fn a_run_starts_from_another_runs_expert_data_only_when_it_was_made_from_the_same_data() {
    let events = |dir: &std::path::Path| log_events(dir, "experts");
    let a = tempfile::tempdir().unwrap();
    run_for(a.path(), tiny_spec(|_| {}), 1);
    let src = a.path().join("checkpoint").join("experts.bin");
    let before = std::fs::read(&src).unwrap();
    assert!(events(a.path())[0]["read"].is_null());

    // Same split, chunk and tower: the file is taken over, not rolled out again.
    let b = tempfile::tempdir().unwrap();
    let mut spec = tiny_spec(|_| {});
    spec.experts_from = Some(src.clone());
    run_for(b.path(), spec, 1);
    let e = events(b.path());
    assert_eq!(e.len(), 1, "{e:?}");
    assert!(e[0]["read"].as_str().is_some(), "{e:?}");
    assert_eq!(
        std::fs::read(b.path().join("checkpoint").join("experts.bin")).unwrap(),
        before
    );

    // Another split: rolled out as usual, and the other run's file is left as it was.
    let c = tempfile::tempdir().unwrap();
    let mut spec = tiny_spec(|c| c.train_episodes += 1);
    spec.experts_from = Some(src.clone());
    run_for(c.path(), spec, 1);
    let e = events(c.path());
    assert!(e[0]["read"].is_null(), "{e:?}");
    assert_eq!(std::fs::read(&src).unwrap(), before);

    // A file that is not there is an error that names it, before the run is made.
    let d = tempfile::tempdir().unwrap();
    let mut spec = tiny_spec(|_| {});
    spec.experts_from = Some(d.path().join("missing.bin"));
    let err = Trainer::create(d.path(), spec).err().unwrap().to_string();
    assert!(err.contains("missing.bin"), "{err}");
    assert!(!d.path().join("run.json").exists());

    // One that is gone when a run resumes (a kept run restored on another machine, its
    // checkpoint without expert data): the expert is rolled out again.
    let (e_dir, f_dir) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let src_e = e_dir.path().join("experts.bin");
    std::fs::copy(&src, &src_e).unwrap();
    let mut spec = tiny_spec(|_| {});
    spec.experts_from = Some(src_e.clone());
    let mut t = Trainer::create(f_dir.path(), spec).unwrap();
    t.stop_after = Some(1);
    t.run(&mut Quiet).unwrap();
    drop(t);
    std::fs::remove_file(&src_e).unwrap();
    // The first run took the file over; a restored kept run has no expert data of its own.
    std::fs::remove_file(f_dir.path().join("checkpoint").join("experts.bin")).unwrap();
    let mut t = Trainer::resume(f_dir.path()).unwrap();
    t.stop_after = Some(1);
    t.run(&mut Quiet).unwrap();
    let e = events(f_dir.path());
    assert!(e.last().unwrap()["read"].is_null(), "{e:?}");
}

#[test]
fn stage_two_labels_are_shared_only_by_runs_with_the_same_expert_data_and_prm() {
    let label_events = |dir: &std::path::Path| log_events(dir, "labels");
    // 6 SAPP steps, then stage 2 labels the expert data and takes one step.
    let a = tempfile::tempdir().unwrap();
    run_for(a.path(), tiny_spec(|_| {}), 7);
    let l = label_events(a.path());
    assert!(l[0]["trajectories"].as_u64().unwrap() > 0, "{l:?}");
    let src = a.path().join("checkpoint").join("experts.bin");

    // A labels file of the first format (no fingerprint) is read on resume and written again
    // with its fingerprint.
    let lpath = a.path().join("checkpoint").join("labels.bin");
    let v2 = std::fs::read(&lpath).unwrap();
    assert_eq!(&v2[..8], b"PTLABEL2");
    let mut v1 = b"PTLABEL1".to_vec();
    v1.extend_from_slice(&v2[16..]);
    std::fs::write(&lpath, &v1).unwrap();
    let mut t = Trainer::resume(a.path()).unwrap();
    t.stop_after = Some(1);
    t.run(&mut Quiet).unwrap();
    drop(t);
    let l = label_events(a.path());
    assert_eq!(l.last().unwrap()["trajectories"], 0, "{l:?}");
    assert!(
        l.last().unwrap()["loaded_points"].as_u64().unwrap() > 0,
        "{l:?}"
    );
    assert_eq!(std::fs::read(&lpath).unwrap(), v2);

    // The same recipe: the same PRM at stage 2, so the labels are read, not made again.
    let b = tempfile::tempdir().unwrap();
    let mut spec = tiny_spec(|_| {});
    spec.experts_from = Some(src.clone());
    run_for(b.path(), spec, 7);
    let l = label_events(b.path());
    assert_eq!(l[0]["trajectories"], 0, "{l:?}");
    assert!(l[0]["loaded_points"].as_u64().unwrap() > 0, "{l:?}");

    // A PRM trained for one step less: the same expert data, labelled again.
    let c = tempfile::tempdir().unwrap();
    let mut spec = tiny_spec(|c| c.sapp.steps -= 1);
    spec.experts_from = Some(src);
    run_for(c.path(), spec, 6);
    let l = label_events(c.path());
    assert!(l[0]["trajectories"].as_u64().unwrap() > 0, "{l:?}");
    assert_eq!(l[0]["loaded_points"], 0, "{l:?}");
}

#[test]
fn a_prm_of_another_window_is_refused_without_stage_one_and_nothing_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    // A model directory whose PRM reads the default window (8 frames).
    let init = tmp.path().join("init");
    let tok = pthink_trainer::run::sim_tokenizer().unwrap();
    let model = preset("tiny", tok.vocab_size()).unwrap();
    let (prm_t, pg_t) = (
        TrainModule::new(&model.prm, 1, 512).unwrap(),
        TrainModule::new(&model.pgvla, 2, 512).unwrap(),
    );
    pthink_trainer::run::write_model_dir(
        &init,
        &model,
        &tok,
        &prm_t,
        &pg_t,
        &[pthink_runtime::Precision::F32],
    )
    .unwrap();
    let spec = |window: Option<usize>, stages: Vec<Stage>| {
        let mut spec = tiny_spec(|c| c.prm_window = window);
        spec.init = Some(init.clone());
        spec.stages = stages;
        spec
    };
    let dir = tmp.path().join("run");
    let e = Trainer::create(&dir, spec(Some(16), vec![Stage::Pgpp]))
        .err()
        .expect("a 16-frame run from an 8-frame PRM without stage 1")
        .to_string();
    assert!(e.contains("16") && e.contains("prm_window"), "{e}");
    assert!(!dir.join("run.json").exists(), "nothing written");
    // Stage 1 retrains the PRM on its new window; the same window needs nothing.
    for (window, stages) in [
        (Some(16), vec![Stage::Sapp, Stage::Pgpp]),
        (Some(8), vec![Stage::Pgpp]),
    ] {
        let dir = tempfile::tempdir().unwrap();
        Trainer::create(&dir.path().join("run"), spec(window, stages)).unwrap();
    }
}

/// The setup's policy, saved to `pg.safetensors` in a fresh directory, and the positions a
/// module built to load it needs.
fn saved_policy(s: &Setup) -> (TrainModule, tempfile::TempDir, std::path::PathBuf, usize) {
    let (_, pg) = modules(s);
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("pg.safetensors");
    pg.save(&f).unwrap();
    let max = s.model.max_sequence(pthink_runtime::Module::Prm) + 64;
    (pg, dir, f, max)
}

#[test]
fn a_grown_policy_starts_as_the_one_it_grew_from() {
    use pthink_runtime::Piece;
    let s = setup();
    let (pg, dir, f, max) = saved_policy(&s);
    let layers = s.model.pgvla.llm.num_hidden_layers;
    let mut deeper = s.model.pgvla.clone();
    deeper.llm.num_hidden_layers = layers + 2;
    let grown = TrainModule::new(&deeper, 9, max).unwrap();
    assert_eq!(grown.load_grown(&f, &[]).unwrap(), 2);
    let ids = s.tok.encode("walk past the sofa and stop").unwrap();
    let logits = |m: &TrainModule| {
        let h = m
            .vlm
            .forward(&[Piece::Tokens(&ids)], None, Mode::Infer)
            .unwrap();
        m.vlm.logits(&h).unwrap()
    };
    let diff = max_abs(&(logits(&pg) - logits(&grown)).unwrap());
    assert!(diff < 1e-5, "grown layers changed the logits by {diff}");
    // The same file into the decoder it came from grows nothing; into a shallower one is an
    // error naming both depths.
    let same = TrainModule::new(&s.model.pgvla, 3, max).unwrap();
    assert_eq!(same.load_grown(&f, &[]).unwrap(), 0);
    let g = dir.path().join("grown.safetensors");
    grown.save(&g).unwrap();
    let e = same.load_grown(&g, &[]).unwrap_err().to_string();
    assert!(
        e.contains(&format!("{} layers", layers + 2)) && e.contains(&layers.to_string()),
        "{e}"
    );
}

#[test]
fn a_tower_on_larger_frames_starts_as_the_old_one_on_pooled_frames() {
    let s = setup();
    let (pg, _dir, f, max) = saved_policy(&s);
    let (p, size) = (
        s.model.pgvla.vision.patch_size,
        s.model.pgvla.vision.image_size,
    );
    let mut big = s.model.pgvla.clone();
    big.vision.patch_size = 2 * p;
    big.vision.image_size = 2 * size;
    let up = TrainModule::new(&big, 5, max).unwrap();
    up.load(&f).unwrap();
    // Any frame at twice the size, and its 2x2 average pooling.
    let n = 2 * size;
    let pixels: Vec<f32> = (0..3 * n * n)
        .map(|i| ((i * 7919 % 251) as f32 / 125.0) - 1.0)
        .collect();
    let frame = Tensor::from_vec(pixels, (1, 3, n, n), &candle_core::Device::Cpu).unwrap();
    let pooled = frame.avg_pool2d(2).unwrap();
    let feats = |m: &TrainModule, x: &Tensor| m.vlm.vision_features(x, Mode::Infer).unwrap();
    let diff = max_abs(&(feats(&pg, &pooled) - feats(&up, &frame)).unwrap());
    assert!(diff < 1e-4, "upscaled patch kernel differs by {diff}");
    // A kernel that is not a whole multiple of the file's is still a shape error.
    let mut odd = s.model.pgvla.clone();
    odd.vision.patch_size = p + 4;
    odd.vision.image_size = (p + 4) * (size / p);
    let e = TrainModule::new(&odd, 5, max)
        .unwrap()
        .load(&f)
        .unwrap_err()
        .to_string();
    assert!(e.contains("patch_embedding") && e.contains("shape"), "{e}");
}

#[test]
fn a_hand_edited_run_json_is_checked_on_resume() {
    let dir = tempfile::tempdir().unwrap();
    drop(Trainer::create(dir.path(), tiny_spec(|_| {})).unwrap());
    let path = dir.path().join("run.json");
    let mut spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    spec["train"]["dagger_share"] = serde_json::json!(2.0);
    std::fs::write(&path, spec.to_string()).unwrap();
    let e = Trainer::resume(dir.path())
        .err()
        .expect("dagger_share 2 must be refused")
        .to_string();
    assert!(
        e.contains("run.json") && e.contains("dagger_share 2"),
        "{e}"
    );
}

#[test]
fn a_dagger_pool_record_that_cannot_be_replayed_is_named_on_resume() {
    let dir = tempfile::tempdir().unwrap();
    // The checkpoint holds a DAgger pool.
    drop(killed_after_dagger(dir.path()));
    let path = dir.path().join("checkpoint/state.json");
    let mut state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let record = &mut state["pool"][0];
    let actions = record["actions"].as_array().unwrap().len();
    let decisions = record["decisions"].as_array_mut().unwrap();
    *decisions.last_mut().unwrap() = serde_json::json!(actions + 5);
    std::fs::write(&path, state.to_string()).unwrap();
    let e = Trainer::resume(dir.path())
        .err()
        .expect("a decision past the record's actions must be refused")
        .to_string();
    assert!(
        e.contains("state.json") && e.contains(&format!("step {}", actions + 5)),
        "{e}"
    );
}

#[test]
fn batched_numeric_progress_equals_one_pass_per_decision_point() {
    let mut s = setup();
    s.model.progress = pthink_runtime::ProgressKind::Numeric;
    s.model.prm.progress_head = true;
    let (prm, _) = modules(&s);
    let ctx = s.ctx();
    let mut reference = 0f32;
    let mut mse = 0.0;
    let mut items = Vec::new();
    for traj in &s.trajs {
        // Every other point, so that the layout has both packed and single sequences.
        let steps: Vec<usize> = (0..traj.len()).step_by(2).collect();
        let (l, m) = stages::numeric(&prm.vlm, traj, &steps, &ctx).unwrap();
        reference += l.to_scalar::<f32>().unwrap();
        mse += m["mse"];
        items.push((traj, steps));
    }
    let points: usize = items.iter().map(|(_, s)| s.len()).sum();
    let (loss, m) = stages::numeric_batch(&prm.vlm, &items, &ctx, points as f64).unwrap();
    assert_eq!(m["samples"], points as f64);
    assert!(
        (m["mse"] - mse).abs() <= 1e-4 * mse,
        "{} vs {mse}",
        m["mse"]
    );
    let got = loss.to_scalar::<f32>().unwrap() * points as f32;
    assert!(reference > 0.0);
    assert!(
        (got - reference).abs() <= 1e-4 * reference,
        "batched {got} vs one pass per point {reference}"
    );
    // The head learns from it.
    let g = loss.backward().unwrap();
    let head: Vec<String> = prm
        .vars()
        .into_iter()
        .filter(|(n, v)| n.starts_with("progress_head") && g.get(v.as_tensor()).is_some())
        .map(|(n, _)| n)
        .collect();
    assert!(!head.is_empty(), "no gradient reaches the progress head");
}

/// The two variants of the paper's Table 4 besides `full` train through the batched passes:
/// the numeric PRM's squared error and instruction reasoning's reconstruction NLL are logged
/// at every step of their stage, and the policy that each trains exports.
#[test]
fn numeric_progress_and_instruction_reasoning_train_end_to_end() {
    for (variant, stage, metric) in [
        (Variant::NumericProgress, "sapp", "mse"),
        (Variant::InstructionReasoning, "pgpp", "aux_nll"),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let mut spec = tiny_spec(|c| {
            c.variant = variant;
            c.dagger_rounds = 0;
            c.sapp.steps = 3;
            c.pgpp.steps = 3;
        });
        spec.stages = variant.stages();
        let mut t = Trainer::create(dir.path(), spec).unwrap();
        t.run(&mut Quiet).unwrap();
        let steps: Vec<serde_json::Value> = std::fs::read_to_string(dir.path().join("log.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .filter(|v| v["stage"] == stage && v["step"].is_u64() && v["event"].is_null())
            .collect();
        assert_eq!(steps.len(), 3, "{variant}: {steps:?}");
        for s in &steps {
            let m = s[metric].as_f64().unwrap_or(f64::NAN);
            assert!(m.is_finite() && m > 0.0, "{variant} {metric}: {s}");
            assert!(s["samples"].as_f64().unwrap() > 0.0, "{variant}: {s}");
        }
        assert!(dir
            .path()
            .join("model")
            .join("pgvla.f32.safetensors")
            .exists());
    }
}
