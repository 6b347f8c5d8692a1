//! Fused CPU kernels for the encoder's non-matmul work, where candle runs one scalar, single-threaded
//! pass per op: softmax (its exp), the layer-scaled residual adds and the bias and GELU (its erf) after a
//! product, with the helpers the other fused ops share (row moments, unzeroed outputs, the run-time
//! dispatch to AVX-512 or AVX2 code). Each splits rows over rayon's threads. They have no backward pass:
//! the model calls them only on tensors that need no gradient (inference and the frozen backbone) and
//! candle's own ops otherwise.

use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Elements per parallel work item of the element-wise kernels.
pub(in crate::encoder) const CHUNK: usize = 1 << 14;

/// e^x to about 2 ulp: Cephes' `expf` range reduction and polynomial, without branches so it vectorises.
#[inline(always)]
pub(in crate::encoder) fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.7);
    // Round x * log2(e) to the nearest integer by the 1.5 * 2^23 trick (no libm call, SSE2 only); the
    // sum's low mantissa bits then hold that integer, which makes 2^n without a float-to-int cast (Rust's
    // saturating `as` kept the loop scalar).
    let magic = 12_582_912.0f32;
    let shifted = x * std::f32::consts::LOG2_E + magic;
    let n = shifted - magic;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    e * f32::from_bits(shifted.to_bits().wrapping_sub(0x4B40_0000 - 127) << 23)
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
pub(in crate::encoder) fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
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

/// The sum of `(v - mean)^2`, in eight independent lanes.
#[inline(always)]
fn sum_sq_dev(v: &[f32], mean: f32) -> f32 {
    let mut lanes = [0f32; 8];
    let chunks = v.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for (l, x) in lanes.iter_mut().zip(c) {
            *l += (x - mean) * (x - mean);
        }
    }
    lanes.iter().sum::<f32>() + rest.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>()
}

/// The mean and (biased) variance of a row, in two passes for accuracy.
#[inline(always)]
pub(in crate::encoder) fn row_moments(v: &[f32]) -> (f32, f32) {
    let mean = fold8(v, 0.0, |s, x| s + x) / v.len() as f32;
    (mean, sum_sq_dev(v, mean) / v.len() as f32)
}

/// A pointer to an output that parallel tasks fill in disjoint parts of.
#[derive(Clone, Copy)]
pub(in crate::encoder) struct Shared(pub(in crate::encoder) *mut f32);

// SAFETY: every task writes only its own elements (the callers' index arithmetic keeps them apart).
unsafe impl Send for Shared {}
// SAFETY: as for Send: tasks sharing the pointer write disjoint elements.
unsafe impl Sync for Shared {}

impl Shared {
    /// The pointer itself: a method, so closures capture the whole `Shared` and not its raw field.
    pub(in crate::encoder) fn ptr(self) -> *mut f32 {
        self.0
    }
}

/// Softmax of every `n`-wide row of `s`, in place.
pub(in crate::encoder) fn softmax_rows_in_place(s: &mut [f32], n: usize) {
    #[inline(always)]
    fn rows(s: &mut [f32], n: usize) {
        for row in s.chunks_exact_mut(n) {
            let max = fold8(row, f32::NEG_INFINITY, |m, v| if v > m { v } else { m });
            row.iter_mut().for_each(|v| *v = exp(*v - max));
            let inv = 1.0 / fold8(row, 0.0, |s, v| s + v);
            row.iter_mut().for_each(|v| *v *= inv);
        }
    }
    dispatch!(rows(s: &mut [f32], n: usize))
}

/// What a linear layer's output gets after its bias, in the pass that adds the bias.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tail {
    /// Nothing.
    None,
    /// GELU with the exact erf.
    Gelu,
}

/// Adds `bias` to every `n`-wide row of `y` and applies `tail`, in one pass over `y`.
pub(in crate::encoder) fn finish_rows(y: &mut [f32], n: usize, bias: Option<&[f32]>, tail: Tail) {
    #[inline(always)]
    fn rows(y: &mut [f32], n: usize, bias: Option<&[f32]>, tail: Tail) {
        for row in y.chunks_exact_mut(n) {
            if let Some(b) = bias {
                row.iter_mut().zip(b).for_each(|(v, b)| *v += b);
            }
            if tail == Tail::Gelu {
                row.iter_mut().for_each(|v| *v = gelu(*v));
            }
        }
    }
    if bias.is_none() && tail == Tail::None {
        return;
    }
    dispatch!(rows(y: &mut [f32], n: usize, bias: Option<&[f32]>, tail: Tail))
}

/// Runs `f(args)` compiled for AVX-512 where the CPU has it, else for AVX2 + FMA, else for the baseline;
/// each argument is written with its type. `f` must be `#[inline(always)]`: a call that is not inlined
/// runs baseline code whatever the caller was compiled for.
macro_rules! dispatch {
    ($f:ident ( $($a:ident : $t:ty),* )) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
            unsafe fn widest($($a: $t),*) {
                $f($($a),*)
            }
            #[target_feature(enable = "avx2,fma")]
            unsafe fn wide($($a: $t),*) {
                $f($($a),*)
            }
            use std::arch::is_x86_feature_detected as has;
            if has!("avx512f") && has!("avx512bw") && has!("avx512dq") && has!("avx512vl") {
                // SAFETY: the CPU has the features `widest` was compiled for, checked just above.
                unsafe { widest($($a),*) }
            } else if has!("avx2") && has!("fma") {
                // SAFETY: as above, for `wide`.
                unsafe { wide($($a),*) }
            } else {
                $f($($a),*)
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        $f($($a),*)
    }};
}
pub(in crate::encoder) use dispatch;

/// One matrix product `c[m, n] = alpha * a[m, k] @ b` of operands read where they lie: `a`'s rows `lda`
/// elements apart, `c`'s `ldc` apart, and `b` given by its columns (`b_by_columns`: column j is
/// `b[j * ldb..][..k]`, as a linear layer's weight rows or attention's keys) or by its rows (row t is
/// `b[t * ldb..][..n]`, as attention's values).
pub(in crate::encoder) struct Strided<'a, T> {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub alpha: f32,
    pub a: *const T,
    pub lda: usize,
    pub b: &'a [T],
    pub ldb: usize,
    pub b_by_columns: bool,
    pub c: *mut f32,
    pub ldc: usize,
}

/// An output buffer left unzeroed: calloc clears a reused allocation with a full pass, which cost a
/// tenth of a batch-1 encode. Every element is written before [`assume_init`].
pub(in crate::encoder) fn output(len: usize) -> Vec<MaybeUninit<f32>> {
    let mut v = Vec::with_capacity(len);
    // SAFETY: the capacity is `len`, and MaybeUninit values need no initialisation.
    unsafe { v.set_len(len) };
    v
}

/// The f32 values of a buffer from [`output`].
///
/// # Safety
/// Every element of `v` has been written.
pub(in crate::encoder) unsafe fn assume_init(v: Vec<MaybeUninit<f32>>) -> Vec<f32> {
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: MaybeUninit<f32> has f32's layout, and the caller vouches that every element is written.
    unsafe { Vec::from_raw_parts(v.as_mut_ptr().cast(), v.len(), v.capacity()) }
}

/// A written part of a buffer from [`output`], as f32.
///
/// # Safety
/// Every element of `s` has been written.
pub(in crate::encoder) unsafe fn written(s: &mut [MaybeUninit<f32>]) -> &mut [f32] {
    // SAFETY: as in `assume_init`.
    unsafe { std::slice::from_raw_parts_mut(s.as_mut_ptr().cast(), s.len()) }
}

/// The f32 elements of a contiguous CPU tensor, for a custom op named `what`.
pub(in crate::encoder) fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        bail!("{what}: f32 input expected")
    };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&v[start..end]),
        None => bail!("{what}: contiguous input expected"),
    }
}

/// Whether `x` is f32 on the CPU, where the fused ops run.
pub(in crate::encoder) fn on_cpu(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == candle_core::DType::F32
}

/// `x + a * gamma` (`gamma` per channel) or `x + a`.
struct Residual;

impl Residual {
    fn run(x: &[f32], a: &[f32], gamma: Option<&[f32]>, shape: &Shape) -> Result<(CpuStorage, Shape)> {
        #[inline(always)]
        fn rows(x: &[f32], a: &[f32], gamma: Option<&[f32]>, y: &mut [MaybeUninit<f32>]) {
            match gamma {
                Some(g) => {
                    let n = g.len();
                    for ((y, x), a) in y.chunks_exact_mut(n).zip(x.chunks_exact(n)).zip(a.chunks_exact(n)) {
                        for (((y, x), a), g) in y.iter_mut().zip(x).zip(a).zip(g) {
                            y.write(x + a * g);
                        }
                    }
                }
                None => y.iter_mut().zip(x).zip(a).for_each(|((y, x), a)| {
                    y.write(x + a);
                }),
            }
        }
        if x.len() != a.len() || gamma.is_some_and(|g| g.is_empty() || !x.len().is_multiple_of(g.len())) {
            bail!(
                "residual: {} values, {} added, {:?} scales",
                x.len(),
                a.len(),
                gamma.map(<[f32]>::len)
            )
        }
        let n = gamma.map_or(1, <[f32]>::len);
        let chunk = (CHUNK / n).max(1) * n;
        let mut y = output(x.len());
        y.par_chunks_mut(chunk)
            .zip(x.par_chunks(chunk).zip(a.par_chunks(chunk)))
            .for_each(
                |(y, (x, a))| dispatch!(rows(x: &[f32], a: &[f32], gamma: Option<&[f32]>, y: &mut [MaybeUninit<f32>])),
            );
        // SAFETY: the chunks cover y, and `rows` writes every element of its chunk.
        Ok((CpuStorage::F32(unsafe { assume_init(y) }), shape.clone()))
    }
}

impl CustomOp2 for Residual {
    fn name(&self) -> &'static str {
        "fused-residual"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, a) = (contiguous_f32(s1, l1, "residual")?, contiguous_f32(s2, l2, "residual")?);
        Residual::run(x, a, None, l1.shape())
    }
}

impl CustomOp3 for Residual {
    fn name(&self) -> &'static str {
        "fused-scaled-residual"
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
        let x = contiguous_f32(s1, l1, "residual")?;
        let a = contiguous_f32(s2, l2, "residual")?;
        let g = contiguous_f32(s3, l3, "residual scale")?;
        Residual::run(x, a, Some(g), l1.shape())
    }
}

/// `x + a * gamma` for `x` and `a` of one shape and `gamma` `[C]` over their last axis (DINOv2's layer
/// scale and residual), or `x + a` without `gamma`: one threaded pass instead of candle's two.
pub fn residual(x: &Tensor, a: &Tensor, gamma: Option<&Tensor>) -> Result<Tensor> {
    let tracked = x.track_op() || a.track_op() || gamma.is_some_and(Tensor::track_op);
    if tracked || !on_cpu(x) || x.shape() != a.shape() {
        return match gamma {
            Some(g) => x + a.broadcast_mul(g)?,
            None => x + a,
        };
    }
    let (x, a) = (x.contiguous()?, a.contiguous()?);
    match gamma {
        Some(g) => x.apply_op3_no_bwd(&a, &g.contiguous()?, &Residual),
        None => x.apply_op2_no_bwd(&a, &Residual),
    }
}

/// The largest element-wise difference of two tensors of one shape, for the fused ops' tests.
#[cfg(test)]
pub(in crate::encoder) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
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
            let d = max_abs_diff(a, b);
            assert!(d < 1e-5, "{d}");
        };
        let mut rows: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        softmax_rows_in_place(&mut rows, 257);
        close(
            &Tensor::from_vec(rows, x.shape(), &dev).unwrap(),
            &candle_nn::ops::softmax_last_dim(&x).unwrap(),
        );
        let y = Tensor::randn(0f32, 1.0, (3, 70, 257), &dev).unwrap();
        let gamma = Tensor::randn(0f32, 1.0, 257, &dev).unwrap();
        close(
            &residual(&x, &y, Some(&gamma)).unwrap(),
            &(&x + y.broadcast_mul(&gamma).unwrap()).unwrap(),
        );
        close(&residual(&x, &y, None).unwrap(), &(&x + &y).unwrap());
    }
}
