#![allow(dead_code)]
use axum::body::Body;
use axum::http::{Request, StatusCode};
use base64::Engine as _;
use http_body_util::BodyExt;
use pthink_runtime::weights::random_module_bytes;
use pthink_runtime::{preset, Agent, Precision, Tokenizer};
use pthink_server::{app, AppState, Limits};
use serde_json::{json, Value};
use std::sync::Arc;
use tower::ServiceExt;

pub const INSTRUCTION: &str = "Walk out of the bedroom and turn left. Go past the green plant into the kitchen. Stop next to the red table.";

pub fn agent() -> Arc<Agent> {
    let tok = Tokenizer::word_level([
        INSTRUCTION,
        "exit the office into the hallway, then wait by the blue sofa.",
    ])
    .unwrap();
    let mut cfg = preset("tiny", tok.vocab_size()).unwrap();
    cfg.max_progress_tokens = 12;
    let prm = random_module_bytes(&cfg.prm, 1, Precision::Int8).unwrap();
    let pg = random_module_bytes(&cfg.pgvla, 2, Precision::Int8).unwrap();
    let c = serde_json::to_vec(&cfg).unwrap();
    Arc::new(
        Agent::from_bytes(
            ("config.json", &c),
            ("tokenizer.json", tok.to_json().as_bytes()),
            ("prm", &prm),
            ("pgvla", &pg),
            Precision::Int8,
        )
        .unwrap(),
    )
}

pub fn state(limits: Limits, key: Option<&str>) -> AppState {
    AppState::new(agent(), limits, key.map(|k| k.to_string()))
}

pub fn frame(size: usize, seed: u64) -> Vec<u8> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..size * size * 3)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 24) as u8
        })
        .collect()
}

pub fn b64(bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

pub fn rgb_image(size: usize, seed: u64) -> Value {
    json!({"format": "rgb8", "width": size, "height": size, "data": b64(&frame(size, seed))})
}

pub fn png_bytes(size: usize, seed: u64) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, size as u32, size as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header()
            .unwrap()
            .write_image_data(&frame(size, seed))
            .unwrap();
    }
    out
}

/// One in-process request; returns (status, JSON body or Null, headers).
pub async fn call(
    state: &AppState,
    method: &str,
    uri: &str,
    ctype: Option<&str>,
    body: Vec<u8>,
    key: Option<&str>,
) -> (StatusCode, Value, axum::http::HeaderMap) {
    let mut req = Request::builder().method(method).uri(uri);
    if let Some(c) = ctype {
        req = req.header("content-type", c);
    }
    if let Some(k) = key {
        req = req.header("authorization", format!("Bearer {k}"));
    }
    let resp = app(state.clone())
        .oneshot(req.body(Body::from(body)).unwrap())
        .await
        .unwrap();
    let status = resp.status();
    let headers = resp.headers().clone();
    let bytes = resp.into_body().collect().await.unwrap().to_bytes();
    let v = serde_json::from_slice(&bytes)
        .unwrap_or(Value::String(String::from_utf8_lossy(&bytes).into_owned()));
    (status, v, headers)
}

pub async fn post_json(
    state: &AppState,
    uri: &str,
    v: &Value,
) -> (StatusCode, Value, axum::http::HeaderMap) {
    call(
        state,
        "POST",
        uri,
        Some("application/json"),
        v.to_string().into_bytes(),
        None,
    )
    .await
}
