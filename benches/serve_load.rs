//! A bounded load run on loopback: C concurrent clients, each one episode of S steps against an
//! in-process `pthink serve` with a random `tiny` (or `PTHINK_LOAD_PRESET=small`) int8 model.
//! Prints p50/p99 step latency (client-observed, HTTP included) and throughput.
//! `cargo bench --bench serve_load` (env: PTHINK_LOAD_CLIENTS, PTHINK_LOAD_STEPS, PTHINK_LOAD_WORKERS).

use base64::Engine as _;
use pthink_runtime::weights::random_module_bytes;
use pthink_runtime::{preset, Agent, Precision, Tokenizer};
use std::sync::Arc;
use std::time::Instant;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() {
    // `cargo test --benches` runs it too (cargo passes no `--bench` then): the same bounded
    // run, as a smoke check that every answer is a 200.
    let clients = env("PTHINK_LOAD_CLIENTS", 8);
    let steps = env("PTHINK_LOAD_STEPS", 20);
    let workers = env("PTHINK_LOAD_WORKERS", 2);
    let name = std::env::var("PTHINK_LOAD_PRESET").unwrap_or_else(|_| "tiny".into());
    let instruction = "Walk out of the bedroom and turn left. Go past the green plant into the kitchen. Stop next to the red table.";
    let tok = Tokenizer::word_level([instruction]).expect("tokenizer");
    let mut cfg = preset(&name, tok.vocab_size()).expect("preset");
    cfg.max_progress_tokens = 24;
    let prm = random_module_bytes(&cfg.prm, 1, Precision::Int8).expect("prm");
    let pg = random_module_bytes(&cfg.pgvla, 2, Precision::Int8).expect("pgvla");
    let c = serde_json::to_vec(&cfg).expect("config");
    let agent = Agent::from_bytes(
        ("config.json", &c),
        ("tokenizer.json", tok.to_json().as_bytes()),
        ("prm", &prm),
        ("pgvla", &pg),
        Precision::Int8,
    )
    .expect("agent");
    let size = agent.image_size();
    let limits = pthink_server::Limits {
        workers,
        ..pthink_server::Limits::default()
    };
    let state = pthink_server::AppState::new(Arc::new(agent), limits, None);
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()
            .expect("runtime");
        rt.block_on(async move {
            let l = tokio::net::TcpListener::bind("127.0.0.1:0")
                .await
                .expect("bind");
            addr_tx.send(l.local_addr().expect("addr")).expect("send");
            pthink_server::serve(l, state, async {
                let _ = stop_rx.await;
            })
            .await
            .expect("serve");
        });
    });
    let base = format!("http://{}", addr_rx.recv().expect("addr"));
    let t0 = Instant::now();
    let threads: Vec<_> = (0..clients)
        .map(|k| {
            let base = base.clone();
            std::thread::spawn(move || {
                let mut lat = Vec::new();
                let mut id: Option<String> = None;
                for s in 0..steps {
                    let frame: Vec<u8> = (0..size * size * 3).map(|i| ((i * 31 + k * 7 + s * 13) % 251) as u8).collect();
                    let mut body = serde_json::json!({"image": {"format": "rgb8", "width": size, "height": size,
                        "data": base64::engine::general_purpose::STANDARD.encode(&frame)}});
                    match &id {
                        None => body["instruction"] = instruction.into(),
                        Some(i) => body["episode_id"] = i.clone().into(),
                    }
                    let t = Instant::now();
                    let v: serde_json::Value = ureq::post(&format!("{base}/act")).send_json(body).expect("act").into_json().expect("json");
                    lat.push(t.elapsed().as_secs_f64() * 1e3);
                    id = v["episode_id"].as_str().map(|s| s.to_string());
                }
                lat
            })
        })
        .collect();
    let mut lat: Vec<f64> = threads
        .into_iter()
        .flat_map(|t| t.join().expect("client"))
        .collect();
    let wall = t0.elapsed().as_secs_f64();
    lat.sort_by(f64::total_cmp);
    let q = |p: f64| lat[((lat.len() as f64 - 1.0) * p).round() as usize];
    println!(
        "serve_load: preset {name} int8, {clients} clients x {steps} steps, {workers} workers: \
         p50 {:.1} ms, p99 {:.1} ms, {:.1} steps/s ({} steps in {:.2} s, 0 errors)",
        q(0.5),
        q(0.99),
        lat.len() as f64 / wall,
        lat.len(),
        wall
    );
    let _ = stop_tx.send(());
    let _ = server.join();
}
