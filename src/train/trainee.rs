//! The trained variables and what is done with them outside the loop: the cached view sets they read,
//! validation on the holdout's views, and checkpoints.

use super::cache::Cache;
use super::optim::{self, AdamW};
use super::views::Place;
use super::{BranchChoice, StepLog, TrainError, ValLog};
use crate::encoder::{Branches, Config, Precision};
use crate::error::{AtPath, FileProblem};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// The trained variables, in name order, and the branches built over them.
pub struct Trainee {
    pub branches: Branches,
    pub vars: Vec<(String, Var)>,
}

fn trained(name: &str, choice: BranchChoice) -> bool {
    let branch = if name.starts_with("branches.he.") {
        choice.he()
    } else if name.starts_with("branches.vpr.") {
        choice.vpr()
    } else {
        false
    };
    branch && !name.contains(".norm_a.")
}

impl Trainee {
    /// Variables for the tensors `choice` trains (adapters and heads; never LN_a or the backbone); the
    /// rest of `tensors` stays constant.
    pub fn new(cfg: &Config, tensors: &HashMap<String, Tensor>, choice: BranchChoice) -> candle_core::Result<Trainee> {
        let mut map = HashMap::new();
        let mut vars = Vec::new();
        for (name, t) in tensors {
            if trained(name, choice) {
                let v = Var::from_tensor(&t.to_dtype(DType::F32)?)?;
                map.insert(name.clone(), v.as_tensor().clone());
                vars.push((name.clone(), v));
            } else if name.starts_with("branches.") || name.starts_with("backbone.norm.") {
                map.insert(name.clone(), t.clone());
            }
        }
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let branches = Branches::new(
            cfg,
            VarBuilder::from_tensors(map, DType::F32, &Device::Cpu),
            Precision::F32,
        )?;
        Ok(Trainee { branches, vars })
    }
}

/// Whether the two branches' LN_a are the same, so one cached stream serves both.
pub(super) fn same_norm_a(cfg: &Config, t: &HashMap<String, Tensor>) -> candle_core::Result<bool> {
    for i in 0..cfg.depth {
        for p in ["weight", "bias"] {
            let a = &t[&format!("branches.he.blocks.{i}.norm_a.{p}")];
            let b = &t[&format!("branches.vpr.blocks.{i}.norm_a.{p}")];
            if a.sub(b)?.abs()?.max_all()?.to_scalar::<f32>()? != 0.0 {
                return Ok(false);
            }
        }
    }
    Ok(true)
}

/// A set of places and their cached views.
pub(super) struct ViewSet {
    pub(super) places: Vec<Place>,
    /// Views per place; view v of place p is record p * per_place + v (v = 0 is the tile).
    pub(super) per_place: usize,
    pub(super) cache: Cache,
}

impl ViewSet {
    pub(super) fn view(&self, place: usize, v: usize) -> usize {
        place * self.per_place + v
    }
}

/// One descriptor per view.
type Rows = Vec<Vec<f32>>;

/// Descriptors of every view of a set, without gradients.
fn describe(
    t: &Trainee,
    set: &ViewSet,
    streams: (usize, usize),
    he: bool,
    vpr: bool,
) -> candle_core::Result<(Rows, Rows)> {
    let n = set.cache.len();
    let (mut h, mut p) = (Vec::new(), Vec::new());
    for start in (0..n).step_by(32) {
        let idx: Vec<usize> = (start..(start + 32).min(n)).collect();
        if he {
            let x = set.cache.inputs(&idx, streams.0, &Device::Cpu)?;
            h.extend(t.branches.height(&x, None)?.detach().to_vec2::<f32>()?);
        }
        if vpr {
            let x = set.cache.inputs(&idx, streams.1, &Device::Cpu)?;
            p.extend(t.branches.place(&x, None)?.detach().to_vec2::<f32>()?);
        }
    }
    Ok((h, p))
}

/// Validation on the holdout's cached views: each photo against every tile.
pub(super) fn validate(
    t: &Trainee,
    set: &ViewSet,
    streams: (usize, usize),
    choice: BranchChoice,
    step: usize,
) -> candle_core::Result<ValLog> {
    let (h, p) = describe(t, set, streams, choice.he(), choice.vpr())?;
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    let tiles: Vec<usize> = (0..set.places.len()).map(|i| set.view(i, 0)).collect();
    let (mut place_ok, mut height_ok, mut n) = (0usize, 0usize, 0usize);
    for (pi, place) in set.places.iter().enumerate() {
        for v in 1..set.per_place {
            let q = set.view(pi, v);
            n += 1;
            let best = |d: &[Vec<f32>]| {
                (0..tiles.len())
                    .max_by(|&a, &b| dot(&d[q], &d[tiles[a]]).total_cmp(&dot(&d[q], &d[tiles[b]])))
                    .unwrap_or(0)
            };
            if !p.is_empty() {
                let b = &set.places[best(&p)];
                if (b.x.0 - place.x.0).hypot(b.y.0 - place.y.0) <= 100.0 {
                    place_ok += 1;
                }
            }
            if !h.is_empty() && set.places[best(&h)].level == place.level {
                height_ok += 1;
            }
        }
    }
    let frac = |k: usize| k as f64 / n.max(1) as f64;
    Ok(ValLog {
        step,
        place_r1_100m: (!p.is_empty()).then(|| frac(place_ok)),
        height_r1_level: (!h.is_empty()).then(|| frac(height_ok)),
    })
}

pub(super) const CHECKPOINT: &str = "checkpoint.safetensors";

/// The checkpoint's own record: where the run stands.
#[derive(Debug, Serialize, Deserialize)]
pub(super) struct CheckpointMeta {
    pub(super) step: usize,
    pub(super) fingerprint: serde_json::Value,
    pub(super) history: Vec<StepLog>,
    pub(super) validation: Vec<ValLog>,
    pub(super) batch_places: Vec<usize>,
}

pub(super) fn save_checkpoint(path: &Path, t: &Trainee, opt: &AdamW, meta: &CheckpointMeta) -> Result<(), TrainError> {
    let mut tensors: Vec<(String, Tensor)> = t
        .vars
        .iter()
        .map(|(n, v)| (format!("var.{n}"), v.as_tensor().clone()))
        .collect();
    tensors.extend(opt.state(&t.vars));
    let json = serde_json::to_string(meta).expect("json");
    let bytes = optim::serialize(&tensors, &json).at(path)?;
    crate::staging::write_atomic(path, &bytes)?;
    Ok(())
}

pub(super) fn load_checkpoint(path: &Path, t: &Trainee, opt: &mut AdamW) -> Result<CheckpointMeta, TrainError> {
    let (tensors, json) = optim::deserialize(path)?;
    let meta: CheckpointMeta =
        serde_json::from_str(&json).map_err(|e| TrainError::file(path, format!("not a training checkpoint: {e}")))?;
    for (name, v) in &t.vars {
        let saved = tensors
            .get(&format!("var.{name}"))
            .ok_or_else(|| TrainError::file(path, format!("lacks {name}: a checkpoint of another architecture")))?;
        if saved.dims() != v.dims() {
            return Err(TrainError::file(
                path,
                format!(
                    "{name} is {:?}, not {:?}: a checkpoint of another architecture",
                    saved.dims(),
                    v.dims()
                ),
            ));
        }
        v.set(saved).at(path)?;
    }
    opt.restore(&t.vars, &tensors, meta.step).at(path)?;
    Ok(meta)
}
