//! A soak run: one `pthink serve` process (the shipped `models/small`, int8) under a steady load
//! near its capacity for N minutes, episodes created, stepped, deleted, abandoned to expire
//! (TTL) and evicted (session cap). Prints one row per window: steps, p50 / p99 latency
//! (client-observed, HTTP included), 4xx and 5xx answers, evictions, live sessions and the
//! server's resident memory, then the memory at the start and at the end.
//!
//! `cargo bench --bench soak` (60 minutes). Env: PTHINK_SOAK_MINUTES (60), PTHINK_SOAK_WINDOW_S
//! (300), PTHINK_SOAK_CLIENTS (4), PTHINK_SOAK_WORKERS (2), PTHINK_SOAK_TTL_S (30),
//! PTHINK_SOAK_MAX_SESSIONS (24), PTHINK_SOAK_MODEL (models/small). Under `cargo test
//! --benches` (no `--bench` argument) it runs for 4 seconds and fails on any 5xx or transport
//! error.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[path = "../tests/support/frame.rs"]
mod frame;
use frame::frame;

const INSTRUCTIONS: [&str; 3] = [
    "walk forward past the red sofa, turn left at the doorway and stop next to the plant",
    "go out of the bedroom, turn right and walk to the kitchen table",
    "turn around, walk down the hallway and stop in front of the green cabinet",
];

fn env(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// What the clients saw in one window.
#[derive(Default, Clone)]
struct Window {
    latency_ms: Vec<f64>,
    c4xx: u64,
    c5xx: u64,
    transport: u64,
}

struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn rss_mib(pid: u32) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn metric(base: &str, name: &str) -> f64 {
    let text = ureq::get(&format!("{base}/metrics"))
        .call()
        .ok()
        .and_then(|r| r.into_string().ok())
        .unwrap_or_default();
    text.lines()
        .find(|l| l.starts_with(name) && l[name.len()..].starts_with(' '))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(f64::NAN)
}

/// One client: episodes of 5 to 40 steps, each then deleted, or abandoned (to expire or be
/// evicted), or abandoned and stepped once more later (a 404 when it is gone by then).
fn client(k: u64, base: String, size: usize, stop: Arc<AtomicBool>, win: Arc<Mutex<Window>>) {
    let agent = ureq::AgentBuilder::new()
        .timeout(Duration::from_secs(60))
        .build();
    let mut rng = ChaCha8Rng::seed_from_u64(k);
    let mut abandoned: Vec<String> = Vec::new();
    let mut n = 0u64;
    let record = |status: Option<u16>, ms: f64| {
        let mut w = win.lock().unwrap();
        match status {
            Some(200..=299) => w.latency_ms.push(ms),
            Some(400..=499) => w.c4xx += 1,
            Some(_) => w.c5xx += 1,
            None => w.transport += 1,
        }
    };
    while !stop.load(Ordering::Relaxed) {
        n += 1;
        let id = format!("c{k}-{n}");
        let steps = rng.random_range(5..=40);
        let instruction = INSTRUCTIONS[rng.random_range(0..INSTRUCTIONS.len())];
        for s in 0..steps {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            let mut body = json!({"image": frame(size, k << 32 | n << 8 | s)});
            if s == 0 {
                body["instruction"] = json!(instruction);
            }
            let t = Instant::now();
            let r = agent
                .post(&format!("{base}/v1/episodes/{id}/act"))
                .send_json(body);
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let status = match r {
                Ok(r) => Some(r.status()),
                Err(ureq::Error::Status(c, _)) => Some(c),
                Err(_) => None,
            };
            record(status, ms);
            if status != Some(200) {
                break;
            }
        }
        match rng.random_range(0..3) {
            0 => {
                let r = agent.delete(&format!("{base}/v1/episodes/{id}")).call();
                let status = match r {
                    Ok(r) => Some(r.status()),
                    Err(ureq::Error::Status(c, _)) => Some(c),
                    Err(_) => None,
                };
                if !matches!(status, Some(204 | 404)) {
                    record(status, 0.0);
                }
            }
            1 => {}
            _ => abandoned.push(id),
        }
        // Now and then an abandoned episode comes back: it continues, or it is gone (404).
        if abandoned.len() > 4 {
            let id = abandoned.remove(rng.random_range(0..abandoned.len()));
            let t = Instant::now();
            let r = agent
                .post(&format!("{base}/v1/episodes/{id}/act"))
                .send_json(json!({"image": frame(size, n)}));
            let status = match r {
                Ok(r) => Some(r.status()),
                Err(ureq::Error::Status(c, _)) => Some(c),
                Err(_) => None,
            };
            record(status, t.elapsed().as_secs_f64() * 1e3);
        }
    }
}

fn main() {
    // `cargo bench` passes --bench; `cargo test --benches` does not (its quick check).
    let test = !std::env::args().any(|a| a == "--bench");
    let (minutes, window_s) = if test {
        (0, 2)
    } else {
        (
            env("PTHINK_SOAK_MINUTES", 60),
            env("PTHINK_SOAK_WINDOW_S", 300),
        )
    };
    let total = if test {
        Duration::from_secs(4)
    } else {
        Duration::from_secs(minutes * 60)
    };
    let clients = env("PTHINK_SOAK_CLIENTS", 4);
    let workers = env("PTHINK_SOAK_WORKERS", 2);
    let ttl = env("PTHINK_SOAK_TTL_S", 30);
    let max_sessions = env("PTHINK_SOAK_MAX_SESSIONS", 24);
    let model = std::env::var("PTHINK_SOAK_MODEL")
        .unwrap_or_else(|_| format!("{}/models/small", env!("CARGO_MANIFEST_DIR")));
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let base = format!("http://127.0.0.1:{port}");
    let child = Command::new(env!("CARGO_BIN_EXE_pthink"))
        .args([
            "serve",
            "--addr",
            &format!("127.0.0.1:{port}"),
            "--model",
            &model,
        ])
        .args(["--workers", &workers.to_string()])
        .args(["--ttl-secs", &ttl.to_string()])
        .args(["--max-sessions", &max_sessions.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start pthink serve");
    let server = Server(child);
    let pid = server.0.id();
    let t0 = Instant::now();
    while ureq::get(&format!("{base}/healthz")).call().is_err() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the server did not start"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let size = ureq::get(&format!("{base}/v1/model"))
        .call()
        .expect("model")
        .into_json::<Value>()
        .expect("json")["image_size"]
        .as_u64()
        .expect("image_size") as usize;
    let rss_idle = rss_mib(pid);
    let stop = Arc::new(AtomicBool::new(false));
    let win = Arc::new(Mutex::new(Window::default()));
    let threads: Vec<_> = (0..clients)
        .map(|k| {
            let (base, stop, win) = (base.clone(), stop.clone(), win.clone());
            std::thread::spawn(move || client(k, base, size, stop, win))
        })
        .collect();
    println!(
        "soak: {model}, {clients} clients, {workers} workers, ttl {ttl} s, at most \
         {max_sessions} sessions; server RSS idle {rss_idle:.1} MiB"
    );
    println!("| minutes | steps | p50 ms | p99 ms | 4xx | 5xx | transport errors | evictions | live sessions | server RSS MiB |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let start = Instant::now();
    let mut rows = Vec::new();
    let mut evicted_before = 0.0;
    let (mut all5, mut all_transport) = (0, 0);
    while start.elapsed() < total {
        let left = total.saturating_sub(start.elapsed());
        std::thread::sleep(left.min(Duration::from_secs(window_s)));
        let mut w = std::mem::take(&mut *win.lock().unwrap());
        w.latency_ms.sort_by(f64::total_cmp);
        let q = |p: f64| {
            if w.latency_ms.is_empty() {
                f64::NAN
            } else {
                w.latency_ms[((w.latency_ms.len() as f64 - 1.0) * p).round() as usize]
            }
        };
        let evicted = metric(&base, "pthink_evictions_total");
        let live = metric(&base, "pthink_live_sessions");
        let rss = rss_mib(pid);
        println!(
            "| {:.1} | {} | {:.1} | {:.1} | {} | {} | {} | {} | {} | {:.1} |",
            start.elapsed().as_secs_f64() / 60.0,
            w.latency_ms.len(),
            q(0.5),
            q(0.99),
            w.c4xx,
            w.c5xx,
            w.transport,
            evicted - evicted_before,
            live,
            rss
        );
        evicted_before = evicted;
        all5 += w.c5xx;
        all_transport += w.transport;
        rows.push(rss);
    }
    stop.store(true, Ordering::Relaxed);
    for t in threads {
        let _ = t.join();
    }
    let (first, last) = (rows[0], rows[rows.len() - 1]);
    println!(
        "soak: server RSS after the first window {first:.1} MiB, at the end {last:.1} MiB \
         ({:+.1}%), {all5} 5xx, {all_transport} transport errors, {evicted_before} evictions",
        100.0 * (last - first) / first
    );
    assert_eq!((all5, all_transport), (0, 0), "the server failed requests");
}
