//! pthink-trainer: the three training stages of Progress-Think on the `sim` environment
//! (shared/METHOD.md fixes every loss), DAgger, the paper's variants, closed-loop evaluation
//! with progress alignment, export to the runtime's model directory, and plots.
//!
//! The models are the runtime's own (`pthink_runtime::Vlm`) over trainable variables, run in
//! `Mode::Train` (differentiable ops only); prompts are built with the runtime's history
//! functions, so training and inference see the same token sequences (tested).

pub mod base;
pub mod batch;
pub mod config;
pub mod data;
mod error;
pub mod eval;
mod experts;
pub mod export;
mod labels;
pub mod losses;
pub mod module;
pub mod optim;
pub mod parallel;
pub mod plots;
pub mod prompt;
pub mod run;
pub mod stages;

pub use config::{Stage, TrainConfig, Variant};
pub use error::{Result, TrainError};
pub use run::{Event, Observer, Trainer};
