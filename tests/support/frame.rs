//! The wire frame that the replica test and the soak bench send: a deterministic
//! pseudo-random RGB image as the JSON `image` object of `/act`. Included by path
//! (`#[path = ...] mod frame;`) from `tests/replicas.rs` and `benches/soak.rs`.

use base64::Engine as _;
use serde_json::{json, Value};

/// A `size` x `size` rgb8 frame of xorshift noise from `seed`.
pub fn frame(size: usize, seed: u64) -> Value {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let rgb: Vec<u8> = (0..size * size * 3)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 24) as u8
        })
        .collect();
    json!({"format": "rgb8", "width": size, "height": size,
           "data": base64::engine::general_purpose::STANDARD.encode(rgb)})
}
