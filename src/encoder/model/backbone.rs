//! The frozen DINOv2 backbone: patch embedding, interpolated position embeddings and the transformer
//! blocks, each of fused attention and MLP products.

use super::layers::{dense, ln, Dense, Norm, Timer};
use crate::encoder::cpu::bf16::Kernels;
use crate::encoder::cpu::kernels::Tail;
use crate::encoder::cpu::{kernels, norms, products};
use crate::encoder::pos_embed::interpolate_dinov2;
use crate::encoder::Config;
use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder};

pub(super) struct Attention {
    pub(super) qkv: Dense,
    pub(super) proj: Dense,
    pub(super) heads: usize,
    pub(super) scale: f64,
    pub(super) kernels: Option<&'static Kernels>,
}

impl Attention {
    pub(super) fn new(dim: usize, heads: usize, vb: VarBuilder, kernels: Option<&'static Kernels>) -> Result<Self> {
        Ok(Attention {
            qkv: dense(dim, dim * 3, vb.pp("qkv"), kernels)?,
            proj: dense(dim, dim, vb.pp("proj"), kernels)?,
            heads,
            scale: 1.0 / ((dim / heads) as f64).sqrt(),
            kernels,
        })
    }

    pub(super) fn forward(&self, x: &Tensor, timer: &mut Timer) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let hd = c / self.heads;
        let qkv = self.qkv.forward(x)?;
        timer.lap("linear layers");
        let out = match products::attention(&qkv, self.heads, self.scale, self.kernels)? {
            Some(out) => out,
            None => {
                let qkv = qkv.reshape((b, n, 3, self.heads, hd))?.permute((2, 0, 3, 1, 4))?;
                let q = (qkv.get(0)?.contiguous()? * self.scale)?;
                let k = qkv.get(1)?.contiguous()?;
                let v = qkv.get(2)?.contiguous()?;
                let attn = candle_nn::ops::softmax_last_dim(&q.matmul(&k.t()?)?)?;
                attn.matmul(&v)?.transpose(1, 2)?.reshape((b, n, c))?
            }
        };
        timer.lap("attention (QK^T, softmax, AV)");
        let out = self.proj.forward(&out)?;
        timer.lap("linear layers");
        Ok(out)
    }
}

pub(super) struct Block {
    pub(super) norm1: Norm,
    pub(super) attn: Attention,
    pub(super) ls1: Tensor,
    pub(super) norm2: Norm,
    pub(super) fc1: Dense,
    pub(super) fc2: Dense,
    pub(super) ls2: Tensor,
}

impl Block {
    pub(super) fn new(cfg: &Config, vb: VarBuilder, kernels: Option<&'static Kernels>) -> Result<Self> {
        let d = cfg.hidden;
        let hidden = d * cfg.mlp_ratio;
        Ok(Block {
            norm1: ln(d, cfg.ln_eps, vb.pp("norm1"))?,
            attn: Attention::new(d, cfg.heads, vb.pp("attn"), kernels)?,
            ls1: vb.get(d, "ls1.gamma")?,
            norm2: ln(d, cfg.ln_eps, vb.pp("norm2"))?,
            fc1: dense(d, hidden, vb.pp("mlp.fc1"), kernels)?,
            fc2: dense(hidden, d, vb.pp("mlp.fc2"), kernels)?,
            ls2: vb.get(d, "ls2.gamma")?,
        })
    }

    /// The attention half from the block's input `x` and its first norm `n1`: `x + ls1 * attn(n1)` and
    /// that sum's second norm, the two fused on the CPU.
    pub(super) fn attend(&self, x: &Tensor, n1: &Tensor, timer: &mut Timer) -> Result<(Tensor, Tensor)> {
        let a = self.attn.forward(n1, timer)?;
        let out = match norms::residual_norms(x, &a, &self.ls1, Some(self.norm2.params()), &[])? {
            Some(f) => (f.sum, f.norm.expect("a norm was asked for")),
            None => {
                let x = kernels::residual(x, &a, Some(&self.ls1))?;
                let n2 = self.norm2.forward(&x)?;
                (x, n2)
            }
        };
        timer.lap("residuals and layer norms");
        Ok(out)
    }

    /// The MLP's output from the second norm, before its layer scale.
    pub(super) fn mlp(&self, n2: &Tensor, timer: &mut Timer) -> Result<Tensor> {
        let h = self.fc1.forward_tail(n2, Tail::Gelu)?;
        timer.lap("linear layers (fc1 with its GELU)");
        let m = self.fc2.forward(&h)?;
        timer.lap("linear layers");
        Ok(m)
    }

    pub(super) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let timer = &mut Timer::off();
        let n1 = self.norm1.forward(x)?;
        let (x, n2) = self.attend(x, &n1, timer)?;
        let m = self.mlp(&n2, timer)?;
        kernels::residual(&x, &m, Some(&self.ls2))
    }
}

/// The frozen DINOv2 ViT backbone up to its last block (its final norm ends each branch, in [`Branches`]).
pub(super) struct Backbone {
    pub(super) patch: Conv2d,
    /// The patch embedding's kernel as a `[C, 3 * patch * patch]` matrix, for the CPU's fused product.
    pub(super) patch_matrix: Tensor,
    pub(super) cls_token: Tensor,
    pub(super) pos_embed: Tensor,
    pub(super) blocks: Vec<Block>,
}

impl Backbone {
    pub(super) fn new(cfg: &Config, vb: VarBuilder, kernels: Option<&'static Kernels>) -> Result<Self> {
        let d = cfg.hidden;
        let conv = Conv2dConfig {
            stride: cfg.patch,
            ..Default::default()
        };
        let w = vb.get((d, 3, cfg.patch, cfg.patch), "patch_embed.proj.weight")?;
        let b = vb.get(d, "patch_embed.proj.bias")?;
        let m = cfg.pos_grid;
        let table = vb.get((1, 1 + m * m, d), "pos_embed")?;
        let g = cfg.grid();
        let pos_embed = if g == m {
            table
        } else {
            let cls = table.narrow(1, 0, 1)?;
            let grid: Vec<f32> = table.narrow(1, 1, m * m)?.flatten_all()?.to_vec1()?;
            let interp = interpolate_dinov2(&grid, m, d, g);
            let interp = Tensor::from_vec(interp, (1, g * g, d), table.device())?;
            Tensor::cat(&[&cls, &interp], 1)?
        };
        Ok(Backbone {
            patch_matrix: w.flatten_from(1)?,
            patch: Conv2d::new(w, Some(b), conv),
            cls_token: vb.get((1, 1, d), "cls_token")?,
            pos_embed,
            blocks: (0..cfg.depth)
                .map(|i| Block::new(cfg, vb.pp(format!("blocks.{i}")), kernels))
                .collect::<Result<_>>()?,
        })
    }

    /// The patch tokens `[B, g * g, C]`: on the CPU one product over the patches laid out as rows
    /// (the convolution's stride equals its kernel, so each output is a patch times the kernel), where
    /// candle's convolution lays the image out channels-last and multiplies it one tile at a time.
    pub(super) fn embed_patches(&self, images: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = images.dims4()?;
        let p = self.patch.config().stride;
        let (gh, gw) = (h / p, w / p);
        if !images.track_op() && kernels::on_cpu(images) {
            let rows = images
                .narrow(2, 0, gh * p)?
                .narrow(3, 0, gw * p)?
                .reshape((b, c, gh, p, gw, p))?
                .permute((0, 2, 4, 1, 3, 5))?
                .reshape((b, gh * gw, c * p * p))?;
            if let Some(x) = products::linear(&rows, &self.patch_matrix, self.patch.bias(), Tail::None)? {
                return Ok(x);
            }
        }
        self.patch.forward(images)?.flatten_from(2)?.transpose(1, 2)
    }

    /// The tokens x_0 the first block reads: the class token and the patch tokens, with positions.
    pub(super) fn embed(&self, images: &Tensor) -> Result<Tensor> {
        let b = images.dim(0)?;
        let x = self.embed_patches(images)?;
        let cls = self.cls_token.broadcast_as((b, 1, self.cls_token.dim(2)?))?;
        Tensor::cat(&[&cls, &x], 1)?.broadcast_add(&self.pos_embed)
    }

    /// Every block's output, x_1 ..= x_depth.
    pub(super) fn blocks(&self, images: &Tensor) -> Result<Vec<Tensor>> {
        self.blocks_to(images, self.blocks.len())
    }

    /// The outputs of the first `n` blocks only (all of them when `n` exceeds the depth).
    pub(super) fn blocks_to(&self, images: &Tensor, n: usize) -> Result<Vec<Tensor>> {
        let mut x = self.embed(images)?;
        let mut outs = Vec::with_capacity(n.min(self.blocks.len()));
        for blk in self.blocks.iter().take(n) {
            x = blk.forward(&x)?;
            outs.push(x.clone());
        }
        Ok(outs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use std::collections::HashMap;

    #[test]
    fn patch_product_equals_the_convolution_on_sizes_the_patch_does_not_divide() {
        let cfg = Config {
            depth: 0,
            ..Config::tiny()
        };
        let (d, p, dev) = (cfg.hidden, cfg.patch, Device::Cpu);
        let m = cfg.pos_grid;
        let tensors = HashMap::from([
            (
                "patch_embed.proj.weight".to_string(),
                Tensor::randn(0f32, 1.0, (d, 3, p, p), &dev).unwrap(),
            ),
            (
                "patch_embed.proj.bias".to_string(),
                Tensor::randn(0f32, 1.0, d, &dev).unwrap(),
            ),
            (
                "pos_embed".to_string(),
                Tensor::zeros((1, 1 + m * m, d), DType::F32, &dev).unwrap(),
            ),
            (
                "cls_token".to_string(),
                Tensor::zeros((1, 1, d), DType::F32, &dev).unwrap(),
            ),
        ]);
        let backbone = Backbone::new(&cfg, VarBuilder::from_tensors(tensors, DType::F32, &dev), None).unwrap();
        let images = Tensor::randn(0f32, 1.0, (2, 3, 3 * p + 5, 2 * p + 13), &dev).unwrap();
        let got = backbone.embed_patches(&images).unwrap();
        let want = backbone
            .patch
            .forward(&images)
            .unwrap()
            .flatten_from(2)
            .unwrap()
            .transpose(1, 2)
            .unwrap();
        assert_eq!(got.dims(), &[2, 6, d]);
        // Relative to the largest output (sums of 588 products of normal values): an absolute 1e-4 failed
        // about once in fifty runs on f32 summation order alone.
        let scale = want.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        let diff = kernels::max_abs_diff(&got, &want);
        assert!(
            diff < 1e-5 * scale,
            "largest difference {diff} of outputs up to {scale}"
        );
    }
}
