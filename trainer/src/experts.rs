//! The expert data on disk (`checkpoint/experts.bin`), so that a resumed run reads its expert
//! trajectories back instead of rolling the expert out and encoding every frame again (about
//! 10 minutes for 40,000 training episodes at `small`).
//!
//! Format (little-endian): the magic `PTEXPRT1`, a `u64` fingerprint of what made the data
//! ([`fingerprint`]: the training split, the camera, the chunk and, with frozen vision, the
//! tower's weights), a `u32` count, then per trajectory: `u32` episode index, `u32` decision
//! points T, `u32` actions executed A, `u32` chunk K, `u32` frame width and height (0 x 0 when
//! the frames were freed once the frozen tower's features stood for them); T `u32` decision
//! indices; T x K `u8` label actions; A `u8` actions (indices in `Action::ALL`); T frames of
//! width x height x 3 bytes; a `u8` 1 when the frozen tower's features follow (`u32` patches,
//! `u32` width, then T x patches x width f16), else 0 (then the frames must be there). The
//! instruction and the episode's names come from the training split. Progress labels live in
//! `labels.bin`.

use crate::data::Trajectory;
use crate::error::{file_err, Result};
use candle_core::{DType, Device, Tensor};
use pthink_runtime::Tokenizer;
use pthink_sim::{Action, Dataset};
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::Path;

const MAGIC: &[u8; 8] = b"PTEXPRT1";

/// FNV-1a, 64 bits: a hash that is the same on every platform and Rust version.
#[derive(Clone, Copy)]
pub struct Fnv(u64);

impl Default for Fnv {
    fn default() -> Fnv {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
}

impl Fnv {
    pub fn bytes(&mut self, b: &[u8]) -> &mut Fnv {
        for &x in b {
            self.0 ^= x as u64;
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
        self
    }

    pub fn u64(&mut self, v: u64) -> &mut Fnv {
        self.bytes(&v.to_le_bytes())
    }

    pub fn finish(&self) -> u64 {
        self.0
    }
}

/// The fingerprint of an expert data set: the training split's episodes (ids, scenes,
/// instructions), the chunk, the most decisions per episode, `probe` (the expert's trajectory
/// on one episode, made now: its frames, labels and actions change with the renderer, the
/// camera or the expert) and, when the data carries frozen-tower features, the tower's weights
/// (`tower`: each variable's name and values, in a fixed order).
pub fn fingerprint(
    train: &Dataset,
    probe: &Trajectory,
    chunk: usize,
    max_decisions: usize,
    tower: Option<&[(String, Tensor)]>,
) -> Result<u64> {
    let mut h = Fnv::default();
    h.u64(train.episodes.len() as u64)
        .u64(chunk as u64)
        .u64(max_decisions as u64)
        .u64(probe.frame_size.0 as u64)
        .u64(probe.frame_size.1 as u64);
    for f in &probe.frames {
        h.bytes(f);
    }
    for l in &probe.labels {
        for &a in l {
            h.u64(a as u64);
        }
    }
    for a in &probe.actions {
        h.u64(a.index() as u64);
    }
    for e in &train.episodes {
        h.u64(e.episode_id)
            .bytes(e.scene_id.as_bytes())
            .u64(0)
            .bytes(e.instruction_text.as_bytes())
            .u64(0);
    }
    match tower {
        None => {
            h.u64(0);
        }
        Some(vars) => {
            h.u64(vars.len() as u64);
            for (name, t) in vars {
                h.bytes(name.as_bytes()).u64(0);
                for v in t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()? {
                    h.bytes(&v.to_bits().to_le_bytes());
                }
            }
        }
    }
    Ok(h.finish())
}

/// Writes `trajs` (episode index, trajectory) with `fingerprint` to `path`, through a
/// temporary file renamed at the end, so that a killed write leaves no partial file.
pub fn write(path: &Path, fingerprint: u64, trajs: &[(usize, &Trajectory)]) -> Result<()> {
    let tmp = path.with_extension("bin.tmp");
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(|e| file_err(d, e))?;
    }
    let f = std::fs::File::create(&tmp).map_err(|e| file_err(&tmp, e))?;
    let mut w = BufWriter::with_capacity(1 << 20, f);
    let io = |e: std::io::Error| file_err(&tmp, e);
    let u32le = |w: &mut BufWriter<std::fs::File>, v: usize| -> Result<()> {
        let v = u32::try_from(v).map_err(|_| file_err(&tmp, format!("{v} does not fit a u32")))?;
        w.write_all(&v.to_le_bytes()).map_err(io)
    };
    w.write_all(MAGIC).map_err(io)?;
    w.write_all(&fingerprint.to_le_bytes()).map_err(io)?;
    u32le(&mut w, trajs.len())?;
    for &(i, t) in trajs {
        let k = t.labels.first().map_or(0, Vec::len);
        u32le(&mut w, i)?;
        u32le(&mut w, t.len())?;
        u32le(&mut w, t.actions.len())?;
        u32le(&mut w, k)?;
        let stored = if t.frames.is_empty() && t.features.is_some() {
            (0, 0)
        } else {
            t.frame_size
        };
        u32le(&mut w, stored.0)?;
        u32le(&mut w, stored.1)?;
        for &d in &t.decisions {
            u32le(&mut w, d)?;
        }
        for l in &t.labels {
            if l.len() != k {
                return Err(file_err(&tmp, format!("episode {i}: ragged labels")));
            }
            let b: Vec<u8> = l.iter().map(|&a| a as u8).collect();
            w.write_all(&b).map_err(io)?;
        }
        let b: Vec<u8> = t.actions.iter().map(|a| a.index() as u8).collect();
        w.write_all(&b).map_err(io)?;
        let frame_bytes = stored.0 * stored.1 * 3;
        if frame_bytes > 0 && t.frames.len() != t.len() {
            return Err(file_err(
                &tmp,
                format!(
                    "episode {i}: {} frames for {} decision points",
                    t.frames.len(),
                    t.len()
                ),
            ));
        }
        for f in &t.frames {
            if f.len() != frame_bytes {
                return Err(file_err(
                    &tmp,
                    format!("episode {i}: a frame of {} bytes", f.len()),
                ));
            }
            w.write_all(f).map_err(io)?;
        }
        match &t.features {
            None => w.write_all(&[0]).map_err(io)?,
            Some(feat) => {
                let (n, p, h) = feat.dims3()?;
                if n != t.len() {
                    return Err(file_err(
                        &tmp,
                        format!("episode {i}: features of {n} frames"),
                    ));
                }
                w.write_all(&[1]).map_err(io)?;
                u32le(&mut w, p)?;
                u32le(&mut w, h)?;
                let v = feat
                    .to_dtype(DType::F16)?
                    .flatten_all()?
                    .to_vec1::<half::f16>()?;
                let mut b = Vec::with_capacity(v.len() * 2);
                for x in v {
                    b.extend_from_slice(&x.to_bits().to_le_bytes());
                }
                w.write_all(&b).map_err(io)?;
            }
        }
    }
    w.flush().map_err(io)?;
    w.into_inner()
        .map_err(|e| file_err(&tmp, e.to_string()))?
        .sync_all()
        .map_err(io)?;
    std::fs::rename(&tmp, path).map_err(|e| file_err(path, e))
}

/// The fingerprint an expert data file was written with. A missing or damaged file is an
/// error that names it.
pub fn stored_fingerprint(path: &Path) -> Result<u64> {
    let f = std::fs::File::open(path).map_err(|e| file_err(path, e))?;
    let mut r = Reader {
        r: BufReader::new(f),
        at: 0,
        path,
    };
    if r.take(8)? != MAGIC {
        return Err(file_err(path, "not an expert data file (bad magic)"));
    }
    Ok(u64::from_le_bytes(r.take(8)?.try_into().expect("8 bytes")))
}

/// Puts the expert data file `src` at `dst`: a hard link where the file system allows one (no
/// copy of the gigabytes; a later [`write`] to `dst` replaces the link, never `src`), else a
/// copy through a temporary file.
pub fn link_or_copy(src: &Path, dst: &Path) -> Result<()> {
    if let Some(d) = dst.parent() {
        std::fs::create_dir_all(d).map_err(|e| file_err(d, e))?;
    }
    if std::fs::hard_link(src, dst).is_ok() {
        return Ok(());
    }
    let tmp = dst.with_extension("bin.tmp");
    std::fs::copy(src, &tmp).map_err(|e| file_err(src, e))?;
    std::fs::rename(&tmp, dst).map_err(|e| file_err(dst, e))
}

/// Reads the trajectories at `path` when its fingerprint is `fingerprint` (`Ok(None)` when
/// there is no file or it was made from other data); their instructions and names come from
/// `train`, tokenized by `tok`. A damaged file is an error that names it.
pub fn read(
    path: &Path,
    fingerprint: u64,
    train: &Dataset,
    tok: &Tokenizer,
) -> Result<Option<Vec<(usize, Trajectory)>>> {
    let f = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(file_err(path, e)),
    };
    let mut r = Reader {
        r: BufReader::with_capacity(1 << 20, f),
        at: 0,
        path,
    };
    if r.take(8)? != MAGIC {
        return Err(file_err(path, "not an expert data file (bad magic)"));
    }
    let fp = u64::from_le_bytes(r.take(8)?.try_into().expect("8 bytes"));
    if fp != fingerprint {
        return Ok(None);
    }
    let n = r.u32()?;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let (i, t, a, k, w, h) = (r.u32()?, r.u32()?, r.u32()?, r.u32()?, r.u32()?, r.u32()?);
        let e = train.episodes.get(i).ok_or_else(|| {
            file_err(
                path,
                format!(
                    "episode index {i} is outside the {} training episodes",
                    train.episodes.len()
                ),
            )
        })?;
        let decisions = (0..t).map(|_| r.u32()).collect::<Result<Vec<_>>>()?;
        let labels = (0..t)
            .map(|_| Ok(r.take(k)?.into_iter().map(usize::from).collect()))
            .collect::<Result<Vec<Vec<usize>>>>()?;
        let actions = r
            .take(a)?
            .into_iter()
            .map(|x| {
                Action::from_index(x as usize)
                    .ok_or_else(|| file_err(path, format!("episode {i}: action index {x}")))
            })
            .collect::<Result<Vec<_>>>()?;
        let frames = if w * h == 0 {
            Vec::new()
        } else {
            (0..t)
                .map(|_| r.take(w * h * 3))
                .collect::<Result<Vec<_>>>()?
        };
        let features = match r.take(1)?[0] {
            0 => None,
            1 => {
                let (p, d) = (r.u32()?, r.u32()?);
                let v: Vec<half::f16> = r
                    .take(t * p * d * 2)?
                    .chunks_exact(2)
                    .map(|c| half::f16::from_bits(u16::from_le_bytes([c[0], c[1]])))
                    .collect();
                Some(Tensor::from_vec(v, (t, p, d), &Device::Cpu)?)
            }
            x => return Err(file_err(path, format!("episode {i}: features flag {x}"))),
        };
        if t > 0 && frames.is_empty() && features.is_none() {
            return Err(file_err(
                path,
                format!("episode {i}: neither frames nor features"),
            ));
        }
        out.push((
            i,
            Trajectory {
                episode_id: e.episode_id,
                scene_id: e.scene_id.clone(),
                instruction_text: e.instruction_text.clone(),
                instruction: tok.encode(&e.instruction_text)?,
                frames,
                frame_size: (w, h),
                labels,
                decisions,
                actions,
                progress: vec![None; t],
                features,
                on_policy: false,
            },
        ));
    }
    let mut extra = [0u8; 1];
    if r.r.read(&mut extra).map_err(|e| file_err(path, e))? > 0 {
        return Err(file_err(path, "bytes after the last trajectory"));
    }
    Ok(Some(out))
}

struct Reader<'a> {
    r: BufReader<std::fs::File>,
    at: u64,
    path: &'a Path,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Result<Vec<u8>> {
        let mut b = vec![0u8; n];
        self.r
            .read_exact(&mut b)
            .map_err(|e| file_err(self.path, format!("truncated at byte {}: {e}", self.at)))?;
        self.at += n as u64;
        Ok(b)
    }

    fn u32(&mut self) -> Result<usize> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")) as usize)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{self, Driver};
    use pthink_sim::{DatasetConfig, Runner, Split};

    #[test]
    fn expert_data_round_trips_and_other_data_or_bad_files_are_refused() {
        let mut dc = DatasetConfig::default();
        dc.set_episodes(Split::Train, 3);
        let ds = Dataset::generate(Split::Train, &dc).unwrap();
        let tok =
            Tokenizer::word_level(ds.episodes.iter().map(|e| e.instruction_text.as_str())).unwrap();
        let mut runner = Runner::new(&ds, data::camera(16));
        let mut trajs: Vec<Trajectory> = ds
            .episodes
            .iter()
            .map(|e| data::rollout(&mut runner, e, &tok, 3, 3, 6, Driver::Expert).unwrap())
            .collect();
        // Features on two of the three (values that f16 holds exactly).
        for t in trajs.iter_mut().take(2) {
            let n = t.len() * 4 * 2;
            let v: Vec<f32> = (0..n).map(|i| i as f32 * 0.25 - 3.0).collect();
            t.features = Some(
                Tensor::from_vec(v, (t.len(), 4, 2), &Device::Cpu)
                    .unwrap()
                    .to_dtype(DType::F16)
                    .unwrap(),
            );
        }
        // The first one's frames freed, as a frozen-tower run does once features stand for them.
        trajs[0].drop_frames();
        assert!(trajs[0].frames.is_empty() && !trajs[0].is_empty());
        trajs[2].drop_frames();
        assert_eq!(
            trajs[2].frames.len(),
            trajs[2].len(),
            "no features: frames kept"
        );
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("checkpoint").join("experts.bin");
        let tower = vec![(
            "vision_tower.w".to_string(),
            Tensor::new(&[1f32, 2.0], &Device::Cpu).unwrap(),
        )];
        let fp = fingerprint(&ds, &trajs[0], 3, 6, Some(&tower)).unwrap();
        let refs: Vec<(usize, &Trajectory)> = trajs.iter().enumerate().rev().collect();
        write(&path, fp, &refs).unwrap();
        assert!(!path.with_extension("bin.tmp").exists());
        let back = read(&path, fp, &ds, &tok).unwrap().unwrap();
        assert_eq!(back.len(), 3);
        for (i, t) in back {
            let want = &trajs[i];
            assert_eq!(t.episode_id, want.episode_id);
            assert_eq!(t.instruction, want.instruction);
            assert_eq!(t.frames, want.frames);
            // Freed frames are stored as 0 x 0.
            let size_back = if i == 0 { (0, 0) } else { want.frame_size };
            assert_eq!(t.frame_size, size_back);
            assert_eq!(t.labels, want.labels);
            assert_eq!(t.decisions, want.decisions);
            assert_eq!(t.actions, want.actions);
            assert_eq!(t.progress, vec![None; want.len()]);
            let f32s = |t: &Option<Tensor>| {
                t.as_ref().map(|x| {
                    x.to_dtype(DType::F32)
                        .unwrap()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap()
                })
            };
            assert_eq!(f32s(&t.features), f32s(&want.features), "episode {i}");
        }
        // Frames gone without features to stand for them: refused, naming the episode.
        let mut bare = trajs[2].clone();
        bare.frames.clear();
        let e = write(&dir.path().join("bare.bin"), fp, &[(2, &bare)])
            .unwrap_err()
            .to_string();
        assert!(e.contains("episode 2") && e.contains("0 frames"), "{e}");
        // Other data: another tower, no tower, another probe, fewer decisions.
        let other = vec![(
            "vision_tower.w".to_string(),
            Tensor::new(&[1f32, 2.5], &Device::Cpu).unwrap(),
        )];
        for f in [
            fingerprint(&ds, &trajs[0], 3, 6, Some(&other)).unwrap(),
            fingerprint(&ds, &trajs[0], 3, 6, None).unwrap(),
            fingerprint(&ds, &trajs[1], 3, 6, Some(&tower)).unwrap(),
            fingerprint(&ds, &trajs[0], 3, 5, Some(&tower)).unwrap(),
        ] {
            assert_ne!(f, fp);
            assert!(read(&path, f, &ds, &tok).unwrap().is_none());
        }
        assert!(read(&dir.path().join("none.bin"), fp, &ds, &tok)
            .unwrap()
            .is_none());
        // A truncated file, trailing bytes, another kind of file: errors that name it.
        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.path().join("cut.bin");
        std::fs::write(&cut, &bytes[..bytes.len() - 3]).unwrap();
        let e = read(&cut, fp, &ds, &tok).unwrap_err().to_string();
        assert!(e.contains("cut.bin") && e.contains("truncated"), "{e}");
        let mut long = bytes.clone();
        long.push(7);
        std::fs::write(&cut, &long).unwrap();
        let e = read(&cut, fp, &ds, &tok).unwrap_err().to_string();
        assert!(e.contains("after the last trajectory"), "{e}");
        std::fs::write(&cut, b"PTLABEL1xxxxxxxx").unwrap();
        let e = read(&cut, fp, &ds, &tok).unwrap_err().to_string();
        assert!(e.contains("bad magic"), "{e}");
    }
}
