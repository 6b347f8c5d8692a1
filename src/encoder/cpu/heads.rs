//! The heads' pooling on the CPU, each one pass where candle runs a chain of small ops per batch:
//! - GeM over the patch tokens plus the class token, the height head's input;
//! - SALAD's aggregation per image: the dustbin row, three log-domain Sinkhorn iterations, the
//!   assignment-weighted sum of the cluster features, and the three L2 normalisations.
//!
//! No backward pass: None where a gradient is needed or the tensors are not f32 on the CPU, and the model
//! composes candle's ops then.

use super::kernels::{contiguous_f32, on_cpu};
use super::products::gemm_f32;
use candle_core::{bail, CpuStorage, CustomOp1, Device, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Patch-token rows per parallel work item of GeM: several items per image, so one image spreads over
/// the threads.
const GEM_ROWS: usize = 32;

/// `(mean_t max(x_t, 1e-6)^p)^(1/p) + cls` per channel, from `[B, N, D]` (the class token first) to
/// `[B, D]`, with `x^p` as `exp(p ln x)` like the composed head.
struct GemPool {
    p: f32,
}

impl CustomOp1 for GemPool {
    fn name(&self) -> &'static str {
        "gem-pool"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "gem pool")?;
        let &[b, n, d] = l.shape().dims() else {
            bail!("gem pool: [B, N, D] input expected, got {:?}", l.shape())
        };
        if n < 2 || d == 0 {
            bail!("gem pool: a class token and patch tokens expected, got {:?}", l.shape())
        }
        let p = self.p;
        let mut out = vec![0f32; b * d];
        out.par_chunks_mut(d).zip(x.par_chunks(n * d)).for_each(|(o, image)| {
            let (cls, patches) = image.split_at(d);
            let sums = patches
                .par_chunks(GEM_ROWS * d)
                .map(|rows| {
                    let mut acc = vec![0f32; d];
                    for row in rows.chunks_exact(d) {
                        acc.iter_mut()
                            .zip(row)
                            .for_each(|(a, &v)| *a += (p * v.max(1e-6).ln()).exp());
                    }
                    acc
                })
                .reduce(
                    || vec![0f32; d],
                    |mut a, b| {
                        a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
                        a
                    },
                );
            let tokens = (n - 1) as f32;
            o.iter_mut()
                .zip(&sums)
                .zip(cls)
                .for_each(|((o, s), c)| *o = ((s / tokens).ln() / p).exp() + c);
        });
        Ok((CpuStorage::F32(out), Shape::from((b, d))))
    }
}

/// GeM's pooled patch tokens plus the class token, `[B, D]`, from a branch's output `[B, N, D]` and
/// the learnt exponent `p` (`[1]`). None where a gradient is needed or the tensors are not f32 on the
/// CPU.
pub fn gem_pool(out: &Tensor, p: &Tensor) -> Result<Option<Tensor>> {
    if [out, p].iter().any(|t| t.track_op() || !on_cpu(t)) {
        return Ok(None);
    }
    let p = p.flatten_all()?.to_vec1::<f32>()?;
    let &[p] = p.as_slice() else {
        bail!("gem pool: one exponent expected, got {}", p.len())
    };
    out.contiguous()?.apply_op1_no_bwd(&GemPool { p }).map(Some)
}

/// `ln(sum(exp(x)))` over `x`, shifted by its maximum.
fn log_sum_exp(x: impl Iterator<Item = f32> + Clone) -> f32 {
    let max = x.clone().fold(f32::NEG_INFINITY, f32::max);
    if max == f32::NEG_INFINITY {
        return max;
    }
    x.map(|v| (v - max).exp()).sum::<f32>().ln() + max
}

/// `v / max(||v||, 1e-12)` in place.
fn l2_normalise(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= n);
}

/// One image's descriptor into `out` (`token_dim + cluster_dim * m`) from its cluster features `f`
/// `[T, cluster_dim]`, scores `s` `[T, m]` (both channels-last) and global token `token`.
fn image(f: &[f32], s: &[f32], token: &[f32], dust: f32, (tn, m): (usize, usize), out: &mut [f32]) {
    let cd = f.len() / tn;
    let rows = m + 1;
    // scores[i][j]: cluster i (the dustbin last) of token j.
    let mut scores = vec![dust; rows * tn];
    for (j, sj) in s.chunks_exact(m).enumerate() {
        for (i, v) in sj.iter().enumerate() {
            scores[i * tn + j] = *v;
        }
    }
    let norm = -((tn + m) as f32).ln();
    // The dustbin's mass is T - m; with as many clusters as tokens its log is -inf and it takes none.
    let log_a = |i: usize| {
        if i == m {
            norm + (tn as f32 - m as f32).ln()
        } else {
            norm
        }
    };
    let (mut u, mut v) = (vec![0f32; rows], vec![0f32; tn]);
    for _ in 0..3 {
        for (i, ui) in u.iter_mut().enumerate() {
            let row = &scores[i * tn..(i + 1) * tn];
            *ui = log_a(i) - log_sum_exp(row.iter().zip(&v).map(|(s, v)| s + v));
        }
        for (j, vj) in v.iter_mut().enumerate() {
            *vj = norm - log_sum_exp((0..rows).map(|i| scores[i * tn + j] + u[i]));
        }
    }
    // The assignment p[i][j] of the real clusters, in place of their scores.
    let p = &mut scores[..m * tn];
    for (i, row) in p.chunks_exact_mut(tn).enumerate() {
        row.iter_mut()
            .zip(&v)
            .for_each(|(s, v)| *s = (*s + u[i] + v - norm).exp());
    }
    let (tok, agg) = out.split_at_mut(token.len());
    tok.copy_from_slice(token);
    l2_normalise(tok);
    // agg[c][i] = sum_j f[j][c] p[i][j]: f^T (columns cd apart) times p^T (columns tn apart).
    // SAFETY: f is tn x cd and p m x tn, both dense; agg is cd x m, written whole by gemm (k = tn > 0).
    unsafe {
        gemm_f32(
            (cd, m, tn),
            1.0,
            (f.as_ptr(), 1, cd),
            (p.as_ptr(), 1, tn),
            (agg.as_mut_ptr(), m),
            1,
        )
    };
    let mut norms = vec![0f32; m];
    for row in agg.chunks_exact(m) {
        norms.iter_mut().zip(row).for_each(|(n, x)| *n += x * x);
    }
    norms.iter_mut().for_each(|n| *n = n.sqrt().max(1e-12));
    for row in agg.chunks_exact_mut(m) {
        row.iter_mut().zip(&norms).for_each(|(x, n)| *x /= n);
    }
    l2_normalise(out);
}

/// SALAD's place descriptors `[B, token_dim + cluster_dim * m]` from the cluster features `f`
/// `[B, T, cluster_dim]` and scores `s` `[B, T, m]` of the patch tokens (channels-last), the global
/// token `token` `[B, token_dim]` and the dustbin score `dust` (a scalar). None where a gradient is
/// needed or the tensors are not f32 on the CPU.
pub fn salad_aggregate(f: &Tensor, s: &Tensor, token: &Tensor, dust: &Tensor) -> Result<Option<Tensor>> {
    if [f, s, token, dust].iter().any(|t| t.track_op() || !on_cpu(t)) {
        return Ok(None);
    }
    let (b, tn, cd) = f.dims3()?;
    let (sb, stn, m) = s.dims3()?;
    let (tb, td) = token.dims2()?;
    if sb != b || tb != b || stn != tn || m == 0 || tn == 0 || cd == 0 {
        bail!(
            "salad: features {:?}, scores {:?}, token {:?}: one batch, the same tokens, none empty",
            f.dims(),
            s.dims(),
            token.dims()
        )
    }
    let dust = dust.to_scalar::<f32>()?;
    let [f, s, token] = [f, s, token].map(|t| t.flatten_all().and_then(|t| t.to_vec1::<f32>()));
    let (f, s, token) = (f?, s?, token?);
    let width = td + cd * m;
    let mut out = vec![0f32; b * width];
    out.par_chunks_mut(width).enumerate().for_each(|(i, out)| {
        image(
            &f[i * tn * cd..(i + 1) * tn * cd],
            &s[i * tn * m..(i + 1) * tn * m],
            &token[i * td..(i + 1) * td],
            dust,
            (tn, m),
            out,
        )
    });
    Tensor::from_vec(out, (b, width), &Device::Cpu).map(Some)
}
