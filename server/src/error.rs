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

impl From<pthink_runtime::RuntimeError> for ApiError {
    fn from(e: pthink_runtime::RuntimeError) -> ApiError {
        use pthink_runtime::RuntimeError as R;
        match e {
            R::Frame(m) => ApiError::bad_request("bad_image", m),
            R::Instruction(m) => ApiError::bad_request("bad_instruction", m),
            R::Invalid(m) => ApiError::bad_request("invalid", m),
            other => ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                "inference_failed",
                other.to_string(),
            ),
        }
    }
}
