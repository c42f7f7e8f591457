//! `pthink export`: a run's weights as the runtime's model directory (f16 and int8 for both
//! modules), with the int8-vs-f32 action agreement and SR measured on val_unseen.

use crate::data::{self, Driver};
use crate::error::{file_err, Result, TrainError};
use crate::eval;
use pthink_runtime::weights::io;
use pthink_runtime::{Agent, ModelDir, Module, Precision};
use pthink_sim::{Runner, Split};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ExportReport {
    pub source: PathBuf,
    pub out: PathBuf,
    /// Bytes of each file written.
    pub files: Vec<(String, u64)>,
    /// Decision points compared (expert trajectories of val_unseen, the same frames for both).
    pub compared: usize,
    /// Share of decision points where the int8 agent's first action equals the f32 agent's.
    pub first_action_agreement: f64,
    /// Share where the whole 3-action chunk agrees.
    pub chunk_agreement: f64,
    pub episodes: usize,
    pub sr_f32: f64,
    pub sr_int8: f64,
    pub spl_f32: f64,
    pub spl_int8: f64,
}

/// The model directory of a run: its final `model/`, else the latest `after_<stage>/`; or
/// `run` itself when it is an f32 model directory.
pub fn run_model_dir(run: &Path) -> Result<PathBuf> {
    if ModelDir::has(run, Precision::F32) {
        // A model directory itself (e.g. a run's after_pgpp/).
        return Ok(run.to_path_buf());
    }
    for d in ["model", "after_ppcf", "after_pgpp", "after_sapp"] {
        let p = run.join(d);
        if ModelDir::open(&p).is_ok() {
            return Ok(p);
        }
    }
    Err(TrainError::Invalid(format!(
        "{} holds no trained model yet (no model/ or after_<stage>/ directory)",
        run.display()
    )))
}

/// Writes `out` (config, tokenizer, f16 and int8 weights of both modules) from the f32 model
/// of `run`, and measures int8 against f32 on `episodes` val_unseen episodes.
pub fn export(run: &Path, out: &Path, episodes: usize) -> Result<ExportReport> {
    let src = run_model_dir(run)?;
    let (from, to) = (ModelDir::open(&src)?, ModelDir::create(out)?);
    let mut files = Vec::new();
    let size = |p: &Path| {
        std::fs::metadata(p)
            .map(|m| m.len())
            .map_err(|e| file_err(p, e))
    };
    for name in [ModelDir::CONFIG, ModelDir::TOKENIZER] {
        if from != to {
            to.write_raw(name, &from.read(name)?)?;
        }
        files.push((name.to_string(), size(&to.path().join(name))?));
    }
    let cfg = from.config()?;
    for (module, vcfg) in [(Module::Prm, &cfg.prm), (Module::PgVla, &cfg.pgvla)] {
        let p = from.weights_path(module, Precision::F32);
        let bytes = from.read_weights(module, Precision::F32)?;
        let store = io::deserialize(&p.display().to_string(), &bytes, false)?;
        for prec in [Precision::F16, Precision::Int8] {
            let b = pthink_runtime::weights::module_bytes(vcfg, &store, prec)?;
            to.write_weights(module, prec, &b)?;
            files.push((ModelDir::weights_name(module, prec), b.len() as u64));
        }
    }
    let f32_agent = Arc::new(Agent::load(&src, Precision::F32)?);
    let int8_agent = Arc::new(Agent::load(out, Precision::Int8)?);
    // Agreement on the same frames: both agents watch the expert's trajectories.
    let ds = eval::dataset(Split::ValUnseen, episodes)?;
    let mut runner = Runner::new(&ds, data::camera(f32_agent.image_size()));
    let (mut n, mut first, mut chunk) = (0usize, 0usize, 0usize);
    for ep in ds.episodes.iter().take(episodes) {
        let mut a = f32_agent.start(&ep.instruction_text)?;
        let mut b = int8_agent.start(&ep.instruction_text)?;
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
        let traj = data::rollout(
            &mut runner,
            ep,
            &f32_agent.tokenizer,
            cfg.chunk,
            cfg.chunk,
            200,
            Driver::Mixed {
                agent: &f32_agent,
                beta: 1.0,
                rng: &mut rng,
            },
        )?;
        for f in &traj.frames {
            let (w, h) = traj.frame_size;
            let x = a.step(f, w, h)?;
            let y = b.step(f, w, h)?;
            n += 1;
            first += (x.chunk[0].index == y.chunk[0].index) as usize;
            chunk += x
                .chunk
                .iter()
                .zip(&y.chunk)
                .all(|(p, q)| p.index == q.index) as usize;
        }
    }
    let e32 = eval::evaluate(&f32_agent, Split::ValUnseen, episodes, &mut |_| {})?;
    let e8 = eval::evaluate(&int8_agent, Split::ValUnseen, episodes, &mut |_| {})?;
    let nf = n.max(1) as f64;
    Ok(ExportReport {
        source: src,
        out: out.to_path_buf(),
        files,
        compared: n,
        first_action_agreement: 100.0 * first as f64 / nf,
        chunk_agreement: 100.0 * chunk as f64 / nf,
        episodes: e32.summary.episodes,
        sr_f32: e32.summary.sr,
        sr_int8: e8.summary.sr,
        spl_f32: e32.summary.spl,
        spl_int8: e8.summary.spl,
    })
}
