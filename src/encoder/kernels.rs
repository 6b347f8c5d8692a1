//! Fused CPU kernels for the encoder's non-matmul work, where candle runs one scalar, single-threaded
//! pass per op: GELU (its erf), attention's softmax (its exp) and the adapters' dilated depth-wise 3x3
//! convolution with its bias and residual. Each splits rows over rayon's threads and runs AVX2 + FMA
//! code where the CPU has it. They have no backward pass: the model calls them only on tensors that
//! need no gradient (inference and the frozen backbone) and candle's own ops otherwise.

use candle_core::{bail, CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Elements per parallel work item of the element-wise kernels.
const CHUNK: usize = 1 << 14;

/// e^x to about 2 ulp: Cephes' `expf` range reduction and polynomial, without branches so it vectorises.
#[inline(always)]
fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.7);
    // Round x * log2(e) to the nearest integer by the 1.5 * 2^23 trick (no libm call, SSE2 only).
    let magic = 12_582_912.0f32;
    let n = (x * std::f32::consts::LOG2_E + magic) - magic;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    e * f32::from_bits(((n as i32 + 127) << 23) as u32)
}

/// erf(x) to a few ulp: the rational approximation of Eigen's `generic_fast_erf_float` on [-4, 4].
#[inline(always)]
fn erf(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = -2.726_142_3e-10f32;
    p = p * x2 + 2.770_681_4e-8;
    p = p * x2 + -2.101_024e-6;
    p = p * x2 + -5.692_506_4e-5;
    p = p * x2 + -7.349_906e-4;
    p = p * x2 + -2.954_600_1e-3;
    p = p * x2 + -1.609_603_3e-2;
    let mut q = -1.456_607_2e-5f32;
    q = q * x2 + -2.133_740_6e-4;
    q = q * x2 + -1.682_827e-3;
    q = q * x2 + -7.373_329e-3;
    q = q * x2 + -1.426_473_9e-2;
    x * p / q
}

#[inline(always)]
fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

#[inline(always)]
fn gelu_slice(x: &[f32], y: &mut [f32]) {
    y.iter_mut().zip(x).for_each(|(y, x)| *y = gelu(*x));
}

/// Folds `v` in eight independent lanes, so the compiler may vectorise a reduction it must otherwise
/// keep in order.
#[inline(always)]
fn fold8(v: &[f32], init: f32, f: impl Fn(f32, f32) -> f32) -> f32 {
    let mut lanes = [init; 8];
    let chunks = v.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for (l, x) in lanes.iter_mut().zip(c) {
            *l = f(*l, *x);
        }
    }
    lanes.into_iter().chain(rest.iter().copied()).fold(init, &f)
}

#[inline(always)]
fn softmax_row(x: &[f32], y: &mut [f32]) {
    let max = fold8(x, f32::NEG_INFINITY, |m, v| if v > m { v } else { m });
    for (y, x) in y.iter_mut().zip(x) {
        *y = exp(*x - max);
    }
    let inv = 1.0 / fold8(y, 0.0, |s, v| s + v);
    y.iter_mut().for_each(|v| *v *= inv);
}

/// Runs `f` compiled for AVX2 + FMA where the CPU has them, else for the baseline.
macro_rules! dispatch {
    ($f:ident ( $($a:expr),* )) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx2,fma")]
            unsafe fn wide(x: &[f32], y: &mut [f32]) {
                $f(x, y)
            }
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                // SAFETY: the CPU has the features `wide` was compiled for, checked just above.
                unsafe { wide($($a),*) }
            } else {
                $f($($a),*)
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        $f($($a),*)
    }};
}

/// The f32 elements of a contiguous CPU tensor, for a custom op named `what`.
pub(super) fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        bail!("{what}: f32 input expected")
    };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&v[start..end]),
        None => bail!("{what}: contiguous input expected"),
    }
}

struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "fused-gelu-erf"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "gelu")?;
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .for_each(|(y, x)| dispatch!(gelu_slice(x, y)));
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }
}

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "fused-softmax-last-dim"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "softmax")?;
        let n = *l.shape().dims().last().unwrap_or(&1);
        let mut y = vec![0f32; x.len()];
        let rows = (CHUNK / n.max(1)).max(1) * n;
        y.par_chunks_mut(rows).zip(x.par_chunks(rows)).for_each(|(y, x)| {
            for (y, x) in y.chunks_exact_mut(n).zip(x.chunks_exact(n)) {
                dispatch!(softmax_row(x, y))
            }
        });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }
}

fn on_cpu(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == candle_core::DType::F32
}

/// GELU with the exact erf (PyTorch's default), fused and threaded on the CPU.
pub fn gelu_erf(x: &Tensor) -> Result<Tensor> {
    if x.track_op() || !on_cpu(x) {
        return x.gelu_erf();
    }
    x.contiguous()?.apply_op1_no_bwd(&Gelu)
}

/// Softmax over the last axis, fused and threaded on the CPU.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if x.track_op() || !on_cpu(x) {
        return candle_nn::ops::softmax_last_dim(x);
    }
    x.contiguous()?.apply_op1_no_bwd(&Softmax)
}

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_and_erf_match_the_library_functions() {
        let mut worst = (0f32, 0f32);
        for i in -20_000..=20_000 {
            let x = i as f32 / 1000.0;
            let e = ((exp(x) - x.exp()) / x.exp()).abs();
            let r = (erf(x) - candle_core::cpu::erf::erf_f32(x)).abs();
            worst = (worst.0.max(e), worst.1.max(r));
        }
        assert!(worst.0 < 2e-7 && worst.1 < 6e-7, "{worst:?}");
        assert!((erf(10.0) - 1.0).abs() < 2e-7 && (erf(-10.0) + 1.0).abs() < 2e-7);
        assert_eq!(exp(-200.0), exp(-87.3));
    }

    #[test]
    fn fused_ops_equal_candles() {
        let dev = candle_core::Device::Cpu;
        let x = Tensor::randn(0f32, 2.0, (3, 70, 257), &dev).unwrap();
        let close = |a: &Tensor, b: &Tensor| {
            let d = (a - b)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(d < 1e-5, "{d}");
        };
        close(&gelu_erf(&x).unwrap(), &x.gelu_erf().unwrap());
        close(
            &softmax_last_dim(&x).unwrap(),
            &candle_nn::ops::softmax_last_dim(&x).unwrap(),
        );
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
