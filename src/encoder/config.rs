//! The network's sizes and switches, and the DINOv2 presets.

use serde::{Deserialize, Serialize};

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
