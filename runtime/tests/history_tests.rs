mod common;

use pthink_runtime::history::{history_frames, streaming_start};
use pthink_runtime::{HistoryMode, Precision};
use std::sync::Arc;

#[test]
fn streaming_appends_then_keeps_the_newest_half() {
    let w = 8;
    for n in 1..=8 {
        assert_eq!(streaming_start(n, w), 0);
        assert_eq!(
            history_frames(HistoryMode::Streaming, n, w),
            (0..n).map(Some).collect::<Vec<_>>()
        );
    }
    // Frame 9 overflows: keep 5..9 (the newest 4), then append up to 8 again.
    assert_eq!(streaming_start(9, w), 5);
    assert_eq!(streaming_start(13, w), 5);
    assert_eq!(streaming_start(14, w), 10);
    for n in 1..200 {
        let h = history_frames(HistoryMode::Streaming, n, w);
        assert!(h.len() <= w && h.len() >= w / 2 || n < w / 2);
        assert_eq!(
            h.last(),
            Some(&Some(n - 1)),
            "the current frame is always last"
        );
        // Append-only between shifts: the previous history is a prefix, or a shift happened.
        let prev = history_frames(HistoryMode::Streaming, n.saturating_sub(1), w);
        assert!(h.starts_with(&prev) || h.len() == w / 2);
    }
}

#[test]
fn sampled_mode_is_navila_linspace_with_black_padding() {
    // 3 frames seen: 5 black frames, the 2 past ones, the current one.
    assert_eq!(
        history_frames(HistoryMode::Sampled, 3, 8),
        vec![None, None, None, None, None, Some(0), Some(1), Some(2)]
    );
    // 30 frames: 7 past frames at floor(linspace(0, 28, 7, endpoint=False)), then frame 29.
    let h = history_frames(HistoryMode::Sampled, 30, 8);
    assert_eq!(
        h,
        vec![
            Some(0),
            Some(4),
            Some(8),
            Some(12),
            Some(16),
            Some(20),
            Some(24),
            Some(29)
        ]
    );
    assert_eq!(history_frames(HistoryMode::Sampled, 1, 8).len(), 8);
}

#[test]
fn the_sampled_mode_agent_runs_and_recomputes() {
    let mut a = Arc::try_unwrap(common::agent(Precision::F32, 11)).unwrap();
    a.config.history = HistoryMode::Sampled;
    let a = Arc::new(a);
    let size = a.image_size();
    let mut ep = a.start(common::TEXTS[2]).unwrap();
    for s in 0..12 {
        let out = ep.step(&common::frame(size, s), size, size).unwrap();
        assert_eq!(out.chunk.len(), 3);
    }
}
