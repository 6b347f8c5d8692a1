//! The weights-import pipeline behind `hevpr weights import`: a backbone from any supported layout,
//! optionally the authors' branch checkpoints, the configuration inferred or read, every tensor the
//! project's file needs initialised as the authors do when no input provides it.

use super::{self as weights, onnx, Format, Identity, Weights, WeightsError};
use crate::encoder::Config;
use crate::error::{AtPath, FileProblem};
use candle_core::Tensor;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// What to import.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// Backbone weights in any [`Format`].
    pub backbone: PathBuf,
    /// Its format; detected from the file when `None`.
    pub format: Option<Format>,
    /// The authors' Lightning checkpoint of the height branch.
    pub he_ckpt: Option<PathBuf>,
    /// The authors' Lightning checkpoint of the place branch.
    pub vpr_ckpt: Option<PathBuf>,
    /// A branches file ([`export_branches`]): every `branches.*` tensor, trained by `hevpr train`.
    pub branches: Option<PathBuf>,
    /// Seed of the initialised tensors.
    pub seed: u64,
    /// Input side in pixels the model runs at.
    pub image_size: usize,
    /// Attention heads, for a backbone width that matches no preset.
    pub heads: Option<usize>,
    /// Centre mask in the height branch; by default on when `he_ckpt` is given (as the authors trained).
    pub he_centre_mask: Option<bool>,
    /// Centre mask in the place branch; on by default.
    pub vpr_centre_mask: Option<bool>,
}

/// Tensors of any supported file, in the project's names (`branch` picks a checkpoint's branch).
pub fn read_any(path: &Path, format: Format, branch: &str) -> Result<HashMap<String, Tensor>, WeightsError> {
    Ok(match format {
        Format::Native => weights::load_unchecked(path, &candle_core::Device::Cpu)?.tensors,
        Format::Pth => weights::import_meta_pth(path)?,
        Format::Hf => weights::import_hf(path)?,
        Format::Onnx => onnx::import_onnx(path)?,
        Format::Ckpt => weights::import_ckpt(path, branch)?,
    })
}

/// The configuration of a file's tensors: from the header of a project file, else inferred.
pub fn config_of(
    path: &Path,
    format: Format,
    tensors: &HashMap<String, Tensor>,
    heads: Option<usize>,
) -> Result<Config, WeightsError> {
    match format {
        Format::Native => Ok(weights::read_header(path)?.0.config),
        _ => weights::infer_config(path, tensors, heads),
    }
}

fn file_label(path: &Path) -> Result<String, WeightsError> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok(format!("{name} (sha256 {})", weights::sha256_file(path)?))
}

/// Runs the import: the weights to save, with their provenance.
pub fn import(o: &ImportOptions) -> Result<Weights, WeightsError> {
    let format = match o.format {
        Some(f) => f,
        None => Format::detect(&o.backbone)?,
    };
    let mut tensors = read_any(&o.backbone, format, "he")?;
    tensors.retain(|k, _| format == Format::Native || k.starts_with("backbone.") || format == Format::Ckpt);
    let mut cfg = config_of(&o.backbone, format, &tensors, o.heads)?;
    cfg.image_size = o.image_size;
    cfg.check().map_err(|problem| WeightsError::ImportConfig {
        path: o.backbone.clone(),
        problem,
    })?;
    let mut source = vec![format!("backbone: {} [{format:?}]", file_label(&o.backbone)?)];
    for (branch, ckpt) in [("he", &o.he_ckpt), ("vpr", &o.vpr_ckpt)] {
        if let Some(path) = ckpt {
            let t = weights::import_ckpt(path, branch)?;
            tensors.retain(|k, _| !k.starts_with(&format!("branches.{branch}.")));
            tensors.extend(t.into_iter().filter(|(k, _)| k.starts_with("branches.")));
            source.push(format!("{branch}: {}", file_label(path)?));
        }
    }
    let mut training = None;
    if let Some(path) = &o.branches {
        let (t, header) = read_branches(path)?;
        if header.config.hidden != cfg.hidden || header.config.depth != cfg.depth {
            return Err(WeightsError::file(
                path,
                format!(
                    "branches for a {}-wide, {}-block backbone, not this {}-wide, {}-block one",
                    header.config.hidden, header.config.depth, cfg.hidden, cfg.depth
                ),
            ));
        }
        tensors.retain(|k, _| !k.starts_with("branches."));
        tensors.extend(t);
        cfg.he_centre_mask = header.config.he_centre_mask;
        cfg.vpr_centre_mask = header.config.vpr_centre_mask;
        source.push(format!("branches: {} ({})", file_label(path)?, header.identity.source));
        training = header.identity.training;
    }
    cfg.he_centre_mask = o
        .he_centre_mask
        .unwrap_or(o.he_ckpt.is_some() || ((format == Format::Native || o.branches.is_some()) && cfg.he_centre_mask));
    cfg.vpr_centre_mask = o.vpr_centre_mask.unwrap_or(o.branches.is_none() || cfg.vpr_centre_mask);
    let made = weights::init_missing(&cfg, &mut tensors, o.seed).at(&o.backbone)?;
    if made > 0 {
        source.push(format!(
            "{made} branch and head tensors initialised as the authors do (seed {})",
            o.seed
        ));
    }
    let identity = Identity {
        architecture: cfg.architecture.clone(),
        source: source.join("; "),
        seed: (made > 0).then_some(o.seed),
        weights_sha256: String::new(),
        training,
    };
    Ok(Weights {
        config: cfg,
        identity,
        tensors,
    })
}

/// Writes the `branches.*` tensors of a project weights file as f16, with its header: a few MB that,
/// with a backbone, make the whole model again (`import --branches`).
pub fn export_branches(weights: &Path, out: &Path) -> Result<usize, WeightsError> {
    let (header, bytes) = weights::read_header(weights)?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| WeightsError::file(weights, format!("not a safetensors file: {e}")))?;
    let mut data = Vec::new();
    for (name, view) in st.tensors() {
        if !name.starts_with("branches.") {
            continue;
        }
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(WeightsError::file(
                weights,
                format!("{name}: {:?}, not F32", view.dtype()),
            ));
        }
        let halves: Vec<u8> = view
            .data()
            .chunks_exact(4)
            .flat_map(|b| half::f16::from_f32(f32::from_le_bytes([b[0], b[1], b[2], b[3]])).to_le_bytes())
            .collect();
        data.push((name, halves, view.shape().to_vec()));
    }
    data.sort_by(|a, b| a.0.cmp(&b.0));
    let views = data
        .iter()
        .map(|(k, b, s)| {
            let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F16, s.clone(), b).at(out)?;
            Ok((k.clone(), view))
        })
        .collect::<Result<Vec<_>, WeightsError>>()?;
    let meta = HashMap::from([(
        weights::HEADER_KEY.to_string(),
        serde_json::to_string(&header).expect("header serialises"),
    )]);
    let bytes = safetensors::serialize(views, Some(meta)).at(out)?;
    crate::staging::write_atomic(out, &bytes)?;
    Ok(data.len())
}

/// The tensors and header of a branches file.
fn read_branches(path: &Path) -> Result<(HashMap<String, Tensor>, weights::Header), WeightsError> {
    let (header, bytes) = weights::read_header(path)?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &candle_core::Device::Cpu).at(path)?;
    if let Some(k) = tensors.keys().find(|k| !k.starts_with("branches.")) {
        return Err(WeightsError::file(
            path,
            format!("holds {k}: a branches file holds branches.* only"),
        ));
    }
    let tensors = tensors
        .into_iter()
        .map(|(k, t)| Ok((k, t.to_dtype(candle_core::DType::F32).at(path)?)))
        .collect::<Result<_, WeightsError>>()?;
    Ok((tensors, header))
}
