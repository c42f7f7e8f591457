//! Which frames a call sees (METHOD.md, "History"). The trainer builds its samples with the
//! same functions, so that training and inference see the same prompts.

use crate::config::HistoryMode;

/// First frame of the streaming window when the agent has seen `n` frames (decision points).
/// Frames are appended until the window holds `w`; the next frame then keeps only the newest
/// `w / 2` (re-prefilled once from the frame cache), so the cache stays exact and the
/// re-prefill cost is amortised over `w / 2` steps.
pub fn streaming_start(n: usize, w: usize) -> usize {
    let mut s = 0;
    for k in 1..=n {
        if k - s > w {
            s = k - (w / 2).max(1);
        }
    }
    s
}

/// Frame indices of the history at a call after `n` frames (the current frame is `n - 1`).
/// `None` is a black frame (the sampled mode pads at the front).
pub fn history_frames(mode: HistoryMode, n: usize, w: usize) -> Vec<Option<usize>> {
    if n == 0 {
        return Vec::new();
    }
    match mode {
        HistoryMode::Streaming => (streaming_start(n, w)..n).map(Some).collect(),
        HistoryMode::Sampled => {
            // NaVILA: 7 past frames at linspace(0, p - 1, 7, endpoint=False), black frames
            // padded at the front while fewer than 7 exist, plus the current frame.
            let past = n - 1;
            let k = w.saturating_sub(1).max(1);
            let mut out: Vec<Option<usize>> = if past >= k {
                (0..k)
                    .map(|i| Some(((i as f64) * (past as f64 - 1.0) / k as f64).floor() as usize))
                    .collect()
            } else {
                let mut v = vec![None; k - past];
                v.extend((0..past).map(Some));
                v
            };
            out.push(Some(n - 1));
            out
        }
    }
}
