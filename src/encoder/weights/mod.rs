//! Encoder weights: the project's own safetensors file (tensors under the model's VarBuilder paths, the
//! configuration and provenance in the header), a JSON sidecar and completeness checks; the authors'
//! initialisation of branches and heads ([`init`]); readers of Meta's .pth, Hugging Face safetensors, the
//! Hugging Face ONNX export ([`onnx`]) and the authors' Lightning .ckpt ([`sources`]); and the importer
//! that makes a project file from them ([`import`]). Everything is read by Rust code.

pub mod import;
pub mod init;
pub mod onnx;
pub mod sources;

pub use init::init_missing;
pub use sources::{from_hf_names, import_ckpt, import_hf, import_meta_pth, infer_config, Format};

use super::Config;
use crate::checksum::sha256_hex;
use crate::error::{AtPath, FileError, FileProblem, Remedy, Setting};
use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// Version of the project's weights layout.
pub const FORMAT_VERSION: u32 = 1;
/// The safetensors header key holding [`Header`] as JSON.
pub const HEADER_KEY: &str = "hevpr";

/// A weights problem, naming the file and the tensor.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error(transparent)]
    File(#[from] FileError),
    /// The file's extension names no format hevpr reads.
    #[error("{}: cannot tell the weights format from the extension; name it (native, pth, hf, onnx or ckpt)", path.display())]
    UnknownFormat { path: PathBuf },
    /// `default` names a model that is in none of the places it may be.
    #[error("the default model is absent: looked at {}; make it with scripts/default-model.sh or point at a weights file", looked.join(", "))]
    NoDefault { looked: Vec<String> },
    #[error("{}: missing tensor {name} (expected shape {expected:?})", path.display())]
    Missing {
        path: PathBuf,
        name: String,
        expected: Vec<usize>,
    },
    #[error("{}: tensor {name} has shape {found:?} where {expected:?} is expected", path.display())]
    Shape {
        path: PathBuf,
        name: String,
        found: Vec<usize>,
        expected: Vec<usize>,
    },
    #[error("{}: tensor {name} has dtype {found}, not a floating-point type", path.display())]
    Dtype { path: PathBuf, name: String, found: String },
    /// The configuration an import would write makes no network.
    #[error("{}: {problem} (in the config this import would write, from its image size and heads)", path.display())]
    ImportConfig { path: PathBuf, problem: String },
}

impl WeightsError {
    /// What the user can change to get past this error.
    pub fn remedy(&self) -> Option<Remedy> {
        match self {
            WeightsError::UnknownFormat { .. } => Some(Remedy::Set(Setting::WeightsFormat)),
            WeightsError::ImportConfig { .. } => Some(Remedy::Set(Setting::ImageSize)),
            _ => None,
        }
    }
}

/// The environment variable that names the default model's file.
pub const DEFAULT_WEIGHTS_ENV: &str = "HEVPR_DEFAULT_WEIGHTS";

/// Where `default` may be, in order: `$HEVPR_DEFAULT_WEIGHTS`, the checkout's models/ (where
/// scripts/default-model.sh writes it), then the per-user data folder
/// (`$XDG_DATA_HOME/hevpr/` or `~/.local/share/hevpr/`).
pub fn default_candidates() -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Some(p) = std::env::var_os(DEFAULT_WEIGHTS_ENV).filter(|p| !p.is_empty()) {
        out.push(PathBuf::from(p));
    }
    out.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default.safetensors"));
    let data = std::env::var_os("XDG_DATA_HOME")
        .filter(|p| !p.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".local/share")));
    if let Some(d) = data {
        out.push(d.join("hevpr/default.safetensors"));
    }
    out
}

/// The file `default` names: the first of [`default_candidates`] that exists.
pub fn default_weights() -> Result<PathBuf, WeightsError> {
    let candidates = default_candidates();
    candidates
        .iter()
        .find(|p| p.is_file())
        .cloned()
        .ok_or_else(|| WeightsError::NoDefault {
            looked: candidates.iter().map(|p| p.display().to_string()).collect(),
        })
}

/// The weights file a recipe's `encoder.weights` value names (already resolved against the recipe).
pub fn resolve(name: &str) -> Result<PathBuf, WeightsError> {
    if name == "default" {
        default_weights()
    } else {
        Ok(PathBuf::from(name))
    }
}

/// Where the weights came from, recorded in the file and in every database built with it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Identity {
    pub architecture: String,
    /// The importer's description of the sources (file names and their sha256).
    pub source: String,
    /// Seed of the initialised tensors, if any were initialised.
    pub seed: Option<u64>,
    /// sha256 of the project weights file (set when loaded).
    #[serde(default)]
    pub weights_sha256: String,
    /// How `hevpr train` made the branches, for trained weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training: Option<Training>,
}

/// The provenance of trained branches.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Training {
    /// sha256 of the recipe text whose imagery gave the views.
    pub recipe_sha256: String,
    /// The ground never rendered for training (`east`, ... or a bbox), and the guard band around it.
    pub holdout: String,
    pub guard_m: f64,
    /// `he`, `vpr` or `both`.
    pub branch: String,
    /// Whether the photos were trained as of known or unknown heading.
    pub heading: String,
    /// How far the training photos differed from the map (synth-queries' presets; `none` in files of
    /// older hevpr).
    #[serde(default)]
    pub realism: crate::choice::RealismLevel,
    pub seed: u64,
    pub steps: usize,
    pub places_per_batch: usize,
    pub views: usize,
    pub lr: f64,
    /// Mean losses of the last 20 steps.
    pub final_place_loss: Option<f32>,
    pub final_height_loss: Option<f32>,
    pub hevpr_version: String,
    /// The weights training started from.
    pub start_weights_sha256: String,
    /// Where the backbone (and the start) came from.
    pub backbone_source: String,
}

/// The JSON stored under [`HEADER_KEY`].
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Header {
    pub format_version: u32,
    pub config: Config,
    pub identity: Identity,
}

/// Tensors under the model's names with the configuration they fit.
pub struct Weights {
    pub config: Config,
    pub identity: Identity,
    pub tensors: HashMap<String, Tensor>,
}

/// Every tensor the model reads, with its shape, in name order.
pub fn expected_tensors(cfg: &Config) -> BTreeMap<String, Vec<usize>> {
    let mut t = BTreeMap::new();
    let d = cfg.hidden;
    let mlp = d * cfg.mlp_ratio;
    let m = cfg.pos_grid;
    let mut add = |k: String, s: &[usize]| {
        t.insert(k, s.to_vec());
    };
    add("backbone.cls_token".into(), &[1, 1, d]);
    add("backbone.pos_embed".into(), &[1, 1 + m * m, d]);
    add("backbone.patch_embed.proj.weight".into(), &[d, 3, cfg.patch, cfg.patch]);
    add("backbone.patch_embed.proj.bias".into(), &[d]);
    for i in 0..cfg.depth {
        let p = format!("backbone.blocks.{i}");
        for n in ["norm1", "norm2"] {
            add(format!("{p}.{n}.weight"), &[d]);
            add(format!("{p}.{n}.bias"), &[d]);
        }
        add(format!("{p}.attn.qkv.weight"), &[3 * d, d]);
        add(format!("{p}.attn.qkv.bias"), &[3 * d]);
        add(format!("{p}.attn.proj.weight"), &[d, d]);
        add(format!("{p}.attn.proj.bias"), &[d]);
        add(format!("{p}.ls1.gamma"), &[d]);
        add(format!("{p}.ls2.gamma"), &[d]);
        add(format!("{p}.mlp.fc1.weight"), &[mlp, d]);
        add(format!("{p}.mlp.fc1.bias"), &[mlp]);
        add(format!("{p}.mlp.fc2.weight"), &[d, mlp]);
        add(format!("{p}.mlp.fc2.bias"), &[d]);
    }
    add("backbone.norm.weight".into(), &[d]);
    add("backbone.norm.bias".into(), &[d]);
    let a = cfg.adapter_dim;
    for br in ["he", "vpr"] {
        for i in 0..cfg.depth {
            let p = format!("branches.{br}.blocks.{i}");
            add(format!("{p}.norm_a.weight"), &[d]);
            add(format!("{p}.norm_a.bias"), &[d]);
            let q = format!("{p}.mona_adapter_ffn");
            add(format!("{q}.norm.weight"), &[d]);
            add(format!("{q}.norm.bias"), &[d]);
            add(format!("{q}.gamma"), &[d]);
            add(format!("{q}.gammax"), &[d]);
            add(format!("{q}.project1.weight"), &[a, d]);
            add(format!("{q}.project1.bias"), &[a]);
            add(format!("{q}.project2.weight"), &[d, a]);
            add(format!("{q}.project2.bias"), &[d]);
            add(format!("{q}.adapter_conv.conv.weight"), &[a, 1, 3, 3]);
            add(format!("{q}.adapter_conv.conv.bias"), &[a]);
            add(format!("{q}.adapter_conv.projector.weight"), &[a, a, 1, 1]);
            add(format!("{q}.adapter_conv.projector.bias"), &[a]);
        }
    }
    let g = "branches.he.aggregator";
    add(format!("{g}.p"), &[1]);
    add(format!("{g}.fc.weight"), &[cfg.height_dim, d]);
    add(format!("{g}.fc.bias"), &[cfg.height_dim]);
    let s = &cfg.salad;
    let v = "branches.vpr.aggregator";
    add(format!("{v}.token_features.0.weight"), &[s.hidden, d]);
    add(format!("{v}.token_features.0.bias"), &[s.hidden]);
    add(format!("{v}.token_features.2.weight"), &[s.token_dim, s.hidden]);
    add(format!("{v}.token_features.2.bias"), &[s.token_dim]);
    for (name, out) in [("cluster_features", s.cluster_dim), ("score", s.clusters)] {
        add(format!("{v}.{name}.0.weight"), &[s.hidden, d, 1, 1]);
        add(format!("{v}.{name}.0.bias"), &[s.hidden]);
        add(format!("{v}.{name}.3.weight"), &[out, s.hidden, 1, 1]);
        add(format!("{v}.{name}.3.bias"), &[out]);
    }
    add(format!("{v}.dust_bin"), &[]);
    t
}

/// Checks that `tensors` hold every tensor `cfg` needs, with its shape and a float dtype; converts them
/// to f32. Extra tensors are dropped.
pub fn check(
    path: &Path,
    cfg: &Config,
    tensors: HashMap<String, Tensor>,
) -> Result<HashMap<String, Tensor>, WeightsError> {
    let mut tensors = tensors;
    let mut out = HashMap::new();
    for (name, shape) in expected_tensors(cfg) {
        let t = tensors.remove(&name).ok_or_else(|| WeightsError::Missing {
            path: path.into(),
            name: name.clone(),
            expected: shape.clone(),
        })?;
        if !matches!(t.dtype(), DType::F32 | DType::F16 | DType::BF16 | DType::F64) {
            return Err(WeightsError::Dtype {
                path: path.into(),
                name,
                found: format!("{:?}", t.dtype()),
            });
        }
        if t.dims() != shape.as_slice() {
            return Err(WeightsError::Shape {
                path: path.into(),
                name,
                found: t.dims().to_vec(),
                expected: shape,
            });
        }
        let t = t.to_dtype(DType::F32).at(path)?;
        out.insert(name, t);
    }
    Ok(out)
}

/// sha256 of a file, hex.
pub fn sha256_file(path: &Path) -> Result<String, WeightsError> {
    Ok(crate::checksum::sha256_file(path).at(path)?)
}

/// Reads the header of a project weights file.
pub fn read_header(path: &Path) -> Result<(Header, Vec<u8>), WeightsError> {
    let bytes = std::fs::read(path).at(path)?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| WeightsError::file(path, format!("not a safetensors file: {e}")))?;
    let json = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(HEADER_KEY))
        .ok_or_else(|| {
            WeightsError::file(
                path,
                format!("no `{HEADER_KEY}` header: not an hevpr weights file (use `hevpr weights import`)"),
            )
        })?;
    let header: Header =
        serde_json::from_str(json).map_err(|e| WeightsError::file(path, format!("header `{HEADER_KEY}`: {e}")))?;
    if header.format_version != FORMAT_VERSION {
        return Err(WeightsError::file(
            path,
            format!("weights format {} is not {FORMAT_VERSION}", header.format_version),
        ));
    }
    header
        .config
        .check()
        .map_err(|e| WeightsError::file(path, format!("header `{HEADER_KEY}`: {e}")))?;
    Ok((header, bytes))
}

/// The text under [`HEADER_KEY`] of a safetensors file, read from its header alone (the tensors are
/// not read); None when the file has no such entry.
pub(super) fn header_text(path: &Path) -> Result<Option<String>, WeightsError> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).at(path)?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len)
        .map_err(|e| WeightsError::file(path, format!("not a safetensors file: {e}")))?;
    let len = u64::from_le_bytes(len);
    if len > 100 << 20 {
        return Err(WeightsError::file(
            path,
            format!("not a safetensors file: a {len}-byte header"),
        ));
    }
    let mut header = vec![0u8; len as usize];
    f.read_exact(&mut header)
        .map_err(|e| WeightsError::file(path, format!("not a safetensors file: {e}")))?;
    let json: serde_json::Value = serde_json::from_slice(&header)
        .map_err(|e| WeightsError::file(path, format!("not a safetensors file: {e}")))?;
    Ok(json
        .get("__metadata__")
        .and_then(|m| m.get(HEADER_KEY))
        .and_then(|h| h.as_str())
        .map(str::to_string))
}

/// The configuration in a project weights file, read from its header alone (the tensors are not read).
pub fn read_config(path: &Path) -> Result<Config, WeightsError> {
    let text = header_text(path)?
        .ok_or_else(|| WeightsError::file(path, format!("no `{HEADER_KEY}` header: not an hevpr weights file")))?;
    let header: Header =
        serde_json::from_str(&text).map_err(|e| WeightsError::file(path, format!("header `{HEADER_KEY}`: {e}")))?;
    header
        .config
        .check()
        .map_err(|e| WeightsError::file(path, format!("header `{HEADER_KEY}`: {e}")))?;
    Ok(header.config)
}

/// Loads a project weights file onto `device`, checking every tensor.
pub fn load(path: &Path, device: &Device) -> Result<Weights, WeightsError> {
    let w = load_unchecked(path, device)?;
    let tensors = check(path, &w.config, w.tensors)?;
    Ok(Weights { tensors, ..w })
}

/// A project weights file's header and tensors as stored, without checking them against its
/// configuration (for `weights inspect`, which reports what is missing instead of stopping at it).
pub fn load_unchecked(path: &Path, device: &Device) -> Result<Weights, WeightsError> {
    let (header, bytes) = read_header(path)?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, device).at(path)?;
    let mut identity = header.identity;
    identity.weights_sha256 = sha256_hex(&bytes);
    Ok(Weights {
        config: header.config,
        identity,
        tensors,
    })
}

/// Writes a project weights file (aside, then renamed) and its JSON sidecar `<path>.json`.
pub fn save(path: &Path, w: &Weights) -> Result<String, WeightsError> {
    let tensors = check(path, &w.config, w.tensors.clone())?;
    let mut identity = w.identity.clone();
    identity.weights_sha256 = String::new();
    let header = Header {
        format_version: FORMAT_VERSION,
        config: w.config.clone(),
        identity,
    };
    let meta = HashMap::from([(
        HEADER_KEY.to_string(),
        serde_json::to_string(&header).expect("header serialises"),
    )]);
    let ordered: Vec<(String, Tensor)> = expected_tensors(&w.config)
        .into_keys()
        .map(|k| {
            let t = tensors[&k].clone();
            (k, t)
        })
        .collect();
    let bytes = serialize_f32(&ordered, meta).at(path)?;
    let sha = sha256_hex(&bytes);
    write_atomic(path, &bytes)?;
    let sidecar = serde_json::json!({
        "format_version": FORMAT_VERSION,
        "architecture": w.config.architecture,
        "source": w.identity.source,
        "seed": w.identity.seed,
        "training": w.identity.training,
        "sha256": sha,
        "tensors": expected_tensors(&w.config).len(),
        "config": w.config,
    });
    let side = sidecar_path(path);
    write_atomic(&side, serde_json::to_string_pretty(&sidecar).expect("json").as_bytes())?;
    Ok(sha)
}

/// A safetensors file of `tensors` as f32 with `meta` as its metadata.
pub fn serialize_f32(tensors: &[(String, Tensor)], meta: HashMap<String, String>) -> candle_core::Result<Vec<u8>> {
    let msg = |e: safetensors::SafeTensorError| candle_core::Error::Msg(e.to_string());
    let data: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(k, t)| {
            let v: Vec<f32> = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
            Ok((
                k.clone(),
                v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                t.dims().to_vec(),
            ))
        })
        .collect::<candle_core::Result<_>>()?;
    let views = data
        .iter()
        .map(|(k, b, s)| {
            let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b).map_err(msg)?;
            Ok((k.clone(), view))
        })
        .collect::<candle_core::Result<Vec<_>>>()?;
    safetensors::serialize(views, Some(meta)).map_err(msg)
}

/// `<weights>.json`.
pub fn sidecar_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".json");
    PathBuf::from(s)
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), WeightsError> {
    if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).at(dir)?;
    }
    Ok(crate::staging::write_atomic(path, bytes)?)
}
