#![allow(dead_code)]
use pthink_runtime::weights::{io, module_bytes, Loader, Store};
use pthink_runtime::{preset, Agent, ModelConfig, Precision, Tokenizer, Vlm};

pub const TEXTS: &[&str] = &[
    "Walk out of the bedroom and turn left. Go past the green plant into the kitchen. Stop next to the red table.",
    "Turn around and exit the office into the hallway, then turn right. Wait by the blue sofa.",
    "You are starting in the library. Proceed through the doorway; your destination is the white bed.",
];

pub fn tokenizer() -> Tokenizer {
    Tokenizer::word_level(TEXTS.iter().copied()).unwrap()
}

pub fn config(tok: &Tokenizer) -> ModelConfig {
    preset("tiny", tok.vocab_size()).unwrap()
}

/// A module's weights as trainable variables (f32), seeded.
pub fn vars(cfg: &ModelConfig, seed: u64) -> Store {
    Store::vars(&cfg.prm, seed).unwrap()
}

pub fn vlm(cfg: &ModelConfig, store: &Store) -> Vlm {
    let positions = pthink_runtime::Module::ALL
        .iter()
        .map(|&m| cfg.max_sequence(m))
        .max()
        .unwrap_or(0);
    Vlm::load(&cfg.prm, &Loader::new(store), positions).unwrap()
}

/// The module re-read from a file written at `precision`.
pub fn at_precision(cfg: &ModelConfig, store: &Store, precision: Precision) -> Store {
    let bytes = module_bytes(&cfg.prm, store, precision).unwrap();
    io::deserialize("test.safetensors", &bytes, precision == Precision::Int8).unwrap()
}

/// An agent whose PRM and PG-VLA come from the seeds, at `precision`.
pub fn agent(precision: Precision, seed: u64) -> std::sync::Arc<Agent> {
    agent_with(precision, seed, |_| {})
}

/// [`agent`] with its config changed by `edit` first (windows, history mode).
pub fn agent_with(
    precision: Precision,
    seed: u64,
    edit: impl FnOnce(&mut ModelConfig),
) -> std::sync::Arc<Agent> {
    let tok = tokenizer();
    let mut cfg = config(&tok);
    edit(&mut cfg);
    let prm = at_precision(&cfg, &vars(&cfg, seed), precision);
    let pg = at_precision(&cfg, &vars(&cfg, seed + 1), precision);
    let prm = vlm(&cfg, &prm);
    let pg = vlm(&cfg, &pg);
    std::sync::Arc::new(Agent::new(cfg, tok, prm, pg, precision).unwrap())
}

/// A deterministic pseudo-random RGB frame.
pub fn frame(size: usize, seed: u64) -> Vec<u8> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..size * size * 3)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 24) as u8
        })
        .collect()
}

/// Relative L2 error of `a` against the reference `b`.
pub fn rel_err(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    let norm = |t: &candle_core::Tensor| {
        t.sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            .sqrt()
    };
    norm(&(a - b).unwrap()) / norm(b).max(1e-12)
}
