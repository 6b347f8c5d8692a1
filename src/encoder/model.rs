//! The HE-VPR network in candle: one frozen DINOv2 backbone pass, two bypass adapter branches (`he`,
//! `vpr`) reading every block's output, the GeM height head and the SALAD place head, exactly as
//! shared/MODEL-SPEC.md states. VarBuilder paths equal the project's checkpoint keys: `backbone.*` are
//! Meta's DINOv2 names, `branches.<he|vpr>.blocks.<i>.{norm_a,mona_adapter_ffn}.*` and
//! `branches.<he|vpr>.aggregator.*` the authors' names.

use super::bf16::{self, Kernels};
use super::heads;
use super::kernels::{self, Tail};
use super::linear;
use super::norms::{self, BranchEntry, NormParams};
use super::pos_embed::interpolate_dinov2;
use super::products;
use super::{Config, Precision};
use candle_core::{bail, DType, Module, Result, Tensor, D};
use candle_nn::{Conv2d, Conv2dConfig, Linear, VarBuilder};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::cell::RefCell;

/// LayerNorm with affine parameters. It runs candle's fused kernel unless the input or a parameter needs
/// a gradient: the fused kernel has no backward pass, so training goes through plain ops.
struct Norm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl Norm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !(x.track_op() || self.weight.track_op() || self.bias.track_op()) {
            return candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps as f32);
        }
        let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
        let std = (centred.sqr()?.mean_keepdim(D::Minus1)? + self.eps)?.sqrt()?;
        let normed = centred.broadcast_div(&std)?;
        (&normed * per_channel(&self.weight, &normed)?)? + per_channel(&self.bias, &normed)?
    }

    fn params(&self) -> NormParams<'_> {
        NormParams {
            weight: &self.weight,
            bias: &self.bias,
            eps: self.eps,
        }
    }
}

/// A per-channel `[C]` tensor spread over every row of `like` (`[.., C]`). Constants are a broadcast
/// view; a tensor being trained is spread as `ones @ v`, so its gradient's sum over the rows is a matrix
/// product: candle sums over leading axes with a strided loop, which took a fifth of a training step.
fn per_channel(v: &Tensor, like: &Tensor) -> Result<Tensor> {
    if !v.track_op() {
        return v.broadcast_as(like.shape());
    }
    let c = v.elem_count();
    let rows = like.elem_count() / c;
    Tensor::ones((rows, 1), v.dtype(), v.device())?
        .matmul(&v.reshape((1, c))?)?
        .reshape(like.shape())
}

fn ln(dim: usize, eps: f64, vb: VarBuilder) -> Result<Norm> {
    Ok(Norm {
        weight: vb.get(dim, "weight")?,
        bias: vb.get(dim, "bias")?,
        eps,
    })
}

/// Training-time dropout (the authors': 0.1 after each adapter's GELU, 0.3 inside SALAD's cluster and
/// score MLPs), its masks drawn from a seeded generator so a step can be replayed exactly.
pub struct Dropout {
    rng: RefCell<ChaCha8Rng>,
    /// Drop probability in the adapters.
    pub adapter: f32,
    /// Drop probability in SALAD.
    pub salad: f32,
}

impl Dropout {
    /// Masks drawn from `rng`.
    pub fn new(rng: ChaCha8Rng, adapter: f32, salad: f32) -> Dropout {
        Dropout {
            rng: RefCell::new(rng),
            adapter,
            salad,
        }
    }

    fn apply(&self, x: &Tensor, p: f32) -> Result<Tensor> {
        if p <= 0.0 {
            return Ok(x.clone());
        }
        let keep = 1.0 / (1.0 - p);
        let mut rng = self.rng.borrow_mut();
        let mask: Vec<f32> = (0..x.elem_count())
            .map(|_| if rng.random::<f32>() < p { 0.0 } else { keep })
            .collect();
        x * Tensor::from_vec(mask, x.shape(), x.device())?
    }
}

fn drop(d: Option<&Dropout>, x: Tensor, p: impl Fn(&Dropout) -> f32) -> Result<Tensor> {
    match d {
        Some(d) => d.apply(&x, p(d)),
        None => Ok(x),
    }
}

/// The bf16 kernels when the model runs in bf16.
fn kernels_for(precision: Precision) -> Result<Option<&'static Kernels>> {
    match precision {
        Precision::F32 => Ok(None),
        Precision::Bf16 => bf16::kernels().map(Some).map_err(candle_core::Error::msg),
    }
}

/// A linear layer: candle's f32 product, or one of [`linear::Linear`]'s from weights laid out once, at
/// load (the f32 weights are not kept then): bf16, or f32 on hevpr's AVX-512 kernel for a frozen layer.
/// Only candle's layers have gradients: training builds its branches in f32 with variables for what it
/// trains, and nothing upstream of a frozen layer is trained (the branches run beside the backbone).
enum Dense {
    F32(Linear),
    Frozen(linear::Linear),
}

impl Dense {
    /// The layer `f32` in the model's precision (`kernels` for bf16). In f32 a layer whose weights are
    /// not variables (frozen) leaves candle's product for hevpr's kernel on a CPU with AVX-512.
    fn new(f32: Linear, kernels: Option<&'static Kernels>) -> Result<Dense> {
        let frozen = !f32.weight().is_variable() && !f32.bias().is_some_and(Tensor::is_variable);
        if kernels.is_none() && !(frozen && f32.weight().device().is_cpu() && linear::Linear::f32_runs()) {
            return Ok(Dense::F32(f32));
        }
        let (out_dim, in_dim) = f32.weight().dims2()?;
        let w: Vec<f32> = f32.weight().flatten_all()?.to_vec1()?;
        let b = f32.bias().map(|b| b.to_vec1()).transpose()?;
        Ok(match kernels {
            Some(kernels) => Dense::Frozen(linear::Linear::bf16(kernels, &w, b, out_dim, in_dim)),
            None => match linear::Linear::f32(&w, b, out_dim, in_dim) {
                Some(l) => Dense::Frozen(l),
                None => Dense::F32(f32),
            },
        })
    }

    /// `x @ w.T + b` over the last axis of `x`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_tail(x, Tail::None)
    }

    /// `tail(x @ w.T + b)`: fused on the CPU, candle's ops where a gradient is needed. Those fold the
    /// leading axes into one: candle's Linear broadcasts the weight, which is slow for 3-D inputs.
    fn forward_tail(&self, x: &Tensor, tail: Tail) -> Result<Tensor> {
        let l = match self {
            Dense::Frozen(_) if x.track_op() => bail!("a frozen linear layer has no gradient"),
            Dense::Frozen(op) => return x.contiguous()?.apply_op1_no_bwd(&op.with_tail(tail)),
            Dense::F32(l) => l,
        };
        if let Some(y) = products::linear(x, l.weight(), l.bias(), tail)? {
            return Ok(y);
        }
        let dims = x.dims().to_vec();
        let c = *dims.last().expect("a linear layer's input has an axis");
        let y = x.reshape((x.elem_count() / c, c))?.matmul(&l.weight().t()?)?;
        let y = match l.bias() {
            Some(bias) => (&y + per_channel(bias, &y)?)?,
            None => y,
        };
        let y = match tail {
            Tail::None => y,
            Tail::Gelu => y.gelu_erf()?,
        };
        let mut out = dims;
        *out.last_mut().expect("checked above") = y.dim(1)?;
        y.reshape(out)
    }
}

fn dense(cin: usize, cout: usize, vb: VarBuilder, kernels: Option<&'static Kernels>) -> Result<Dense> {
    Dense::new(candle_nn::linear(cin, cout, vb)?, kernels)
}

/// A 1x1 convolution stored as `[out, in, 1, 1]`, applied to channels-last tokens as a linear map.
fn conv1x1_as_dense(cin: usize, cout: usize, vb: VarBuilder, kernels: Option<&'static Kernels>) -> Result<Dense> {
    let w = vb.get((cout, cin, 1, 1), "weight")?.reshape((cout, cin))?;
    let b = vb.get(cout, "bias")?;
    Dense::new(Linear::new(w, Some(b)), kernels)
}

struct Attention {
    qkv: Dense,
    proj: Dense,
    heads: usize,
    scale: f64,
    kernels: Option<&'static Kernels>,
}

impl Attention {
    fn new(dim: usize, heads: usize, vb: VarBuilder, kernels: Option<&'static Kernels>) -> Result<Self> {
        Ok(Attention {
            qkv: dense(dim, dim * 3, vb.pp("qkv"), kernels)?,
            proj: dense(dim, dim, vb.pp("proj"), kernels)?,
            heads,
            scale: 1.0 / ((dim / heads) as f64).sqrt(),
            kernels,
        })
    }

    fn forward(&self, x: &Tensor, timer: &mut Timer) -> Result<Tensor> {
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

struct Block {
    norm1: Norm,
    attn: Attention,
    ls1: Tensor,
    norm2: Norm,
    fc1: Dense,
    fc2: Dense,
    ls2: Tensor,
}

impl Block {
    fn new(cfg: &Config, vb: VarBuilder, kernels: Option<&'static Kernels>) -> Result<Self> {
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
    fn attend(&self, x: &Tensor, n1: &Tensor, timer: &mut Timer) -> Result<(Tensor, Tensor)> {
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
    fn mlp(&self, n2: &Tensor, timer: &mut Timer) -> Result<Tensor> {
        let h = self.fc1.forward_tail(n2, Tail::Gelu)?;
        timer.lap("linear layers (fc1 with its GELU)");
        let m = self.fc2.forward(&h)?;
        timer.lap("linear layers");
        Ok(m)
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let timer = &mut Timer::off();
        let n1 = self.norm1.forward(x)?;
        let (x, n2) = self.attend(x, &n1, timer)?;
        let m = self.mlp(&n2, timer)?;
        kernels::residual(&x, &m, Some(&self.ls2))
    }
}

/// The frozen DINOv2 ViT backbone up to its last block (its final norm ends each branch, in [`Branches`]).
struct Backbone {
    patch: Conv2d,
    /// The patch embedding's kernel as a `[C, 3 * patch * patch]` matrix, for the CPU's fused product.
    patch_matrix: Tensor,
    cls_token: Tensor,
    pos_embed: Tensor,
    blocks: Vec<Block>,
}

impl Backbone {
    fn new(cfg: &Config, vb: VarBuilder, kernels: Option<&'static Kernels>) -> Result<Self> {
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
    fn embed_patches(&self, images: &Tensor) -> Result<Tensor> {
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
    fn embed(&self, images: &Tensor) -> Result<Tensor> {
        let b = images.dim(0)?;
        let x = self.embed_patches(images)?;
        let cls = self.cls_token.broadcast_as((b, 1, self.cls_token.dim(2)?))?;
        Tensor::cat(&[&cls, &x], 1)?.broadcast_add(&self.pos_embed)
    }

    /// Every block's output, x_1 ..= x_depth.
    fn blocks(&self, images: &Tensor) -> Result<Vec<Tensor>> {
        let mut x = self.embed(images)?;
        let mut outs = Vec::with_capacity(self.blocks.len());
        for blk in &self.blocks {
            x = blk.forward(&x)?;
            outs.push(x.clone());
        }
        Ok(outs)
    }
}

/// Mona, the multi-cognitive adapter of one block of one branch.
struct Mona {
    norm: Norm,
    gamma: Tensor,
    gammax: Tensor,
    project1: Dense,
    /// Depth-wise 3x3 kernel `[A, 1, 3, 3]` as stored, and its bias `[A]`.
    dw_weight: Tensor,
    dw_bias: Tensor,
    dilation: usize,
    projector: Dense,
    project2: Dense,
    centre_mask: bool,
    grid: usize,
}

impl Mona {
    fn new(cfg: &Config, centre_mask: bool, vb: VarBuilder, kernels: Option<&'static Kernels>) -> Result<Self> {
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

    fn forward(&self, t: &Tensor, dropout: Option<&Dropout>) -> Result<Tensor> {
        self.adapt(t, &self.mix(t)?, dropout, &mut Timer::off())
    }

    /// The input mix `LN(p) * gamma + p * gammax` of the patch tokens `p` of `t`.
    fn mix(&self, t: &Tensor) -> Result<Tensor> {
        let nm = &self.norm;
        if let Some(x) = kernels::mona_mix(t, &nm.weight, &nm.bias, nm.eps, &self.gamma, &self.gammax)? {
            return Ok(x);
        }
        let identity = t.narrow(1, 1, t.dim(1)? - 1)?;
        let normed = self.norm.forward(&identity)?;
        (&normed * per_channel(&self.gamma, &normed)?)? + (&identity * per_channel(&self.gammax, &identity)?)?
    }

    /// The adapter's output on `t`, from `t`'s input mix `x`.
    fn adapt(&self, t: &Tensor, x: &Tensor, dropout: Option<&Dropout>, timer: &mut Timer) -> Result<Tensor> {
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
        let h = match kernels::adapter_mid(&pz, &z, g, self.centre_mask)? {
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
        let out = kernels::mona_out(t, &o)?;
        timer.lap("branches: depth-wise, mask, GELU, residuals");
        Ok(out)
    }

    /// `p` plus the dilated depth-wise 3x3 convolution of `p` (zero padding = dilation, so the grid keeps
    /// its size) on a channels-last `[B, g, g, A]` map. Without gradients it is one fused kernel; with
    /// them, nine shifted multiply-adds (candle's grouped conv2d runs one convolution per channel, which
    /// made this tiny layer a third of the branches' time). The taps are taken from the stored kernel on
    /// every call, so a trained kernel's updates reach them.
    fn depthwise_residual(&self, p: &Tensor) -> Result<Tensor> {
        let (_, g, _, a) = p.dims4()?;
        let d = self.dilation;
        let taps = self.dw_weight.reshape((a, 9))?.t()?.contiguous()?; // [9, A], row = ky * 3 + kx
        if let Some(z) = kernels::depthwise_residual(p, &taps, &self.dw_bias, d)? {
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
fn centre_mask(z: &Tensor, g: usize) -> Result<Tensor> {
    let mean = z.mean_keepdim(1)?;
    let var = z.broadcast_sub(&mean)?.sqr()?.mean_keepdim(1)?; // [B, 1, C]
    let d2 = Tensor::from_vec(kernels::centre_distances(g), (1, g * g, 1), z.device())?;
    let mask = d2.broadcast_mul(&var)?.neg()?.exp()?;
    z * mask
}

/// One bypass branch: its running tensor starts at ones and takes each block's normalised output.
struct Branch {
    norm_a: Vec<Norm>,
    mona: Vec<Mona>,
}

impl Branch {
    fn new(cfg: &Config, centre_mask: bool, vb: VarBuilder, kernels: Option<&'static Kernels>) -> Result<Self> {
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
    fn inputs(&self, blocks: &[Tensor]) -> Result<Vec<Tensor>> {
        blocks.iter().zip(&self.norm_a).map(|(x, n)| n.forward(x)).collect()
    }

    /// What block `l`'s fused exit computes for this branch, whose running tensor is `running`.
    fn entry<'a>(&'a self, l: usize, running: &'a Tensor) -> BranchEntry<'a> {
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
    fn forward(&self, inputs: &[Tensor], final_norm: &Norm, dropout: Option<&Dropout>) -> Result<Tensor> {
        let mut b = inputs[0].ones_like()?;
        for (x, m) in inputs.iter().zip(&self.mona) {
            b = m.forward(&kernels::residual(x, &b, None)?, dropout)?;
        }
        final_norm.forward(&b)
    }
}

fn l2_normalize(x: &Tensor, dim: usize) -> Result<Tensor> {
    let n = x.sqr()?.sum_keepdim(dim)?.sqrt()?.clamp(1e-12, f64::INFINITY)?;
    x.broadcast_div(&n)
}

/// GeM pooling of the patch tokens plus the class token, projected to the height descriptor.
struct Gem {
    /// The learnable exponent, `[1]`.
    p: Tensor,
    fc: Dense,
}

impl Gem {
    fn new(cfg: &Config, vb: VarBuilder, kernels: Option<&'static Kernels>) -> Result<Self> {
        Ok(Gem {
            p: vb.get(1, "p")?,
            fc: dense(cfg.hidden, cfg.height_dim, vb.pp("fc"), kernels)?,
        })
    }

    /// `x^p` as `exp(p ln x)`, since `powf` takes a constant exponent and p is learnt.
    fn forward(&self, out: &Tensor) -> Result<Tensor> {
        let pooled = match heads::gem_pool(out, &self.p)? {
            Some(pooled) => pooled,
            None => composed_gem_pool(out, &self.p)?,
        };
        l2_normalize(&self.fc.forward(&pooled)?, 1)
    }
}

/// GeM's pooled patch tokens plus the class token in candle's ops (differentiable in `out` and `p`).
fn composed_gem_pool(out: &Tensor, p: &Tensor) -> Result<Tensor> {
    let n = out.dim(1)?;
    let cls = out.narrow(1, 0, 1)?.squeeze(1)?;
    let patches = out.narrow(1, 1, n - 1)?;
    let powered = patches.clamp(1e-6, f64::INFINITY)?.log()?.broadcast_mul(p)?.exp()?;
    powered.mean(1)?.log()?.broadcast_div(p)?.exp()? + cls
}

/// SALAD: optimal-transport assignment of patch features to clusters with a dustbin, plus a global token.
struct Salad {
    token1: Dense,
    token2: Dense,
    cluster1: Dense,
    cluster2: Dense,
    score1: Dense,
    score2: Dense,
    /// The dustbin score, a scalar.
    dust_bin: Tensor,
}

impl Salad {
    fn new(cfg: &Config, vb: VarBuilder, kernels: Option<&'static Kernels>) -> Result<Self> {
        let s = &cfg.salad;
        let d = cfg.hidden;
        Ok(Salad {
            token1: dense(d, s.hidden, vb.pp("token_features.0"), kernels)?,
            token2: dense(s.hidden, s.token_dim, vb.pp("token_features.2"), kernels)?,
            cluster1: conv1x1_as_dense(d, s.hidden, vb.pp("cluster_features.0"), kernels)?,
            cluster2: conv1x1_as_dense(s.hidden, s.cluster_dim, vb.pp("cluster_features.3"), kernels)?,
            score1: conv1x1_as_dense(d, s.hidden, vb.pp("score.0"), kernels)?,
            score2: conv1x1_as_dense(s.hidden, s.clusters, vb.pp("score.3"), kernels)?,
            dust_bin: vb.get((), "dust_bin")?,
        })
    }

    fn forward(&self, out: &Tensor, dropout: Option<&Dropout>) -> Result<Tensor> {
        let n = out.dim(1)?;
        let cls = out.narrow(1, 0, 1)?.squeeze(1)?;
        let patches = out.narrow(1, 1, n - 1)?;
        let t = self.token2.forward(&self.token1.forward(&cls)?.relu()?)?;
        let mlp = |first: &Dense, second: &Dense| -> Result<Tensor> {
            let h = drop(dropout, first.forward(&patches)?, |d| d.salad)?;
            second.forward(&h.relu()?)
        };
        // Channels-last [B, T, C].
        let f = mlp(&self.cluster1, &self.cluster2)?;
        let s = mlp(&self.score1, &self.score2)?;
        match heads::salad_aggregate(&f, &s, &t, &self.dust_bin)? {
            Some(desc) => Ok(desc),
            None => composed_salad_aggregate(&f, &s, &t, &self.dust_bin),
        }
    }
}

/// SALAD's aggregation in candle's ops (differentiable): from the patch tokens' cluster features `f`
/// and scores `s` (channels-last `[B, T, C]`), the global token `t` and the dustbin score.
fn composed_salad_aggregate(f: &Tensor, s: &Tensor, t: &Tensor, dust_bin: &Tensor) -> Result<Tensor> {
    // Transposed to [B, C, T] to match the paper's conv layout.
    let (f, s) = (f.transpose(1, 2)?, s.transpose(1, 2)?);
    let (b, m, tokens) = s.dims3()?;
    let dust = dust_bin.reshape((1, 1, 1))?.broadcast_as((b, 1, tokens))?;
    let scores = Tensor::cat(&[&s.contiguous()?, &dust.contiguous()?], 1)?; // [B, m+1, T]
    let p = sinkhorn(&scores, m, tokens)?.narrow(1, 0, m)?; // [B, m, T]
    let v = f.contiguous()?.matmul(&p.t()?.contiguous()?)?; // [B, cluster_dim, m]
    let v = l2_normalize(&v, 1)?.flatten_from(1)?;
    let desc = Tensor::cat(&[&l2_normalize(t, 1)?, &v], 1)?;
    l2_normalize(&desc, 1)
}

/// Three log-domain Sinkhorn iterations (reg 1) with a dustbin row, as SALAD's `get_matching_probs`.
fn sinkhorn(scores: &Tensor, m: usize, n: usize) -> Result<Tensor> {
    let (b, rows, _) = scores.dims3()?;
    let norm = -((n + m) as f64).ln();
    let mut log_a = vec![norm as f32; rows];
    // The dustbin's mass is n - m (`Config::check` keeps n >= m); with n = m its log is -inf.
    log_a[rows - 1] += (n as f64 - m as f64).ln() as f32;
    let dev = scores.device();
    let log_a = Tensor::from_vec(log_a, (1, rows), dev)?.broadcast_as((b, rows))?;
    let log_b = Tensor::full(norm as f32, (b, n), dev)?;
    let mut u = Tensor::zeros((b, rows), DType::F32, dev)?;
    let mut v = Tensor::zeros((b, n), DType::F32, dev)?;
    for _ in 0..3 {
        u = (&log_a - logsumexp(&scores.broadcast_add(&v.unsqueeze(1)?)?, 2)?)?;
        v = (&log_b - logsumexp(&scores.broadcast_add(&u.unsqueeze(2)?)?, 1)?)?;
    }
    let log_p = (scores
        .broadcast_add(&u.unsqueeze(2)?)?
        .broadcast_add(&v.unsqueeze(1)?)?
        - norm)?;
    log_p.exp()
}

/// Log-sum-exp over `dim`; the shift by the maximum is a constant for the gradient.
fn logsumexp(x: &Tensor, dim: usize) -> Result<Tensor> {
    let max = x.max_keepdim(dim)?.detach();
    let s = x.broadcast_sub(&max)?.exp()?.sum_keepdim(dim)?.log()?;
    s.broadcast_add(&max)?.squeeze(dim)
}

/// Accumulates wall time per named part of a forward pass when on; free when off.
struct Timer {
    last: Option<std::time::Instant>,
    spans: Vec<(&'static str, std::time::Duration)>,
}

impl Timer {
    fn on() -> Self {
        Timer {
            last: Some(std::time::Instant::now()),
            spans: Vec::new(),
        }
    }

    fn off() -> Self {
        Timer {
            last: None,
            spans: Vec::new(),
        }
    }

    /// Adds the time since the previous lap to `part`.
    fn lap(&mut self, part: &'static str) {
        let Some(last) = self.last else { return };
        let now = std::time::Instant::now();
        match self.spans.iter_mut().find(|(p, _)| *p == part) {
            Some((_, d)) => *d += now - last,
            None => self.spans.push((part, now - last)),
        }
        self.last = Some(now);
    }
}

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
    use std::collections::HashMap;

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

    #[test]
    fn fused_salad_aggregation_equals_candles_ops() {
        let dev = Device::Cpu;
        let (b, t, cd, m, td) = (3, 40, 12, 7, 9);
        let f = Tensor::randn(0f32, 1.0, (b, t, cd), &dev).unwrap();
        let s = Tensor::randn(0f32, 2.0, (b, t, m), &dev).unwrap();
        let token = Tensor::randn(0f32, 1.0, (b, td), &dev).unwrap();
        let dust = Tensor::new(0.7f32, &dev).unwrap();
        let got = heads::salad_aggregate(&f, &s, &token, &dust).unwrap().unwrap();
        let want = composed_salad_aggregate(&f, &s, &token, &dust).unwrap();
        assert_eq!(got.dims(), &[b, td + cd * m]);
        let d = kernels::max_abs_diff(&got, &want);
        assert!(d < 1e-6, "{d}");
        // As many tokens as clusters: the dustbin takes no mass.
        let (f, s) = (f.narrow(1, 0, m).unwrap(), s.narrow(1, 0, m).unwrap());
        let got = heads::salad_aggregate(&f, &s, &token, &dust).unwrap().unwrap();
        let d = kernels::max_abs_diff(&got, &composed_salad_aggregate(&f, &s, &token, &dust).unwrap());
        assert!(d < 1e-6, "{d}");
        assert!(heads::salad_aggregate(&f, &s.narrow(1, 0, 1).unwrap(), &token, &dust).is_err());
    }

    #[test]
    fn fused_gem_pooling_equals_candles_ops() {
        let dev = Device::Cpu;
        // 70 patch tokens: two full row blocks and a partial one; some values below the clamp.
        let out = Tensor::randn(0.5f32, 1.0, (3, 71, 10), &dev).unwrap();
        for p in [3.0f32, 1.0, 4.7] {
            let p = Tensor::new(&[p], &dev).unwrap();
            let got = heads::gem_pool(&out, &p).unwrap().unwrap();
            let want = composed_gem_pool(&out, &p).unwrap();
            assert_eq!(got.dims(), &[3, 10]);
            let d = kernels::max_abs_diff(&got, &want);
            assert!(d < 1e-5, "{d}");
        }
        let p = Tensor::new(&[3.0f32], &dev).unwrap();
        assert!(
            heads::gem_pool(&out.narrow(1, 0, 1).unwrap(), &p).is_err(),
            "no patch tokens"
        );
        let tracked = candle_core::Var::from_tensor(&p).unwrap();
        assert!(
            heads::gem_pool(&out, tracked.as_tensor()).unwrap().is_none(),
            "a gradient is needed"
        );
    }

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
