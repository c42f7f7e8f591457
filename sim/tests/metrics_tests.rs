mod common;

use pthink_sim::metrics::{episode_metrics, ndtw, Summary};

fn line(from: (f32, f32), to: (f32, f32), n: usize) -> Vec<(f32, f32)> {
    (0..=n)
        .map(|i| {
            let t = i as f32 / n as f32;
            (from.0 + (to.0 - from.0) * t, from.1 + (to.1 - from.1) * t)
        })
        .collect()
}

// A 10 m x 4 m room, goal near the east end. The geodesic distance in an open room is the
// straight line (the 16-connected grid metric errs by at most ~3%).
const GOAL: (f32, f32) = (9.0, 2.0);

#[test]
fn stop_inside_three_metres_is_a_success() {
    let world = common::open_room(10.0, 4.0);
    let field = world.distance_field(GOAL);
    let path = line((1.0, 2.0), (7.0, 2.0), 8);
    let m = episode_metrics(&field, &path, 9, true, &path);
    assert!((m.ne - 2.0).abs() < 0.1, "NE {}", m.ne);
    assert!(m.success && m.oracle_success);
    // Straight path: SPL = d0 / max(d0, P) = 1 up to the grid metric.
    assert!(m.spl > 0.96 && m.spl <= 1.0, "SPL {}", m.spl);
    assert!((m.path_length - 6.0).abs() < 1e-4);
    assert_eq!(m.steps, 9);
}

#[test]
fn stop_outside_three_metres_fails() {
    let world = common::open_room(10.0, 4.0);
    let field = world.distance_field(GOAL);
    let path = line((1.0, 2.0), (5.5, 2.0), 6);
    let m = episode_metrics(&field, &path, 7, true, &path);
    assert!((m.ne - 3.5).abs() < 0.12);
    assert!(!m.success && !m.oracle_success);
    assert_eq!(m.spl, 0.0);
}

#[test]
fn never_stopping_is_a_failure_even_at_the_goal() {
    let world = common::open_room(10.0, 4.0);
    let field = world.distance_field(GOAL);
    let path = line((1.0, 2.0), (8.8, 2.0), 10);
    let m = episode_metrics(&field, &path, 500, false, &path);
    assert!(m.ne < 0.5);
    assert!(!m.success, "running out of steps must not count as success");
    assert!(m.oracle_success);
    assert_eq!(m.spl, 0.0);
}

#[test]
fn oracle_success_without_success() {
    let world = common::open_room(10.0, 4.0);
    let field = world.distance_field(GOAL);
    let mut path = line((1.0, 2.0), (8.0, 2.0), 7);
    path.extend(line((8.0, 2.0), (2.0, 2.0), 6).into_iter().skip(1));
    let m = episode_metrics(&field, &path, path.len() - 1, true, &path);
    assert!(m.oracle_success);
    assert!(!m.success);
    assert!((m.ne - 7.0).abs() < 0.25);
}

#[test]
fn spl_penalises_a_detour() {
    let world = common::open_room(10.0, 4.0);
    let field = world.distance_field(GOAL);
    // d0 = 4 m (from 5,2 to 9,2). Go west 2 m, then east 6 m, stop at the goal: P = 8 m.
    let mut path = line((5.0, 2.0), (3.0, 2.0), 4);
    path.extend(line((3.0, 2.0), (9.0, 2.0), 12).into_iter().skip(1));
    let m = episode_metrics(&field, &path, path.len() - 1, true, &path);
    assert!(m.success);
    assert!((m.path_length - 8.0).abs() < 1e-3);
    let d0 = field.distance(5.0, 2.0);
    assert!((m.spl - d0 / 8.0).abs() < 1e-5);
    assert!((m.spl - 0.5).abs() < 0.03, "SPL {}", m.spl);
}

#[test]
fn ndtw_is_one_on_the_reference_and_decays_away_from_it() {
    let reference = line((1.0, 1.0), (8.0, 1.0), 7);
    assert!((ndtw(&reference, &reference) - 1.0).abs() < 1e-6);
    let shifted: Vec<_> = reference.iter().map(|&(x, y)| (x, y + 1.0)).collect();
    // Every matched pair is 1 m apart: DTW = 8, nDTW = exp(-8 / (8 * 3)).
    assert!((ndtw(&shifted, &reference) - (-1.0f32 / 3.0).exp()).abs() < 1e-5);
    let far: Vec<_> = reference.iter().map(|&(x, y)| (x, y + 3.0)).collect();
    assert!(ndtw(&far, &reference) < ndtw(&shifted, &reference));
}

#[test]
fn summary_reports_percentages() {
    let world = common::open_room(10.0, 4.0);
    let field = world.distance_field(GOAL);
    let ok = episode_metrics(&field, &line((5.0, 2.0), (8.5, 2.0), 5), 6, true, &[]);
    let bad = episode_metrics(&field, &line((1.0, 2.0), (2.0, 2.0), 2), 3, true, &[]);
    let s = Summary::of([&ok, &bad]);
    assert_eq!(s.episodes, 2);
    assert!((s.sr - 50.0).abs() < 1e-9);
    assert!((s.osr - 50.0).abs() < 1e-9);
    assert!((s.ne - (ok.ne + bad.ne) as f64 / 2.0).abs() < 1e-6);
    let v = serde_json::to_value(&s).unwrap();
    for key in ["episodes", "NE", "OSR", "SR", "SPL"] {
        assert!(v.get(key).is_some(), "summary JSON lacks {key}");
    }
}
