//! PNG plots (plotters, bitmap backend, an embedded-free font loaded from the system):
//! loss curves per stage from a run's `log.jsonl`, k_hat over an episode against the
//! ground-truth progress, and SR by instruction-length / path-length buckets for variants.

use crate::error::{file_err, Result, TrainError};
use crate::eval::{Alignment, EvalReport};
use plotters::prelude::*;
use std::path::Path;

const FONT_PATHS: [&str; 4] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
];

/// Registers a system sans-serif font with plotters (once).
fn font() -> Result<()> {
    static DONE: std::sync::OnceLock<std::result::Result<(), String>> = std::sync::OnceLock::new();
    DONE.get_or_init(|| {
        for p in FONT_PATHS {
            if let Ok(b) = std::fs::read(p) {
                let b: &'static [u8] = Box::leak(b.into_boxed_slice());
                return plotters::style::register_font("sans-serif", FontStyle::Normal, b)
                    .map_err(|_| format!("{p}: not a usable font"));
            }
        }
        Err(format!(
            "no font found for the plots (looked for {})",
            FONT_PATHS.join(", ")
        ))
    })
    .clone()
    .map_err(TrainError::Invalid)
}

fn perr(p: &Path, e: impl std::fmt::Display) -> TrainError {
    file_err(p, format!("plotting: {e}"))
}

/// A line chart of several named series.
pub fn lines(
    path: &Path,
    title: &str,
    xlabel: &str,
    ylabel: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<()> {
    font()?;
    let pts: Vec<&(f64, f64)> = series.iter().flat_map(|s| s.1.iter()).collect();
    if pts.is_empty() {
        return Err(TrainError::Invalid(format!(
            "{}: nothing to plot",
            path.display()
        )));
    }
    let (x0, x1) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.0), a.1.max(p.0)));
    let (y0, y1) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.1), a.1.max(p.1)));
    let pad = ((y1 - y0) * 0.05).max(1e-3);
    let (w, h) = (800u32, 480u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| perr(path, e))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1.max(x0 + 1e-9), (y0 - pad)..(y1 + pad))
            .map_err(|e| perr(path, e))?;
        chart
            .configure_mesh()
            .x_desc(xlabel)
            .y_desc(ylabel)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(|e| perr(path, e))?;
        for (i, (name, s)) in series.iter().enumerate() {
            let c = Palette99::pick(i).to_rgba();
            chart
                .draw_series(LineSeries::new(s.iter().copied(), c.stroke_width(2)))
                .map_err(|e| perr(path, e))?
                .label(name.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(|e| perr(path, e))?;
        root.present().map_err(|e| perr(path, e))?;
    }
    let png = pthink_sim::map::encode_png(w, h, &buf)?;
    std::fs::write(path, png).map_err(|e| file_err(path, e))
}

/// Loss curves of a run, one PNG per stage (`loss_<stage>.png`, smoothed over 20 steps).
pub fn loss_curves(run: &Path, out: &Path) -> Result<Vec<std::path::PathBuf>> {
    let p = run.join("log.jsonl");
    let text = std::fs::read_to_string(&p).map_err(|e| file_err(&p, e))?;
    let mut by: std::collections::BTreeMap<String, Vec<(f64, f64)>> = Default::default();
    for (i, line) in text.lines().enumerate() {
        let v: serde_json::Value =
            serde_json::from_str(line).map_err(|e| file_err(&p, format!("line {}: {e}", i + 1)))?;
        if let (Some(s), Some(step), Some(loss)) =
            (v["stage"].as_str(), v["step"].as_f64(), v["loss"].as_f64())
        {
            by.entry(s.to_string()).or_default().push((step, loss));
        }
    }
    std::fs::create_dir_all(out).map_err(|e| file_err(out, e))?;
    let mut files = Vec::new();
    for (stage, pts) in by {
        let smooth: Vec<(f64, f64)> = (0..pts.len())
            .map(|i| {
                let a = i.saturating_sub(19);
                let w = &pts[a..=i];
                (
                    pts[i].0,
                    w.iter().map(|p| p.1).sum::<f64>() / w.len() as f64,
                )
            })
            .collect();
        let f = out.join(format!("loss_{stage}.png"));
        lines(
            &f,
            &format!("{stage}: training loss"),
            "step",
            "loss (mean of 20 steps)",
            &[("loss".into(), smooth)],
        )?;
        files.push(f);
    }
    Ok(files)
}

/// k_hat against the ground-truth completed prefix over the first few episodes.
pub fn progress_curve(a: &Alignment, path: &Path) -> Result<()> {
    let mut series = Vec::new();
    for (i, ep) in a.examples.iter().enumerate() {
        let kh = ep.iter().map(|(t, k, _)| (*t as f64, *k as f64)).collect();
        let kt = ep.iter().map(|(t, _, k)| (*t as f64, *k)).collect();
        series.push((format!("episode {}: k_hat (PRM)", i + 1), kh));
        series.push((format!("episode {}: k_true (sim)", i + 1), kt));
    }
    lines(
        path,
        &format!("PRM progress over {} val_unseen episodes", a.examples.len()),
        "decision point",
        "instruction tokens done",
        &series,
    )
}

/// SR by bucket for each named report: buckets of instruction words and of geodesic length.
pub fn granularity(
    reports: &[(String, EvalReport)],
    out: &Path,
) -> Result<Vec<std::path::PathBuf>> {
    let mut files = Vec::new();
    for (what, key) in [("instruction words", 0), ("path length (m)", 1)] {
        let mut series = Vec::new();
        for (name, r) in reports {
            let val = |e: &crate::eval::EpisodeResult| {
                if key == 0 {
                    e.instruction_words as f64
                } else {
                    e.geodesic_distance as f64
                }
            };
            let mut v: Vec<f64> = r.episodes.iter().map(val).collect();
            v.sort_by(f64::total_cmp);
            if v.is_empty() {
                continue;
            }
            // Quartile buckets of this split.
            let edges: Vec<f64> = (1..4).map(|q| v[q * v.len() / 4]).collect();
            let bucket = |x: f64| edges.iter().filter(|&&e| x >= e).count();
            let mut s = [(0.0, 0.0); 4];
            for e in &r.episodes {
                let b = bucket(val(e));
                s[b].0 += e.success as u8 as f64;
                s[b].1 += 1.0;
            }
            let pts = (0..4)
                .filter(|&b| s[b].1 > 0.0)
                .map(|b| ((b + 1) as f64, 100.0 * s[b].0 / s[b].1))
                .collect();
            series.push((name.clone(), pts));
        }
        let f = out.join(if key == 0 {
            "sr_by_instruction_length.png"
        } else {
            "sr_by_path_length.png"
        });
        lines(
            &f,
            &format!("SR by {what} (quartile buckets)"),
            &format!("{what} quartile"),
            "SR (%)",
            &series,
        )?;
        files.push(f);
    }
    Ok(files)
}
