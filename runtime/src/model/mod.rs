//! The NVILA-style model, one file per part.

pub mod decoder;
mod fused;
pub mod layers;
pub mod projector;
pub mod vit;
pub mod vlm;

pub use layers::Mode;
pub use vlm::{Piece, Vlm};

/// The largest absolute difference between two tensors of one shape (for tests).
#[cfg(test)]
pub(crate) fn max_abs_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}
