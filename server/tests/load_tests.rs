//! Over real loopback HTTP and under load: concurrent episodes, eviction, TTL, backpressure,
//! and random bodies.

mod common;

use axum::http::StatusCode;
use common::*;
use proptest::prelude::*;
use pthink_server::{serve, AppState, Limits};
use serde_json::{json, Value};
use std::time::Duration;

/// Starts the server on an ephemeral loopback port; returns its base URL and a stopper.
fn start(
    state: AppState,
) -> (
    String,
    tokio::sync::oneshot::Sender<()>,
    std::thread::JoinHandle<()>,
) {
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let h = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
            addr_tx.send(l.local_addr().unwrap()).unwrap();
            serve(l, state, async {
                let _ = rx.await;
            })
            .await
            .unwrap();
        });
    });
    let addr = addr_rx.recv().unwrap();
    (format!("http://{addr}"), tx, h)
}

fn post(url: &str, body: &Value) -> Result<Value, String> {
    match ureq::post(url).send_json(body.clone()) {
        Ok(r) => r.into_json().map_err(|e| e.to_string()),
        Err(ureq::Error::Status(code, r)) => {
            Err(format!("{code}: {}", r.into_string().unwrap_or_default()))
        }
        Err(e) => Err(e.to_string()),
    }
}

fn episode_actions(base: &str, k: u64, steps: u64) -> Result<Vec<Value>, String> {
    let mut out = Vec::new();
    let mut id: Option<String> = None;
    for s in 0..steps {
        let mut body = json!({"image": rgb_image(32, k * 1000 + s)});
        match &id {
            None => body["instruction"] = json!(INSTRUCTION),
            Some(i) => body["episode_id"] = json!(i),
        }
        let v = post(&format!("{base}/act"), &body)?;
        id = v["episode_id"].as_str().map(|s| s.to_string());
        out.push(v["actions"].clone());
    }
    Ok(out)
}

#[test]
fn sixteen_concurrent_episodes_match_sequential_runs() {
    let limits = Limits {
        workers: 2,
        queue: 64,
        ..Limits::default()
    };
    let (base, stop, h) = start(state(limits.clone(), None));
    let threads: Vec<_> = (0..16u64)
        .map(|k| {
            let base = base.clone();
            std::thread::spawn(move || episode_actions(&base, k, 30))
        })
        .collect();
    let concurrent: Vec<Vec<Value>> = threads
        .into_iter()
        .map(|t| t.join().unwrap().expect("no errors"))
        .collect();
    // The same episodes one after another on a fresh server.
    let _ = stop.send(());
    h.join().unwrap();
    let (base, stop, h) = start(state(limits, None));
    for (k, got) in concurrent.iter().enumerate() {
        let want = episode_actions(&base, k as u64, 30).unwrap();
        assert_eq!(got, &want, "episode {k}");
    }
    let metrics = ureq::get(&format!("{base}/metrics"))
        .call()
        .unwrap()
        .into_string()
        .unwrap();
    assert!(metrics.contains("pthink_requests_total{route=\"/act\",status=\"200\"} 480"));
    let _ = stop.send(());
    h.join().unwrap();
}

#[tokio::test]
async fn lru_eviction_under_the_session_cap() {
    let st = state(
        Limits {
            max_sessions: 3,
            ..Limits::default()
        },
        None,
    );
    let mut ids = Vec::new();
    for k in 0..5 {
        let (_, v, _) = post_json(
            &st,
            "/act",
            &json!({"instruction": INSTRUCTION, "image": rgb_image(32, k)}),
        )
        .await;
        ids.push(v["episode_id"].as_str().unwrap().to_string());
        tokio::time::sleep(Duration::from_millis(5)).await;
        // Keep the first episode warm: it must survive.
        let (s, _, _) = post_json(
            &st,
            "/act",
            &json!({"episode_id": ids[0], "image": rgb_image(32, 99)}),
        )
        .await;
        assert_eq!(s, StatusCode::OK);
    }
    assert_eq!(st.engine.live_sessions(), 3);
    let alive = |id: &str| {
        let st = st.clone();
        let id = id.to_string();
        async move {
            post_json(
                &st,
                "/act",
                &json!({"episode_id": id, "image": rgb_image(32, 7)}),
            )
            .await
            .0 == StatusCode::OK
        }
    };
    assert!(
        alive(&ids[0]).await,
        "the recently used episode was evicted"
    );
    assert!(
        !alive(&ids[1]).await,
        "the least recently used episode survived"
    );
    assert!(alive(&ids[4]).await);
}

#[tokio::test]
async fn memory_cap_evicts_least_recently_used() {
    // Each tiny episode holds a few hundred KiB of KV cache: a 1 MiB cap keeps only a few.
    let st = state(
        Limits {
            max_cache_bytes: 1 << 20,
            ..Limits::default()
        },
        None,
    );
    for k in 0..12 {
        let (s, _, _) = post_json(
            &st,
            "/act",
            &json!({"instruction": INSTRUCTION, "image": rgb_image(32, k)}),
        )
        .await;
        assert_eq!(s, StatusCode::OK);
    }
    assert!(
        st.engine.cache_bytes() <= 1 << 20,
        "{} bytes held",
        st.engine.cache_bytes()
    );
    assert!(st.engine.live_sessions() < 12);
}

#[tokio::test]
async fn idle_sessions_expire() {
    let st = state(
        Limits {
            ttl: Duration::from_millis(150),
            ..Limits::default()
        },
        None,
    );
    let (_, v, _) = post_json(
        &st,
        "/act",
        &json!({"instruction": INSTRUCTION, "image": rgb_image(32, 1)}),
    )
    .await;
    let id = v["episode_id"].as_str().unwrap().to_string();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let (s, v, _) = post_json(
        &st,
        "/act",
        &json!({"episode_id": id, "image": rgb_image(32, 2)}),
    )
    .await;
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (StatusCode::NOT_FOUND, Some("unknown_episode"))
    );
    assert_eq!(st.engine.live_sessions(), 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_full_queue_answers_503_with_retry_after() {
    let st = state(
        Limits {
            workers: 1,
            queue: 1,
            ..Limits::default()
        },
        None,
    );
    let futs: Vec<_> = (0..12)
        .map(|k| {
            let st = st.clone();
            tokio::spawn(async move {
                post_json(
                    &st,
                    "/act",
                    &json!({"instruction": INSTRUCTION, "image": rgb_image(32, k)}),
                )
                .await
            })
        })
        .collect();
    let mut ok = 0;
    let mut busy = 0;
    for f in futs {
        let (s, v, h) = f.await.unwrap();
        match s {
            StatusCode::OK => ok += 1,
            StatusCode::SERVICE_UNAVAILABLE => {
                busy += 1;
                assert_eq!(v["error"]["code"], "overloaded");
                assert_eq!(h.get("retry-after").unwrap(), "1");
            }
            other => panic!("unexpected {other}: {v}"),
        }
    }
    assert!(ok >= 1 && busy >= 1, "ok {ok}, busy {busy}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]
    #[test]
    fn random_bodies_never_give_a_5xx(body in proptest::collection::vec(any::<u8>(), 0..400), json_like in "[{}\\[\\]\":,a-z0-9 ]{0,80}", pick in 0u8..3) {
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        let st = state(Limits::default(), None);
        let payload = match pick {
            0 => body,
            1 => json_like.into_bytes(),
            _ => json!({"instruction": json_like, "image": {"format": "rgb8", "width": body.len() % 7, "height": 3, "data": b64(&body)}}).to_string().into_bytes(),
        };
        let (s, _, _) = rt.block_on(call(&st, "POST", "/act", Some("application/json"), payload, None));
        prop_assert!(!s.is_server_error(), "status {}", s);
    }
}
