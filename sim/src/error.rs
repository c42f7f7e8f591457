use crate::house::HouseError;

/// Errors of the simulator. File errors name the file, and where it applies the episode and
/// the field.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("{file}: {message}")]
    File { file: String, message: String },
    #[error("{file}: episode {episode}: field `{field}`: {message}")]
    Field {
        file: String,
        episode: String,
        field: String,
        message: String,
    },
    #[error("unknown split `{0}` (expected one of: train, val_seen, val_unseen, rxr_val_unseen)")]
    UnknownSplit(String),
    #[error("split {split} has no episode with id {episode} ({known})")]
    UnknownEpisode {
        split: String,
        episode: String,
        /// What the split holds, e.g. "its ids run from 1000 to 1099".
        known: String,
    },
    #[error("episode {episode}: scene `{scene}` is not part of the data set")]
    MissingScene { episode: u64, scene: String },
    #[error("image: {0}")]
    Image(String),
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("episode {episode}, step {step}: the agent failed: {message}")]
    Policy {
        episode: u64,
        step: usize,
        message: String,
    },
    #[error(transparent)]
    House(#[from] HouseError),
}
