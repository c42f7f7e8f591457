//! VLN-CE metrics exactly as METHOD.md defines them: NE, SR, OSR, SPL, plus path length,
//! steps and nDTW.

use crate::episode::SUCCESS_DISTANCE;
use crate::world::DistanceField;
use serde::{Deserialize, Serialize};

/// Metrics of one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    /// Navigation error: geodesic distance from the final position to the goal, metres.
    pub ne: f32,
    /// Success: the agent called stop and NE < 3 m.
    pub success: bool,
    /// Oracle success: some visited position (the start included) was within 3 m.
    pub oracle_success: bool,
    /// Success weighted by path length: SR * d0 / max(d0, P).
    pub spl: f32,
    /// P: sum of the Euclidean lengths of the moves made, metres.
    pub path_length: f32,
    /// Actions executed, stop included.
    pub steps: usize,
    /// Normalised dynamic time warping against the reference path.
    pub ndtw: f32,
    pub called_stop: bool,
}

/// Computes the metrics of a trajectory.
/// `positions` holds the start and the position after every action (`steps + 1` entries).
pub fn episode_metrics(
    field: &DistanceField,
    positions: &[(f32, f32)],
    steps: usize,
    called_stop: bool,
    reference_path: &[(f32, f32)],
) -> EpisodeMetrics {
    let d = |p: &(f32, f32)| field.distance(p.0, p.1);
    let start = positions.first().copied().unwrap_or((0.0, 0.0));
    let end = positions.last().copied().unwrap_or(start);
    let d0 = d(&start);
    let ne = d(&end);
    let success = called_stop && ne < SUCCESS_DISTANCE;
    let oracle_success = positions.iter().any(|p| d(p) < SUCCESS_DISTANCE);
    let path_length: f32 = positions.windows(2).map(|w| euclid(w[0], w[1])).sum();
    let spl = if success {
        d0 / d0.max(path_length)
    } else {
        0.0
    };
    // VLN-CE records a position only when it changes.
    let mut dedup: Vec<(f32, f32)> = Vec::with_capacity(positions.len());
    for &p in positions {
        if dedup.last() != Some(&p) {
            dedup.push(p);
        }
    }
    EpisodeMetrics {
        ne,
        success,
        oracle_success,
        spl,
        path_length,
        steps,
        ndtw: ndtw(&dedup, reference_path),
        called_stop,
    }
}

fn euclid(a: (f32, f32), b: (f32, f32)) -> f32 {
    ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt()
}

/// nDTW = exp(-DTW(P, R) / (|R| * d_th)) with d_th = 3 m (Ilharco et al. 2019, as VLN-CE),
/// computed with exact dynamic programming.
pub fn ndtw(path: &[(f32, f32)], reference: &[(f32, f32)]) -> f32 {
    if path.is_empty() || reference.is_empty() {
        return 0.0;
    }
    let m = reference.len();
    let mut prev = vec![f32::INFINITY; m + 1];
    let mut cur = vec![f32::INFINITY; m + 1];
    prev[0] = 0.0;
    for &p in path {
        cur[0] = f32::INFINITY;
        for j in 1..=m {
            let c = euclid(p, reference[j - 1]);
            cur[j] = c + prev[j].min(cur[j - 1]).min(prev[j - 1]);
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    (-prev[m] / (m as f32 * SUCCESS_DISTANCE)).exp()
}

/// Means over a split's episodes; SR, OSR, SPL and nDTW in percent.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub episodes: usize,
    #[serde(rename = "NE")]
    pub ne: f64,
    #[serde(rename = "OSR")]
    pub osr: f64,
    #[serde(rename = "SR")]
    pub sr: f64,
    #[serde(rename = "SPL")]
    pub spl: f64,
    pub path_length: f64,
    pub steps: f64,
    #[serde(rename = "nDTW")]
    pub ndtw: f64,
}

impl Summary {
    pub fn of<'a>(metrics: impl IntoIterator<Item = &'a EpisodeMetrics>) -> Summary {
        let mut s = Summary {
            episodes: 0,
            ne: 0.0,
            osr: 0.0,
            sr: 0.0,
            spl: 0.0,
            path_length: 0.0,
            steps: 0.0,
            ndtw: 0.0,
        };
        for m in metrics {
            s.episodes += 1;
            s.ne += m.ne as f64;
            s.osr += m.oracle_success as u8 as f64;
            s.sr += m.success as u8 as f64;
            s.spl += m.spl as f64;
            s.path_length += m.path_length as f64;
            s.steps += m.steps as f64;
            s.ndtw += m.ndtw as f64;
        }
        if s.episodes > 0 {
            let n = s.episodes as f64;
            s.ne /= n;
            s.osr *= 100.0 / n;
            s.sr *= 100.0 / n;
            s.spl *= 100.0 / n;
            s.path_length /= n;
            s.steps /= n;
            s.ndtw *= 100.0 / n;
        }
        s
    }
}
