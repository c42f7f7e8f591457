//! The NVILA-style model, one file per part.

pub mod decoder;
mod fused;
pub mod layers;
pub mod projector;
pub mod vit;
pub mod vlm;

pub use layers::Mode;
pub use vlm::{Piece, Vlm};
