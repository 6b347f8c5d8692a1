//! The bypass branches: a Mona adapter on every backbone block's output, with the branch's own norm,
//! feeding its head.

use super::layers::{conv1x1_as_dense, dense, drop, ln, per_channel, Dense, Dropout, Norm, Timer};
use crate::encoder::cpu::bf16::Kernels;
use crate::encoder::cpu::norms::BranchEntry;
use crate::encoder::cpu::{adapters, kernels};
use crate::encoder::Config;
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

/// Mona, the multi-cognitive adapter of one block of one branch.
pub(super) struct Mona {
    pub(super) norm: Norm,
    pub(super) gamma: Tensor,
    pub(super) gammax: Tensor,
    pub(super) project1: Dense,
    /// Depth-wise 3x3 kernel `[A, 1, 3, 3]` as stored, and its bias `[A]`.
    pub(super) dw_weight: Tensor,
    pub(super) dw_bias: Tensor,
    pub(super) dilation: usize,
    pub(super) projector: Dense,
    pub(super) project2: Dense,
    pub(super) centre_mask: bool,
    pub(super) grid: usize,
}

impl Mona {
    pub(super) fn new(
        cfg: &Config,
        centre_mask: bool,
        vb: VarBuilder,
        kernels: Option<&'static Kernels>,
    ) -> Result<Self> {
        let (d, a) = (cfg.hidden, cfg.adapter_dim);
        let cv = vb.pp("adapter_conv.conv");
        Ok(Mona {
            norm: ln(d, 1e-5, vb.pp("norm"))?,
            gamma: vb.get(d, "gamma")?,
            gammax: vb.get(d, "gammax")?,
            project1: dense(d, a, vb.pp("project1"), kernels)?,
            dw_weight: cv.get((a, 1, 3, 3), "weight")?,
            dw_bias: cv.get(a, "bias")?,
            dilation: cfg.adapter_dilation,
            projector: conv1x1_as_dense(a, a, vb.pp("adapter_conv.projector"), kernels)?,
            project2: dense(a, d, vb.pp("project2"), kernels)?,
            centre_mask,
            grid: cfg.grid(),
        })
    }

    pub(super) fn forward(&self, t: &Tensor, dropout: Option<&Dropout>) -> Result<Tensor> {
        self.adapt(t, &self.mix(t)?, dropout, &mut Timer::off())
    }

    /// The input mix `LN(p) * gamma + p * gammax` of the patch tokens `p` of `t`.
    pub(super) fn mix(&self, t: &Tensor) -> Result<Tensor> {
        let nm = &self.norm;
        if let Some(x) = adapters::mona_mix(t, &nm.weight, &nm.bias, nm.eps, &self.gamma, &self.gammax)? {
            return Ok(x);
        }
        let identity = t.narrow(1, 1, t.dim(1)? - 1)?;
        let normed = self.norm.forward(&identity)?;
        (&normed * per_channel(&self.gamma, &normed)?)? + (&identity * per_channel(&self.gammax, &identity)?)?
    }

    /// The adapter's output on `t`, from `t`'s input mix `x`.
    pub(super) fn adapt(&self, t: &Tensor, x: &Tensor, dropout: Option<&Dropout>, timer: &mut Timer) -> Result<Tensor> {
        let (b, _, _) = t.dims3()?;
        let g = self.grid;
        let p = self.project1.forward(x)?;
        timer.lap("branches: products");
        let a = p.dim(2)?;
        let p = p.reshape((b, g, g, a))?;
        let z = self.depthwise_residual(&p)?.reshape((b, g * g, a))?;
        timer.lap("branches: depth-wise, mask, GELU, residuals");
        let pz = self.projector.forward(&z)?;
        timer.lap("branches: products");
        let h = match adapters::adapter_mid(&pz, &z, g, self.centre_mask)? {
            Some(h) => h,
            None => {
                let zt = (pz + z)?;
                let zt = if self.centre_mask { centre_mask(&zt, g)? } else { zt };
                zt.gelu_erf()?
            }
        };
        let h = drop(dropout, h, |d| d.adapter)?;
        timer.lap("branches: depth-wise, mask, GELU, residuals");
        let o = self.project2.forward(&h)?;
        timer.lap("branches: products");
        let out = adapters::mona_out(t, &o)?;
        timer.lap("branches: depth-wise, mask, GELU, residuals");
        Ok(out)
    }

    /// `p` plus the dilated depth-wise 3x3 convolution of `p` (zero padding = dilation, so the grid keeps
    /// its size) on a channels-last `[B, g, g, A]` map. Without gradients it is one fused kernel; with
    /// them, nine shifted multiply-adds (candle's grouped conv2d runs one convolution per channel, which
    /// made this tiny layer a third of the branches' time). The taps are taken from the stored kernel on
    /// every call, so a trained kernel's updates reach them.
    pub(super) fn depthwise_residual(&self, p: &Tensor) -> Result<Tensor> {
        let (_, g, _, a) = p.dims4()?;
        let d = self.dilation;
        let taps = self.dw_weight.reshape((a, 9))?.t()?.contiguous()?; // [9, A], row = ky * 3 + kx
        if let Some(z) = adapters::depthwise_residual(p, &taps, &self.dw_bias, d)? {
            return Ok(z);
        }
        let padded = p.pad_with_zeros(1, d, d)?.pad_with_zeros(2, d, d)?;
        let mut acc = (per_channel(&self.dw_bias, p)? + p)?;
        for ky in 0..3 {
            for kx in 0..3 {
                let tap = padded.narrow(1, ky * d, g)?.narrow(2, kx * d, g)?;
                acc = (acc + (&tap * per_channel(&taps.get(ky * 3 + kx)?, &tap)?)?)?;
            }
        }
        Ok(acc)
    }
}

/// Scales each channel's map by a Gaussian around grid cell (g/2, g/2) whose width shrinks as the
/// channel's spatial variance grows. `z` is channels-last `[B, g*g, C]`.
pub(super) fn centre_mask(z: &Tensor, g: usize) -> Result<Tensor> {
    let mean = z.mean_keepdim(1)?;
    let var = z.broadcast_sub(&mean)?.sqr()?.mean_keepdim(1)?; // [B, 1, C]
    let d2 = Tensor::from_vec(adapters::centre_distances(g), (1, g * g, 1), z.device())?;
    let mask = d2.broadcast_mul(&var)?.neg()?.exp()?;
    z * mask
}

/// One bypass branch: its running tensor starts at ones and takes each block's normalised output.
pub(super) struct Branch {
    pub(super) norm_a: Vec<Norm>,
    pub(super) mona: Vec<Mona>,
}

impl Branch {
    pub(super) fn new(
        cfg: &Config,
        centre_mask: bool,
        vb: VarBuilder,
        kernels: Option<&'static Kernels>,
    ) -> Result<Self> {
        let mut norm_a = Vec::new();
        let mut mona = Vec::new();
        for i in 0..cfg.depth {
            let vb = vb.pp(format!("blocks.{i}"));
            norm_a.push(ln(cfg.hidden, cfg.ln_eps, vb.pp("norm_a"))?);
            mona.push(Mona::new(cfg, centre_mask, vb.pp("mona_adapter_ffn"), kernels)?);
        }
        Ok(Branch { norm_a, mona })
    }

    /// LN_a(x_l) of every block output: what the adapters read, and what training caches.
    pub(super) fn inputs(&self, blocks: &[Tensor]) -> Result<Vec<Tensor>> {
        blocks.iter().zip(&self.norm_a).map(|(x, n)| n.forward(x)).collect()
    }

    /// What block `l`'s fused exit computes for this branch, whose running tensor is `running`.
    pub(super) fn entry<'a>(&'a self, l: usize, running: &'a Tensor) -> BranchEntry<'a> {
        let m = &self.mona[l];
        BranchEntry {
            norm_a: self.norm_a[l].params(),
            running,
            mix_norm: m.norm.params(),
            gamma: &m.gamma,
            gammax: &m.gammax,
        }
    }

    /// b_12 after the backbone's final norm, from [`Branch::inputs`].
    pub(super) fn forward(&self, inputs: &[Tensor], final_norm: &Norm, dropout: Option<&Dropout>) -> Result<Tensor> {
        let mut b = inputs[0].ones_like()?;
        for (x, m) in inputs.iter().zip(&self.mona) {
            b = m.forward(&kernels::residual(x, &b, None)?, dropout)?;
        }
        final_norm.forward(&b)
    }
}
