//! Fused CPU kernels for the encoder's non-matmul work, where candle runs one scalar, single-threaded
//! pass per op: softmax (its exp), the layer-scaled residual adds, Mona's input mix (layer norm and two
//! scales) and residual, the adapters' dilated depth-wise 3x3 convolution with its bias and residual,
//! and their 1x1 projection's residual, centre mask and GELU (its erf). Each splits rows over rayon's
//! threads and runs AVX2 + FMA code where the CPU has it. They have no backward pass: the model calls them only on tensors that need no gradient
//! (inference and the frozen backbone) and candle's own ops otherwise.

use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Elements per parallel work item of the element-wise kernels.
pub(super) const CHUNK: usize = 1 << 14;

/// e^x to about 2 ulp: Cephes' `expf` range reduction and polynomial, without branches so it vectorises.
#[inline(always)]
fn exp(x: f32) -> f32 {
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
fn gelu(x: f32) -> f32 {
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
pub(super) fn row_moments(v: &[f32]) -> (f32, f32) {
    let mean = fold8(v, 0.0, |s, x| s + x) / v.len() as f32;
    (mean, sum_sq_dev(v, mean) / v.len() as f32)
}

/// A pointer to an output that parallel tasks fill in disjoint parts of.
#[derive(Clone, Copy)]
pub(super) struct Shared(pub(super) *mut f32);

// SAFETY: every task writes only its own elements (the callers' index arithmetic keeps them apart).
unsafe impl Send for Shared {}
unsafe impl Sync for Shared {}

impl Shared {
    /// The pointer itself: a method, so closures capture the whole `Shared` and not its raw field.
    pub(super) fn ptr(self) -> *mut f32 {
        self.0
    }
}

/// Softmax of every `n`-wide row of `s`, in place.
pub(super) fn softmax_rows_in_place(s: &mut [f32], n: usize) {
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
pub(super) fn finish_rows(y: &mut [f32], n: usize, bias: Option<&[f32]>, tail: Tail) {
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
pub(super) use dispatch;

/// One matrix product `c[m, n] = alpha * a[m, k] @ b` of operands read where they lie: `a`'s rows `lda`
/// elements apart, `c`'s `ldc` apart, and `b` given by its columns (`b_by_columns`: column j is
/// `b[j * ldb..][..k]`, as a linear layer's weight rows or attention's keys) or by its rows (row t is
/// `b[t * ldb..][..n]`, as attention's values).
pub(super) struct Strided<'a, T> {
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
pub(super) fn output(len: usize) -> Vec<MaybeUninit<f32>> {
    let mut v = Vec::with_capacity(len);
    // SAFETY: the capacity is `len`, and MaybeUninit values need no initialisation.
    unsafe { v.set_len(len) };
    v
}

/// The f32 values of a buffer from [`output`].
///
/// # Safety
/// Every element of `v` has been written.
pub(super) unsafe fn assume_init(v: Vec<MaybeUninit<f32>>) -> Vec<f32> {
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: MaybeUninit<f32> has f32's layout, and the caller vouches that every element is written.
    unsafe { Vec::from_raw_parts(v.as_mut_ptr().cast(), v.len(), v.capacity()) }
}

/// A written part of a buffer from [`output`], as f32.
///
/// # Safety
/// Every element of `s` has been written.
pub(super) unsafe fn written(s: &mut [MaybeUninit<f32>]) -> &mut [f32] {
    // SAFETY: as in `assume_init`.
    unsafe { std::slice::from_raw_parts_mut(s.as_mut_ptr().cast(), s.len()) }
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

/// Whether `x` is f32 on the CPU, where the fused ops run.
pub(super) fn on_cpu(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == candle_core::DType::F32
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
/// mask's exponent per unit of variance (shared/MODEL-SPEC.md; the centre is cell 8 of 16).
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

/// The largest element-wise difference of two tensors of one shape, for the fused ops' tests.
#[cfg(test)]
pub(super) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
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
