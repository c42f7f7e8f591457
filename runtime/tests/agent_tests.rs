mod common;

use pthink_runtime::{Agent, Precision, RuntimeError};
use std::sync::Arc;

#[test]
fn an_episode_steps_and_reports_timings_and_progress() {
    let agent = common::agent(Precision::Int8, 3);
    let size = agent.image_size();
    let mut ep = agent.start(common::TEXTS[0]).unwrap();
    let per_frame = agent.prm.config().tokens_per_frame() + 1; // <image> and its tokens
    for s in 0..5 {
        let out = ep.step(&common::frame(size, s), size, size).unwrap();
        assert_eq!(out.chunk.len(), 3);
        assert!(!out.actions.is_empty() && out.actions.len() <= 3);
        let t = &out.timings;
        assert!(t.total_ms >= t.vision_ms && t.vision_ms >= t.projector_ms);
        // The phases add up to each module's time.
        assert!((t.prm_prefill_ms + t.prm_decode_ms - t.prm_ms).abs() < 1e-6);
        assert!((t.pgvla_prefill_ms + t.pgvla_decode_ms - t.pgvla_ms).abs() < 1e-6);
        // The first call prefills the instruction and a frame, the next ones one new frame
        // (the window of 8 is not full yet); the PRM scores its draft after the marker, the
        // PG-VLA feeds its suffix and the K - 1 actions before the last.
        if s == 0 {
            assert!(t.prm_prefill_tokens > per_frame && t.pgvla_prefill_tokens > per_frame);
        } else {
            assert_eq!(
                (t.prm_prefill_tokens, t.pgvla_prefill_tokens),
                (per_frame, per_frame)
            );
        }
        assert!(t.prm_decode_tokens >= 1);
        assert!(t.pgvla_decode_tokens >= 3);
        assert!(out.progress.tokens <= agent.config.max_progress_tokens);
    }
    assert_eq!(ep.steps(), 5);
    // Frames of another size are resized.
    ep.step(&common::frame(64, 9), 64, 64).unwrap();
}

#[test]
fn executed_actions_per_call_follow_e() {
    for e in 1..=3 {
        let mut a = Arc::try_unwrap(common::agent(Precision::F32, 4)).unwrap();
        a.options.executed = e;
        let a = Arc::new(a);
        let size = a.image_size();
        let mut ep = a.start(common::TEXTS[1]).unwrap();
        let out = ep.step(&common::frame(size, 1), size, size).unwrap();
        let stop_at = out
            .chunk
            .iter()
            .position(|c| c.name == "stop")
            .map(|p| p + 1)
            .unwrap_or(3);
        assert_eq!(out.actions.len(), e.min(stop_at));
        assert_eq!(out.actions[..], out.chunk[..out.actions.len()]);
    }
    let mut a = Arc::try_unwrap(common::agent(Precision::F32, 4)).unwrap();
    a.options.executed = 4;
    let err = Arc::new(a).start("go").err().unwrap();
    assert!(matches!(err, RuntimeError::Invalid(_)), "{err}");
}

#[test]
fn a_given_progress_replaces_the_prms() {
    let agent = common::agent(Precision::F32, 6);
    let size = agent.image_size();
    let (mut a, mut b) = (
        agent.start(common::TEXTS[0]).unwrap(),
        agent.start(common::TEXTS[0]).unwrap(),
    );
    let ids = agent.instruction_tokens(common::TEXTS[0]).unwrap();
    let mut differed = false;
    for s in 0..4 {
        let f = common::frame(size, s);
        let own = a.step(&f, size, size).unwrap();
        // The PRM's own progress, given back, is the same decision.
        let same = b
            .step_with_progress(&f, size, size, &own.progress.ids)
            .unwrap();
        assert_eq!(same.chunk, own.chunk, "step {s}");
        assert_eq!(same.progress.ids, own.progress.ids);
        // Another progress is what the policy reads (and what the output reports).
        let other: Vec<u32> = ids[..ids.len().min(s as usize * 3)].to_vec();
        let mut c = agent.start(common::TEXTS[0]).unwrap();
        for t in 0..s {
            c.step(&common::frame(size, t), size, size).unwrap();
        }
        let given = c.step_with_progress(&f, size, size, &other).unwrap();
        assert_eq!(given.progress.ids, other);
        differed |= given
            .chunk
            .iter()
            .zip(&own.chunk)
            .any(|(x, y)| x.prob != y.prob);
    }
    assert!(
        differed,
        "the given progress never changed the policy's probabilities"
    );
    let mut ep = agent.start(common::TEXTS[0]).unwrap();
    let f = common::frame(size, 0);
    let vocab = agent.config.pgvla.llm.vocab_size as u32;
    let err = ep
        .step_with_progress(&f, size, size, &[vocab])
        .err()
        .unwrap();
    assert!(
        matches!(err, RuntimeError::Invalid(ref m) if m.contains(&vocab.to_string())),
        "{err}"
    );
    let long = vec![ids[0]; agent.config.max_progress_tokens + 1];
    let err = ep.step_with_progress(&f, size, size, &long).err().unwrap();
    assert!(
        matches!(err, RuntimeError::Invalid(ref m) if m.contains("longer")),
        "{err}"
    );
    // Rejected inputs leave the episode as it was.
    assert_eq!(ep.steps(), 0);
    ep.step(&f, size, size).unwrap();
}

#[test]
fn bad_inputs_are_typed_errors() {
    let agent = common::agent(Precision::F32, 5);
    let size = agent.image_size();
    assert!(matches!(
        agent.start("   ").err().unwrap(),
        RuntimeError::Instruction(_)
    ));
    let long = "walk ".repeat(500);
    let err = agent.start(&long).err().unwrap();
    assert!(
        matches!(err, RuntimeError::Instruction(ref m) if m.contains("500 tokens")),
        "{err}"
    );
    let mut ep = agent.start(common::TEXTS[0]).unwrap();
    let err = ep.step(&[0u8; 10], size, size).err().unwrap();
    assert!(
        matches!(err, RuntimeError::Frame(ref m) if m.contains("needs")),
        "{err}"
    );
    let err = ep.step(&[], 0, 0).err().unwrap();
    assert!(matches!(err, RuntimeError::Frame(_)), "{err}");
    // The episode is still usable after a bad frame.
    ep.step(&common::frame(size, 1), size, size).unwrap();
    assert!(matches!(
        "int4".parse::<Precision>().err().unwrap(),
        RuntimeError::UnknownPrecision(_)
    ));
}

#[test]
fn mismatched_tokenizers_are_rejected() {
    let tok = common::tokenizer();
    let cfg = common::config(&tok);
    let mut other = cfg.clone();
    other.pgvla.llm.vocab_size += 5;
    let prm = common::vlm(&cfg, &common::vars(&cfg, 1));
    let store = pthink_runtime::weights::Store::vars(&other.pgvla, 2).unwrap();
    let pg = pthink_runtime::Vlm::load(
        &other.pgvla,
        &pthink_runtime::weights::Loader::new(&store),
        512,
    )
    .unwrap();
    let err = Agent::new(other, tok.clone(), prm.clone(), pg, Precision::F32)
        .err()
        .unwrap();
    assert!(matches!(err, RuntimeError::TokenizerMismatch(_)), "{err}");
    let big = pthink_runtime::Tokenizer::word_level(
        common::TEXTS
            .iter()
            .copied()
            .chain(["zebra quokka axolotl"]),
    )
    .unwrap();
    let err = Agent::new(cfg, big, prm.clone(), prm, Precision::F32)
        .err()
        .unwrap();
    assert!(matches!(err, RuntimeError::TokenizerMismatch(_)), "{err}");
}

#[test]
fn model_directories_load_with_clear_errors() {
    let tok = common::tokenizer();
    let cfg = common::config(&tok);
    let dir = tempfile::tempdir().unwrap();
    let load_err = |p| Agent::load(dir.path(), p).err().unwrap().to_string();
    let err = load_err(Precision::Int8);
    assert!(err.contains("config.json"), "{err}");
    std::fs::write(
        dir.path().join("config.json"),
        serde_json::to_vec(&cfg).unwrap(),
    )
    .unwrap();
    std::fs::write(dir.path().join("tokenizer.json"), tok.to_json()).unwrap();
    let write_int8 = |m: &str| {
        let b = pthink_runtime::weights::random_module_bytes(&cfg.prm, 1, Precision::Int8).unwrap();
        std::fs::write(dir.path().join(format!("{m}.int8.safetensors")), b).unwrap();
    };
    for m in ["prm", "pgvla"] {
        write_int8(m);
    }
    Agent::load(dir.path(), Precision::Int8).unwrap();
    let err = load_err(Precision::F16);
    assert!(err.contains("prm.f16.safetensors"), "{err}");
    assert!(err.contains("prm weights at int8 only"), "{err}");
    std::fs::remove_file(dir.path().join("prm.int8.safetensors")).unwrap();
    let err = load_err(Precision::Int8);
    assert!(err.contains("no prm weights at any precision"), "{err}");
    write_int8("prm");
    let mut bad = serde_json::to_value(&cfg).unwrap();
    bad["prm"]["llm"]["num_key_value_heads"] = serde_json::json!(3);
    std::fs::write(dir.path().join("config.json"), bad.to_string()).unwrap();
    let err = load_err(Precision::Int8);
    assert!(err.contains("num_key_value_heads"), "{err}");
}

/// `unstick`: a call of only forward moves followed by the same frame (the agent hit a wall)
/// makes the next call start with something other than a forward move; the same agent without
/// the guard, fed the same frames, starts that call by moving forward.
#[test]
fn unstick_turns_away_from_a_frame_that_forward_moves_did_not_change() {
    let forward = |name: &str| name.starts_with("forward_");
    let mut triggered = 0;
    for seed in 0..12 {
        let plain = common::agent(Precision::F32, seed);
        let mut guarded = Arc::try_unwrap(common::agent(Precision::F32, seed)).unwrap();
        guarded.options.unstick = true;
        let guarded = Arc::new(guarded);
        let size = plain.image_size();
        let text = common::TEXTS[seed as usize % common::TEXTS.len()];
        let (mut a, mut b) = (plain.start(text).unwrap(), guarded.start(text).unwrap());
        let wall = common::frame(size, 100 + seed);
        let mut stuck = false;
        for _ in 0..4 {
            let (oa, ob) = (
                a.step(&wall, size, size).unwrap(),
                b.step(&wall, size, size).unwrap(),
            );
            if stuck {
                assert!(
                    !forward(&ob.actions[0].name),
                    "seed {seed}: {:?}",
                    ob.actions
                );
                if forward(&oa.actions[0].name) {
                    triggered += 1;
                }
                break;
            }
            // Until the guard acts, both agents choose alike.
            assert_eq!(oa.actions, ob.actions, "seed {seed}");
            stuck = ob.actions.iter().all(|x| forward(&x.name));
        }
    }
    assert!(triggered > 0, "no seed drove forward into the wall twice");
}
