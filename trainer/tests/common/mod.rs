//! Helpers the trainer's test files share.

use candle_core::Tensor;

/// Largest absolute element.
pub fn max_abs(t: &Tensor) -> f32 {
    t.abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}
