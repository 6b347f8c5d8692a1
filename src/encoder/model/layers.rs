//! The layers every part of the network is made of: layer norms, linear layers on the kernel the
//! precision picks, dropout for training, and the per-part timer of the profile.

use crate::encoder::cpu::bf16::{self, Kernels};
use crate::encoder::cpu::kernels::Tail;
use crate::encoder::cpu::norms::NormParams;
use crate::encoder::cpu::packed::PackedLinear;
use crate::encoder::cpu::products;
use crate::encoder::Precision;
use candle_core::{bail, Result, Tensor, D};
use candle_nn::{Linear, VarBuilder};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::cell::RefCell;

/// LayerNorm with affine parameters. It runs candle's fused kernel unless the input or a parameter needs
/// a gradient: the fused kernel has no backward pass, so training goes through plain ops.
pub(super) struct Norm {
    pub(super) weight: Tensor,
    pub(super) bias: Tensor,
    pub(super) eps: f64,
}

impl Norm {
    pub(super) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !(x.track_op() || self.weight.track_op() || self.bias.track_op()) {
            return candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps as f32);
        }
        let centred = x.broadcast_sub(&x.mean_keepdim(D::Minus1)?)?;
        let std = (centred.sqr()?.mean_keepdim(D::Minus1)? + self.eps)?.sqrt()?;
        let normed = centred.broadcast_div(&std)?;
        (&normed * per_channel(&self.weight, &normed)?)? + per_channel(&self.bias, &normed)?
    }

    pub(super) fn params(&self) -> NormParams<'_> {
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
pub(super) fn per_channel(v: &Tensor, like: &Tensor) -> Result<Tensor> {
    if !v.track_op() {
        return v.broadcast_as(like.shape());
    }
    let c = v.elem_count();
    let rows = like.elem_count() / c;
    Tensor::ones((rows, 1), v.dtype(), v.device())?
        .matmul(&v.reshape((1, c))?)?
        .reshape(like.shape())
}

pub(super) fn ln(dim: usize, eps: f64, vb: VarBuilder) -> Result<Norm> {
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

    pub(super) fn apply(&self, x: &Tensor, p: f32) -> Result<Tensor> {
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

pub(super) fn drop(d: Option<&Dropout>, x: Tensor, p: impl Fn(&Dropout) -> f32) -> Result<Tensor> {
    match d {
        Some(d) => d.apply(&x, p(d)),
        None => Ok(x),
    }
}

/// The bf16 kernels when the model runs in bf16.
pub(super) fn kernels_for(precision: Precision) -> Result<Option<&'static Kernels>> {
    match precision {
        Precision::F32 => Ok(None),
        Precision::Bf16 => bf16::kernels().map(Some).map_err(candle_core::Error::msg),
    }
}

/// A linear layer: candle's f32 product, or one of [`PackedLinear`]'s from weights laid out once, at
/// load (the f32 weights are not kept then): bf16, or f32 on hevpr's AVX-512 kernel for a frozen layer.
/// Only candle's layers have gradients: training builds its branches in f32 with variables for what it
/// trains, and nothing upstream of a frozen layer is trained (the branches run beside the backbone).
pub(super) enum Dense {
    F32(Linear),
    Frozen(PackedLinear),
}

impl Dense {
    /// The layer `f32` in the model's precision (`kernels` for bf16). In f32 a layer whose weights are
    /// not variables (frozen) leaves candle's product for hevpr's kernel on a CPU with AVX-512.
    pub(super) fn new(f32: Linear, kernels: Option<&'static Kernels>) -> Result<Dense> {
        let frozen = !f32.weight().is_variable() && !f32.bias().is_some_and(Tensor::is_variable);
        if kernels.is_none() && !(frozen && f32.weight().device().is_cpu() && PackedLinear::f32_runs()) {
            return Ok(Dense::F32(f32));
        }
        let (out_dim, in_dim) = f32.weight().dims2()?;
        let w: Vec<f32> = f32.weight().flatten_all()?.to_vec1()?;
        let b = f32.bias().map(|b| b.to_vec1()).transpose()?;
        Ok(match kernels {
            Some(kernels) => Dense::Frozen(PackedLinear::bf16(kernels, &w, b, out_dim, in_dim)),
            None => match PackedLinear::f32(&w, b, out_dim, in_dim) {
                Some(l) => Dense::Frozen(l),
                None => Dense::F32(f32),
            },
        })
    }

    /// `x @ w.T + b` over the last axis of `x`.
    pub(super) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_tail(x, Tail::None)
    }

    /// `tail(x @ w.T + b)`: fused on the CPU, candle's ops where a gradient is needed. Those fold the
    /// leading axes into one: candle's Linear broadcasts the weight, which is slow for 3-D inputs.
    pub(super) fn forward_tail(&self, x: &Tensor, tail: Tail) -> Result<Tensor> {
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

pub(super) fn dense(cin: usize, cout: usize, vb: VarBuilder, kernels: Option<&'static Kernels>) -> Result<Dense> {
    Dense::new(candle_nn::linear(cin, cout, vb)?, kernels)
}

/// A 1x1 convolution stored as `[out, in, 1, 1]`, applied to channels-last tokens as a linear map.
pub(super) fn conv1x1_as_dense(
    cin: usize,
    cout: usize,
    vb: VarBuilder,
    kernels: Option<&'static Kernels>,
) -> Result<Dense> {
    let w = vb.get((cout, cin, 1, 1), "weight")?.reshape((cout, cin))?;
    let b = vb.get(cout, "bias")?;
    Dense::new(Linear::new(w, Some(b)), kernels)
}

/// Accumulates wall time per named part of a forward pass when on; free when off.
pub(super) struct Timer {
    pub(super) last: Option<std::time::Instant>,
    pub(super) spans: Vec<(&'static str, std::time::Duration)>,
}

impl Timer {
    pub(super) fn on() -> Self {
        Timer {
            last: Some(std::time::Instant::now()),
            spans: Vec::new(),
        }
    }

    pub(super) fn off() -> Self {
        Timer {
            last: None,
            spans: Vec::new(),
        }
    }

    /// Adds the time since the previous lap to `part`.
    pub(super) fn lap(&mut self, part: &'static str) {
        let Some(last) = self.last else { return };
        let now = std::time::Instant::now();
        match self.spans.iter_mut().find(|(p, _)| *p == part) {
            Some((_, d)) => *d += now - last,
            None => self.spans.push((part, now - last)),
        }
        self.last = Some(now);
    }
}
