//! AdamW exactly as PyTorch's `torch.optim.AdamW` (decoupled weight decay, bias-corrected moments), with
//! its state saved in checkpoints: candle's AdamW keeps its step count private, so a resumed run could not
//! continue it.

use crate::error::{AtPath, FileError};
use candle_core::backprop::GradStore;
use candle_core::{Device, Result, Tensor, Var};
use std::collections::HashMap;
use std::path::Path;

/// The optimiser and its moments, one pair per trained variable (in the variables' order).
pub struct AdamW {
    lr: f64,
    weight_decay: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    t: usize,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl AdamW {
    /// Betas (0.9, 0.999), eps 1e-8, as PyTorch's defaults.
    pub fn new(vars: &[(String, Var)], lr: f64, weight_decay: f64) -> Result<AdamW> {
        let zeros = || {
            vars.iter()
                .map(|(_, v)| v.as_tensor().zeros_like())
                .collect::<Result<Vec<_>>>()
        };
        Ok(AdamW {
            lr,
            weight_decay,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            t: 0,
            m: zeros()?,
            v: zeros()?,
        })
    }

    /// One update of every variable that has a gradient.
    pub fn step(&mut self, vars: &[(String, Var)], grads: &GradStore) -> Result<()> {
        self.t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        for (i, (_, var)) in vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let m = ((&self.m[i] * b1)? + (g * (1.0 - b1))?)?;
            let v = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let theta = (var.as_tensor() * (1.0 - self.lr * self.weight_decay))?;
            let denom = ((&v / c2)?.sqrt()? + self.eps)?;
            let update = ((&m / c1)? / denom)?;
            var.set(&(theta - (update * self.lr)?)?)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(())
    }

    /// The moments under `adam_m.<name>` and `adam_v.<name>`.
    pub fn state(&self, vars: &[(String, Var)]) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (i, (name, _)) in vars.iter().enumerate() {
            out.push((format!("adam_m.{name}"), self.m[i].clone()));
            out.push((format!("adam_v.{name}"), self.v[i].clone()));
        }
        out
    }

    /// Takes the moments back from a checkpoint written after `step` updates.
    pub fn restore(&mut self, vars: &[(String, Var)], saved: &HashMap<String, Tensor>, step: usize) -> Result<()> {
        for (i, (name, _)) in vars.iter().enumerate() {
            let get = |k: String| {
                saved
                    .get(&k)
                    .cloned()
                    .ok_or_else(|| candle_core::Error::Msg(format!("lacks {k}")))
            };
            self.m[i] = get(format!("adam_m.{name}"))?;
            self.v[i] = get(format!("adam_v.{name}"))?;
        }
        self.t = step;
        Ok(())
    }
}

/// A safetensors file of f32 tensors with `json` under the metadata key `hevpr-train`.
pub fn serialize(tensors: &[(String, Tensor)], json: &str) -> Result<Vec<u8>> {
    let meta = HashMap::from([("hevpr-train".to_string(), json.to_string())]);
    crate::encoder::weights::serialize_f32(tensors, meta)
}

/// The tensors and the JSON of a file [`serialize`] wrote.
pub fn deserialize(path: &Path) -> std::result::Result<(HashMap<String, Tensor>, String), FileError> {
    let bytes = std::fs::read(path).at(path)?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| FileError::new(path, format!("not a training checkpoint: {e}")))?;
    let json = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get("hevpr-train"))
        .cloned()
        .ok_or_else(|| FileError::new(path, "not a training checkpoint (no hevpr-train metadata)"))?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).at(path)?;
    Ok((tensors, json))
}
