/// Errors of the runtime. They name what was wrong: the file, the tensor, the field, the value.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {message}")]
    File { path: String, message: String },
    #[error("{file}: tensor `{tensor}`: {message}")]
    Tensor {
        file: String,
        tensor: String,
        message: String,
    },
    #[error("config: field `{field}`: {message}")]
    Config { field: String, message: String },
    #[error(
        "unknown preset `{0}` (expected tiny, {small} or nvila-2b)",
        small = crate::config::SMALL_PRESETS.join(", ")
    )]
    UnknownPreset(String),
    #[error("unknown precision `{0}` (expected f32, f16 or int8)")]
    UnknownPrecision(String),
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    #[error("the PRM and the PG-VLA use different tokenizers: {0}")]
    TokenizerMismatch(String),
    #[error("frame: {0}")]
    Frame(String),
    #[error("instruction: {0}")]
    Instruction(String),
    #[error("device `{name}`: {message}")]
    Device { name: String, message: String },
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, RuntimeError>;
