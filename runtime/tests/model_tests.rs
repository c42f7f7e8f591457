mod common;

use candle_core::{Device, Tensor};
use pthink_runtime::cache::KvCache;
use pthink_runtime::{Mode, Piece};

fn pixels(n: usize, size: usize, seed: u64) -> Tensor {
    let data: Vec<f32> = common::frame(size, seed)
        .iter()
        .cycle()
        .take(n * 3 * size * size)
        .map(|&b| b as f32 / 127.5 - 1.0)
        .collect();
    Tensor::from_vec(data, (n, 3, size, size), &Device::Cpu).unwrap()
}

/// `v` (named `name`) received a gradient, nonzero and finite.
fn assert_gradient(grads: &candle_core::backprop::GradStore, name: &str, v: &candle_core::Var) {
    let g = grads
        .get(v.as_tensor())
        .unwrap_or_else(|| panic!("no gradient for {name}"));
    let norm = g
        .sqr()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(
        norm > 0.0 && norm.is_finite(),
        "zero or bad gradient for {name}: {norm}"
    );
}

#[test]
fn training_and_inference_modes_give_the_same_logits() {
    let tok = common::tokenizer();
    let cfg = common::config(&tok);
    let store = common::vars(&cfg, 1);
    let vlm = common::vlm(&cfg, &store);
    let px = pixels(2, cfg.prm.vision.image_size, 3);
    let ids = tok.encode(common::TEXTS[0]).unwrap();
    let mut out = Vec::new();
    for mode in [Mode::Train, Mode::Infer] {
        let frames = vlm.encode_frames(&px, mode).unwrap();
        let (f0, f1) = (frames.get(0).unwrap(), frames.get(1).unwrap());
        let h = vlm
            .forward(
                &[
                    Piece::Tokens(&ids[..5]),
                    Piece::Frame(&f0),
                    Piece::Tokens(&ids[5..9]),
                    Piece::Frame(&f1),
                ],
                None,
                mode,
            )
            .unwrap();
        out.push(vlm.logits(&h).unwrap());
    }
    let e = common::rel_err(&out[0], &out[1]);
    assert!(e < 1e-5, "train vs infer relative error {e}");
}

#[test]
fn every_parameter_receives_a_gradient_in_training_mode() {
    let tok = common::tokenizer();
    let cfg = common::config(&tok);
    let store = common::vars(&cfg, 2);
    let vlm = common::vlm(&cfg, &store);
    let frames = vlm
        .encode_frames(&pixels(1, cfg.prm.vision.image_size, 5), Mode::Train)
        .unwrap();
    let f0 = frames.get(0).unwrap();
    let ids = tok.encode(common::TEXTS[1]).unwrap();
    let h = vlm
        .forward(
            &[
                Piece::Tokens(&ids[..4]),
                Piece::Frame(&f0),
                Piece::Tokens(&ids[4..]),
            ],
            None,
            Mode::Train,
        )
        .unwrap();
    let logits = vlm.logits(&h).unwrap().squeeze(0).unwrap();
    let targets = Tensor::new(&ids[1..], &Device::Cpu).unwrap();
    let n = targets.dim(0).unwrap();
    let t = logits.dim(0).unwrap();
    let loss =
        candle_nn::loss::cross_entropy(&logits.narrow(0, t - n - 1, n).unwrap(), &targets).unwrap();
    let grads = loss.backward().unwrap();
    let vars = store.variables();
    assert!(vars.len() > 30);
    for (name, v) in vars {
        assert_gradient(&grads, &name, &v);
    }
}

/// Merge 1 (`small64t`: one token per patch) and merge 4 (`small128p8`'s; here one token for
/// the tiny config's 4 x 4 patch grid): the frame has that many tokens and the projector's
/// weights (merge^2 patches wide) still learn.
#[test]
fn each_merge_gives_its_token_count_and_its_projector_learns() {
    let tok = common::tokenizer();
    for (merge, tokens) in [(1, 16), (4, 1)] {
        let mut cfg = common::config(&tok);
        let v = &cfg.prm.vision;
        assert_eq!(
            v.image_size / v.patch_size,
            4,
            "the tiny config's patch grid"
        );
        cfg.prm.merge = merge;
        cfg.pgvla.merge = merge;
        assert_eq!(cfg.prm.tokens_per_frame(), tokens, "merge {merge}");
        let store = common::vars(&cfg, 4);
        let vlm = common::vlm(&cfg, &store);
        let frames = vlm
            .encode_frames(&pixels(1, cfg.prm.vision.image_size, 6), Mode::Train)
            .unwrap();
        assert_eq!(
            frames.dims(),
            &[1, tokens, cfg.prm.llm.hidden_size],
            "merge {merge}"
        );
        let ids = tok.encode(common::TEXTS[1]).unwrap();
        let f0 = frames.get(0).unwrap();
        let h = vlm
            .forward(
                &[Piece::Tokens(&ids[..4]), Piece::Frame(&f0)],
                None,
                Mode::Train,
            )
            .unwrap();
        let grads = vlm
            .logits(&h)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for (name, v) in store.variables() {
            if name.starts_with("mm_projector.") {
                assert_gradient(&grads, &name, &v);
            }
        }
    }
}

#[test]
fn cached_logits_match_uncached_over_steps_and_truncations() {
    let tok = common::tokenizer();
    let cfg = common::config(&tok);
    let store = common::vars(&cfg, 3);
    let vlm = common::vlm(&cfg, &store);
    let size = cfg.prm.vision.image_size;
    let frames: Vec<Tensor> = (0..12)
        .map(|i| {
            vlm.encode_frames(&pixels(1, size, 10 + i), Mode::Infer)
                .unwrap()
                .squeeze(0)
                .unwrap()
        })
        .collect();
    let ids = tok.encode(common::TEXTS[2]).unwrap();
    let sp = tok.special.clone();
    let prefix: Vec<u32> = std::iter::once(sp.bos).chain(ids.iter().copied()).collect();
    let image = [sp.image];
    let mut cache = KvCache::new(&cfg.prm.llm, 16).unwrap(); // small: forces growth
    vlm.forward(&[Piece::Tokens(&prefix)], Some(&mut cache), Mode::Infer)
        .unwrap();
    let mut window: Vec<usize> = Vec::new();
    let mut worst = 0f32;
    for step in 0..12 {
        // Sliding window: at 6 frames, keep the newest 3 (re-prefilled), as the agent does.
        if window.len() == 6 {
            window.drain(..3);
            cache.truncate(prefix.len());
            let mut pieces = Vec::new();
            for &f in &window {
                pieces.push(Piece::Tokens(&image));
                pieces.push(Piece::Frame(&frames[f]));
            }
            vlm.forward(&pieces, Some(&mut cache), Mode::Infer).unwrap();
        }
        window.push(step);
        vlm.forward(
            &[Piece::Tokens(&image), Piece::Frame(&frames[step])],
            Some(&mut cache),
            Mode::Infer,
        )
        .unwrap();
        let ck = cache.checkpoint();
        // A per-step suffix, then rolled back.
        let suffix: Vec<u32> = vec![
            sp.progress,
            ids[step % ids.len()],
            ids[(step * 3) % ids.len()],
            sp.actions,
        ];
        let h_cached = vlm
            .forward(&[Piece::Tokens(&suffix)], Some(&mut cache), Mode::Infer)
            .unwrap();
        let cached = vlm.logits(&h_cached).unwrap();
        cache.truncate(ck);
        // The same sequence, uncached.
        let mut pieces = vec![Piece::Tokens(&prefix)];
        for &f in &window {
            pieces.push(Piece::Tokens(&image));
            pieces.push(Piece::Frame(&frames[f]));
        }
        pieces.push(Piece::Tokens(&suffix));
        let h_full = vlm.forward(&pieces, None, Mode::Infer).unwrap();
        let t = h_full.dim(1).unwrap();
        let full = vlm
            .logits(&h_full.narrow(1, t - suffix.len(), suffix.len()).unwrap())
            .unwrap();
        let e = common::rel_err(&cached, &full);
        worst = worst.max(e);
        assert_eq!(cache.len(), ck);
    }
    assert!(worst < 1e-4, "cached vs uncached relative error {worst}");
}

#[test]
fn agent_with_caches_acts_like_agent_without() {
    // Cross-step reuse (frame cache, KV reuse, window shifts at W = 8) against recomputing
    // every call: identical progress and chunks over 20 steps.
    agents_with_and_without_caches_agree(|_| {});
}

#[test]
fn a_prm_window_longer_than_the_policys_is_cached_exactly() {
    // The PRM keeps 12 frames (shifting at 13), the policy 4 (shifting at 5, 7, 9, ...).
    agents_with_and_without_caches_agree(|c| {
        c.window = 4;
        c.prm_window = Some(12);
    });
}

fn agents_with_and_without_caches_agree(edit: impl Fn(&mut pthink_runtime::ModelConfig)) {
    let a = common::agent_with(pthink_runtime::Precision::F32, 7, &edit);
    let b = {
        let mut b = std::sync::Arc::try_unwrap(common::agent_with(
            pthink_runtime::Precision::F32,
            7,
            &edit,
        ))
        .unwrap();
        b.options.cache = false;
        std::sync::Arc::new(b)
    };
    let size = a.image_size();
    let mut ea = a.start(common::TEXTS[0]).unwrap();
    let mut eb = b.start(common::TEXTS[0]).unwrap();
    for step in 0..20 {
        let f = common::frame(size, 100 + step);
        let oa = ea.step(&f, size, size).unwrap();
        let ob = eb.step(&f, size, size).unwrap();
        assert_eq!(
            oa.chunk.iter().map(|c| c.index).collect::<Vec<_>>(),
            ob.chunk.iter().map(|c| c.index).collect::<Vec<_>>(),
            "step {step}"
        );
        assert_eq!(oa.progress, ob.progress, "step {step}");
        for (x, y) in oa.chunk.iter().zip(&ob.chunk) {
            assert!(
                (x.prob - y.prob).abs() < 1e-4,
                "step {step}: {} vs {}",
                x.prob,
                y.prob
            );
        }
    }
}

#[test]
fn each_module_prefills_the_frames_of_its_own_window() {
    // PRM window 12, policy window 4: at every step each module feeds the frames its own
    // streaming history adds (one new frame, or the kept half after a shift), so the PRM goes
    // on reading frames the policy has dropped.
    use pthink_runtime::history::history_frames;
    use pthink_runtime::HistoryMode;
    let a = common::agent_with(pthink_runtime::Precision::F32, 7, |c| {
        c.window = 4;
        c.prm_window = Some(12);
    });
    let size = a.image_size();
    let per = a.config.prm.tokens_per_frame() + 1;
    let prefix = a.instruction_tokens(common::TEXTS[0]).unwrap().len() + 1;
    let expected = |n: usize, w: usize| {
        let now = history_frames(HistoryMode::Streaming, n, w);
        let before = history_frames(HistoryMode::Streaming, n - 1, w);
        let new = if now.starts_with(&before) {
            now.len() - before.len()
        } else {
            now.len()
        };
        new * per + if n == 1 { prefix } else { 0 }
    };
    let mut ep = a.start(common::TEXTS[0]).unwrap();
    let mut shifts = (0, 0);
    for n in 1..=20 {
        let out = ep.step(&common::frame(size, n as u64), size, size).unwrap();
        let t = &out.timings;
        assert_eq!(t.prm_prefill_tokens, expected(n, 12), "PRM at step {n}");
        assert_eq!(t.pgvla_prefill_tokens, expected(n, 4), "PG-VLA at step {n}");
        if n > 1 {
            shifts.0 += (t.prm_prefill_tokens > per) as usize;
            shifts.1 += (t.pgvla_prefill_tokens > per) as usize;
        }
    }
    // The policy's window shifted more often than the PRM's.
    assert!(shifts.1 > shifts.0 && shifts.0 > 0, "{shifts:?}");
}

#[test]
fn a_position_gap_is_the_same_through_the_cache_and_in_one_pass() {
    // prefix, gap of 7, suffix: one causal pass at explicit positions against the prefix
    // cached, the gap skipped in the cache, the suffix fed after it; and the gap matters.
    use pthink_runtime::cache::KvCache;
    use pthink_runtime::{Mode, Piece};
    let tok = common::tokenizer();
    let cfg = common::config(&tok);
    let vlm = common::vlm(&cfg, &common::vars(&cfg, 3));
    let prefix: Vec<u32> = (2..12).collect();
    let suffix: Vec<u32> = (20..25).collect();
    let pieces = [
        Piece::Tokens(&prefix),
        Piece::Gap(7),
        Piece::Tokens(&suffix),
    ];
    let one = vlm.forward(&pieces, None, Mode::Infer).unwrap();
    let mut cache = KvCache::new(&cfg.prm.llm, 64).unwrap();
    vlm.forward(&[Piece::Tokens(&prefix)], Some(&mut cache), Mode::Infer)
        .unwrap();
    let ck = cache.checkpoint();
    cache.skip_positions(7);
    assert_eq!(cache.next_position(), prefix.len() + 7);
    let cached = vlm
        .forward(&[Piece::Tokens(&suffix)], Some(&mut cache), Mode::Infer)
        .unwrap();
    let tail = one.narrow(1, prefix.len(), suffix.len()).unwrap();
    assert!(common::rel_err(&cached, &tail) < 1e-5);
    // The same pieces through the cache in one call.
    cache.truncate(0);
    assert_eq!(cache.next_position(), 0);
    let whole = vlm.forward(&pieces, Some(&mut cache), Mode::Infer).unwrap();
    assert!(common::rel_err(&whole, &one) < 1e-5);
    // Rolling back to before the gap closes it.
    cache.truncate(ck);
    assert_eq!(cache.next_position(), ck);
    let no_gap = vlm
        .forward(&[Piece::Tokens(&suffix)], Some(&mut cache), Mode::Infer)
        .unwrap();
    assert!(common::rel_err(&no_gap, &tail) > 1e-3);
}
