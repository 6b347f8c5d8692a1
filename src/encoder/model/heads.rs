//! The heads: GeM pooling to the height descriptor and SALAD's optimal-transport aggregation to the
//! place descriptor, both L2-normalised.

use super::layers::{conv1x1_as_dense, dense, drop, Dense, Dropout};
use crate::encoder::cpu::bf16::Kernels;
use crate::encoder::cpu::heads;
use crate::encoder::Config;
use candle_core::{DType, Result, Tensor};
use candle_nn::VarBuilder;

pub(super) fn l2_normalize(x: &Tensor, dim: usize) -> Result<Tensor> {
    let n = x.sqr()?.sum_keepdim(dim)?.sqrt()?.clamp(1e-12, f64::INFINITY)?;
    x.broadcast_div(&n)
}

/// GeM pooling of the patch tokens plus the class token, projected to the height descriptor.
pub(super) struct Gem {
    /// The learnable exponent, `[1]`.
    pub(super) p: Tensor,
    pub(super) fc: Dense,
}

impl Gem {
    pub(super) fn new(cfg: &Config, vb: VarBuilder, kernels: Option<&'static Kernels>) -> Result<Self> {
        Ok(Gem {
            p: vb.get(1, "p")?,
            fc: dense(cfg.hidden, cfg.height_dim, vb.pp("fc"), kernels)?,
        })
    }

    /// `x^p` as `exp(p ln x)`, since `powf` takes a constant exponent and p is learnt.
    pub(super) fn forward(&self, out: &Tensor) -> Result<Tensor> {
        let pooled = match heads::gem_pool(out, &self.p)? {
            Some(pooled) => pooled,
            None => composed_gem_pool(out, &self.p)?,
        };
        l2_normalize(&self.fc.forward(&pooled)?, 1)
    }
}

/// GeM's pooled patch tokens plus the class token in candle's ops (differentiable in `out` and `p`).
pub(super) fn composed_gem_pool(out: &Tensor, p: &Tensor) -> Result<Tensor> {
    let n = out.dim(1)?;
    let cls = out.narrow(1, 0, 1)?.squeeze(1)?;
    let patches = out.narrow(1, 1, n - 1)?;
    let powered = patches.clamp(1e-6, f64::INFINITY)?.log()?.broadcast_mul(p)?.exp()?;
    powered.mean(1)?.log()?.broadcast_div(p)?.exp()? + cls
}

/// SALAD: optimal-transport assignment of patch features to clusters with a dustbin, plus a global token.
pub(super) struct Salad {
    pub(super) token1: Dense,
    pub(super) token2: Dense,
    pub(super) cluster1: Dense,
    pub(super) cluster2: Dense,
    pub(super) score1: Dense,
    pub(super) score2: Dense,
    /// The dustbin score, a scalar.
    pub(super) dust_bin: Tensor,
}

impl Salad {
    pub(super) fn new(cfg: &Config, vb: VarBuilder, kernels: Option<&'static Kernels>) -> Result<Self> {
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

    pub(super) fn forward(&self, out: &Tensor, dropout: Option<&Dropout>) -> Result<Tensor> {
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
pub(super) fn composed_salad_aggregate(f: &Tensor, s: &Tensor, t: &Tensor, dust_bin: &Tensor) -> Result<Tensor> {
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
pub(super) fn sinkhorn(scores: &Tensor, m: usize, n: usize) -> Result<Tensor> {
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
pub(super) fn logsumexp(x: &Tensor, dim: usize) -> Result<Tensor> {
    let max = x.max_keepdim(dim)?.detach();
    let s = x.broadcast_sub(&max)?.exp()?.sum_keepdim(dim)?.log()?;
    s.broadcast_add(&max)?.squeeze(dim)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoder::cpu::kernels;
    use candle_core::Device;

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
}
