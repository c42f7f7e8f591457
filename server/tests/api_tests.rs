//! Every route and every error, in process.

mod common;

use axum::http::StatusCode;
use common::*;
use pthink_server::Limits;
use serde_json::{json, Value};

fn code(v: &Value) -> &str {
    v["error"]["code"].as_str().unwrap_or("")
}

#[tokio::test]
async fn act_starts_and_continues_an_episode() {
    let st = state(Limits::default(), None);
    let (s, v, _) = post_json(
        &st,
        "/act",
        &json!({"instruction": INSTRUCTION, "image": rgb_image(32, 1)}),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{v}");
    let id = v["episode_id"].as_str().unwrap().to_string();
    assert_eq!(v["step"], 1);
    let actions = v["actions"].as_array().unwrap();
    assert!(!actions.is_empty() && actions.len() <= 3);
    for a in actions {
        let name = a["name"].as_str().unwrap();
        assert!(pthink_runtime::ACTION_NAMES.contains(&name));
        if name.starts_with("forward") {
            assert!(a["forward_m"].as_f64().unwrap() > 0.0);
        } else if name.starts_with("left") {
            assert!(a["turn_deg"].as_f64().unwrap() > 0.0);
        } else if name.starts_with("right") {
            assert!(a["turn_deg"].as_f64().unwrap() < 0.0);
        }
    }
    for k in ["vision", "prm", "pgvla", "total"] {
        assert!(v["timing_ms"][k].is_number());
    }
    assert!(v["progress"]["tokens"].is_u64() && v["progress"]["text"].is_string());
    // Next step of the same episode, a PNG of another size this time.
    let png = json!({"format": "png", "width": 48, "height": 48, "data": b64(&png_bytes(48, 2))});
    let (s, v, _) = post_json(&st, "/act", &json!({"episode_id": id, "image": png})).await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["step"], 2);
    // Reset restarts the episode with its instruction.
    let (s, v, _) = post_json(
        &st,
        "/act",
        &json!({"episode_id": id, "reset": true, "image": rgb_image(32, 3)}),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["step"], 1);
    // DELETE, then the episode is unknown.
    let (s, _, _) = call(
        &st,
        "DELETE",
        &format!("/v1/episodes/{id}"),
        None,
        vec![],
        None,
    )
    .await;
    assert_eq!(s, StatusCode::NO_CONTENT);
    let (s, v, _) = post_json(
        &st,
        "/act",
        &json!({"episode_id": id, "image": rgb_image(32, 4)}),
    )
    .await;
    assert_eq!(
        (s, code(&v)),
        (StatusCode::NOT_FOUND, "unknown_episode"),
        "{v}"
    );
    let (s, v, _) = call(
        &st,
        "DELETE",
        &format!("/v1/episodes/{id}"),
        None,
        vec![],
        None,
    )
    .await;
    assert_eq!((s, code(&v)), (StatusCode::NOT_FOUND, "unknown_episode"));
}

#[tokio::test]
async fn episodes_route_creates_sessions_with_client_ids() {
    let st = state(Limits::default(), None);
    let (s, v, _) = post_json(
        &st,
        "/v1/episodes",
        &json!({"instruction": INSTRUCTION, "episode_id": "habitat-17"}),
    )
    .await;
    assert_eq!(s, StatusCode::CREATED, "{v}");
    assert_eq!(v["episode_id"], "habitat-17");
    let (s, v, _) = post_json(
        &st,
        "/act",
        &json!({"episode_id": "habitat-17", "image": rgb_image(32, 1)}),
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{v}");
    // The running episode keeps its instruction, but a blank one sent with it is refused.
    let (s, v, _) = post_json(
        &st,
        "/act",
        &json!({"episode_id": "habitat-17", "instruction": " ", "image": rgb_image(32, 1)}),
    )
    .await;
    assert_eq!(
        (s, code(&v)),
        (StatusCode::BAD_REQUEST, "bad_instruction"),
        "{v}"
    );
    let (s, v, _) = post_json(&st, "/v1/episodes", &json!({"episode_id": "x"})).await;
    assert_eq!((s, code(&v)), (StatusCode::BAD_REQUEST, "bad_json"), "{v}");
    let (s, v, _) = post_json(&st, "/v1/episodes", &json!({"instruction": "  "})).await;
    assert_eq!(
        (s, code(&v)),
        (StatusCode::BAD_REQUEST, "bad_instruction"),
        "{v}"
    );
    // An id must be a usable path segment: "" could never be deleted.
    let (s, v, _) = post_json(
        &st,
        "/v1/episodes",
        &json!({"instruction": INSTRUCTION, "episode_id": ""}),
    )
    .await;
    assert_eq!(
        (s, code(&v)),
        (StatusCode::BAD_REQUEST, "bad_episode_id"),
        "{v}"
    );
}

#[tokio::test]
async fn multipart_act_takes_an_image_file_and_a_json_field() {
    let st = state(Limits::default(), None);
    let boundary = "XyZ";
    let meta = json!({"instruction": INSTRUCTION, "width": 40, "height": 40}).to_string();
    let mut body = Vec::new();
    body.extend(
        format!(
            "--{boundary}\r\nContent-Disposition: form-data; name=\"request\"\r\n\r\n{meta}\r\n"
        )
        .bytes(),
    );
    body.extend(format!("--{boundary}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"f.png\"\r\nContent-Type: image/png\r\n\r\n").bytes());
    body.extend(png_bytes(40, 5));
    body.extend(format!("\r\n--{boundary}--\r\n").bytes());
    let (s, v, _) = call(
        &st,
        "POST",
        "/act",
        Some(&format!("multipart/form-data; boundary={boundary}")),
        body,
        None,
    )
    .await;
    assert_eq!(s, StatusCode::OK, "{v}");
    assert_eq!(v["step"], 1);
    // Multipart without the image part.
    let body = format!("--{boundary}\r\nContent-Disposition: form-data; name=\"request\"\r\n\r\n{meta}\r\n--{boundary}--\r\n");
    let (s, v, _) = call(
        &st,
        "POST",
        "/act",
        Some(&format!("multipart/form-data; boundary={boundary}")),
        body.into_bytes(),
        None,
    )
    .await;
    assert_eq!(
        (s, code(&v)),
        (StatusCode::BAD_REQUEST, "missing_image"),
        "{v}"
    );
}

#[tokio::test]
async fn bad_requests_get_4xx_with_a_code_and_a_message() {
    let st = state(
        Limits {
            body_limit: 64 << 10,
            ..Limits::default()
        },
        None,
    );
    let cases: Vec<(Vec<u8>, StatusCode, &str)> = vec![
        (b"{not json".to_vec(), StatusCode::BAD_REQUEST, "bad_json"),
        (json!({"instruction": INSTRUCTION}).to_string().into_bytes(), StatusCode::BAD_REQUEST, "missing_image"),
        (json!({"instruction": INSTRUCTION, "image": {"format": "rgb8", "width": 32, "height": 32, "data": "@@@"}}).to_string().into_bytes(), StatusCode::BAD_REQUEST, "bad_base64"),
        (json!({"instruction": INSTRUCTION, "image": {"format": "rgb8", "width": 33, "height": 32, "data": b64(&frame(32, 1))}}).to_string().into_bytes(), StatusCode::BAD_REQUEST, "bad_image"),
        (json!({"instruction": INSTRUCTION, "image": {"format": "png", "width": 20, "height": 20, "data": b64(&png_bytes(32, 1))}}).to_string().into_bytes(), StatusCode::BAD_REQUEST, "bad_image"),
        (json!({"instruction": INSTRUCTION, "image": {"format": "gif", "data": "AAAA"}}).to_string().into_bytes(), StatusCode::BAD_REQUEST, "bad_json"),
        (json!({"instruction": INSTRUCTION, "image": {"format": "jpeg", "data": b64(b"not a jpeg")}}).to_string().into_bytes(), StatusCode::BAD_REQUEST, "bad_image"),
        (json!({"image": rgb_image(32, 1)}).to_string().into_bytes(), StatusCode::BAD_REQUEST, "missing_instruction"),
        (json!({"episode_id": "nope", "image": rgb_image(32, 1)}).to_string().into_bytes(), StatusCode::NOT_FOUND, "unknown_episode"),
        (json!({"instruction": INSTRUCTION, "image": rgb_image(32, 1), "colour": "red"}).to_string().into_bytes(), StatusCode::BAD_REQUEST, "bad_json"),
        (json!({"instruction": "walk ".repeat(400), "image": rgb_image(32, 1)}).to_string().into_bytes(), StatusCode::BAD_REQUEST, "bad_instruction"),
        (json!({"instruction": null, "episode_id": "e1", "image": rgb_image(32, 1)}).to_string().into_bytes(), StatusCode::BAD_REQUEST, "bad_json"),
        (json!({"instruction": INSTRUCTION, "episode_id": "", "image": rgb_image(32, 1)}).to_string().into_bytes(), StatusCode::BAD_REQUEST, "bad_episode_id"),
        (json!({"instruction": INSTRUCTION, "episode_id": "a/b", "image": rgb_image(32, 1)}).to_string().into_bytes(), StatusCode::BAD_REQUEST, "bad_episode_id"),
        (json!({"instruction": " \u{85}", "image": rgb_image(32, 1)}).to_string().into_bytes(), StatusCode::BAD_REQUEST, "bad_instruction"),
        (json!({"instruction": INSTRUCTION, "image": {"format": "rgb8", "width": 32, "data": b64(&frame(32, 1))}}).to_string().into_bytes(), StatusCode::BAD_REQUEST, "bad_image"),
        (vec![b' '; 100 << 10], StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large"),
    ];
    for (body, status, want) in cases {
        let (s, v, _) = call(&st, "POST", "/act", Some("application/json"), body, None).await;
        assert_eq!(s, status, "{v}");
        assert_eq!(code(&v), want, "{v}");
        assert!(!v["error"]["message"].as_str().unwrap().is_empty());
    }
    let (s, v, _) = call(&st, "GET", "/nowhere", None, vec![], None).await;
    assert_eq!((s, code(&v)), (StatusCode::NOT_FOUND, "not_found"));
    let (s, v, _) = call(&st, "GET", "/act", None, vec![], None).await;
    assert_eq!(
        (s, code(&v)),
        (StatusCode::METHOD_NOT_ALLOWED, "method_not_allowed")
    );
}

/// A PNG whose header claims 5000 x 5000 pixels (with 8 bytes of pixel data): refused from its header,
/// before a 75 MB buffer is allocated for it.
#[tokio::test]
async fn an_oversized_png_is_refused_from_its_header() {
    let mut header = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut header, 5000, 5000);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().unwrap();
        // A token IDAT chunk: the decoder reads the header up to the first one.
        w.write_chunk(png::chunk::IDAT, &[0; 8]).unwrap();
    }
    let st = state(Limits::default(), None);
    let body =
        json!({"instruction": INSTRUCTION, "image": {"format": "png", "data": b64(&header)}});
    let (s, v, _) = post_json(&st, "/act", &body).await;
    assert_eq!((s, code(&v)), (StatusCode::BAD_REQUEST, "bad_image"), "{v}");
    let message = v["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("5000x5000 is not a usable frame size"),
        "{message}"
    );
}

#[tokio::test]
async fn a_bad_request_never_changes_another_episode() {
    let st = state(Limits::default(), None);
    let (_, a, _) = post_json(
        &st,
        "/act",
        &json!({"instruction": INSTRUCTION, "image": rgb_image(32, 1)}),
    )
    .await;
    let id = a["episode_id"].as_str().unwrap().to_string();
    // Garbage for the same episode: rejected before it touches the session.
    let (s, _, _) = post_json(&st, "/act", &json!({"episode_id": id, "image": {"format": "rgb8", "width": 3, "height": 3, "data": "AAAA"}})).await;
    assert_eq!(s, StatusCode::BAD_REQUEST);
    let (_, b, _) = post_json(
        &st,
        "/act",
        &json!({"episode_id": id, "image": rgb_image(32, 2)}),
    )
    .await;
    assert_eq!(b["step"], 2);
    // The same two frames in a fresh session give the same answers.
    let (_, c, _) = post_json(
        &st,
        "/act",
        &json!({"instruction": INSTRUCTION, "image": rgb_image(32, 1)}),
    )
    .await;
    let cid = c["episode_id"].as_str().unwrap().to_string();
    let (_, d, _) = post_json(
        &st,
        "/act",
        &json!({"episode_id": cid, "image": rgb_image(32, 2)}),
    )
    .await;
    assert_eq!(a["actions"], c["actions"]);
    assert_eq!(b["actions"], d["actions"]);
}

#[tokio::test]
async fn model_health_metrics_and_openapi() {
    let st = state(Limits::default(), None);
    let (s, v, _) = call(&st, "GET", "/v1/model", None, vec![], None).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(v["image_size"], 32);
    assert_eq!(v["precision"], "int8");
    assert_eq!(v["actions"].as_array().unwrap().len(), 10);
    let (s, v, _) = call(&st, "GET", "/healthz", None, vec![], None).await;
    assert_eq!((s, v["status"].as_str()), (StatusCode::OK, Some("ok")));
    post_json(
        &st,
        "/act",
        &json!({"instruction": INSTRUCTION, "image": rgb_image(32, 1)}),
    )
    .await;
    post_json(&st, "/act", &json!({"image": rgb_image(32, 1)})).await;
    let (s, v, _) = call(&st, "GET", "/metrics", None, vec![], None).await;
    assert_eq!(s, StatusCode::OK);
    let text = v.as_str().unwrap();
    for needle in [
        "pthink_requests_total{route=\"/act\",status=\"200\"} 1",
        "pthink_requests_total{route=\"/act\",status=\"400\"} 1",
        "pthink_request_duration_seconds_bucket{route=\"/act\",le=\"+Inf\"} 2",
        "pthink_step_duration_seconds_count 1",
        "pthink_live_sessions 1",
        "pthink_queue_depth 0",
    ] {
        assert!(text.contains(needle), "metrics lack `{needle}`:\n{text}");
    }
    let (s, v, _) = call(&st, "GET", "/openapi.json", None, vec![], None).await;
    assert_eq!(s, StatusCode::OK);
    for path in [
        "/act",
        "/v1/episodes",
        "/v1/episodes/{id}",
        "/v1/episodes/{id}/act",
        "/v1/model",
        "/healthz",
        "/metrics",
        "/openapi.json",
    ] {
        assert!(v["paths"].get(path).is_some(), "openapi lacks {path}");
    }
    // What the server refuses, the schema says: a new episode needs an instruction, ids have
    // a pattern, instructions a non-blank character, unknown fields are refused.
    let schemas = &v["components"]["schemas"];
    for name in ["ActRequest", "ActMultipartRequest"] {
        assert_eq!(
            schemas[name]["anyOf"].as_array().map(|a| a.len()),
            Some(2),
            "{name}"
        );
    }
    // The path route's bodies need neither field, and its id has the pattern.
    let ep = &v["paths"]["/v1/episodes/{id}/act"]["post"];
    for (ctype, name) in [
        ("application/json", "EpisodeActRequest"),
        ("multipart/form-data", "EpisodeActMultipart"),
    ] {
        assert_eq!(
            ep["requestBody"]["content"][ctype]["schema"]["$ref"],
            json!(format!("#/components/schemas/{name}"))
        );
        assert!(schemas[name].is_object() && schemas[name].get("anyOf").is_none());
    }
    assert!(ep["parameters"][0]["schema"]["pattern"].is_string());
    let create = &schemas["CreateEpisodeRequest"];
    assert_eq!(create["additionalProperties"], json!(false));
    assert_eq!(create["properties"]["instruction"]["minLength"], json!(1));
    assert!(create["properties"]["episode_id"]["pattern"].is_string());
}

#[tokio::test]
async fn bearer_token_auth() {
    let st = state(Limits::default(), Some("s3cret"));
    let body = json!({"instruction": INSTRUCTION, "image": rgb_image(32, 1)})
        .to_string()
        .into_bytes();
    let (s, v, _) = call(
        &st,
        "POST",
        "/act",
        Some("application/json"),
        body.clone(),
        None,
    )
    .await;
    assert_eq!((s, code(&v)), (StatusCode::UNAUTHORIZED, "unauthorized"));
    let (s, _, _) = call(
        &st,
        "POST",
        "/act",
        Some("application/json"),
        body.clone(),
        Some("wrong"),
    )
    .await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
    let (s, _, _) = call(
        &st,
        "POST",
        "/act",
        Some("application/json"),
        body,
        Some("s3cret"),
    )
    .await;
    assert_eq!(s, StatusCode::OK);
    let (s, _, _) = call(&st, "GET", "/healthz", None, vec![], None).await;
    assert_eq!(s, StatusCode::OK, "health checks need no token");
    let (s, _, _) = call(&st, "GET", "/metrics", None, vec![], None).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED);
}

#[tokio::test]
async fn cors_preflight_is_answered() {
    let st = state(Limits::default(), Some("k"));
    let req = axum::http::Request::builder()
        .method("OPTIONS")
        .uri("/act")
        .header("origin", "http://localhost:8000")
        .header("access-control-request-method", "POST")
        .body(axum::body::Body::empty())
        .unwrap();
    let resp = tower::ServiceExt::oneshot(pthink_server::app(st), req)
        .await
        .unwrap();
    assert!(resp.status().is_success());
    assert!(resp.headers().contains_key("access-control-allow-origin"));
}

#[tokio::test]
async fn web_directory_is_served_without_a_token_and_the_api_still_needs_one() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("index.html"), "<h1>demo</h1>").unwrap();
    std::fs::create_dir(dir.path().join("pkg")).unwrap();
    std::fs::write(dir.path().join("pkg/x_bg.wasm"), b"\0asm").unwrap();
    let st = state(Limits::default(), Some("k")).with_web(dir.path());
    let (s, v, _) = call(&st, "GET", "/", None, vec![], None).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(v, Value::String("<h1>demo</h1>".into()));
    let (s, _, h) = call(&st, "GET", "/pkg/x_bg.wasm", None, vec![], None).await;
    assert_eq!(s, StatusCode::OK);
    assert_eq!(
        h["content-type"], "application/wasm",
        "browsers need it to stream-compile"
    );
    let (s, _, _) = call(&st, "GET", "/nothing.js", None, vec![], None).await;
    assert_eq!(s, StatusCode::NOT_FOUND);
    let (s, _, _) = call(&st, "GET", "/../Cargo.toml", None, vec![], None).await;
    assert!(
        s.is_client_error(),
        "no path outside the web directory: {s}"
    );
    let (s, _, _) = call(&st, "GET", "/metrics", None, vec![], None).await;
    assert_eq!(s, StatusCode::UNAUTHORIZED, "API routes keep their token");
    let (s, _, _) = call(&st, "GET", "/v1/model", None, vec![], Some("k")).await;
    assert_eq!(s, StatusCode::OK);
}

#[tokio::test]
async fn the_episode_path_route_acts_like_act_with_the_id_in_the_path() {
    let st = state(Limits::default(), None);
    // Unknown id, no instruction: the episode is gone (or never was).
    let (s, v, _) = post_json(
        &st,
        "/v1/episodes/robot-3/act",
        &json!({"image": rgb_image(32, 1)}),
    )
    .await;
    assert_eq!(
        (s, code(&v)),
        (StatusCode::NOT_FOUND, "unknown_episode"),
        "{v}"
    );
    assert!(v["error"]["message"].as_str().unwrap().contains("robot-3"));
    // With the instruction it starts under the client's id, then continues without it.
    let mut via_path = Vec::new();
    for k in 0..3u64 {
        let mut body = json!({"image": rgb_image(32, 10 + k)});
        if k == 0 {
            body["instruction"] = json!(INSTRUCTION);
        }
        let (s, v, _) = post_json(&st, "/v1/episodes/robot-3/act", &body).await;
        assert_eq!(s, StatusCode::OK, "{v}");
        assert_eq!(
            (v["episode_id"].as_str(), v["step"].as_u64()),
            (Some("robot-3"), Some(k + 1))
        );
        via_path.push(v["actions"].clone());
    }
    // The same frames through /act give the same actions.
    let mut id = None;
    for k in 0..3u64 {
        let mut body = json!({"image": rgb_image(32, 10 + k)});
        match &id {
            None => body["instruction"] = json!(INSTRUCTION),
            Some(i) => body["episode_id"] = json!(i),
        }
        let (s, v, _) = post_json(&st, "/act", &body).await;
        assert_eq!(s, StatusCode::OK, "{v}");
        id = v["episode_id"].as_str().map(String::from);
        assert_eq!(v["actions"], via_path[k as usize], "step {k}");
    }
    // An id in the body (the path carries it), and an id no balancer could hash, are refused.
    for body_id in ["robot-4", "robot-3"] {
        let (s, v, _) = post_json(
            &st,
            "/v1/episodes/robot-3/act",
            &json!({"episode_id": body_id, "image": rgb_image(32, 1)}),
        )
        .await;
        assert_eq!(
            (s, code(&v)),
            (StatusCode::BAD_REQUEST, "bad_episode_id"),
            "{v}"
        );
    }
    let (s, v, _) = post_json(
        &st,
        "/v1/episodes/a%20b/act",
        &json!({"instruction": INSTRUCTION, "image": rgb_image(32, 1)}),
    )
    .await;
    assert_eq!(
        (s, code(&v)),
        (StatusCode::BAD_REQUEST, "bad_episode_id"),
        "{v}"
    );
    // Reset through the path restarts it.
    let (s, v, _) = post_json(
        &st,
        "/v1/episodes/robot-3/act",
        &json!({"reset": true, "image": rgb_image(32, 1)}),
    )
    .await;
    assert_eq!((s, v["step"].as_u64()), (StatusCode::OK, Some(1)), "{v}");
}
