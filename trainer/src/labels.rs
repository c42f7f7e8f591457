//! Stage 2's progress labels of the expert trajectories on disk (`checkpoint/labels.bin`), so
//! that a resumed run does not pay the frozen PRM's labelling passes again.
//!
//! The frozen PRM does not change during stage 2, so a label once computed stays right for the
//! whole stage. Format (little-endian): the magic `PTLABEL2`, a `u64` fingerprint of what made
//! the labels (the expert data, the frozen PRM's weights, the progress settings: two runs on
//! one split with one PRM can share them), a `u32` count of trajectories, then for each, in index order, a `u32` count of decision points and one entry per point: a
//! `u16` code, `0xFFFF` for no label yet, `0xFFFE` for explicit tokens (a `u16` count, then the
//! `u32` ids), else the length k of the label as a prefix of the instruction (prefix decoding's
//! labels always are one, so most points cost two bytes). Files of the first format
//! (`PTLABEL1`, the same without the fingerprint) are still read.

use crate::data::Trajectory;
use crate::error::{file_err, Result};
use std::path::Path;

const MAGIC: &[u8; 8] = b"PTLABEL2";
const MAGIC_V1: &[u8; 8] = b"PTLABEL1";
const NONE: u16 = 0xFFFF;
const TOKENS: u16 = 0xFFFE;

/// The labels of `trajs` (in order), made as `fingerprint` says, as bytes.
pub fn encode<'a>(
    fingerprint: u64,
    trajs: impl ExactSizeIterator<Item = &'a Trajectory>,
) -> Vec<u8> {
    let mut out = MAGIC.to_vec();
    out.extend_from_slice(&fingerprint.to_le_bytes());
    out.extend_from_slice(&(trajs.len() as u32).to_le_bytes());
    for t in trajs {
        out.extend_from_slice(&(t.progress.len() as u32).to_le_bytes());
        for p in &t.progress {
            match p {
                None => out.extend_from_slice(&NONE.to_le_bytes()),
                Some(p) if p.len() < TOKENS as usize && t.instruction.starts_with(p) => {
                    out.extend_from_slice(&(p.len() as u16).to_le_bytes())
                }
                Some(p) => {
                    out.extend_from_slice(&TOKENS.to_le_bytes());
                    out.extend_from_slice(&(p.len().min(u16::MAX as usize) as u16).to_le_bytes());
                    for &id in p.iter().take(u16::MAX as usize) {
                        out.extend_from_slice(&id.to_le_bytes());
                    }
                }
            }
        }
    }
    out
}

/// The fingerprint the labels in `bytes` (read from `path`) were written with; `None` for a
/// file of the first format, which has none.
pub fn fingerprint(path: &Path, bytes: &[u8]) -> Result<Option<u64>> {
    let mut r = Reader { bytes, at: 0, path };
    match r.take(8)? {
        m if m == MAGIC => Ok(Some(u64::from_le_bytes(
            r.take(8)?.try_into().expect("8 bytes"),
        ))),
        m if m == MAGIC_V1 => Ok(None),
        _ => Err(file_err(path, "not a labels file (bad magic)")),
    }
}

/// Applies the labels in `bytes` (read from `path`, named in errors) to `trajs`, which must be
/// the same trajectories in the same order. Returns the number of labelled points.
pub fn decode_into(path: &Path, bytes: &[u8], trajs: &mut [&mut Trajectory]) -> Result<usize> {
    let mut r = Reader { bytes, at: 0, path };
    let head = if fingerprint(path, bytes)?.is_some() {
        16
    } else {
        8
    };
    r.take(head)?;
    let n = r.u32()? as usize;
    if n != trajs.len() {
        return Err(file_err(
            path,
            format!(
                "holds labels of {n} trajectories, the run has {}",
                trajs.len()
            ),
        ));
    }
    let mut labelled = 0;
    for (i, t) in trajs.iter_mut().enumerate() {
        let points = r.u32()? as usize;
        if points != t.progress.len() {
            return Err(file_err(
                path,
                format!(
                    "trajectory {i}: {points} decision points in the file, {} in the run",
                    t.progress.len()
                ),
            ));
        }
        for p in 0..points {
            let code = r.u16()?;
            let label = match code {
                NONE => None,
                TOKENS => {
                    let len = r.u16()? as usize;
                    let mut ids = Vec::with_capacity(len);
                    for _ in 0..len {
                        ids.push(r.u32()?);
                    }
                    Some(ids)
                }
                k if (k as usize) <= t.instruction.len() => {
                    Some(t.instruction[..k as usize].to_vec())
                }
                k => {
                    return Err(file_err(
                        path,
                        format!(
                        "trajectory {i}, point {p}: prefix of {k} tokens, the instruction has {}",
                        t.instruction.len()
                    ),
                    ))
                }
            };
            labelled += usize::from(label.is_some());
            t.progress[p] = label;
        }
    }
    if r.at != bytes.len() {
        return Err(file_err(
            path,
            format!("{} bytes after the last label", bytes.len() - r.at),
        ));
    }
    Ok(labelled)
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
    path: &'a Path,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self.at + n;
        if end > self.bytes.len() {
            return Err(file_err(
                self.path,
                format!("truncated at byte {} of {}", self.at, self.bytes.len()),
            ));
        }
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }

    fn u16(&mut self) -> Result<u16> {
        Ok(u16::from_le_bytes(
            self.take(2)?.try_into().expect("2 bytes"),
        ))
    }

    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn traj(instruction: Vec<u32>, progress: Vec<Option<Vec<u32>>>) -> Trajectory {
        Trajectory {
            episode_id: 0,
            scene_id: String::new(),
            instruction_text: String::new(),
            instruction,
            frames: vec![Vec::new(); progress.len()],
            frame_size: (1, 1),
            labels: Vec::new(),
            decisions: (0..progress.len()).collect(),
            actions: Vec::new(),
            progress,
            features: None,
            on_policy: false,
        }
    }

    #[test]
    fn labels_round_trip_and_bad_files_are_refused_by_name() {
        let a = traj(
            vec![5, 6, 7],
            vec![Some(vec![]), Some(vec![5, 6]), None, Some(vec![9, 9])],
        );
        let b = traj(vec![1], vec![Some(vec![1])]);
        let bytes = encode(42, [&a, &b].into_iter());
        // Prefix labels take two bytes; the one that is not a prefix is spelled out.
        assert_eq!(bytes.len(), 16 + 4 + (4 + 2 * 4 + 2 + 8) + (4 + 2));
        let path = Path::new("run/checkpoint/labels.bin");
        assert_eq!(fingerprint(path, &bytes).unwrap(), Some(42));
        // A file of the first format (no fingerprint) reads the same.
        let mut v1 = MAGIC_V1.to_vec();
        v1.extend_from_slice(&bytes[16..]);
        assert_eq!(fingerprint(path, &v1).unwrap(), None);
        let mut a1 = traj(a.instruction.clone(), vec![None; 4]);
        let mut b1 = traj(b.instruction.clone(), vec![None]);
        assert_eq!(decode_into(path, &v1, &mut [&mut a1, &mut b1]).unwrap(), 4);
        assert_eq!(a1.progress, a.progress);
        let e = fingerprint(path, b"PTLABELX12345678").unwrap_err();
        assert!(e.to_string().contains("bad magic"), "{e}");
        let (mut a2, mut b2) = (
            traj(a.instruction.clone(), vec![None; 4]),
            traj(b.instruction.clone(), vec![None]),
        );
        let n = decode_into(path, &bytes, &mut [&mut a2, &mut b2]).unwrap();
        assert_eq!(n, 4);
        assert_eq!(a2.progress, a.progress);
        assert_eq!(b2.progress, b.progress);
        // Another run's trajectories, a truncated file, trailing bytes.
        let e = decode_into(path, &bytes, &mut [&mut a2]).unwrap_err();
        assert!(e.to_string().contains("labels.bin") && e.to_string().contains("2 trajectories"));
        let e = decode_into(path, &bytes[..bytes.len() - 1], &mut [&mut a2, &mut b2]);
        assert!(e.unwrap_err().to_string().contains("truncated"));
        let mut long = bytes.clone();
        long.push(0);
        let e = decode_into(path, &long, &mut [&mut a2, &mut b2]);
        assert!(e.unwrap_err().to_string().contains("1 bytes after"));
        let mut short = traj(vec![], vec![None; 4]);
        let e = decode_into(path, &bytes, &mut [&mut short, &mut b2]).unwrap_err();
        assert!(e.to_string().contains("prefix of 2 tokens"), "{e}");
    }
}
