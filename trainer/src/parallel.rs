//! Where the trainer's data-parallel work runs: on every core this process may use.
//!
//! At `small` candle's matmuls are fastest on one thread each (`RAYON_NUM_THREADS=1`, which
//! candle reads for its gemm), and the trainer gets its speed from running independent parts at
//! once instead: a step's shards, the frozen PRM's labelling passes, rollouts, evaluation
//! episodes. With rayon's global pool cut to one thread, that work runs on a pool of its own,
//! one thread per core of the process's CPU mask (so `taskset -c 0` still means one core).

use std::sync::OnceLock;

/// Cores this process may run on.
fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// The pool for the trainer's parallel parts: rayon's global pool when it already spans the
/// cores, else one of `cores()` threads.
fn pool() -> Option<&'static rayon::ThreadPool> {
    static POOL: OnceLock<Option<rayon::ThreadPool>> = OnceLock::new();
    if rayon::current_num_threads() >= cores() {
        return None;
    }
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(cores())
            .thread_name(|i| format!("pthink-train-{i}"))
            .build()
            .ok()
    })
    .as_ref()
}

/// Runs `f` with its rayon calls on the trainer's pool (see the module's doc). Results do not
/// depend on the pool's size: every parallel loop of the trainer collects in order.
pub fn install<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    match pool() {
        Some(p) => p.install(f),
        None => f(),
    }
}

/// Threads that [`install`] runs on.
pub fn threads() -> usize {
    install(rayon::current_num_threads)
}
