//! What the commands share: data-set arguments, progress bars, the bundled model, sizes.

pub(crate) mod bench;
pub(crate) mod demo;
pub(crate) mod eval;
pub(crate) mod model;
pub(crate) mod serve;
pub(crate) mod sim;
pub(crate) mod train;

use crate::DataArgs;
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use pthink_runtime::ModelDir;
use pthink_sim::{Dataset, DatasetConfig, Split};
use std::path::{Path, PathBuf};

pub(crate) fn config(data: &DataArgs) -> DatasetConfig {
    let mut cfg = DatasetConfig {
        seed: data.seed,
        ..DatasetConfig::default()
    };
    if let Some(n) = data.train_houses {
        cfg.train_houses = n;
    }
    if let Some(n) = data.unseen_houses {
        cfg.unseen_houses = n;
    }
    cfg
}

/// The split from `--data`, or generated in memory (only the first `at_least` episodes when
/// that is all that is needed).
pub(crate) fn dataset(split: Split, data: &DataArgs, at_least: Option<usize>) -> Result<Dataset> {
    if let Some(dir) = &data.data {
        return pthink_sim::fs::load_split(dir, split)
            .with_context(|| format!("loading split {split} from {}", dir.display()));
    }
    let mut cfg = config(data);
    if let Some(n) = at_least {
        cfg.set_episodes(split, n.min(cfg.episodes(split)).max(1));
    }
    Ok(Dataset::generate(split, &cfg)?)
}

pub(crate) fn spinner(msg: &str) -> ProgressBar {
    let bar = ProgressBar::new_spinner();
    bar.set_message(msg.to_string());
    bar.enable_steady_tick(std::time::Duration::from_millis(120));
    bar
}

/// A bar of `len` units drawn with `template` (indicatif's syntax; `{bar:30}` is the bar).
pub(crate) fn bar(len: usize, template: &str) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    bar.set_style(
        ProgressStyle::with_template(template)
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar
}

pub(crate) fn progress(n: usize, msg: &str) -> ProgressBar {
    let bar = bar(
        n,
        "{msg} [{bar:30}] {pos}/{len} episodes, {elapsed} (eta {eta})",
    );
    bar.set_message(msg.to_string());
    bar
}

/// The bundled trained model, found next to the working directory or the executable.
pub(crate) fn bundled_model() -> Option<PathBuf> {
    let mut c = vec![PathBuf::from(BUNDLED_MODEL)];
    if let Ok(exe) = std::env::current_exe() {
        for a in exe.ancestors().skip(1).take(4) {
            c.push(a.join(BUNDLED_MODEL));
        }
    }
    c.push(Path::new(env!("CARGO_MANIFEST_DIR")).join(BUNDLED_MODEL));
    c.into_iter().find(|p| ModelDir::open(p).is_ok())
}

pub(crate) fn human(n: usize) -> String {
    match n {
        n if n >= 1_000_000_000 => format!("{:.2}B", n as f64 / 1e9),
        n if n >= 1_000_000 => format!("{:.2}M", n as f64 / 1e6),
        n if n >= 1_000 => format!("{:.1}K", n as f64 / 1e3),
        n => n.to_string(),
    }
}

pub(crate) fn bytes_h(n: usize) -> String {
    match n {
        n if n >= 1 << 30 => format!("{:.2} GiB", n as f64 / (1u64 << 30) as f64),
        n if n >= 1 << 20 => format!("{:.1} MiB", n as f64 / (1u64 << 20) as f64),
        n => format!("{:.1} KiB", n as f64 / 1024.0),
    }
}

/// Default model directory: the bundled agent.
pub(crate) const BUNDLED_MODEL: &str = "models/small";
