//! Prometheus text metrics: requests by route and status, latency histograms, live sessions,
//! queue depth, evictions.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

const BUCKETS: [f64; 12] = [
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0,
];

#[derive(Default)]
struct Histogram {
    counts: [u64; BUCKETS.len()],
    sum: f64,
    n: u64,
}

impl Histogram {
    fn observe(&mut self, v: f64) {
        for (i, b) in BUCKETS.iter().enumerate() {
            if v <= *b {
                self.counts[i] += 1;
            }
        }
        self.sum += v;
        self.n += 1;
    }

    fn render(&self, name: &str, labels: &str, out: &mut String) {
        let sep = if labels.is_empty() { "" } else { "," };
        for (i, b) in BUCKETS.iter().enumerate() {
            out.push_str(&format!(
                "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {}\n",
                self.counts[i]
            ));
        }
        out.push_str(&format!(
            "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {}\n",
            self.n
        ));
        let l = if labels.is_empty() {
            String::new()
        } else {
            format!("{{{labels}}}")
        };
        out.push_str(&format!(
            "{name}_sum{l} {}\n{name}_count{l} {}\n",
            self.sum, self.n
        ));
    }
}

#[derive(Default)]
pub struct Metrics {
    requests: Mutex<BTreeMap<(String, u16), u64>>,
    latency: Mutex<BTreeMap<String, Histogram>>,
    step: Mutex<Histogram>,
    pub evictions: AtomicU64,
    pub rejected: AtomicU64,
}

impl Metrics {
    pub fn record(&self, route: &str, status: u16, seconds: f64) {
        if let Ok(mut r) = self.requests.lock() {
            *r.entry((route.to_string(), status)).or_default() += 1;
        }
        if let Ok(mut l) = self.latency.lock() {
            l.entry(route.to_string()).or_default().observe(seconds);
        }
    }

    pub fn record_step(&self, seconds: f64) {
        if let Ok(mut h) = self.step.lock() {
            h.observe(seconds);
        }
    }

    pub fn render(&self, live_sessions: usize, queue_depth: usize, cache_bytes: usize) -> String {
        let mut out = String::new();
        out.push_str("# HELP pthink_requests_total HTTP requests by route and status.\n# TYPE pthink_requests_total counter\n");
        if let Ok(r) = self.requests.lock() {
            for ((route, status), n) in r.iter() {
                out.push_str(&format!(
                    "pthink_requests_total{{route=\"{route}\",status=\"{status}\"}} {n}\n"
                ));
            }
        }
        out.push_str("# HELP pthink_request_duration_seconds Request latency by route.\n# TYPE pthink_request_duration_seconds histogram\n");
        if let Ok(l) = self.latency.lock() {
            for (route, h) in l.iter() {
                h.render(
                    "pthink_request_duration_seconds",
                    &format!("route=\"{route}\""),
                    &mut out,
                );
            }
        }
        out.push_str("# HELP pthink_step_duration_seconds Agent step (inference) latency.\n# TYPE pthink_step_duration_seconds histogram\n");
        if let Ok(h) = self.step.lock() {
            h.render("pthink_step_duration_seconds", "", &mut out);
        }
        out.push_str(&format!(
            "# HELP pthink_live_sessions Episodes held.\n# TYPE pthink_live_sessions gauge\npthink_live_sessions {live_sessions}\n\
             # HELP pthink_queue_depth Steps waiting for a worker.\n# TYPE pthink_queue_depth gauge\npthink_queue_depth {queue_depth}\n\
             # HELP pthink_cache_bytes KV-cache bytes held by sessions.\n# TYPE pthink_cache_bytes gauge\npthink_cache_bytes {cache_bytes}\n\
             # HELP pthink_evictions_total Sessions evicted (TTL, LRU or memory).\n# TYPE pthink_evictions_total counter\npthink_evictions_total {}\n\
             # HELP pthink_rejected_total Steps rejected because the queue was full.\n# TYPE pthink_rejected_total counter\npthink_rejected_total {}\n",
            self.evictions.load(Ordering::Relaxed),
            self.rejected.load(Ordering::Relaxed)
        ));
        out
    }
}
