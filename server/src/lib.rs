//! pthink-server: the HTTP service a simulator or a robot calls. `POST /act` takes a frame and
//! answers the next actions; each episode's caches stay in a session between calls. The
//! server knows nothing of model internals: it calls the runtime's `Agent`/`Episode`.

pub mod engine;
pub mod error;
pub mod image;
pub mod metrics;

use axum::body::Body;
use axum::extract::{FromRequest, MatchedPath, Multipart, Path, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{delete, get, post};
use axum::{Json, Router};
use engine::{Acted, Engine};
use error::ApiError;
use serde::Deserialize;
use serde_json::{json, Value};
use std::sync::Arc;
use std::time::Instant;

pub use engine::Limits;

/// The OpenAPI document of this service (kept in the repository as `server/openapi.json`).
pub const OPENAPI: &str = include_str!("../openapi.json");

#[derive(Clone)]
pub struct AppState {
    pub engine: Arc<Engine>,
    /// Bearer token required on every route but `/healthz` and `/openapi.json` (and the
    /// static files of `web`).
    pub api_key: Option<String>,
    /// A directory of static files served on every path the API does not use (the browser
    /// demo, `pthink serve --web wasm/web`).
    pub web: Option<std::path::PathBuf>,
}

impl AppState {
    pub fn new(
        agent: Arc<pthink_runtime::Agent>,
        limits: Limits,
        api_key: Option<String>,
    ) -> AppState {
        AppState {
            engine: Arc::new(Engine::new(agent, limits)),
            api_key,
            web: None,
        }
    }

    /// Also serves the static files under `dir` (GET and HEAD, on paths no API route uses).
    pub fn with_web(mut self, dir: impl Into<std::path::PathBuf>) -> AppState {
        self.web = Some(dir.into());
        self
    }
}

/// The service's routes, ready for `axum::serve` or for in-process tests.
pub fn app(state: AppState) -> Router {
    let api = Router::new()
        .route("/act", post(act))
        .route("/v1/episodes", post(create_episode))
        .route("/v1/episodes/{id}", delete(delete_episode))
        .route("/v1/model", get(model))
        .route("/healthz", get(|| async { Json(json!({"status": "ok"})) }))
        .route("/metrics", get(metrics))
        .route(
            "/openapi.json",
            get(|| async { ([(header::CONTENT_TYPE, "application/json")], OPENAPI) }),
        );
    let api = match &state.web {
        Some(dir) => api.fallback_service(
            tower_http::services::ServeDir::new(dir).append_index_html_on_directories(true),
        ),
        None => api.fallback(|| async {
            ApiError::new(StatusCode::NOT_FOUND, "not_found", "no such route")
        }),
    };
    api.method_not_allowed_fallback(|| async {
        ApiError::new(
            StatusCode::METHOD_NOT_ALLOWED,
            "method_not_allowed",
            "method not allowed on this route",
        )
    })
    .layer(middleware::from_fn_with_state(state.clone(), auth))
    .layer(middleware::from_fn_with_state(state.clone(), observe))
    .layer(axum::extract::DefaultBodyLimit::disable())
    .layer(tower_http::cors::CorsLayer::permissive())
    .with_state(state)
}

async fn observe(State(st): State<AppState>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().to_string())
        .unwrap_or_else(|| "unmatched".to_string());
    let t0 = Instant::now();
    let resp = next.run(req).await;
    st.engine
        .metrics
        .record(&route, resp.status().as_u16(), t0.elapsed().as_secs_f64());
    resp
}

async fn auth(State(st): State<AppState>, req: Request, next: Next) -> Response {
    // Static files (no API route matched) are public: the demo page runs without the API.
    let static_file = st.web.is_some() && req.extensions().get::<MatchedPath>().is_none();
    let open = matches!(req.uri().path(), "/healthz" | "/openapi.json")
        || req.method() == axum::http::Method::OPTIONS
        || static_file;
    if let (Some(key), false) = (&st.api_key, open) {
        let given = req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        if given != Some(key.as_str()) {
            return ApiError::new(
                StatusCode::UNAUTHORIZED,
                "unauthorized",
                "missing or wrong bearer token",
            )
            .into_response();
        }
    }
    next.run(req).await
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ImageIn {
    format: String,
    width: Option<usize>,
    height: Option<usize>,
    data: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ActIn {
    episode_id: Option<String>,
    instruction: Option<String>,
    image: Option<ImageIn>,
    #[serde(default)]
    reset: bool,
}

/// The JSON part of a multipart `/act` (the image comes as a file part).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ActMeta {
    episode_id: Option<String>,
    instruction: Option<String>,
    #[serde(default)]
    reset: bool,
    width: Option<usize>,
    height: Option<usize>,
}

fn parse_json<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    serde_json::from_slice(bytes)
        .map_err(|e| ApiError::bad_request("bad_json", format!("invalid request JSON: {e}")))
}

async fn read_body(st: &AppState, body: Body) -> Result<axum::body::Bytes, ApiError> {
    let limit = st.engine.limits.body_limit;
    axum::body::to_bytes(body, limit).await.map_err(|_| {
        ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "payload_too_large",
            format!("request body larger than {limit} bytes"),
        )
    })
}

async fn act(State(st): State<AppState>, req: Request) -> Result<Json<Value>, ApiError> {
    let ctype = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    let (meta, frame) = if ctype.starts_with("multipart/form-data") {
        multipart_act(&st, req).await?
    } else {
        let bytes = read_body(&st, req.into_body()).await?;
        let body: ActIn = parse_json(&bytes)?;
        let img = body
            .image
            .ok_or_else(|| ApiError::bad_request("missing_image", "`image` is required"))?;
        let raw = image::decode_base64(&img.data)?;
        let declared = match (img.width, img.height) {
            (Some(w), Some(h)) => Some((w, h)),
            (None, None) => None,
            _ => {
                return Err(ApiError::bad_request(
                    "bad_image",
                    "give both image.width and image.height, or neither",
                ))
            }
        };
        let frame = image::decode(&img.format, &raw, declared)?;
        (
            ActMeta {
                episode_id: body.episode_id,
                instruction: body.instruction,
                reset: body.reset,
                width: None,
                height: None,
            },
            frame,
        )
    };
    let session =
        st.engine
            .session_for(meta.episode_id, meta.instruction.as_deref(), meta.reset)?;
    let acted = st.engine.step(session, frame).await?;
    Ok(Json(act_json(&acted)))
}

async fn multipart_act(st: &AppState, req: Request) -> Result<(ActMeta, image::Rgb), ApiError> {
    let limit = st.engine.limits.body_limit;
    let (parts, body) = req.into_parts();
    let bytes = axum::body::to_bytes(body, limit).await.map_err(|_| {
        ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "payload_too_large",
            format!("request body larger than {limit} bytes"),
        )
    })?;
    let req = Request::from_parts(parts, Body::from(bytes));
    let mut mp = Multipart::from_request(req, &())
        .await
        .map_err(|e| ApiError::bad_request("bad_multipart", e.body_text()))?;
    let mut meta: Option<ActMeta> = None;
    let mut image: Option<Vec<u8>> = None;
    while let Some(field) = mp
        .next_field()
        .await
        .map_err(|e| ApiError::bad_request("bad_multipart", e.body_text()))?
    {
        let name = field.name().unwrap_or("").to_string();
        let data = field
            .bytes()
            .await
            .map_err(|e| ApiError::bad_request("bad_multipart", e.body_text()))?;
        match name.as_str() {
            "request" | "json" => meta = Some(parse_json(&data)?),
            "image" => image = Some(data.to_vec()),
            other => {
                return Err(ApiError::bad_request(
                    "bad_multipart",
                    format!("unexpected part `{other}` (expected `image` and `request`)"),
                ))
            }
        }
    }
    let meta = meta.unwrap_or(ActMeta {
        episode_id: None,
        instruction: None,
        reset: false,
        width: None,
        height: None,
    });
    let image = image.ok_or_else(|| {
        ApiError::bad_request("missing_image", "multipart `/act` needs an `image` part")
    })?;
    let format = image::sniff(&image).ok_or_else(|| {
        ApiError::bad_request("bad_image", "the `image` part is neither PNG nor JPEG")
    })?;
    let declared = meta.width.zip(meta.height);
    let frame = image::decode(format, &image, declared)?;
    Ok((meta, frame))
}

fn act_json(a: &Acted) -> Value {
    let actions: Vec<Value> = a
        .output
        .actions
        .iter()
        .map(|c| {
            let mut v = json!({"name": c.name});
            if let Some(m) = c
                .name
                .strip_prefix("forward_")
                .and_then(|d| d.parse::<f64>().ok())
            {
                v["forward_m"] = json!(m / 100.0);
            } else if let Some(d) = c
                .name
                .strip_prefix("left_")
                .and_then(|d| d.parse::<f64>().ok())
            {
                v["turn_deg"] = json!(d);
            } else if let Some(d) = c
                .name
                .strip_prefix("right_")
                .and_then(|d| d.parse::<f64>().ok())
            {
                v["turn_deg"] = json!(-d);
            }
            v
        })
        .collect();
    let t = &a.output.timings;
    json!({
        "episode_id": a.episode_id,
        "step": a.step,
        "actions": actions,
        "progress": {"text": a.output.progress.text, "tokens": a.output.progress.tokens},
        "timing_ms": {"vision": t.vision_ms, "prm": t.prm_ms, "pgvla": t.pgvla_ms, "total": t.total_ms},
    })
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CreateIn {
    instruction: String,
    episode_id: Option<String>,
}

async fn create_episode(
    State(st): State<AppState>,
    body: Body,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    let bytes = read_body(&st, body).await?;
    let c: CreateIn = parse_json(&bytes)?;
    let s = st.engine.create(c.episode_id, &c.instruction)?;
    Ok((StatusCode::CREATED, Json(json!({"episode_id": s.id}))))
}

async fn delete_episode(
    State(st): State<AppState>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    if st.engine.delete(&id)? {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "unknown_episode",
            format!("episode `{id}` is unknown"),
        ))
    }
}

async fn model(State(st): State<AppState>) -> Json<Value> {
    let a = &st.engine.agent;
    let c = &a.config;
    Json(json!({
        "preset": c.preset,
        "precision": a.precision.name(),
        "image_size": a.image_size(),
        "chunk": c.chunk,
        "executed": a.options.executed,
        "window": c.window,
        "history": c.history,
        "vocab_size": a.tokenizer.vocab_size(),
        "parameters": {
            "prm": pthink_runtime::weights::parameter_count(&c.prm),
            "pgvla": pthink_runtime::weights::parameter_count(&c.pgvla),
        },
        "actions": pthink_runtime::ACTION_NAMES,
    }))
}

async fn metrics(State(st): State<AppState>, _h: HeaderMap) -> impl IntoResponse {
    let e = &st.engine;
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        e.metrics
            .render(e.live_sessions(), e.queue_depth(), e.cache_bytes()),
    )
}

/// Serves until `shutdown` resolves, then drains the requests in flight. Sweeps expired
/// sessions every few seconds.
pub async fn serve(
    listener: tokio::net::TcpListener,
    state: AppState,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let engine = state.engine.clone();
    let sweeper = tokio::spawn(async move {
        let mut tick = tokio::time::interval(std::time::Duration::from_secs(5));
        loop {
            tick.tick().await;
            engine.sweep();
        }
    });
    let r = axum::serve(listener, app(state))
        .with_graceful_shutdown(shutdown)
        .await;
    sweeper.abort();
    r
}
