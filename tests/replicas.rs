//! Two `pthink serve` replicas behind Debian's nginx, run with deploy/nginx.conf (only its
//! ports and scratch paths rewritten), all on loopback:
//! - 16 episodes x 30 steps, concurrently through nginx, give exactly what one replica gives;
//! - one replica is killed mid-run: the survivor's episodes finish without an error, the dead
//!   one's get 404 `unknown_episode` (never a hang: every answer within 90 s), and starting
//!   them again works.
//!
//! Needs `nginx` on PATH (scripts/setup.sh installs it), so it is ignored by a plain
//! `cargo test`; scripts/test.sh runs it with `--ignored`.

use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant};

#[path = "support/frame.rs"]
mod frame;
use frame::frame;

const INSTRUCTION: &str =
    "walk forward past the red sofa, turn left at the doorway and stop next to the plant";
const EPISODES: usize = 16;
const STEPS: usize = 30;

/// A process stopped when dropped: SIGKILL (a replica dying), or SIGTERM (nginx, whose master
/// stops its workers on a TERM and would orphan them on a KILL).
struct Proc(Child, libc::c_int);

impl Drop for Proc {
    fn drop(&mut self) {
        unsafe {
            libc::kill(self.0.id() as libc::pid_t, self.1);
        }
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn agent() -> ureq::Agent {
    ureq::AgentBuilder::new()
        .timeout_connect(Duration::from_secs(5))
        .timeout(Duration::from_secs(120))
        .build()
}

fn wait_healthy(base: &str, what: &str, child: &mut Child) {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(60) {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("{what} exited early with {status}");
        }
        if agent().get(&format!("{base}/healthz")).call().is_ok() {
            return;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    panic!("{what} at {base} did not become healthy in 60 s");
}

fn replica(port: u16) -> Proc {
    let mut c = Command::new(env!("CARGO_BIN_EXE_pthink"))
        .args([
            "serve",
            "--addr",
            &format!("127.0.0.1:{port}"),
            "--workers",
            "1",
        ])
        .arg("--model")
        .arg(root().join("models/small"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start pthink serve");
    wait_healthy(&format!("http://127.0.0.1:{port}"), "replica", &mut c);
    Proc(c, libc::SIGKILL)
}

/// deploy/nginx.conf with its ports and /tmp/pthink-nginx paths rewritten.
fn nginx(dir: &Path, port: u16, replicas: [u16; 2]) -> Proc {
    let conf = std::fs::read_to_string(root().join("deploy/nginx.conf")).unwrap();
    let d = dir.to_str().unwrap();
    let conf = conf
        .replace("/tmp/pthink-nginx", d)
        .replace("127.0.0.1:8080", &format!("127.0.0.1:{port}"))
        .replace("127.0.0.1:8081", &format!("127.0.0.1:{}", replicas[0]))
        .replace("127.0.0.1:8082", &format!("127.0.0.1:{}", replicas[1]));
    assert_eq!(
        conf.matches(&format!("127.0.0.1:{}", replicas[1])).count(),
        1
    );
    for sub in ["client_body", "proxy", "fastcgi", "uwsgi", "scgi"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
    }
    // nginx's workers drop root for `nobody` and must reach the scratch directory.
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o777)).unwrap();
    let path = dir.join("nginx.conf");
    std::fs::write(&path, conf).unwrap();
    let mut c = Command::new(nginx_binary())
        .arg("-p")
        .arg(dir)
        .arg("-c")
        .arg(&path)
        .args(["-g", "daemon off;"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start nginx (install it: apt-get install nginx, or bash scripts/setup.sh)");
    wait_healthy(&format!("http://127.0.0.1:{port}"), "nginx", &mut c);
    Proc(c, libc::SIGTERM)
}

/// `$NGINX`, else `nginx` on PATH, else Debian's /usr/sbin/nginx (not on a user's PATH).
fn nginx_binary() -> PathBuf {
    if let Some(p) = std::env::var_os("NGINX") {
        return p.into();
    }
    let on_path = std::env::var_os("PATH")
        .map(|p| std::env::split_paths(&p).any(|d| d.join("nginx").is_file()))
        .unwrap_or(false);
    if on_path {
        "nginx".into()
    } else {
        "/usr/sbin/nginx".into()
    }
}

/// What one step answered: status, body, and which replica nginx used (when behind it).
struct Answer {
    status: u16,
    body: Value,
    upstream: Option<String>,
}

fn act(base: &str, id: &str, body: &Value) -> Answer {
    let r = agent()
        .post(&format!("{base}/v1/episodes/{id}/act"))
        .send_json(body.clone());
    let resp = match r {
        Ok(r) => r,
        Err(ureq::Error::Status(_, r)) => r,
        Err(e) => panic!("episode {id}: no answer: {e}"),
    };
    let upstream = resp.header("x-pthink-upstream").map(String::from);
    let status = resp.status();
    let body = resp.into_json().unwrap_or(Value::Null);
    Answer {
        status,
        body,
        upstream,
    }
}

fn step_body(size: usize, e: usize, s: usize, start: bool) -> Value {
    let mut b = json!({"image": frame(size, (e * 1000 + s) as u64)});
    if start {
        b["instruction"] = json!(INSTRUCTION);
    }
    b
}

/// What the test compares: each step's actions and progress.
fn outcome(a: &Answer) -> Value {
    json!({"step": a.body["step"], "actions": a.body["actions"], "progress": a.body["progress"]["text"]})
}

/// Runs `EPISODES` x `STEPS` concurrently against `base`; every answer must be a 200.
fn run_all(base: &str, prefix: &str, size: usize) -> (Vec<Vec<Value>>, Vec<Option<String>>) {
    let handles: Vec<_> = (0..EPISODES)
        .map(|e| {
            let base = base.to_string();
            let id = format!("{prefix}-{e}");
            std::thread::spawn(move || {
                let mut out = Vec::new();
                let mut upstream = None;
                for s in 0..STEPS {
                    let a = act(&base, &id, &step_body(size, e, s, s == 0));
                    assert_eq!(a.status, 200, "episode {id} step {s}: {}", a.body);
                    if s > 0 {
                        assert_eq!(a.upstream, upstream, "episode {id} changed replica");
                    }
                    upstream = a.upstream.clone();
                    out.push(outcome(&a));
                }
                (out, upstream)
            })
        })
        .collect();
    handles.into_iter().map(|h| h.join().unwrap()).unzip()
}

#[test]
#[ignore = "needs nginx; scripts/test.sh runs it"]
fn two_replicas_behind_nginx_equal_one_and_survive_losing_one() {
    let t0 = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let ports = [free_port(), free_port()];
    let front = free_port();
    let a = replica(ports[0]);
    let mut b = Some(replica(ports[1]));
    let _ng = nginx(dir.path(), front, ports);
    let size: usize = agent()
        .get(&format!("http://127.0.0.1:{}/v1/model", ports[0]))
        .call()
        .unwrap()
        .into_json::<Value>()
        .unwrap()["image_size"]
        .as_u64()
        .unwrap() as usize;

    // One replica alone, then both behind nginx: the same answers, episode by episode.
    let (alone, _) = run_all(&format!("http://127.0.0.1:{}", ports[0]), "solo", size);
    let (fronted, upstreams) = run_all(&format!("http://127.0.0.1:{front}"), "lb", size);
    for e in 0..EPISODES {
        assert_eq!(fronted[e], alone[e], "episode {e} differs through nginx");
    }
    let on = |p: u16| {
        upstreams
            .iter()
            .filter(|u| u.as_deref() == Some(&format!("127.0.0.1:{p}")))
            .count()
    };
    assert!(
        on(ports[0]) > 0 && on(ports[1]) > 0 && on(ports[0]) + on(ports[1]) == EPISODES,
        "episodes per replica: {} and {} ({upstreams:?})",
        on(ports[0]),
        on(ports[1])
    );

    // Kill one replica mid-run: every episode has taken 10 steps when it dies.
    let base = format!("http://127.0.0.1:{front}");
    let at_kill = Arc::new(Barrier::new(EPISODES + 1));
    let resumed = Arc::new(Barrier::new(EPISODES + 1));
    let dead = format!("127.0.0.1:{}", ports[1]);
    let handles: Vec<_> = (0..EPISODES)
        .map(|e| {
            let (base, at_kill, resumed, dead) =
                (base.clone(), at_kill.clone(), resumed.clone(), dead.clone());
            std::thread::spawn(move || {
                let id = format!("kill-{e}");
                let mut upstream = None;
                for s in 0..10 {
                    let a = act(&base, &id, &step_body(size, e, s, s == 0));
                    assert_eq!(a.status, 200, "episode {id} step {s}: {}", a.body);
                    upstream = a.upstream;
                }
                let was_dead = upstream.as_deref() == Some(dead.as_str());
                at_kill.wait();
                resumed.wait();
                let mut s = 10;
                let mut restarted = false;
                while s < STEPS {
                    let t = Instant::now();
                    let a = act(&base, &id, &step_body(size, e, s, restarted && s == 10));
                    // After the kill all 16 episodes queue on one replica's one worker: seconds
                    // on a loaded machine. A hang is an answer that never comes.
                    assert!(t.elapsed() < Duration::from_secs(90), "episode {id} hung");
                    if was_dead && !restarted {
                        // The dead replica's episode is gone, said plainly; start it again.
                        assert_eq!(a.status, 404, "episode {id}: {}", a.body);
                        assert_eq!(a.body["error"]["code"], "unknown_episode", "{}", a.body);
                        restarted = true;
                        continue;
                    }
                    assert_eq!(a.status, 200, "episode {id} step {s}: {}", a.body);
                    if restarted && s == 10 {
                        assert_eq!(a.body["step"], 1, "a restarted episode starts over");
                    }
                    s += 1;
                }
                (was_dead, restarted)
            })
        })
        .collect();
    at_kill.wait();
    drop(b.take());
    // nginx closes its idle keep-alive connections to the dead replica as it sees them close.
    std::thread::sleep(Duration::from_millis(500));
    resumed.wait();
    let ends: Vec<(bool, bool)> = handles.into_iter().map(|h| h.join().unwrap()).collect();
    let lost = ends.iter().filter(|e| e.0).count();
    assert!(
        lost > 0 && lost < EPISODES,
        "{lost} episodes on the killed replica"
    );
    assert!(ends.iter().all(|(dead, restarted)| dead == restarted));
    drop(a);
    eprintln!(
        "replica test: {} episodes x {STEPS} steps, {lost} lost with their replica and restarted, {:.1} s",
        EPISODES,
        t0.elapsed().as_secs_f64()
    );
}
