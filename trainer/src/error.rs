/// Errors of the trainer. They name the file, the field or the value that was wrong.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Runtime(#[from] pthink_runtime::RuntimeError),
    #[error(transparent)]
    Sim(#[from] pthink_sim::SimError),
    #[error(transparent)]
    Bridge(#[from] pthink_bridge::BridgeError),
    #[error("{path}: {message}")]
    File { path: String, message: String },
    #[error("config: {0}")]
    Config(String),
    #[error("unknown variant `{0}` (expected one of: {list})", list = crate::config::Variant::NAMES.join(", "))]
    UnknownVariant(String),
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, TrainError>;

pub(crate) fn file_err(path: &std::path::Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::File {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}
