//! The HE-VPR network in candle: one frozen DINOv2 backbone pass, two bypass adapter branches (`he`,
//! `vpr`) reading every block's output, the GeM height head and the SALAD place head, exactly as
//! the HE-VPR paper and the authors' code compute it. VarBuilder paths equal the project's checkpoint keys: `backbone.*` are
//! Meta's DINOv2 names, `branches.<he|vpr>.blocks.<i>.{norm_a,mona_adapter_ffn}.*` and
//! `branches.<he|vpr>.aggregator.*` the authors' names.

mod adapters;
mod backbone;
mod heads;
mod layers;

pub use layers::Dropout;

use crate::encoder::cpu::kernels;
use crate::encoder::cpu::norms::{self};
use crate::encoder::{Config, Precision};
use adapters::Branch;
use backbone::Backbone;
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use heads::{Gem, Salad};
use layers::{kernels_for, ln, Norm, Timer};

/// Everything one forward computes, for parity checks.
pub struct Trace {
    /// x_1 ..= x_depth of the backbone.
    pub blocks: Vec<Tensor>,
    /// The height branch's output after the final norm, `[B, 1 + g*g, D]`.
    pub he: Tensor,
    /// The place branch's output after the final norm.
    pub vpr: Tensor,
    /// `[B, height_dim]`, L2-normalised.
    pub height: Tensor,
    /// `[B, place_dim]`, L2-normalised.
    pub place: Tensor,
}

/// Both bypass branches with their heads and the backbone's final norm they end in: everything after
/// the backbone's blocks, and all that training touches.
pub struct Branches {
    he: Branch,
    vpr: Branch,
    gem: Gem,
    salad: Salad,
    norm: Norm,
}

impl Branches {
    /// Reads `branches.*` and `backbone.norm.*` through `vb`; a VarBuilder over trained variables gives a
    /// differentiable model (in f32: bf16 weights are converted once, so they would not follow training).
    pub fn new(cfg: &Config, vb: VarBuilder, precision: Precision) -> Result<Self> {
        cfg.check().map_err(candle_core::Error::msg)?;
        let br = vb.pp("branches");
        let kernels = kernels_for(precision)?;
        Ok(Branches {
            he: Branch::new(cfg, cfg.he_centre_mask, br.pp("he"), kernels)?,
            vpr: Branch::new(cfg, cfg.vpr_centre_mask, br.pp("vpr"), kernels)?,
            gem: Gem::new(cfg, br.pp("he.aggregator"), kernels)?,
            salad: Salad::new(cfg, br.pp("vpr.aggregator"), kernels)?,
            norm: ln(cfg.hidden, cfg.ln_eps, vb.pp("backbone.norm"))?,
        })
    }

    /// The height branch's adapter inputs LN_a(x_l), one `[B, T, D]` per block.
    pub fn he_inputs(&self, blocks: &[Tensor]) -> Result<Vec<Tensor>> {
        self.he.inputs(blocks)
    }

    /// The place branch's adapter inputs.
    pub fn vpr_inputs(&self, blocks: &[Tensor]) -> Result<Vec<Tensor>> {
        self.vpr.inputs(blocks)
    }

    /// `[B, height_dim]` height descriptors from the height branch's adapter inputs.
    pub fn height(&self, inputs: &[Tensor], dropout: Option<&Dropout>) -> Result<Tensor> {
        self.gem.forward(&self.he.forward(inputs, &self.norm, dropout)?)
    }

    /// `[B, place_dim]` place descriptors from the place branch's adapter inputs.
    pub fn place(&self, inputs: &[Tensor], dropout: Option<&Dropout>) -> Result<Tensor> {
        self.salad
            .forward(&self.vpr.forward(inputs, &self.norm, dropout)?, dropout)
    }
}

/// The block outputs (where kept) and both branches' outputs after the final norm.
struct Pass {
    blocks: Vec<Tensor>,
    he: Tensor,
    vpr: Tensor,
}

/// The whole HE-VPR encoder.
pub struct HeVpr {
    backbone: Backbone,
    branches: Branches,
}

impl HeVpr {
    /// Builds the model; every tensor is read through `vb` under the project's checkpoint names. In
    /// bf16 the linear layers' weights are converted here, once.
    pub fn new(cfg: &Config, vb: VarBuilder, precision: Precision) -> Result<Self> {
        cfg.check().map_err(candle_core::Error::msg)?;
        Ok(HeVpr {
            backbone: Backbone::new(cfg, vb.pp("backbone"), kernels_for(precision)?)?,
            branches: Branches::new(cfg, vb, precision)?,
        })
    }

    /// The frozen backbone's block outputs x_1 ..= x_depth for `[B, 3, S, S]` normalised images.
    pub fn blocks(&self, images: &Tensor) -> Result<Vec<Tensor>> {
        self.backbone.blocks(images)
    }

    /// Block `n`'s output x_n (1-based, at most the depth), running only the blocks up to it.
    pub fn block(&self, images: &Tensor, n: usize) -> Result<Tensor> {
        let outs = self.backbone.blocks_to(images, n.max(1))?;
        outs.into_iter()
            .last()
            .ok_or_else(|| candle_core::Error::msg("the backbone has no blocks"))
    }

    /// The branches and heads.
    pub fn branches(&self) -> &Branches {
        &self.branches
    }

    /// One backbone pass with both branches advanced block by block, each block's exit fused with every
    /// norm that reads it (norms.rs), so no block output outlives the next block unless `keep_blocks`.
    /// None where the fused kernels do not apply: off the CPU, or with gradients.
    fn stream(&self, images: &Tensor, keep_blocks: bool, timer: &mut Timer) -> Result<Option<Pass>> {
        let (bb, br) = (&self.backbone, &self.branches);
        let Some(first) = bb.blocks.first() else {
            return Ok(None);
        };
        if !kernels::on_cpu(images) {
            return Ok(None);
        }
        let mut x = bb.embed(images)?;
        timer.lap("patch embedding");
        let mut n1 = first.norm1.forward(&x)?;
        timer.lap("residuals and layer norms");
        let mut running = [x.ones_like()?, x.ones_like()?];
        let mut blocks = Vec::new();
        for (l, blk) in bb.blocks.iter().enumerate() {
            let (sum, n2) = blk.attend(&x, &n1, timer)?;
            let m = blk.mlp(&n2, timer)?;
            let next = bb.blocks.get(l + 1).map(|b| b.norm1.params());
            let entries = [br.he.entry(l, &running[0]), br.vpr.entry(l, &running[1])];
            let Some(exit) = norms::residual_norms(&sum, &m, &blk.ls2, next, &entries)? else {
                return Ok(None);
            };
            timer.lap("residuals and layer norms");
            x = exit.sum;
            if let Some(n) = exit.norm {
                n1 = n;
            }
            if keep_blocks {
                blocks.push(x.clone());
            }
            for ((t, mix), (branch, r)) in exit
                .branches
                .iter()
                .zip([&br.he, &br.vpr].into_iter().zip(&mut running))
            {
                *r = branch.mona[l].adapt(t, mix, None, timer)?;
            }
        }
        let [he, vpr] = running;
        let pass = Pass {
            blocks,
            he: br.norm.forward(&he)?,
            vpr: br.norm.forward(&vpr)?,
        };
        timer.lap("final norms");
        Ok(Some(pass))
    }

    /// The same pass from candle's ops and the kernels that apply, block outputs kept.
    fn composed(&self, images: &Tensor) -> Result<Pass> {
        let br = &self.branches;
        let blocks = self.blocks(images)?;
        let he = br.he.forward(&br.he.inputs(&blocks)?, &br.norm, None)?;
        let vpr = br.vpr.forward(&br.vpr.inputs(&blocks)?, &br.norm, None)?;
        Ok(Pass { blocks, he, vpr })
    }

    fn pass(&self, images: &Tensor, keep_blocks: bool, timer: &mut Timer) -> Result<Pass> {
        match self.stream(images, keep_blocks, timer)? {
            Some(pass) => Ok(pass),
            None => self.composed(images),
        }
    }

    /// One backbone pass for `[B, 3, S, S]` normalised images; both branches read its block outputs.
    pub fn trace(&self, images: &Tensor) -> Result<Trace> {
        let br = &self.branches;
        let pass = self.pass(images, true, &mut Timer::off())?;
        Ok(Trace {
            height: br.gem.forward(&pass.he)?,
            place: br.salad.forward(&pass.vpr, None)?,
            blocks: pass.blocks,
            he: pass.he,
            vpr: pass.vpr,
        })
    }

    /// Wall time of each part of one forward pass: the backbone's products, attention and fused
    /// residuals and norms, the branches' products and element-wise work, then each head. CPU ops run
    /// synchronously, so laps time them.
    pub fn profile(&self, images: &Tensor) -> Result<Vec<(&'static str, std::time::Duration)>> {
        let br = &self.branches;
        let mut timer = Timer::on();
        let pass = self.pass(images, false, &mut timer)?;
        br.gem.forward(&pass.he)?;
        timer.lap("gem head");
        br.salad.forward(&pass.vpr, None)?;
        timer.lap("salad head");
        Ok(timer.spans)
    }

    /// Height and place descriptors of `[B, 3, S, S]` normalised images.
    pub fn forward(&self, images: &Tensor) -> Result<(Tensor, Tensor)> {
        let br = &self.branches;
        let pass = self.pass(images, false, &mut Timer::off())?;
        Ok((br.gem.forward(&pass.he)?, br.salad.forward(&pass.vpr, None)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn streamed_pass_equals_the_composed_one() {
        let dev = Device::Cpu;
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/encoder/tiny.safetensors");
        let w = crate::encoder::weights::load(&path, &dev).unwrap();
        let vb = VarBuilder::from_tensors(w.tensors, DType::F32, &dev);
        let m = HeVpr::new(&w.config, vb, Precision::F32).unwrap();
        let size = w.config.image_size;
        let x = Tensor::randn(0f32, 1.0, (2, 3, size, size), &dev).unwrap();
        let streamed = m.stream(&x, true, &mut Timer::off()).unwrap().unwrap();
        let composed = m.composed(&x).unwrap();
        assert_eq!(streamed.blocks.len(), w.config.depth);
        let pairs = streamed.blocks.iter().zip(&composed.blocks);
        for (a, b) in pairs.chain([(&streamed.he, &composed.he), (&streamed.vpr, &composed.vpr)]) {
            assert_eq!(a.dims(), b.dims());
            let d = kernels::max_abs_diff(a, b);
            assert!(d < 1e-4, "{d}");
        }
        assert!(m
            .stream(&x, false, &mut Timer::off())
            .unwrap()
            .unwrap()
            .blocks
            .is_empty());
    }
}
