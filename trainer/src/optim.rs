//! AdamW with decoupled weight decay and global-norm clipping, whose state can be saved and
//! restored (a resumed run must end with the same parameters as an uninterrupted one).

use crate::error::{file_err, Result};
use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use std::collections::HashMap;
use std::path::Path;

pub struct AdamW {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub t: usize,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

/// What one step did.
#[derive(Clone, Copy, Debug, Default)]
pub struct StepInfo {
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Variables that received no gradient.
    pub missing: usize,
}

impl AdamW {
    pub fn new(vars: Vec<(String, Var)>) -> Result<AdamW> {
        let m = vars
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<candle_core::Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(AdamW {
            vars,
            m,
            v,
            t: 0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        })
    }

    /// One update with learning rate `lr`; gradients are clipped to global norm `clip`.
    pub fn step(&mut self, grads: &GradStore, lr: f64, wd: f64, clip: f64) -> Result<StepInfo> {
        let mut sq = 0f64;
        let mut missing = 0;
        let gs: Vec<Option<Tensor>> = self
            .vars
            .iter()
            .map(|(_, v)| grads.get(v.as_tensor()).cloned())
            .collect();
        for g in &gs {
            match g {
                Some(g) => sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64,
                None => missing += 1,
            }
        }
        let norm = sq.sqrt();
        let scale = if clip > 0.0 && norm > clip {
            clip / norm
        } else {
            1.0
        };
        if !norm.is_finite() {
            return Err(crate::TrainError::Invalid(format!(
                "gradient norm is {norm} at optimiser step {}: training diverged (lower the learning rate)",
                self.t + 1
            )));
        }
        self.t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        for (i, g) in gs.into_iter().enumerate() {
            let Some(g) = g else { continue };
            let g = (g * scale)?;
            self.m[i] = ((&self.m[i] * b1)? + (&g * (1.0 - b1))?)?;
            self.v[i] = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let mh = (&self.m[i] / c1)?;
            let vh = (&self.v[i] / c2)?;
            let var = &self.vars[i].1;
            let upd = (mh / (vh.sqrt()? + self.eps)?)?;
            let w = ((var.as_tensor() * (1.0 - lr * wd))? - (upd * lr)?)?;
            var.set(&w)?;
        }
        Ok(StepInfo {
            grad_norm: norm,
            missing,
        })
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let mut map = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            map.insert(format!("m.{name}"), self.m[i].clone());
            map.insert(format!("v.{name}"), self.v[i].clone());
        }
        candle_core::safetensors::save(&map, path).map_err(|e| file_err(path, e))
    }

    pub fn load(&mut self, path: &Path, t: usize) -> Result<()> {
        let map = candle_core::safetensors::load(path, &candle_core::Device::Cpu)
            .map_err(|e| file_err(path, e))?;
        for (i, (name, var)) in self.vars.iter().enumerate() {
            for (key, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let t = map
                    .get(&format!("{key}.{name}"))
                    .ok_or_else(|| file_err(path, format!("tensor `{key}.{name}` is missing")))?;
                if t.dims() != var.as_tensor().dims() {
                    return Err(file_err(
                        path,
                        format!("tensor `{key}.{name}` has shape {:?}", t.dims()),
                    ));
                }
                *slot = t.clone();
            }
        }
        self.t = t;
        Ok(())
    }
}
