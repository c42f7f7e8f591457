//! Reading and writing split directories (feature `fs`):
//! `DIR/{split}/{split}.json.gz`, `DIR/{split}/{split}_gt.json.gz`, `DIR/scenes/*.json.gz`.

use crate::episode::{Dataset, Split};
use crate::format::{decode_split, encode_scene, encode_split};
use crate::SimError;
use std::path::{Path, PathBuf};

fn io_err(path: &Path, e: std::io::Error) -> SimError {
    SimError::File {
        file: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Paths of a split's files under `dir`.
pub fn split_files(dir: &Path, split: Split) -> (PathBuf, PathBuf) {
    let d = dir.join(split.name());
    (
        d.join(format!("{}.json.gz", split.name())),
        d.join(format!("{}_gt.json.gz", split.name())),
    )
}

/// Writes a split and its scenes under `dir`; returns the files written.
pub fn write_split(dir: &Path, dataset: &Dataset) -> Result<Vec<PathBuf>, SimError> {
    let (eps, gt) = split_files(dir, dataset.split);
    let parent = eps.parent().unwrap_or(dir);
    std::fs::create_dir_all(parent).map_err(|e| io_err(parent, e))?;
    std::fs::create_dir_all(dir.join("scenes")).map_err(|e| io_err(dir, e))?;
    let (eb, gb) = encode_split(dataset)?;
    let mut written = Vec::new();
    for (path, bytes) in [(eps, eb), (gt, gb)] {
        write_atomic(&path, &bytes)?;
        written.push(path);
    }
    for (id, house) in &dataset.scenes {
        let path = dir.join(id);
        write_atomic(&path, &encode_scene(house)?)?;
        written.push(path);
    }
    Ok(written)
}

/// Writes through a temporary file and a rename, so that a crash never leaves a half file.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), SimError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| io_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io_err(path, e))
}

/// Loads a split written by [`write_split`] (or any directory in that layout).
pub fn load_split(dir: &Path, split: Split) -> Result<Dataset, SimError> {
    let (eps, gt) = split_files(dir, split);
    let eb = std::fs::read(&eps).map_err(|e| io_err(&eps, e))?;
    let gb = std::fs::read(&gt).map_err(|e| io_err(&gt, e))?;
    let (en, gn) = (eps.display().to_string(), gt.display().to_string());
    decode_split(split, (&en, &eb), (&gn, &gb), |scene_id| {
        let rel = Path::new(scene_id);
        if rel.is_absolute()
            || rel
                .components()
                .any(|c| matches!(c, std::path::Component::ParentDir))
        {
            return Err(SimError::File {
                file: en.clone(),
                message: format!(
                    "scene_id `{scene_id}` must be a relative path inside the data directory"
                ),
            });
        }
        let path = dir.join(rel);
        let bytes = std::fs::read(&path).map_err(|e| io_err(&path, e))?;
        Ok((path.display().to_string(), bytes))
    })
}
