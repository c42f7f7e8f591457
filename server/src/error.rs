use crate::engine::EngineError;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde_json::json;

/// An error answer: `{"error": {"code", "message"}}` with a status that fits it.
#[derive(Debug, Clone)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
    pub retry_after: Option<u64>,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> ApiError {
        ApiError {
            status,
            code,
            message: message.into(),
            retry_after: None,
        }
    }

    pub fn bad_request(code: &'static str, message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::BAD_REQUEST, code, message)
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = json!({"error": {"code": self.code, "message": self.message}});
        let mut resp = (self.status, axum::Json(body)).into_response();
        if let Some(s) = self.retry_after {
            if let Ok(v) = HeaderValue::from_str(&s.to_string()) {
                resp.headers_mut().insert(header::RETRY_AFTER, v);
            }
        }
        resp
    }
}

impl From<EngineError> for ApiError {
    fn from(e: EngineError) -> ApiError {
        use pthink_runtime::RuntimeError as R;
        let message = e.to_string();
        let (status, code) = match e {
            EngineError::MissingInstruction => (StatusCode::BAD_REQUEST, "missing_instruction"),
            EngineError::BadEpisodeId(_) => (StatusCode::BAD_REQUEST, "bad_episode_id"),
            EngineError::UnknownEpisode(_) => (StatusCode::NOT_FOUND, "unknown_episode"),
            EngineError::Overloaded => (StatusCode::SERVICE_UNAVAILABLE, "overloaded"),
            EngineError::ShuttingDown => (StatusCode::SERVICE_UNAVAILABLE, "shutting_down"),
            EngineError::EpisodeBusy => (StatusCode::CONFLICT, "episode_busy"),
            EngineError::Timeout(_) => (StatusCode::GATEWAY_TIMEOUT, "timeout"),
            EngineError::Worker(_) => (StatusCode::INTERNAL_SERVER_ERROR, "inference_failed"),
            EngineError::Poisoned => (StatusCode::INTERNAL_SERVER_ERROR, "internal"),
            EngineError::Runtime(R::Frame(_)) => (StatusCode::BAD_REQUEST, "bad_image"),
            EngineError::Runtime(R::Instruction(_)) => (StatusCode::BAD_REQUEST, "bad_instruction"),
            EngineError::Runtime(R::Invalid(_)) => (StatusCode::BAD_REQUEST, "invalid"),
            EngineError::Runtime(_) => (StatusCode::INTERNAL_SERVER_ERROR, "inference_failed"),
        };
        let mut a = ApiError::new(status, code, message);
        if code == "overloaded" {
            a.retry_after = Some(1);
        }
        a
    }
}
