mod common;

use pthink_runtime::cache::KvCache;
use pthink_runtime::decode::{
    decode_actions, greedy_progress, log_softmax, prefix_loglik, prefix_progress, sample_prefix,
    speculative_progress, ProgressQuery, Sampler,
};
use pthink_runtime::{Mode, Piece};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn speculative_decoding_equals_greedy_on_100_prompts() {
    let tok = common::tokenizer();
    let cfg = common::config(&tok);
    let sp = tok.special.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut accepted_some = 0;
    for case in 0..100u64 {
        let store = common::vars(&cfg, 1000 + case % 5);
        let vlm = common::vlm(&cfg, &store);
        let v = tok.vocab_size() as u32;
        let len = rng.random_range(3..20);
        let prompt: Vec<u32> = (0..len).map(|_| rng.random_range(0..v)).collect();
        let run = |spec: Option<&[u32]>| {
            let mut cache = KvCache::new(&cfg.prm.llm, 64).unwrap();
            vlm.forward(&[Piece::Tokens(&prompt)], Some(&mut cache), Mode::Infer)
                .unwrap();
            let q = |draft| ProgressQuery {
                marker: sp.progress,
                draft,
                eos: sp.eos,
                max: 24,
            };
            match spec {
                None => greedy_progress(&vlm, &mut cache, &q(&[])).unwrap(),
                Some(d) => speculative_progress(&vlm, &mut cache, &q(d)).unwrap(),
            }
        };
        let greedy = run(None);
        // Drafts that agree with greedy for a while and then diverge, fully random drafts,
        // and the empty draft.
        let keep = rng.random_range(0..=greedy.len());
        let mut d1: Vec<u32> = greedy[..keep].to_vec();
        d1.extend((0..rng.random_range(0..10)).map(|_| rng.random_range(0..v)));
        let d2: Vec<u32> = (0..rng.random_range(1..30))
            .map(|_| rng.random_range(0..v))
            .collect();
        for d in [&d1[..], &d2[..], &[][..]] {
            assert_eq!(run(Some(d)), greedy, "case {case}, draft {d:?}");
        }
        if keep > 0 {
            accepted_some += 1;
        }
    }
    assert!(
        accepted_some > 10,
        "the accept path was exercised {accepted_some} times"
    );
}

#[test]
fn the_action_grammar_always_yields_k_valid_actions() {
    let tok = common::tokenizer();
    let cfg = common::config(&tok);
    let sp = tok.special.clone();
    let vlm = common::vlm(&cfg, &common::vars(&cfg, 4));
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut sampler = Sampler::new(5, 1.5, 1.0);
    for _ in 0..50 {
        let prompt: Vec<u32> = (0..rng.random_range(1..12))
            .map(|_| rng.random_range(0..tok.vocab_size() as u32))
            .chain([sp.actions])
            .collect();
        for k in 1..=3 {
            let mut cache = KvCache::new(&cfg.prm.llm, 32).unwrap();
            let out = decode_actions(
                &vlm,
                &mut cache,
                &prompt,
                &sp.action,
                k,
                &[],
                Some(&mut sampler),
            )
            .unwrap();
            assert_eq!(out.len(), k);
            for a in &out {
                assert!(a.index < 10);
                assert!(a.prob > 0.0 && a.prob <= 1.0);
            }
        }
    }
}

#[test]
fn a_forbidden_first_action_gives_the_next_most_probable_one() {
    let tok = common::tokenizer();
    let cfg = common::config(&tok);
    let sp = tok.special.clone();
    let vlm = common::vlm(&cfg, &common::vars(&cfg, 4));
    let prompt = [3u32, 7, 11, sp.actions];
    let decode = |forbid: &[usize]| {
        let mut cache = KvCache::new(&cfg.prm.llm, 32).unwrap();
        decode_actions(&vlm, &mut cache, &prompt, &sp.action, 3, forbid, None)
    };
    let free = decode(&[]).unwrap();
    let best = free[0].index;
    let masked = decode(&[best]).unwrap();
    let m = masked[0].index;
    assert_ne!(m, best);
    // All but two allowed: the first action is the more probable of the two.
    let pair = |a: usize, b: usize| {
        let forbid: Vec<usize> = (0..10).filter(|&j| j != a && j != b).collect();
        decode(&forbid).unwrap()[0]
    };
    for i in (0..10).filter(|&i| i != best && i != m) {
        assert_eq!(
            pair(m, i).index,
            m,
            "action {i} beats the masked choice {m}"
        );
    }
    // And its probability is renormalised over the allowed actions: p_m / (1 - p_best), with
    // p_m from the pair (best, m), where best wins with p_best / (p_best + p_m).
    let q = pair(best, m);
    assert_eq!(q.index, best);
    let (p_best, q) = (free[0].prob as f64, q.prob as f64);
    let p_m = p_best * (1.0 - q) / q;
    assert!(
        (masked[0].prob as f64 - p_m / (1.0 - p_best)).abs() < 1e-4,
        "{} against {}",
        masked[0].prob,
        p_m / (1.0 - p_best)
    );
    // Forbidding every action, or one that does not exist, is an error, not a panic.
    assert!(decode(&(0..10).collect::<Vec<_>>()).is_err());
    assert!(decode(&[10]).is_err());
}

#[test]
fn sampling_is_seeded_and_returns_log_probs() {
    let logits = [0.5f32, 2.0, -1.0, 0.0];
    let draw = |seed| {
        let mut s = Sampler::new(seed, 1.0, 1.0);
        (0..50).map(|_| s.sample(&logits).0).collect::<Vec<_>>()
    };
    assert_eq!(draw(3), draw(3));
    assert_ne!(draw(3), draw(4));
    let mut s = Sampler::new(0, 1.0, 1.0);
    let (i, lp) = s.sample(&logits);
    let lse = logits.iter().map(|l| l.exp()).sum::<f32>().ln();
    assert!((lp - (logits[i] - lse)).abs() < 1e-5);
    // top_p small: only the argmax can be drawn.
    let mut s = Sampler::new(0, 1.0, 0.01);
    assert!((0..20).all(|_| s.sample(&logits).0 == 1));
}

/// The slow path: -CE_k of each prefix "w_1..w_k <eos>", each scored by its own uncached pass.
fn slow_prefix_loglik(
    vlm: &pthink_runtime::Vlm,
    prompt: &[u32],
    marker: u32,
    draft: &[u32],
    eos: u32,
) -> Vec<f32> {
    (1..=draft.len())
        .map(|k| {
            let mut input = prompt.to_vec();
            input.push(marker);
            input.extend_from_slice(&draft[..k]);
            let h = vlm
                .forward(&[Piece::Tokens(&input)], None, Mode::Infer)
                .unwrap();
            let rows: Vec<Vec<f32>> = vlm
                .logits(&h)
                .unwrap()
                .squeeze(0)
                .unwrap()
                .to_vec2()
                .unwrap();
            let n = rows.len();
            let mut ll = log_softmax(&rows[n - 1], 1.0)[eos as usize];
            for (i, &w) in draft[..k].iter().enumerate() {
                ll += log_softmax(&rows[n - 2 - k + 1 + i], 1.0)[w as usize];
            }
            ll
        })
        .collect()
}

#[test]
fn prefix_decoding_picks_the_most_likely_prefix_on_50_prompts() {
    let tok = common::tokenizer();
    let cfg = common::config(&tok);
    let sp = tok.special.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    for case in 0..50u64 {
        let store = common::vars(&cfg, 2000 + case % 5);
        let vlm = common::vlm(&cfg, &store);
        let v = tok.vocab_size() as u32;
        let prompt: Vec<u32> = (0..rng.random_range(3..12))
            .map(|_| rng.random_range(0..v))
            .collect();
        let draft: Vec<u32> = (0..rng.random_range(1..16))
            .map(|_| rng.random_range(0..v))
            .collect();
        let slow = slow_prefix_loglik(&vlm, &prompt, sp.progress, &draft, sp.eos);
        // The one-pass scores equal the slow ones.
        let mut input = prompt.clone();
        input.push(sp.progress);
        input.extend_from_slice(&draft);
        let h = vlm
            .forward(&[Piece::Tokens(&input)], None, Mode::Infer)
            .unwrap();
        let n = h.dim(1).unwrap();
        let rows = vlm
            .logits(&h.narrow(1, n - draft.len() - 1, draft.len() + 1).unwrap())
            .unwrap()
            .squeeze(0)
            .unwrap();
        let fast_ll = prefix_loglik(&rows, &draft, sp.eos).unwrap();
        for (k, (a, b)) in fast_ll.iter().zip(&slow).enumerate() {
            assert!(
                (a - b).abs() <= 1e-4 * b.abs().max(1.0),
                "case {case}, k {}: {a} vs {b}",
                k + 1
            );
        }
        // The cached decode picks the argmax of the slow scores.
        let mut cache = KvCache::new(&cfg.prm.llm, 64).unwrap();
        vlm.forward(&[Piece::Tokens(&prompt)], Some(&mut cache), Mode::Infer)
            .unwrap();
        let ck = cache.len();
        let q = |draft, max| ProgressQuery {
            marker: sp.progress,
            draft,
            eos: sp.eos,
            max,
        };
        let fast = prefix_progress(&vlm, &mut cache, &q(&draft, 24)).unwrap();
        let best = (0..slow.len()).fold(0, |b, k| if slow[k] > slow[b] { k } else { b });
        assert_eq!(fast, draft[..best + 1].to_vec(), "case {case}");
        // The cap: never longer than `max`, and the empty draft gives the empty progress.
        cache.truncate(ck);
        let capped = prefix_progress(&vlm, &mut cache, &q(&draft, 2)).unwrap();
        assert!(!capped.is_empty() && capped.len() <= 2 && draft.starts_with(&capped));
        cache.truncate(ck);
        assert!(prefix_progress(&vlm, &mut cache, &q(&[], 24))
            .unwrap()
            .is_empty());
        // Sampled hypotheses are prefixes of the draft.
        let mut sampler = Sampler::new(case, 1.0, 1.0);
        cache.truncate(ck);
        let h = sample_prefix(&vlm, &mut cache, &q(&draft, 24), &mut sampler).unwrap();
        assert!(!h.is_empty() && draft.starts_with(&h), "case {case}: {h:?}");
    }
}
