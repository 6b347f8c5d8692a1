//! The HE-VPR encoder: configuration presets, weights, preprocessing and batched encoding of images into
//! height (GeM) and place (SALAD) descriptors with one DINOv2 backbone pass.
//!
//! Make the default model, then encode: `bash scripts/default-model.sh && hevpr encode --weights
//! models/default.safetensors tile.png --json`.

#[cfg(target_arch = "x86_64")]
mod avx512;
pub mod bf16;
mod heads;
pub mod import;
mod kernels;
pub mod linear;
pub mod mkl;
mod model;
mod norms;
pub mod onnx;
pub mod pos_embed;
pub mod precision;
pub mod preprocess;
mod products;
pub mod weights;

pub use model::{Branches, Dropout, HeVpr, Trace};
pub use precision::{Bf16Hardware, Precision, PrecisionChoice};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};
use std::path::Path;
use weights::WeightsError;

/// The largest size any configuration field may take: products of sizes stay far inside `usize`.
const MAX_SIZE: usize = 1 << 16;
/// The largest patch grid side: 4,096 tokens, whose attention scores take 64 MiB per head at a time.
const MAX_GRID: usize = 64;

/// SALAD head sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SaladConfig {
    pub clusters: usize,
    pub cluster_dim: usize,
    pub token_dim: usize,
    /// Width of the hidden layer of the token, cluster-feature and score MLPs.
    pub hidden: usize,
}

/// The network's sizes and switches.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Preset name, or `custom`.
    pub architecture: String,
    pub hidden: usize,
    pub depth: usize,
    pub heads: usize,
    pub patch: usize,
    pub mlp_ratio: usize,
    /// Side of the stored position-embedding grid (37 for DINOv2's 518 px pretraining).
    pub pos_grid: usize,
    pub ln_eps: f64,
    /// Input side in pixels; the patch grid is image_size / patch.
    pub image_size: usize,
    pub adapter_dim: usize,
    pub adapter_dilation: usize,
    /// Centre mask in the height branch's adapters.
    pub he_centre_mask: bool,
    /// Centre mask in the place branch's adapters.
    pub vpr_centre_mask: bool,
    pub height_dim: usize,
    pub salad: SaladConfig,
}

impl Config {
    fn dinov2(architecture: &str, hidden: usize, heads: usize) -> Config {
        Config {
            architecture: architecture.into(),
            hidden,
            depth: 12,
            heads,
            patch: 14,
            mlp_ratio: 4,
            pos_grid: 37,
            ln_eps: 1e-6,
            image_size: 224,
            adapter_dim: 64,
            adapter_dilation: 6,
            he_centre_mask: false,
            vpr_centre_mask: true,
            height_dim: 128,
            salad: SaladConfig {
                clusters: 64,
                cluster_dim: 128,
                token_dim: 256,
                hidden: 512,
            },
        }
    }

    /// DINOv2 ViT-S/14 (facebookresearch/dinov2 `dinov2_vits14`: 384 wide, 12 blocks, 6 heads).
    pub fn vits14() -> Config {
        Config::dinov2("vits14", 384, 6)
    }

    /// DINOv2 ViT-B/14 (`dinov2_vitb14`: 768 wide, 12 blocks, 12 heads), the paper's backbone.
    pub fn vitb14() -> Config {
        Config::dinov2("vitb14", 768, 12)
    }

    /// A tiny configuration for tests: 48 wide, 2 blocks, a 5 x 5 position table on an 8 x 8 grid.
    pub fn tiny() -> Config {
        Config {
            architecture: "tiny".into(),
            hidden: 48,
            depth: 2,
            heads: 4,
            patch: 14,
            mlp_ratio: 4,
            pos_grid: 5,
            ln_eps: 1e-6,
            image_size: 112,
            adapter_dim: 8,
            adapter_dilation: 6,
            he_centre_mask: false,
            vpr_centre_mask: true,
            height_dim: 16,
            salad: SaladConfig {
                clusters: 4,
                cluster_dim: 8,
                token_dim: 16,
                hidden: 32,
            },
        }
    }

    /// The preset of a backbone width, if DINOv2 has one.
    pub fn preset_for_hidden(hidden: usize) -> Option<Config> {
        match hidden {
            384 => Some(Config::vits14()),
            768 => Some(Config::vitb14()),
            _ => None,
        }
    }

    /// Why these sizes make no network, naming the field; `Ok` when they make one. Every file's header is
    /// checked with it, so that a hostile header is refused before anything is sized from it.
    pub fn check(&self) -> Result<(), String> {
        let s = &self.salad;
        let sizes = [
            ("hidden", self.hidden),
            ("depth", self.depth),
            ("heads", self.heads),
            ("patch", self.patch),
            ("mlp_ratio", self.mlp_ratio),
            ("pos_grid", self.pos_grid),
            ("image_size", self.image_size),
            ("adapter_dim", self.adapter_dim),
            ("adapter_dilation", self.adapter_dilation),
            ("height_dim", self.height_dim),
            ("salad.clusters", s.clusters),
            ("salad.cluster_dim", s.cluster_dim),
            ("salad.token_dim", s.token_dim),
            ("salad.hidden", s.hidden),
        ];
        for (field, v) in sizes {
            if !(1..=MAX_SIZE).contains(&v) {
                return Err(format!("config field `{field}` is {v}; it must be 1 to {MAX_SIZE}"));
            }
        }
        if !self.hidden.is_multiple_of(self.heads) {
            return Err(format!(
                "config field `heads` is {}, which does not divide `hidden` ({})",
                self.heads, self.hidden
            ));
        }
        if !self.image_size.is_multiple_of(self.patch) {
            return Err(format!(
                "config field `image_size` is {} px, not a multiple of `patch` ({} px), as DINOv2's patch embedding needs",
                self.image_size, self.patch
            ));
        }
        if self.grid() > MAX_GRID {
            return Err(format!(
                "config field `image_size` is {} px: a {}-patch grid side, more than {MAX_GRID}",
                self.image_size,
                self.grid()
            ));
        }
        let tokens = self.grid() * self.grid();
        if tokens < s.clusters {
            return Err(format!(
                "config field `salad.clusters` is {}, more than the {tokens} patch tokens of a {} px image (SALAD's dustbin holds tokens - clusters)",
                s.clusters, self.image_size
            ));
        }
        if !(self.ln_eps.is_finite() && self.ln_eps > 0.0) {
            return Err(format!(
                "config field `ln_eps` is {}; it must be a positive number",
                self.ln_eps
            ));
        }
        Ok(())
    }

    /// Side of the patch grid.
    pub fn grid(&self) -> usize {
        self.image_size / self.patch
    }

    /// Dimensions of the place descriptor: token_dim + clusters x cluster_dim (8448 for the presets).
    pub fn place_dim(&self) -> usize {
        self.salad.token_dim + self.salad.clusters * self.salad.cluster_dim
    }

    /// Multiply-accumulate count of one image's forward pass, times two: the FLOPs the benchmark counts.
    pub fn flops_per_image(&self) -> f64 {
        let n = (self.grid() * self.grid() + 1) as f64;
        let d = self.hidden as f64;
        let mlp = d * self.mlp_ratio as f64;
        let block = n * (3.0 * d * d + d * d + 2.0 * d * mlp) + 2.0 * n * n * d;
        let a = self.adapter_dim as f64;
        let adapter = (n - 1.0) * (2.0 * d * a + a * a + 9.0 * a);
        let patch = (n - 1.0) * d * 3.0 * (self.patch * self.patch) as f64;
        let s = &self.salad;
        let salad = (n - 1.0) * (2.0 * d * s.hidden as f64 + s.hidden as f64 * (s.cluster_dim + s.clusters) as f64)
            + (s.cluster_dim * s.clusters) as f64 * (n - 1.0);
        2.0 * (patch + self.depth as f64 * (block + 2.0 * adapter) + salad)
    }
}

/// An encoder problem, naming the file or image.
#[derive(Debug, thiserror::Error)]
pub enum EncoderError {
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error(transparent)]
    File(#[from] crate::error::FileError),
    #[error("encoder: {0}")]
    Model(#[from] candle_core::Error),
    #[error("--precision bf16: {0}")]
    Precision(String),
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
        // ViT-B/14 at 224 is about 46 GFLOP (shared/DEPENDENCIES.md).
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
