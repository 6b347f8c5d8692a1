//! The HE-VPR encoder: configuration presets, weights, preprocessing and batched encoding of images into
//! height (GeM) and place (SALAD) descriptors with one DINOv2 backbone pass.
//!
//! Make the default model, then encode: `bash scripts/default-model.sh && hevpr encode --weights
//! models/default.safetensors tile.png --json`.

pub mod config;
pub mod cpu;
mod model;
pub mod pos_embed;
pub mod precision;
pub mod preprocess;
pub mod weights;

pub use config::{Config, SaladConfig};
pub use cpu::Bf16Hardware;
pub use model::{Branches, Dropout, HeVpr, Trace};
pub use precision::{Precision, PrecisionChoice};

use crate::error::{FileError, Remedy, Setting};
use crate::recipe::Recipe;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use cpu::bf16;
use std::path::{Path, PathBuf};
use weights::WeightsError;

/// An encoder problem, naming the file or image.
#[derive(Debug, thiserror::Error)]
pub enum EncoderError {
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error(transparent)]
    File(#[from] crate::error::FileError),
    #[error("encoder: {0}")]
    Model(#[from] candle_core::Error),
    /// bf16 was asked for and its kernels cannot run here.
    #[error("bf16 precision: {0}")]
    Precision(String),
    /// An update asked for another precision than the database's.
    #[error("the database was built with precision {recorded}; updating it with {asked} would mix precisions in one database (rebuild it in {asked} instead)")]
    PrecisionMismatch { recorded: Precision, asked: Precision },
}

impl EncoderError {
    /// What the user can change to get past this error.
    pub fn remedy(&self) -> Option<Remedy> {
        match self {
            EncoderError::Weights(e) => e.remedy(),
            EncoderError::Precision(_) => Some(Remedy::Set(Setting::Precision)),
            EncoderError::PrecisionMismatch { .. } => Some(Remedy::Rebuild),
            EncoderError::File(_) | EncoderError::Model(_) => None,
        }
    }
}

/// The loaded model with its configuration, ready to encode batches.
pub struct Encoder {
    pub config: Config,
    pub identity: weights::Identity,
    /// The arithmetic of its matrix products.
    pub precision: Precision,
    model: HeVpr,
    device: Device,
}

/// Descriptors of a batch, row-major: `height[i * height_dim ..]`, `place[i * place_dim ..]`.
#[derive(Debug, Clone)]
pub struct Descriptors {
    pub height: Vec<f32>,
    pub place: Vec<f32>,
    pub height_dim: usize,
    pub place_dim: usize,
}

impl Descriptors {
    /// No descriptors of these sizes.
    pub fn empty(height_dim: usize, place_dim: usize) -> Descriptors {
        Descriptors {
            height: Vec::new(),
            place: Vec::new(),
            height_dim,
            place_dim,
        }
    }

    /// How many images they describe.
    pub fn count(&self) -> usize {
        self.height.len() / self.height_dim.max(1)
    }

    /// Image `i`'s height descriptor.
    pub fn height_row(&self, i: usize) -> &[f32] {
        &self.height[i * self.height_dim..(i + 1) * self.height_dim]
    }

    /// Image `i`'s place descriptor.
    pub fn place_row(&self, i: usize) -> &[f32] {
        &self.place[i * self.place_dim..(i + 1) * self.place_dim]
    }

    /// The descriptors of the images at `rows`, in that order.
    pub fn select(&self, rows: impl IntoIterator<Item = usize>) -> Descriptors {
        let mut out = Descriptors::empty(self.height_dim, self.place_dim);
        for i in rows {
            out.push(self.height_row(i), self.place_row(i));
        }
        out
    }

    /// Appends one image's descriptors.
    pub fn push(&mut self, height: &[f32], place: &[f32]) {
        self.height.extend_from_slice(height);
        self.place.extend_from_slice(place);
    }

    /// Appends all of `other`.
    pub fn append(&mut self, other: Descriptors) {
        self.height.extend(other.height);
        self.place.extend(other.place);
    }
}

impl Encoder {
    /// Loads a project weights file (see [`weights`]) in f32; the device is the GPU when built with
    /// `cuda` and one is present, else the CPU.
    pub fn load(path: &Path) -> Result<Encoder, EncoderError> {
        Encoder::load_with(path, Precision::F32)
    }

    /// The weights file `recipe`'s `[encoder] weights` names: a file, or `default`, which is `recorded`
    /// (the file a database was built with) when that exists, else the default model. The error names
    /// the recipe and the key.
    pub fn weights_of(recipe: &Recipe, recorded: Option<&Path>) -> Result<PathBuf, EncoderError> {
        let name = recipe.encoder.weights.as_str();
        if let Some(p) = recorded.filter(|p| name == "default" && p.is_file()) {
            return Ok(p.to_path_buf());
        }
        weights::resolve(name)
            .map_err(|e| EncoderError::File(FileError::new(&recipe.path, format!("encoder.weights: {e}"))))
    }

    /// The encoder `recipe` names ([`Encoder::weights_of`]), loaded to run in `precision`, and its weights
    /// file: how build, update and train open a recipe's encoder.
    pub fn for_recipe(
        recipe: &Recipe,
        recorded: Option<&Path>,
        precision: Precision,
    ) -> Result<(Encoder, PathBuf), EncoderError> {
        let path = Encoder::weights_of(recipe, recorded)?;
        Ok((Encoder::load_with(&path, precision)?, path))
    }

    /// Loads a weights file to run in `precision` (bf16 runs on the CPU only).
    pub fn load_with(path: &Path, precision: Precision) -> Result<Encoder, EncoderError> {
        let device = match precision {
            Precision::F32 => default_device(),
            Precision::Bf16 => Device::Cpu,
        };
        let w = weights::load(path, &device)?;
        Encoder::from_weights(w, device, precision)
    }

    /// Builds the model from loaded weights.
    pub fn from_weights(w: weights::Weights, device: Device, precision: Precision) -> Result<Encoder, EncoderError> {
        if precision == Precision::Bf16 {
            bf16::kernels().map_err(EncoderError::Precision)?;
        }
        let vb = VarBuilder::from_tensors(w.tensors, DType::F32, &device);
        let model = HeVpr::new(&w.config, vb, precision)?;
        Ok(Encoder {
            config: w.config,
            identity: w.identity,
            precision,
            model,
            device,
        })
    }

    /// The weights' SHA-256, marked `+bf16` in bf16: what a rerun of a build, its journal and its parts
    /// compare, since descriptors of one weights file differ between precisions.
    pub fn key(&self) -> String {
        encoder_key(&self.identity.weights_sha256, self.precision)
    }

    /// The network itself, for parity checks.
    pub fn model(&self) -> &HeVpr {
        &self.model
    }

    /// The device tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Encodes preprocessed images (`[B, 3, S, S]` as produced by [`preprocess::batch`]).
    pub fn encode_tensor(&self, images: &Tensor) -> Result<Descriptors, EncoderError> {
        let (h, p) = self.model.forward(&images.to_device(&self.device)?)?;
        Ok(Descriptors {
            height: h.flatten_all()?.to_vec1()?,
            place: p.flatten_all()?.to_vec1()?,
            height_dim: self.config.height_dim,
            place_dim: self.config.place_dim(),
        })
    }

    /// Encodes RGB images in batches of `batch_size`.
    pub fn encode_images(&self, images: &[image::Rgb32FImage], batch_size: usize) -> Result<Descriptors, EncoderError> {
        let mut all = Descriptors::empty(self.config.height_dim, self.config.place_dim());
        for chunk in images.chunks(batch_size.max(1)) {
            let t = preprocess::batch(chunk, self.config.image_size, &Device::Cpu)?;
            all.append(self.encode_tensor(&t)?);
        }
        Ok(all)
    }
}

/// [`Encoder::key`] of weights with this SHA-256 run in `precision`.
pub fn encoder_key(weights_sha256: &str, precision: Precision) -> String {
    match precision {
        Precision::F32 => weights_sha256.to_string(),
        Precision::Bf16 => format!("{weights_sha256}+bf16"),
    }
}

/// The GPU when the `cuda` feature is on and a device answers, else the CPU.
pub fn default_device() -> Device {
    #[cfg(feature = "cuda")]
    if let Ok(d) = Device::new_cuda(0) {
        return d;
    }
    Device::Cpu
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets() {
        assert_eq!(Config::vitb14().place_dim(), 8448);
        assert_eq!(Config::vits14().place_dim(), 8448);
        assert_eq!(Config::vitb14().grid(), 16);
        assert!(!Config::vitb14().he_centre_mask && Config::vitb14().vpr_centre_mask);
        // ViT-B/14 at 224 is about 46 GFLOP: 12 blocks of 257 tokens at width 768.
        let g = Config::vitb14().flops_per_image() / 1e9;
        assert!((40.0..50.0).contains(&g), "{g}");
        for cfg in [Config::vits14(), Config::vitb14(), Config::tiny()] {
            assert_eq!(cfg.check(), Ok(()), "{}", cfg.architecture);
        }
    }

    #[test]
    fn sizes_that_make_no_network_are_refused_by_field() {
        type Edit = fn(&mut Config);
        let edits: [(Edit, &str); 4] = [
            (
                |c| c.salad.clusters = 65,
                "`salad.clusters` is 65, more than the 64 patch tokens",
            ),
            (
                |c| c.image_size = 110,
                "`image_size` is 110 px, not a multiple of `patch` (14 px)",
            ),
            (|c| c.ln_eps = f64::NAN, "`ln_eps` is NaN"),
            (|c| c.mlp_ratio = 0, "`mlp_ratio` is 0"),
        ];
        for (edit, says) in edits {
            let mut cfg = Config::tiny();
            edit(&mut cfg);
            let err = cfg.check().unwrap_err();
            assert!(err.contains(says), "{err}");
            let vb = VarBuilder::zeros(DType::F32, &Device::Cpu);
            let err = HeVpr::new(&cfg, vb, Precision::F32).err().expect("refused").to_string();
            assert!(err.contains(says), "the model refuses it too: {err}");
        }
    }

    #[test]
    fn tiny_model_shapes_from_zeros() {
        let cfg = Config::tiny();
        let vb = VarBuilder::zeros(DType::F32, &Device::Cpu);
        let m = HeVpr::new(&cfg, vb, Precision::F32).unwrap();
        let x = Tensor::zeros((2, 3, cfg.image_size, cfg.image_size), DType::F32, &Device::Cpu).unwrap();
        let t = m.trace(&x).unwrap();
        assert_eq!(t.blocks.len(), 2);
        assert_eq!(t.he.dims(), &[2, 65, 48]);
        assert_eq!(t.height.dims(), &[2, 16]);
        assert_eq!(t.place.dims(), &[2, cfg.place_dim()]);
    }
}
