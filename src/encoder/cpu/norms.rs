//! The backbone's residual adds fused with every layer norm that reads their sums, in one threaded pass
//! over the rows: `y = x + a * gamma`, then from one mean and variance of each row of `y` the next
//! norm of the backbone and each branch's `t = LN_a(y) + b`, and from `t` Mona's input mix
//! `LN(t) * gamma + t * gammax` on the patch tokens. Run one after another, candle's layer norm, the
//! add and the mix read and write every block's `[B, N, D]` activations twelve times; here each row
//! stays in the core's cache from the add to the last output. No backward pass: None where a gradient
//! is needed or the tensors are not f32 on the CPU, and the caller composes its own ops then.

use super::kernels::{assume_init, contiguous_f32, dispatch, on_cpu, output, row_moments, Shared, CHUNK};
use candle_core::{bail, Device, Result, Storage, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// A layer norm's affine parameters `[D]` and its epsilon.
#[derive(Clone, Copy)]
pub struct NormParams<'a> {
    pub weight: &'a Tensor,
    pub bias: &'a Tensor,
    pub eps: f64,
}

/// What one bypass branch takes from a block's output `y`: `t = LN_a(y) + running`, and Mona's input
/// mix of `t`.
#[derive(Clone, Copy)]
pub struct BranchEntry<'a> {
    pub norm_a: NormParams<'a>,
    /// The branch's running tensor before this block's adapter, `[B, N, D]`.
    pub running: &'a Tensor,
    /// Mona's own layer norm.
    pub mix_norm: NormParams<'a>,
    pub gamma: &'a Tensor,
    pub gammax: &'a Tensor,
}

/// The outputs of [`residual_norms`].
pub struct Fused {
    /// `x + a * gamma`, `[B, N, D]`.
    pub sum: Tensor,
    /// The requested norm of the sum.
    pub norm: Option<Tensor>,
    /// Per branch entry: `t` `[B, N, D]` and its mix `[B, N - 1, D]`.
    pub branches: Vec<(Tensor, Tensor)>,
}

/// Everything a row task reads and writes.
struct Job<'a> {
    d: usize,
    tokens: usize,
    x: &'a [f32],
    a: &'a [f32],
    gamma: &'a [f32],
    /// weight, bias and epsilon of the norm of the sum.
    norm: Option<(&'a [f32], &'a [f32], f32)>,
    norm_out: Shared,
    sum_out: Shared,
    entries: Vec<EntryJob<'a>>,
}

struct EntryJob<'a> {
    norm_a: (&'a [f32], &'a [f32], f32),
    running: &'a [f32],
    mix_norm: (&'a [f32], &'a [f32], f32),
    gamma: &'a [f32],
    gammax: &'a [f32],
    t_out: Shared,
    mix_out: Shared,
}

/// `out = (v - mean) * rstd * w + b (+ add)`.
#[inline(always)]
fn normalise(v: &[f32], (mean, rstd): (f32, f32), w: &[f32], b: &[f32], add: Option<&[f32]>, out: &mut [f32]) {
    let affine = out.iter_mut().zip(v).zip(w.iter().zip(b));
    match add {
        Some(add) => affine
            .zip(add)
            .for_each(|(((o, v), (w, b)), a)| *o = (v - mean) * rstd * w + b + a),
        None => affine.for_each(|((o, v), (w, b))| *o = (v - mean) * rstd * w + b),
    }
}

/// Rows `r0..r1` of every output.
#[inline(always)]
fn rows(job: &Job, r0: usize, r1: usize) {
    let d = job.d;
    for r in r0..r1 {
        let span = r * d..(r + 1) * d;
        // SAFETY: row r of each output belongs to this task alone, and every output holds `rows * d`
        // elements (the mix `images * (tokens - 1) * d`, written only for patch rows).
        let row = |out: Shared, i: usize| unsafe { std::slice::from_raw_parts_mut(out.ptr().add(i * d), d) };
        let y = row(job.sum_out, r);
        let (x, a) = (&job.x[span.clone()], &job.a[span.clone()]);
        y.iter_mut()
            .zip(x.iter().zip(a))
            .zip(job.gamma)
            .for_each(|((y, (x, a)), g)| *y = x + a * g);
        let y: &[f32] = y;
        let (mean, var) = row_moments(y);
        let stats = |eps: f32| (mean, 1.0 / (var + eps).sqrt());
        if let Some((w, b, eps)) = job.norm {
            normalise(y, stats(eps), w, b, None, row(job.norm_out, r));
        }
        let (image, token) = (r / job.tokens, r % job.tokens);
        for e in &job.entries {
            let (w, b, eps) = e.norm_a;
            let t = row(e.t_out, r);
            normalise(y, stats(eps), w, b, Some(&e.running[span.clone()]), t);
            if token > 0 {
                let (w, b, eps) = e.mix_norm;
                let mix = row(e.mix_out, image * (job.tokens - 1) + token - 1);
                let t: &[f32] = t;
                let (mean, var) = row_moments(t);
                normalise(t, (mean, 1.0 / (var + eps).sqrt()), w, b, None, mix);
                mix.iter_mut()
                    .zip(t)
                    .zip(e.gamma.iter().zip(e.gammax))
                    .for_each(|((m, t), (g, gx))| *m = *m * g + t * gx);
            }
        }
    }
}

/// `sum = x + a * gamma` for `x`, `a` `[B, N, D]` and `gamma` `[D]`; with `norm`, that norm of the
/// sum; per entry of `entries`, `t = LN_a(sum) + running` and Mona's mix of `t`'s patch tokens. None
/// where a gradient is needed or the tensors are not f32 on the CPU.
pub fn residual_norms(
    x: &Tensor,
    a: &Tensor,
    gamma: &Tensor,
    norm: Option<NormParams>,
    entries: &[BranchEntry],
) -> Result<Option<Fused>> {
    // Every tensor the kernel reads, in the order `Job` takes them, and whether it is an activation
    // `[B, N, D]` rather than a per-channel `[D]` parameter.
    let mut all = vec![(x, true), (a, true), (gamma, false)];
    if let Some(n) = norm {
        all.extend([(n.weight, false), (n.bias, false)]);
    }
    for e in entries {
        all.extend([(e.norm_a.weight, false), (e.norm_a.bias, false), (e.running, true)]);
        all.extend([e.mix_norm.weight, e.mix_norm.bias, e.gamma, e.gammax].map(|p| (p, false)));
    }
    if all.iter().any(|(t, _)| t.track_op() || !on_cpu(t)) {
        return Ok(None);
    }
    let (b, n, d) = x.dims3()?;
    let (full, channels) = ([b, n, d], [d]);
    let fits = |(t, activation): &(&Tensor, bool)| t.dims() == if *activation { &full[..] } else { &channels };
    if !all.iter().all(fits) || (!entries.is_empty() && n < 2) {
        bail!(
            "fused norms: {} tokens; tensors of shapes {:?}",
            n,
            all.iter().map(|(t, _)| t.dims().to_vec()).collect::<Vec<_>>()
        )
    }
    let owned: Vec<Tensor> = all.iter().map(|(t, _)| t.contiguous()).collect::<Result<_>>()?;
    let guards: Vec<_> = owned.iter().map(Tensor::storage_and_layout).collect();
    let views = guards
        .iter()
        .map(|(storage, layout)| match &**storage {
            Storage::Cpu(s) => contiguous_f32(s, layout, "fused norms"),
            _ => bail!("fused norms: CPU tensors expected"),
        })
        .collect::<Result<Vec<_>>>()?;
    let mut views = views.into_iter();
    let mut take = || views.next().expect("one view per tensor in `all`");
    let rows_total = b * n;
    let mut sum_out = output(rows_total * d);
    let mut norm_out = output(if norm.is_some() { rows_total * d } else { 0 });
    let mut outs: Vec<[Vec<MaybeUninit<f32>>; 2]> = entries
        .iter()
        .map(|_| [output(rows_total * d), output(b * (n - 1) * d)])
        .collect();
    let (x, a, gamma) = (take(), take(), take());
    let norm_params = norm.map(|p| (take(), take(), p.eps as f32));
    let entry_jobs = entries
        .iter()
        .zip(outs.iter_mut())
        .map(|(e, [t, mix])| EntryJob {
            norm_a: (take(), take(), e.norm_a.eps as f32),
            running: take(),
            mix_norm: (take(), take(), e.mix_norm.eps as f32),
            gamma: take(),
            gammax: take(),
            t_out: Shared(t.as_mut_ptr().cast()),
            mix_out: Shared(mix.as_mut_ptr().cast()),
        })
        .collect();
    let job = Job {
        d,
        tokens: n,
        x,
        a,
        gamma,
        norm: norm_params,
        norm_out: Shared(norm_out.as_mut_ptr().cast()),
        sum_out: Shared(sum_out.as_mut_ptr().cast()),
        entries: entry_jobs,
    };
    let per_task = (CHUNK / d.max(1)).max(1);
    (0..rows_total.div_ceil(per_task)).into_par_iter().for_each(|task| {
        let (r0, r1) = (task * per_task, ((task + 1) * per_task).min(rows_total));
        let job = &job;
        dispatch!(rows(job: &Job, r0: usize, r1: usize))
    });
    let dev = Device::Cpu;
    // SAFETY: the tasks cover every row, and `rows` writes each output's part of every row: the sum and
    // the norm whole, each `t` whole and each mix for the rows of patch tokens, which are all its rows.
    let tensor = |v: Vec<MaybeUninit<f32>>, dims: &[usize]| unsafe { Tensor::from_vec(assume_init(v), dims, &dev) };
    Ok(Some(Fused {
        sum: tensor(sum_out, &full)?,
        norm: norm.map(|_| tensor(norm_out, &full)).transpose()?,
        branches: outs
            .into_iter()
            .map(|[t, mix]| Ok((tensor(t, &full)?, tensor(mix, &[b, n - 1, d])?)))
            .collect::<Result<_>>()?,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoder::cpu::kernels::max_abs_diff;

    fn ln(x: &Tensor, p: &NormParams) -> Tensor {
        candle_nn::ops::layer_norm(&x.contiguous().unwrap(), p.weight, p.bias, p.eps as f32).unwrap()
    }

    #[test]
    fn fused_norms_equal_the_composed_ops() {
        let dev = Device::Cpu;
        let (b, n, d) = (3, 70, 257);
        let r = |dims: &[usize]| Tensor::randn(0f32, 1.0, dims, &dev).unwrap();
        let (x, a) = (r(&[b, n, d]), r(&[b, n, d]));
        let gamma = r(&[d]);
        let p: Vec<Tensor> = (0..10).map(|_| r(&[d])).collect();
        let norm = NormParams {
            weight: &p[0],
            bias: &p[1],
            eps: 1e-6,
        };
        let runs = [r(&[b, n, d]), r(&[b, n, d])];
        let entry = |i: usize| BranchEntry {
            norm_a: NormParams {
                weight: &p[2 + 4 * i],
                bias: &p[3 + 4 * i],
                eps: 1e-6,
            },
            running: &runs[i],
            mix_norm: NormParams {
                weight: &p[4 + 4 * i],
                bias: &p[5 + 4 * i],
                eps: 1e-5,
            },
            gamma: &p[4 + 4 * (1 - i)],
            gammax: &p[5 + 4 * (1 - i)],
        };
        let entries = [entry(0), entry(1)];
        let got = residual_norms(&x, &a, &gamma, Some(norm), &entries).unwrap().unwrap();
        let sum = (&x + a.broadcast_mul(&gamma).unwrap()).unwrap();
        let close = |got: &Tensor, want: &Tensor| {
            assert_eq!(got.dims(), want.dims());
            let e = max_abs_diff(got, want);
            assert!(e < 2e-5, "{e}");
        };
        close(&got.sum, &sum);
        close(got.norm.as_ref().unwrap(), &ln(&sum, &norm));
        for ((t, mix), e) in got.branches.iter().zip(&entries) {
            let want_t = (ln(&sum, &e.norm_a) + e.running).unwrap();
            close(t, &want_t);
            let patches = want_t.narrow(1, 1, n - 1).unwrap();
            let want_mix = (ln(&patches, &e.mix_norm).broadcast_mul(e.gamma).unwrap()
                + patches.broadcast_mul(e.gammax).unwrap())
            .unwrap();
            close(mix, &want_mix);
        }
        let plain = residual_norms(&x, &a, &gamma, None, &[]).unwrap().unwrap();
        close(&plain.sum, &sum);
        assert!(plain.norm.is_none() && plain.branches.is_empty());
        let tracked = candle_core::Var::from_tensor(&gamma).unwrap();
        assert!(residual_norms(&x, &a, tracked.as_tensor(), None, &[])
            .unwrap()
            .is_none());
        let wrong = r(&[b, n, d + 1]);
        assert!(residual_norms(&x, &wrong, &gamma, None, &[]).is_err());
    }
}
