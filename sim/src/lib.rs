//! pthink-sim: a procedural indoor navigation environment standing in for Habitat and
//! R2R-CE. Seeded multi-room houses with coloured landmarks, an egocentric RGB renderer
//! (HFOV 90 degrees), the 10 VLN-CE actions with collision, geodesic distance fields, a
//! shortest-path expert, R2R- and RxR-style instructions with ground-truth sub-instruction
//! alignment, splits in the R2R-CE file layout, and the VLN-CE metrics.
//!
//! The core builds for wasm32-unknown-unknown; file-system access is behind the `fs` feature.

pub mod action;
pub mod env;
pub mod episode;
mod error;
pub mod expert;
pub mod format;
#[cfg(feature = "fs")]
pub mod fs;
pub mod house;
pub mod instruction;
pub mod map;
pub mod metrics;
pub mod render;
pub mod world;

pub use action::{Action, Pose};
pub use env::{
    BoxError, Env, EpisodeRecord, Evaluation, ExpertPolicy, ForwardPolicy, Observation, Policy,
    RandomPolicy, Runner,
};
pub use episode::{
    Dataset, DatasetConfig, Episode, GroundTruth, Split, MAX_STEPS, SUCCESS_DISTANCE,
};
pub use error::SimError;
pub use house::House;
pub use metrics::{EpisodeMetrics, Summary};
pub use render::{Camera, Dense, Frame, Label, Renderer};
pub use world::{DistanceField, World};
