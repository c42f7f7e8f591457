//! The files of a tiny model made from seeded random weights, as a browser would fetch them.
#![allow(dead_code)]

use pthink_runtime::weights::random_module_bytes;
use pthink_runtime::{preset, Precision, Tokenizer};

pub struct Files {
    pub config: Vec<u8>,
    pub tokenizer: Vec<u8>,
    pub prm: Vec<u8>,
    pub pgvla: Vec<u8>,
}

/// A `tiny` agent over the words of `texts`; the PRM from `seed`, the PG-VLA from `seed + 1`.
pub fn tiny_model<'a>(texts: impl IntoIterator<Item = &'a str>, seed: u64) -> Files {
    let tok = Tokenizer::word_level(texts).unwrap();
    let mut cfg = preset("tiny", tok.vocab_size()).unwrap();
    cfg.max_progress_tokens = 12; // a random PRM talks until the cap: keep calls short
    Files {
        config: serde_json::to_vec(&cfg).unwrap(),
        tokenizer: tok.to_json().as_bytes().to_vec(),
        prm: random_module_bytes(&cfg.prm, seed, Precision::Int8).unwrap(),
        pgvla: random_module_bytes(&cfg.pgvla, seed + 1, Precision::Int8).unwrap(),
    }
}
