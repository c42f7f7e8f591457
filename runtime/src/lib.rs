//! pthink-runtime: the Progress-Think models (NVILA-style: SigLIP-style ViT, 2x2 projector,
//! Qwen2-style decoder) at f32, f16 and int8, per-episode KV caches with checkpoint and
//! truncate, speculative and constrained decoding, and the agent loop. The one implementation
//! of the models: the trainer trains it; the server, the browser and the benchmarks run it.
//! Builds for wasm32-unknown-unknown.

pub mod agent;
pub mod baseline;
pub mod cache;
pub mod config;
pub mod decode;
pub mod device;
mod error;
pub mod history;
pub mod model;
pub mod model_dir;
pub mod prompt;
pub mod tokenizer;
pub mod weights;

pub use agent::{Agent, AgentOptions, ChosenAction, Episode, Progress, StepOutput, Timings};
pub use config::{
    numeric_progress_text, preset, HistoryMode, ModelConfig, ProgressDecode, ProgressKind,
    VlmConfig, SMALL_PRESETS,
};
pub use error::{Result, RuntimeError};
pub use model::{Mode, Piece, Vlm};
pub use model_dir::{ModelDir, Module};
pub use tokenizer::{ActionSpec, Tokenizer, ACTIONS, ACTION_NAMES};
pub use weights::Precision;
