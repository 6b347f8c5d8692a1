//! The Mona adapters' fused CPU ops: the input mix (layer norm and two scales) and residual, the dilated
//! depth-wise 3x3 convolution with its bias and residual, and the 1x1 projection's residual, centre mask
//! and GELU. Like [`super::kernels`]' ops they split rows over rayon's threads, run AVX2 + FMA code where
//! the CPU has it and have no backward pass: each returns None (or composes candle's ops) where a
//! gradient is needed.

use super::kernels::{assume_init, contiguous_f32, dispatch, exp, gelu, on_cpu, output, row_moments};
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;

struct Depthwise {
    dilation: usize,
}

impl CustomOp3 for Depthwise {
    fn name(&self) -> &'static str {
        "fused-depthwise-3x3"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let p = contiguous_f32(s1, l1, "depthwise")?;
        let taps = contiguous_f32(s2, l2, "depthwise taps")?;
        let bias = contiguous_f32(s3, l3, "depthwise bias")?;
        let [_, g, g2, a] = l1.shape().dims() else {
            bail!("depthwise: [B, g, g, A] input expected, got {:?}", l1.shape())
        };
        let (g, a, d) = (*g, *a, self.dilation as isize);
        if *g2 != g || taps.len() != 9 * a || bias.len() != a {
            bail!(
                "depthwise: input {:?}, {} taps, {} biases",
                l1.shape(),
                taps.len(),
                bias.len()
            )
        }
        let mut out = vec![0f32; p.len()];
        out.par_chunks_mut(g * a).enumerate().for_each(|(row, o)| {
            let (bi, i) = (row / g, (row % g) as isize);
            let image = &p[bi * g * g * a..(bi + 1) * g * g * a];
            for j in 0..g as isize {
                let oc = &mut o[j as usize * a..(j as usize + 1) * a];
                let centre = &image[(i as usize * g + j as usize) * a..][..a];
                oc.iter_mut().zip(centre).zip(bias).for_each(|((o, c), bb)| *o = c + bb);
                for ky in 0..3isize {
                    let y = i + (ky - 1) * d;
                    if y < 0 || y >= g as isize {
                        continue;
                    }
                    for kx in 0..3isize {
                        let x = j + (kx - 1) * d;
                        if x < 0 || x >= g as isize {
                            continue;
                        }
                        let src = &image[(y as usize * g + x as usize) * a..][..a];
                        let w = &taps[(ky * 3 + kx) as usize * a..][..a];
                        oc.iter_mut().zip(src).zip(w).for_each(|((o, s), w)| *o += s * w);
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// `p + bias + depthwise(p)` for a channels-last `[B, g, g, A]` map: the dilated 3x3 convolution (zero
/// padding = dilation) with `taps` `[9, A]` (row = ky * 3 + kx) and `bias` `[A]`. None when a gradient is
/// needed; the caller then composes candle's ops.
pub fn depthwise_residual(p: &Tensor, taps: &Tensor, bias: &Tensor, dilation: usize) -> Result<Option<Tensor>> {
    if p.track_op() || taps.track_op() || bias.track_op() || !on_cpu(p) {
        return Ok(None);
    }
    p.contiguous()?
        .apply_op3_no_bwd(&taps.contiguous()?, &bias.contiguous()?, &Depthwise { dilation })
        .map(Some)
}

/// `gelu(mask(a + z))` per image of `[B, g*g, A]` maps, `mask` being the centre mask or nothing.
struct AdapterMid {
    grid: usize,
    centre_mask: bool,
}

impl CustomOp2 for AdapterMid {
    fn name(&self) -> &'static str {
        "fused-adapter-mid"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        #[inline(always)]
        fn image(a: &[f32], z: &[f32], d2: Option<&[f32]>, y: &mut [f32]) {
            y.iter_mut().zip(a).zip(z).for_each(|((y, a), z)| *y = a + z);
            if let Some(d2) = d2 {
                let c = y.len() / d2.len();
                let t = d2.len() as f32;
                let mut mean = vec![0f32; c];
                for row in y.chunks_exact(c) {
                    mean.iter_mut().zip(row).for_each(|(m, v)| *m += v);
                }
                mean.iter_mut().for_each(|m| *m /= t);
                let mut var = vec![0f32; c];
                for row in y.chunks_exact(c) {
                    var.iter_mut()
                        .zip(row)
                        .zip(&mean)
                        .for_each(|((s, v), m)| *s += (v - m) * (v - m));
                }
                var.iter_mut().for_each(|s| *s /= t);
                for (row, d) in y.chunks_exact_mut(c).zip(d2) {
                    row.iter_mut().zip(&var).for_each(|(v, s)| *v *= exp(-d * s));
                }
            }
            y.iter_mut().for_each(|v| *v = gelu(*v));
        }
        let a = contiguous_f32(s1, l1, "adapter")?;
        let z = contiguous_f32(s2, l2, "adapter")?;
        let g = self.grid;
        let [b, t, c] = l1.shape().dims() else {
            bail!("adapter: [B, g*g, A] input expected, got {:?}", l1.shape())
        };
        if *t != g * g || a.len() != z.len() {
            bail!(
                "adapter: inputs {:?} and {:?} on a {g} x {g} grid",
                l1.shape(),
                l2.shape()
            )
        }
        let d2 = self.centre_mask.then(|| centre_distances(g));
        let mut y = vec![0f32; a.len()];
        let per = t * c;
        if per > 0 {
            y.par_chunks_mut(per)
                .zip(a.par_chunks(per).zip(z.par_chunks(per)))
                .for_each(|(y, (a, z))| {
                    let d2 = d2.as_deref();
                    dispatch!(image(a: &[f32], z: &[f32], d2: Option<&[f32]>, y: &mut [f32]))
                });
        }
        Ok((CpuStorage::F32(y), Shape::from((*b, *t, *c))))
    }
}

/// Per cell of a `g x g` grid, its squared distance from cell (g/2, g/2) over `2 (g/2)^2`: the centre
/// mask's exponent per unit of variance (the authors' Mona centre mask; the centre is cell 8 of 16).
pub fn centre_distances(g: usize) -> Vec<f32> {
    let centre = (g / 2) as f32;
    let denom = 2.0 * (g as f32 / 2.0).powi(2);
    (0..g * g)
        .map(|k| {
            let (i, j) = ((k / g) as f32, (k % g) as f32);
            ((i - centre).powi(2) + (j - centre).powi(2)) / denom
        })
        .collect()
}

/// `gelu(mask(a + z))` for channels-last `[B, g*g, A]` maps: the adapter's 1x1 projection `a` plus its
/// input `z`, the centre mask when `centre_mask`, then GELU (erf), in one threaded pass per image. None
/// when a gradient is needed.
pub fn adapter_mid(a: &Tensor, z: &Tensor, grid: usize, centre_mask: bool) -> Result<Option<Tensor>> {
    if a.track_op() || z.track_op() || !on_cpu(a) || a.shape() != z.shape() {
        return Ok(None);
    }
    a.contiguous()?
        .apply_op2_no_bwd(&z.contiguous()?, &AdapterMid { grid, centre_mask })
        .map(Some)
}

/// Mona's input mix of `t` `[B, N, D]`: `LN(p) * gamma + p * gammax` for the patch tokens `p` (rows
/// 1.. of each image), with `params` `[4, D]` = LN weight, LN bias, gamma, gammax.
struct MonaMix {
    eps: f32,
}

impl CustomOp2 for MonaMix {
    fn name(&self) -> &'static str {
        "fused-mona-mix"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        #[inline(always)]
        fn row(t: &[f32], params: &[f32], eps: f32, y: &mut [MaybeUninit<f32>]) {
            let d = t.len();
            let (w, rest) = params.split_at(d);
            let (b, rest) = rest.split_at(d);
            let (gamma, gammax) = rest.split_at(d);
            let (mean, var) = row_moments(t);
            let rstd = 1.0 / (var + eps).sqrt();
            for (i, y) in y.iter_mut().enumerate() {
                y.write(((t[i] - mean) * rstd * w[i] + b[i]) * gamma[i] + t[i] * gammax[i]);
            }
        }
        let t = contiguous_f32(s1, l1, "mona mix")?;
        let params = contiguous_f32(s2, l2, "mona mix parameters")?;
        let [b, n, d] = l1.shape().dims() else {
            bail!("mona mix: [B, N, D] input expected, got {:?}", l1.shape())
        };
        let (b, n, d) = (*b, *n, *d);
        if n < 2 || params.len() != 4 * d {
            bail!("mona mix: input {:?}, {} parameters", l1.shape(), params.len())
        }
        let eps = self.eps;
        let mut y = output(b * (n - 1) * d);
        y.par_chunks_mut(d).enumerate().for_each(|(r, y)| {
            let src = (r / (n - 1)) * n + r % (n - 1) + 1;
            let t = &t[src * d..(src + 1) * d];
            dispatch!(row(t: &[f32], params: &[f32], eps: f32, y: &mut [MaybeUninit<f32>]))
        });
        // SAFETY: the rows cover y, and `row` writes all of its row.
        Ok((CpuStorage::F32(unsafe { assume_init(y) }), Shape::from((b, n - 1, d))))
    }
}

/// `LN(p) * gamma + p * gammax` for the patch tokens `p = t[:, 1..]` of `t` `[B, N, D]` (Mona's input,
/// LN with `weight`, `bias` and `eps`) in one threaded pass; None when a gradient is needed.
pub fn mona_mix(
    t: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
    gamma: &Tensor,
    gammax: &Tensor,
) -> Result<Option<Tensor>> {
    let params = [weight, bias, gamma, gammax];
    if t.track_op() || params.iter().any(|p| p.track_op()) || !on_cpu(t) {
        return Ok(None);
    }
    let params = Tensor::cat(&params, 0)?;
    t.contiguous()?
        .apply_op2_no_bwd(&params, &MonaMix { eps: eps as f32 })
        .map(Some)
}

/// `[t[:, :1], t[:, 1..] + out]` for `t` `[B, N, D]` and `out` `[B, N - 1, D]`.
struct MonaOut;

impl CustomOp2 for MonaOut {
    fn name(&self) -> &'static str {
        "fused-mona-out"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let t = contiguous_f32(s1, l1, "mona out")?;
        let out = contiguous_f32(s2, l2, "mona out")?;
        let [b, n, d] = l1.shape().dims() else {
            bail!("mona out: [B, N, D] input expected, got {:?}", l1.shape())
        };
        let (b, n, d) = (*b, *n, *d);
        if n < 2 || out.len() != b * (n - 1) * d {
            bail!("mona out: input {:?}, {} added values", l1.shape(), out.len())
        }
        let mut y = output(t.len());
        y.par_chunks_mut(n * d).enumerate().for_each(|(bi, y)| {
            let t = &t[bi * n * d..(bi + 1) * n * d];
            let o = &out[bi * (n - 1) * d..(bi + 1) * (n - 1) * d];
            #[inline(always)]
            fn add(x: &[f32], a: &[f32], y: &mut [MaybeUninit<f32>]) {
                y.iter_mut().zip(x).zip(a).for_each(|((y, x), a)| {
                    y.write(x + a);
                });
            }
            let (y0, yp) = y.split_at_mut(d);
            y0.iter_mut().zip(t).for_each(|(y, t)| {
                y.write(*t);
            });
            let tp = &t[d..];
            dispatch!(add(tp: &[f32], o: &[f32], yp: &mut [MaybeUninit<f32>]))
        });
        // SAFETY: each image's block is written whole: its class token row, then the rest.
        Ok((CpuStorage::F32(unsafe { assume_init(y) }), l1.shape().clone()))
    }
}

/// `[t[:, :1], t[:, 1..] + out]`: Mona's residual onto the patch tokens, the class token passed through.
pub fn mona_out(t: &Tensor, out: &Tensor) -> Result<Tensor> {
    if t.track_op() || out.track_op() || !on_cpu(t) {
        let n = t.dim(1)?;
        return Tensor::cat(&[&t.narrow(1, 0, 1)?, &(t.narrow(1, 1, n - 1)? + out)?], 1);
    }
    t.contiguous()?.apply_op2_no_bwd(&out.contiguous()?, &MonaOut)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoder::cpu::kernels::max_abs_diff;

    #[test]
    fn fused_adapter_ops_equal_candles() {
        let dev = candle_core::Device::Cpu;
        let close = |a: &Tensor, b: &Tensor| {
            let d = max_abs_diff(a, b);
            assert!(d < 1e-5, "{d}");
        };
        let (g, a) = (6, 5);
        let pz = Tensor::randn(0f32, 1.0, (2, g * g, a), &dev).unwrap();
        let z = Tensor::randn(0f32, 1.0, (2, g * g, a), &dev).unwrap();
        let s = (&pz + &z).unwrap();
        let var = s
            .broadcast_sub(&s.mean_keepdim(1).unwrap())
            .unwrap()
            .sqr()
            .unwrap()
            .mean_keepdim(1)
            .unwrap();
        let d2 = Tensor::from_vec(centre_distances(g), (1, g * g, 1), &dev).unwrap();
        let mask = d2.broadcast_mul(&var).unwrap().neg().unwrap().exp().unwrap();
        let masked = (&s * mask).unwrap().gelu_erf().unwrap();
        close(&adapter_mid(&pz, &z, g, true).unwrap().unwrap(), &masked);
        close(
            &adapter_mid(&pz, &z, g, false).unwrap().unwrap(),
            &s.gelu_erf().unwrap(),
        );
        assert_eq!(centre_distances(16)[8 * 16 + 8], 0.0);
        assert_eq!(centre_distances(16)[0], 128.0 / 128.0);
        let x = Tensor::randn(0f32, 2.0, (3, 70, 257), &dev).unwrap();
        let gamma = Tensor::randn(0f32, 1.0, 257, &dev).unwrap();
        let n = x.dim(1).unwrap();
        let patches = x.narrow(1, 1, n - 1).unwrap();
        let [w, b, gx] = [0, 1, 2].map(|_| Tensor::randn(0f32, 1.0, 257, &dev).unwrap());
        let normed = candle_nn::ops::layer_norm(&patches.contiguous().unwrap(), &w, &b, 1e-5).unwrap();
        let want = (normed.broadcast_mul(&gamma).unwrap() + patches.broadcast_mul(&gx).unwrap()).unwrap();
        close(&mona_mix(&x, &w, &b, 1e-5, &gamma, &gx).unwrap().unwrap(), &want);
        let out = Tensor::randn(0f32, 1.0, (3, n - 1, 257), &dev).unwrap();
        let want = Tensor::cat(&[&x.narrow(1, 0, 1).unwrap(), &(&patches + &out).unwrap()], 1).unwrap();
        close(&mona_out(&x, &out).unwrap(), &want);
        let tracked = candle_core::Var::from_tensor(&x).unwrap();
        assert!(mona_mix(tracked.as_tensor(), &w, &b, 1e-5, &gamma, &gx)
            .unwrap()
            .is_none());
        let (g, a, d) = (8, 5, 3);
        let p = Tensor::randn(0f32, 1.0, (2, g, g, a), &dev).unwrap();
        let taps = Tensor::randn(0f32, 1.0, (9, a), &dev).unwrap();
        let bias = Tensor::randn(0f32, 1.0, a, &dev).unwrap();
        let fused = depthwise_residual(&p, &taps, &bias, d).unwrap().unwrap();
        let padded = p.pad_with_zeros(1, d, d).unwrap().pad_with_zeros(2, d, d).unwrap();
        let mut want = (&p + bias.broadcast_as(p.shape()).unwrap()).unwrap();
        for ky in 0..3 {
            for kx in 0..3 {
                let tap = padded.narrow(1, ky * d, g).unwrap().narrow(2, kx * d, g).unwrap();
                let w = taps.get(ky * 3 + kx).unwrap().broadcast_as(p.shape()).unwrap();
                want = (want + (tap * w).unwrap()).unwrap();
            }
        }
        close(&fused, &want);
    }
}
