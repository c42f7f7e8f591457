//! pthink-server: the HTTP service a simulator or a robot calls. `POST /act` takes a frame and
//! answers the next actions; each episode's caches stay in a session between calls. The
//! server knows nothing of model internals: it calls the runtime's `Agent`/`Episode`.

pub mod api;
pub mod engine;
pub mod error;
pub mod image;
pub mod metrics;

use api::{ActIn, ActMeta, ActResponse, CreateIn, CreatedEpisode, ErrorOut, Health, ModelInfo};
use axum::body::Body;
use axum::extract::{FromRequest, MatchedPath, Multipart, Path, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{delete, get, post};
use axum::{Json, Router};
use engine::Engine;
use error::ApiError;
use serde_json::Value;
use std::sync::Arc;
use std::time::Instant;

pub use engine::Limits;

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
        .route("/v1/episodes/{id}/act", post(episode_act))
        .route("/v1/model", get(model))
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi_json));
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

/// A frame's declared size: both sides, or neither.
fn declared_size(
    width: Option<usize>,
    height: Option<usize>,
) -> Result<Option<(usize, usize)>, ApiError> {
    match (width, height) {
        (Some(w), Some(h)) => Ok(Some((w, h))),
        (None, None) => Ok(None),
        _ => Err(ApiError::bad_request(
            "bad_image",
            "give both width and height, or neither",
        )),
    }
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

/// One decision: the next actions for a frame.
#[utoipa::path(
    post,
    path = "/act",
    request_body(
        description = "JSON with an inline image, or multipart with an `image` part (PNG or JPEG) and a JSON `request` part",
        content(
            (ActIn = "application/json"),
            (api::ActMultipart = "multipart/form-data")
        )
    ),
    responses(
        (status = 400, description = "Bad input: bad_json, bad_base64, bad_image, missing_image, missing_instruction, bad_instruction, bad_episode_id, bad_multipart", body = ErrorOut),
        (status = 404, description = "unknown_episode", body = ErrorOut),
        api::StepAnswers
    )
)]
async fn act(State(st): State<AppState>, req: Request) -> Result<Json<ActResponse>, ApiError> {
    let (meta, frame) = read_act(&st, req).await?;
    step(&st, meta.episode_id.clone(), meta, frame).await
}

/// Resolves the episode (`id`) of an `/act` request and runs its step.
async fn step(
    st: &AppState,
    id: Option<String>,
    meta: ActMeta,
    frame: image::Rgb,
) -> Result<Json<ActResponse>, ApiError> {
    let session = st
        .engine
        .session_for(id, meta.instruction.as_deref(), meta.reset)?;
    let acted = st.engine.step(session, frame).await?;
    Ok(Json(ActResponse::new(&acted)))
}

/// One decision of the episode named in the path: `/act` with the id where a balancer can
/// hash it (deploy/nginx.conf), so that every call of an episode reaches the replica holding
/// its caches. The client chooses the id; an unknown id starts an episode when the body
/// carries `instruction`, else it is a 404 `unknown_episode` (also what the calls of an
/// episode get after its replica died and the balancer moved them).
#[utoipa::path(
    post,
    path = "/v1/episodes/{id}/act",
    params(("id" = String, Path, description = "The episode id, chosen by the client (1 to 128 of A-Z a-z 0-9 . _ ~ -)")),
    request_body(
        description = "As for `/act`, without `episode_id`: the path carries it",
        content(
            (ActIn = "application/json"),
            (api::ActMultipart = "multipart/form-data")
        )
    ),
    responses(
        (status = 400, description = "Bad input: bad_json, bad_base64, bad_image, missing_image, bad_instruction, bad_episode_id (also for an episode_id in the body), bad_multipart", body = ErrorOut),
        (status = 404, description = "unknown_episode: expired, deleted, never started, or held by a replica that is gone; send `instruction` to start it again", body = ErrorOut),
        api::StepAnswers
    )
)]
async fn episode_act(
    State(st): State<AppState>,
    Path(id): Path<String>,
    req: Request,
) -> Result<Json<ActResponse>, ApiError> {
    let (meta, frame) = read_act(&st, req).await?;
    if let Some(body_id) = meta.episode_id.as_deref() {
        return Err(ApiError::bad_request(
            "bad_episode_id",
            format!(
                "this route takes the episode id from its path ({id:?}); drop episode_id \
                 ({body_id:?}) from the body"
            ),
        ));
    }
    step(&st, Some(id), meta, frame).await
}

/// The request of an `/act` call, JSON with an inline image or multipart.
async fn read_act(st: &AppState, req: Request) -> Result<(ActMeta, image::Rgb), ApiError> {
    let ctype = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    if ctype.starts_with("multipart/form-data") {
        return multipart_act(st, req).await;
    }
    let bytes = read_body(st, req.into_body()).await?;
    let body: ActIn = parse_json(&bytes)?;
    let img = body
        .image
        .ok_or_else(|| ApiError::bad_request("missing_image", "`image` is required"))?;
    let raw = image::decode_base64(&img.data)?;
    let declared = declared_size(img.width, img.height)?;
    let frame = image::decode(img.format.name(), &raw, declared)?;
    Ok((
        ActMeta {
            episode_id: body.episode_id,
            instruction: body.instruction,
            reset: body.reset,
            ..ActMeta::default()
        },
        frame,
    ))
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
    let meta = meta.unwrap_or_default();
    let image = image.ok_or_else(|| {
        ApiError::bad_request("missing_image", "multipart `/act` needs an `image` part")
    })?;
    let format = image::sniff(&image).ok_or_else(|| {
        ApiError::bad_request("bad_image", "the `image` part is neither PNG nor JPEG")
    })?;
    let declared = declared_size(meta.width, meta.height)?;
    let frame = image::decode(format, &image, declared)?;
    Ok((meta, frame))
}

/// Start an episode.
#[utoipa::path(
    post,
    path = "/v1/episodes",
    request_body = CreateIn,
    responses(
        (status = 201, description = "Created", body = CreatedEpisode),
        (status = 400, description = "Bad input: bad_json, bad_instruction, bad_episode_id", body = ErrorOut),
        (status = 401, description = "unauthorized (bearer token)", body = ErrorOut),
        (status = 413, description = "payload_too_large", body = ErrorOut)
    )
)]
async fn create_episode(
    State(st): State<AppState>,
    body: Body,
) -> Result<(StatusCode, Json<CreatedEpisode>), ApiError> {
    let bytes = read_body(&st, body).await?;
    let c: CreateIn = parse_json(&bytes)?;
    let s = st.engine.create(c.episode_id, &c.instruction)?;
    Ok((
        StatusCode::CREATED,
        Json(CreatedEpisode {
            episode_id: s.id.clone(),
        }),
    ))
}

/// End an episode and free its caches.
#[utoipa::path(
    delete,
    path = "/v1/episodes/{id}",
    params(("id" = String, Path, description = "The episode id")),
    responses(
        (status = 204, description = "Deleted"),
        (status = 401, description = "unauthorized (bearer token)", body = ErrorOut),
        (status = 404, description = "unknown_episode", body = ErrorOut)
    )
)]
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

/// The model served.
#[utoipa::path(
    get,
    path = "/v1/model",
    responses(
        (status = 200, description = "Model information", body = ModelInfo),
        (status = 401, description = "unauthorized (bearer token)", body = ErrorOut)
    )
)]
async fn model(State(st): State<AppState>) -> Json<ModelInfo> {
    let a = &st.engine.agent;
    let c = &a.config;
    Json(ModelInfo {
        preset: c.preset.clone(),
        precision: a.precision.name().to_string(),
        image_size: a.image_size(),
        chunk: c.chunk,
        executed: a.options.executed,
        window: c.window,
        history: serde_json::to_value(c.history).unwrap_or(Value::Null),
        vocab_size: a.tokenizer.vocab_size(),
        max_instruction_tokens: c.max_instruction_tokens,
        parameters: api::Parameters {
            prm: pthink_runtime::weights::parameter_count(&c.prm),
            pgvla: pthink_runtime::weights::parameter_count(&c.pgvla),
        },
        actions: pthink_runtime::ACTION_NAMES
            .iter()
            .map(|s| s.to_string())
            .collect(),
    })
}

/// Liveness.
#[utoipa::path(get, path = "/healthz", responses((status = 200, description = "ok", body = Health)))]
async fn healthz() -> Json<Health> {
    Json(Health {
        status: "ok".into(),
    })
}

/// This document (OpenAPI 3.1, generated from the request and answer types).
#[utoipa::path(get, path = "/openapi.json", responses((status = 200, description = "OpenAPI 3.1", body = Object)))]
async fn openapi_json(State(st): State<AppState>) -> Json<Value> {
    Json(api::openapi(st.engine.agent.config.max_instruction_tokens))
}

/// Prometheus metrics.
#[utoipa::path(
    get,
    path = "/metrics",
    responses(
        (status = 200, description = "Prometheus text format", body = String, content_type = "text/plain"),
        (status = 401, description = "unauthorized (bearer token)", body = ErrorOut)
    )
)]
async fn metrics(State(st): State<AppState>, _h: HeaderMap) -> impl IntoResponse {
    let e = &st.engine;
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        e.metrics
            .render(e.live_sessions(), e.queue_depth(), e.cache_bytes()),
    )
}

/// Hands the allocator's free pages back to the system. glibc keeps what expired episodes'
/// caches freed in its arenas, and under steady churn the resident set grew 16% in an hour of
/// the soak bench (docs/BENCHMARKS.md) with nothing leaked: `malloc_trim(0)` on the live
/// server gave back 16 MiB of its 106. Elsewhere a no-op.
fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only walks and trims the allocator's own free lists; it takes the
    // arena locks itself and is safe to call from any thread at any time.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Serves until `shutdown` resolves, then drains the requests in flight. Sweeps expired
/// sessions every few seconds, and gives freed memory back to the system every 30 s.
pub async fn serve(
    listener: tokio::net::TcpListener,
    state: AppState,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let engine = state.engine.clone();
    let sweeper = tokio::spawn(async move {
        let mut tick = tokio::time::interval(std::time::Duration::from_secs(5));
        for n in 0u64.. {
            tick.tick().await;
            engine.sweep();
            if n % 6 == 5 {
                let _ = tokio::task::spawn_blocking(release_free_memory).await;
            }
        }
    });
    let r = axum::serve(listener, app(state))
        .with_graceful_shutdown(shutdown)
        .await;
    sweeper.abort();
    r
}
