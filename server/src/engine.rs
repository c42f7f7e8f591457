//! Sessions and scheduling: each episode's caches live in a session; steps of one episode run
//! in order (a per-session lock), different episodes in parallel on a bounded pool of
//! inference workers (CPU-bound work runs on blocking threads, never on the async runtime). A
//! full queue is refused; idle sessions expire (TTL); caps on sessions and on KV-cache memory
//! evict the least recently used.

use crate::image::Rgb;
use crate::metrics::Metrics;
use pthink_runtime::{Agent, Episode, RuntimeError, StepOutput};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::Semaphore;

/// What can go wrong in the engine; the server layer maps each to an HTTP answer.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error("`instruction` is required to start an episode")]
    MissingInstruction,
    #[error("episode `{0}` is unknown (expired, deleted or never started); send `instruction` to start it")]
    UnknownEpisode(String),
    #[error("episode id {0:?} is not 1 to {MAX_ID_LEN} of the characters A-Z a-z 0-9 . _ ~ -")]
    BadEpisodeId(String),
    #[error("all inference workers are busy and the queue is full; retry later")]
    Overloaded,
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error("the previous step of this episode failed to finish")]
    EpisodeBusy,
    #[error("the step took longer than {} s", .0.as_secs_f64())]
    Timeout(Duration),
    #[error("inference worker failed: {0}")]
    Worker(String),
    #[error("session table lock poisoned")]
    Poisoned,
    /// The runtime refused the instruction or the frame, or failed.
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
}

/// Longest episode id.
pub const MAX_ID_LEN: usize = 128;

/// Episode ids are URL path segments (`/v1/episodes/{id}`) that a balancer can hash as they
/// are: 1 to [`MAX_ID_LEN`] unreserved characters.
pub fn valid_episode_id(id: &str) -> bool {
    (1..=MAX_ID_LEN).contains(&id.len())
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'~' | b'-'))
}

#[derive(Clone, Debug)]
pub struct Limits {
    /// Inference workers (steps running at once).
    pub workers: usize,
    /// Steps allowed to wait for a worker; more are answered 503.
    pub queue: usize,
    pub max_sessions: usize,
    /// KV-cache bytes all sessions may hold together.
    pub max_cache_bytes: usize,
    pub ttl: Duration,
    pub request_timeout: Duration,
    pub body_limit: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            workers: 2,
            queue: 64,
            max_sessions: 256,
            max_cache_bytes: 2 << 30,
            ttl: Duration::from_secs(600),
            request_timeout: Duration::from_secs(120),
            body_limit: 16 << 20,
        }
    }
}

struct SessionState {
    episode: Option<Episode>,
    steps: usize,
}

pub struct Session {
    pub id: String,
    instruction: Mutex<String>,
    state: Arc<tokio::sync::Mutex<SessionState>>,
    last_used: Mutex<Instant>,
    cache_bytes: AtomicUsize,
}

impl Session {
    fn touch(&self) {
        if let Ok(mut t) = self.last_used.lock() {
            *t = Instant::now();
        }
    }

    fn idle(&self, now: Instant) -> Duration {
        self.last_used
            .lock()
            .map(|t| now.saturating_duration_since(*t))
            .unwrap_or_default()
    }
}

pub struct Engine {
    pub agent: Arc<Agent>,
    pub limits: Limits,
    pub metrics: Metrics,
    sessions: Mutex<HashMap<String, Arc<Session>>>,
    workers: Arc<Semaphore>,
    waiting: AtomicUsize,
    next_id: AtomicU64,
}

/// The result of one `/act`.
pub struct Acted {
    pub episode_id: String,
    pub step: usize,
    pub output: StepOutput,
}

type StepResult = (Episode, pthink_runtime::Result<StepOutput>, Duration);

/// Puts the episode back into its session; returns (steps, output, time, cache bytes).
fn finish_step(
    mut guard: tokio::sync::OwnedMutexGuard<SessionState>,
    (episode, out, took): StepResult,
) -> (usize, pthink_runtime::Result<StepOutput>, Duration, usize) {
    let bytes = episode.cache_bytes();
    guard.episode = Some(episode);
    if out.is_ok() {
        guard.steps += 1;
    }
    (guard.steps, out, took, bytes)
}

fn lock_err<T>(_: T) -> EngineError {
    EngineError::Poisoned
}

impl Engine {
    pub fn new(agent: Arc<Agent>, limits: Limits) -> Engine {
        Engine {
            agent,
            workers: Arc::new(Semaphore::new(limits.workers.max(1))),
            limits,
            metrics: Metrics::default(),
            sessions: Mutex::new(HashMap::new()),
            waiting: AtomicUsize::new(0),
            next_id: AtomicU64::new(1),
        }
    }

    pub fn live_sessions(&self) -> usize {
        self.sessions.lock().map(|s| s.len()).unwrap_or(0)
    }

    pub fn queue_depth(&self) -> usize {
        self.waiting.load(Ordering::Relaxed)
    }

    pub fn cache_bytes(&self) -> usize {
        self.sessions
            .lock()
            .map(|s| {
                s.values()
                    .map(|x| x.cache_bytes.load(Ordering::Relaxed))
                    .sum()
            })
            .unwrap_or(0)
    }

    /// Drops sessions idle for longer than the TTL; returns how many.
    pub fn sweep(&self) -> usize {
        let now = Instant::now();
        let Ok(mut s) = self.sessions.lock() else {
            return 0;
        };
        let before = s.len();
        s.retain(|_, v| v.idle(now) <= self.limits.ttl);
        let n = before - s.len();
        self.metrics
            .evictions
            .fetch_add(n as u64, Ordering::Relaxed);
        n
    }

    /// Starts (or restarts) an episode; `id` is chosen by the client or generated.
    pub fn create(
        &self,
        id: Option<String>,
        instruction: &str,
    ) -> Result<Arc<Session>, EngineError> {
        if let Some(id) = id.as_deref().filter(|i| !valid_episode_id(i)) {
            return Err(EngineError::BadEpisodeId(id.to_string()));
        }
        let episode = self.agent.start(instruction)?;
        let id =
            id.unwrap_or_else(|| format!("ep-{}", self.next_id.fetch_add(1, Ordering::Relaxed)));
        let session = Arc::new(Session {
            id: id.clone(),
            instruction: Mutex::new(instruction.to_string()),
            state: Arc::new(tokio::sync::Mutex::new(SessionState {
                episode: Some(episode),
                steps: 0,
            })),
            last_used: Mutex::new(Instant::now()),
            cache_bytes: AtomicUsize::new(0),
        });
        self.sweep();
        let mut s = self.sessions.lock().map_err(lock_err)?;
        s.insert(id, session.clone());
        self.evict_over_caps(&mut s, &session.id);
        Ok(session)
    }

    /// LRU eviction while over the session cap or the cache-memory cap (never `keep`).
    fn evict_over_caps(&self, s: &mut HashMap<String, Arc<Session>>, keep: &str) {
        let now = Instant::now();
        loop {
            let bytes: usize = s
                .values()
                .map(|x| x.cache_bytes.load(Ordering::Relaxed))
                .sum();
            if s.len() <= self.limits.max_sessions && bytes <= self.limits.max_cache_bytes {
                return;
            }
            let victim = s
                .values()
                .filter(|v| v.id != keep)
                .max_by_key(|v| (v.idle(now), v.id.clone()))
                .map(|v| v.id.clone());
            match victim {
                Some(v) => {
                    s.remove(&v);
                    self.metrics.evictions.fetch_add(1, Ordering::Relaxed);
                }
                None => return,
            }
        }
    }

    pub fn get(&self, id: &str) -> Result<Option<Arc<Session>>, EngineError> {
        self.sweep();
        Ok(self.sessions.lock().map_err(lock_err)?.get(id).cloned())
    }

    pub fn delete(&self, id: &str) -> Result<bool, EngineError> {
        Ok(self.sessions.lock().map_err(lock_err)?.remove(id).is_some())
    }

    /// Resolves the session of an `/act` request.
    pub fn session_for(
        &self,
        id: Option<String>,
        instruction: Option<&str>,
        reset: bool,
    ) -> Result<Arc<Session>, EngineError> {
        let missing = || EngineError::MissingInstruction;
        if let Some(id) = id.as_deref().filter(|i| !valid_episode_id(i)) {
            return Err(EngineError::BadEpisodeId(id.to_string()));
        }
        match id {
            None => self.create(None, instruction.ok_or_else(missing)?),
            Some(id) => match self.get(&id)? {
                // A running episode keeps its own instruction, but one that is sent is still
                // checked (every other branch checks it by starting an episode with it).
                Some(s) if !reset => {
                    if let Some(i) = instruction {
                        self.agent.instruction_tokens(i)?;
                    }
                    Ok(s)
                }
                Some(s) => {
                    let instr = match instruction {
                        Some(i) => i.to_string(),
                        None => s.instruction.lock().map_err(lock_err)?.clone(),
                    };
                    self.create(Some(id), &instr)
                }
                None => match instruction {
                    Some(i) => self.create(Some(id), i),
                    None => Err(EngineError::UnknownEpisode(id)),
                },
            },
        }
    }

    /// One step of a session: waits for the session's previous step, then for a worker.
    pub async fn step(&self, session: Arc<Session>, frame: Rgb) -> Result<Acted, EngineError> {
        let mut guard = session.state.clone().lock_owned().await;
        // Backpressure: refuse when too many steps already wait for a worker.
        let permit = match self.workers.clone().try_acquire_owned() {
            Ok(p) => p,
            Err(_) => {
                if self.waiting.fetch_add(1, Ordering::SeqCst) >= self.limits.queue {
                    self.waiting.fetch_sub(1, Ordering::SeqCst);
                    self.metrics.rejected.fetch_add(1, Ordering::Relaxed);
                    return Err(EngineError::Overloaded);
                }
                let p = self.workers.clone().acquire_owned().await;
                self.waiting.fetch_sub(1, Ordering::SeqCst);
                p.map_err(|_| EngineError::ShuttingDown)?
            }
        };
        let mut episode = guard.episode.take().ok_or(EngineError::EpisodeBusy)?;
        let timeout = self.limits.request_timeout;
        let mut handle = tokio::task::spawn_blocking(move || {
            let t0 = Instant::now();
            let out = episode.step(&frame.data, frame.width, frame.height);
            drop(permit);
            (episode, out, t0.elapsed())
        });
        let result = match tokio::time::timeout(timeout, &mut handle).await {
            Ok(joined) => joined.map_err(|e| EngineError::Worker(e.to_string()))?,
            Err(_) => {
                // The step keeps running on its worker; the session stays locked until it
                // finishes and its caches are put back, so the episode is never lost and its
                // next step still runs in order.
                let session = session.clone();
                tokio::spawn(async move {
                    if let Ok(result) = handle.await {
                        let (_, _, _, bytes) = finish_step(guard, result);
                        session.cache_bytes.store(bytes, Ordering::Relaxed);
                        session.touch();
                    }
                });
                return Err(EngineError::Timeout(timeout));
            }
        };
        let (steps, out, took, bytes) = finish_step(guard, result);
        session.cache_bytes.store(bytes, Ordering::Relaxed);
        session.touch();
        self.metrics.record_step(took.as_secs_f64());
        let output = out?;
        if let Ok(mut s) = self.sessions.lock() {
            self.evict_over_caps(&mut s, &session.id);
        }
        Ok(Acted {
            episode_id: session.id.clone(),
            step: steps,
            output,
        })
    }
}
