//! The encoder's matrix products on the CPU with the work around them fused in, where candle runs a
//! product and then one single-threaded pass per element-wise op:
//! - f32 linear layers through the `gemm` crate (candle's own CPU kernels) with the bias and a [`Tail`]
//!   added while each thread's rows are still in cache;
//! - attention from the fused `qkv` projection: per image and head, `softmax(scale * q k^T) v` with
//!   `q`, `k` and `v` read in place and the result written straight into `[B, N, C]`, in f32 through
//!   `gemm` or in bf16 through [`super::bf16`]'s kernels. Candle's batched product runs the heads one after another, each
//!   split over the threads, and needs four copies to lay the heads out and back.
//!
//! They have no backward pass: callers take candle's ops where a gradient is needed.

use super::bf16::{convert, to_bf16, Kernels, Scratch};
use super::kernels::{
    assume_init, contiguous_f32, finish_rows, on_cpu, output, softmax_rows_in_place, written, Shared, Strided, Tail,
};
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use gemm::{gemm, Parallelism};
use half::bf16;
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// `y[m, n] = alpha * lhs @ rhs` for strided operands (row stride `rs`, column stride `cs`), on one
/// thread or split over `threads`.
///
/// # Safety
/// Every pointer must cover the matrix its sizes and strides describe, and no one else may touch `y`.
#[allow(clippy::too_many_arguments)]
pub(in crate::encoder) unsafe fn gemm_f32(
    (m, n, k): (usize, usize, usize),
    alpha: f32,
    (lhs, lhs_rs, lhs_cs): (*const f32, usize, usize),
    (rhs, rhs_rs, rhs_cs): (*const f32, usize, usize),
    (y, y_rs): (*mut f32, usize),
    threads: usize,
) {
    let parallelism = if threads > 1 {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    };
    // SAFETY: the caller vouches for the operands; gemm computes y = 0 * y + alpha * lhs @ rhs without
    // reading y (read_dst = false).
    unsafe {
        gemm(
            m,
            n,
            k,
            y,
            1,
            y_rs as isize,
            false,
            lhs,
            lhs_cs as isize,
            lhs_rs as isize,
            rhs,
            rhs_cs as isize,
            rhs_rs as isize,
            0.0,
            alpha,
            false,
            false,
            false,
            parallelism,
        )
    }
}

/// The product `p` in f32 on this thread: hevpr's AVX-512 kernel where the CPU has it (packing `b` into
/// `scratch`), else `gemm`.
///
/// # Safety
/// `p`'s `a` and `c` must hold the matrices its sizes and strides describe, `c` written by no one else
/// during the call.
unsafe fn product_f32(p: &Strided<f32>, scratch: &mut Scratch) {
    #[cfg(target_arch = "x86_64")]
    if <f32 as super::avx512::Operand>::available() {
        // SAFETY: the CPU runs the kernel; the caller vouches for a and c.
        return unsafe { super::avx512::gemm_packing(p, &mut scratch.f32) };
    }
    let (rs, cs) = if p.b_by_columns { (1, p.ldb) } else { (p.ldb, 1) };
    // SAFETY: the caller vouches for a and c; b's strides stay inside the slice that holds it.
    unsafe {
        gemm_f32(
            (p.m, p.n, p.k),
            p.alpha,
            (p.a, p.lda, 1),
            (p.b.as_ptr(), rs, cs),
            (p.c, p.ldc),
            1,
        )
    }
}

/// `x @ w^T + bias`, then `tail`: `x` `[.., K]`, `w` `[N, K]`, `bias` `[N]`.
struct FusedLinear {
    tail: Tail,
}

impl FusedLinear {
    fn run(
        &self,
        x: &[f32],
        dims: &[usize],
        w: &[f32],
        w_dims: &[usize],
        bias: Option<&[f32]>,
    ) -> Result<(CpuStorage, Shape)> {
        let &[n, k] = w_dims else {
            bail!("linear: [out, in] weight expected, got {w_dims:?}")
        };
        if dims.last() != Some(&k) || bias.is_some_and(|b| b.len() != n) {
            bail!(
                "linear: input {dims:?}, weight {w_dims:?}, bias {:?}",
                bias.map(<[f32]>::len)
            )
        }
        let m: usize = dims[..dims.len() - 1].iter().product();
        if k == 0 || m == 0 {
            let mut y = vec![0f32; m * n];
            finish_rows(&mut y, n, bias, self.tail);
            return Ok((CpuStorage::F32(y), Shape::from(out_dims(dims, n))));
        }
        let mut y = output(m * n);
        let threads = rayon::current_num_threads().max(1);
        let block = |x: &[f32], y: &mut [MaybeUninit<f32>], threads: usize| {
            // SAFETY: x is m' x k and y m' x n, both dense; w is n x k dense, read as its transpose.
            // With k > 0, gemm writes every element of y.
            unsafe {
                gemm_f32(
                    (x.len() / k, n, k),
                    1.0,
                    (x.as_ptr(), k, 1),
                    (w.as_ptr(), 1, k),
                    (y.as_mut_ptr().cast(), n),
                    threads,
                )
            }
        };
        // One block of rows per thread repeats the packing of `w` in each, which pays where there are
        // many rows or `w` is small; otherwise gemm splits the one product over the threads.
        if threads > 1 && m >= 2 * threads && (m >= 512 * threads || n * k <= 1 << 16) {
            let rows = m.div_ceil(threads);
            y.par_chunks_mut(rows * n)
                .zip(x.par_chunks(rows * k))
                .for_each(|(y, x)| {
                    block(x, y, 1);
                    // SAFETY: gemm wrote all of y.
                    finish_rows(unsafe { written(y) }, n, bias, self.tail)
                });
        } else {
            block(x, &mut y, threads);
            let rows = (16_384 / n).max(1);
            // SAFETY: gemm wrote all of y.
            unsafe { written(&mut y) }
                .par_chunks_mut(rows * n)
                .for_each(|y| finish_rows(y, n, bias, self.tail));
        }
        // SAFETY: the blocks cover y, and gemm wrote all of each.
        let y = unsafe { assume_init(y) };
        Ok((CpuStorage::F32(y), Shape::from(out_dims(dims, n))))
    }
}

/// `dims` with the last axis `n`.
fn out_dims(dims: &[usize], n: usize) -> Vec<usize> {
    let mut out = dims.to_vec();
    if let Some(last) = out.last_mut() {
        *last = n;
    }
    out
}

impl CustomOp2 for FusedLinear {
    fn name(&self) -> &'static str {
        "fused-linear"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, w) = (
            contiguous_f32(s1, l1, "linear")?,
            contiguous_f32(s2, l2, "linear weight")?,
        );
        self.run(x, l1.shape().dims(), w, l2.shape().dims(), None)
    }
}

impl CustomOp3 for FusedLinear {
    fn name(&self) -> &'static str {
        "fused-linear"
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
        let x = contiguous_f32(s1, l1, "linear")?;
        let w = contiguous_f32(s2, l2, "linear weight")?;
        let b = contiguous_f32(s3, l3, "linear bias")?;
        self.run(x, l1.shape().dims(), w, l2.shape().dims(), Some(b))
    }
}

/// `tail(x @ w^T + bias)` over the last axis of `x` (`w` `[N, K]`, `bias` `[N]`) in f32; None when a
/// gradient is needed or the tensors are not f32 on the CPU.
pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, tail: Tail) -> Result<Option<Tensor>> {
    if x.track_op() || w.track_op() || bias.is_some_and(Tensor::track_op) || !on_cpu(x) || !on_cpu(w) {
        return Ok(None);
    }
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    let op = FusedLinear { tail };
    match bias {
        Some(b) => x.apply_op3_no_bwd(&w, &b.contiguous()?, &op),
        None => x.apply_op2_no_bwd(&w, &op),
    }
    .map(Some)
}

/// Attention of every head from `qkv` `[B, N, 3C]` (per token: q, k, v, each heads x head-dim), to
/// `[B, N, C]` with the heads side by side, as DINOv2's `(attn @ v).transpose(1, 2).reshape(B, N, C)`.
struct Attention {
    heads: usize,
    scale: f32,
    kernels: Option<&'static Kernels>,
}

/// Where each attention task's operands lie: task t is image t / heads, head t % heads, whose q, k and v
/// are `n` x `hd` matrices with rows 3C apart inside `qkv` `[B, N, 3C]`, and whose output is columns
/// h * hd .. (h + 1) * hd of the image's `[N, C]` block.
struct Heads {
    heads: usize,
    n: usize,
    c: usize,
    hd: usize,
    scale: f32,
}

impl Heads {
    /// Task t's q within a token's row of `qkv`.
    fn base(&self, t: usize) -> usize {
        (t / self.heads) * self.n * 3 * self.c + (t % self.heads) * self.hd
    }

    /// `s = scale * q k^T` of task t (`s` `n` x `n`; k^T given by its columns, the key rows).
    fn scores<'a, T>(&self, qkv: &'a [T], t: usize, s: &mut [f32]) -> Strided<'a, T> {
        let q = self.base(t);
        Strided {
            m: self.n,
            n: self.n,
            k: self.hd,
            alpha: self.scale,
            a: qkv[q..].as_ptr(),
            lda: 3 * self.c,
            b: &qkv[q + self.c..],
            ldb: 3 * self.c,
            b_by_columns: true,
            c: s.as_mut_ptr(),
            ldc: self.n,
        }
    }

    /// `out = p v` of task t, from its probabilities `p` (`n` x `n`) into its block of `out` `[B, N, C]`
    /// (v given by its rows).
    fn mix<'a, T>(&self, qkv: &'a [T], t: usize, p: *const T, out: *mut f32) -> Strided<'a, T> {
        let at = (t / self.heads) * self.n * self.c + (t % self.heads) * self.hd;
        Strided {
            m: self.n,
            n: self.hd,
            k: self.n,
            alpha: 1.0,
            a: p,
            lda: self.n,
            b: &qkv[self.base(t) + 2 * self.c..],
            ldb: 3 * self.c,
            b_by_columns: false,
            // The offset stays inside `out`, which holds every task's block; wrapping_add keeps this
            // safe code.
            c: out.wrapping_add(at),
            ldc: self.c,
        }
    }
}

impl CustomOp1 for Attention {
    fn name(&self) -> &'static str {
        "fused-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let qkv = contiguous_f32(s, l, "attention")?;
        let &[b, n, c3] = l.shape().dims() else {
            bail!("attention: [B, N, 3C] input expected, got {:?}", l.shape())
        };
        if c3 % (3 * self.heads) != 0 {
            bail!(
                "attention: {c3} channels do not split into q, k, v of {} heads",
                self.heads
            )
        }
        let (c, hd) = (c3 / 3, c3 / 3 / self.heads);
        let mut out = output(b * n * c);
        let dst = Shared(out.as_mut_ptr().cast());
        let heads = Heads {
            heads: self.heads,
            n,
            c,
            hd,
            scale: self.scale,
        };
        let tasks = b * self.heads;
        match self.kernels {
            None => (0..tasks).into_par_iter().for_each_init(
                || (vec![0f32; n * n], Scratch::default()),
                |(s, scratch), t| {
                    // SAFETY: `Heads` keeps both products inside qkv, s and task t's output block,
                    // which only task t writes.
                    unsafe {
                        product_f32(&heads.scores(qkv, t, s), scratch);
                        softmax_rows_in_place(s, n);
                        product_f32(&heads.mix(qkv, t, s.as_ptr(), dst.ptr()), scratch);
                    }
                },
            ),
            Some(kernels) => {
                let qkv = to_bf16(qkv);
                (0..tasks).into_par_iter().for_each_init(
                    || (vec![0f32; n * n], vec![bf16::ZERO; n * n], Scratch::default()),
                    |(s, sb, scratch), t| {
                        // SAFETY: as in the f32 branch, over the bf16 copy of qkv.
                        unsafe {
                            kernels.gemm_strided(&heads.scores(&qkv, t, s), scratch);
                            softmax_rows_in_place(s, n);
                            convert(s, sb);
                            kernels.gemm_strided(&heads.mix(&qkv, t, sb.as_ptr(), dst.ptr()), scratch);
                        }
                    },
                )
            }
        }
        // SAFETY: the tasks' blocks (every image, every head's columns) cover out, and the products wrote
        // them.
        Ok((CpuStorage::F32(unsafe { assume_init(out) }), Shape::from((b, n, c))))
    }
}

/// `softmax(scale * q k^T) v` of every head, from `qkv` `[B, N, 3 * heads * hd]` to `[B, N, heads * hd]`:
/// f32, or bf16 products with f32 accumulation and softmax through `kernels`. None when a gradient is
/// needed or the input is not f32 on the CPU.
pub fn attention(qkv: &Tensor, heads: usize, scale: f64, kernels: Option<&'static Kernels>) -> Result<Option<Tensor>> {
    if qkv.track_op() || !on_cpu(qkv) {
        return Ok(None);
    }
    let op = Attention {
        heads,
        scale: scale as f32,
        kernels,
    };
    qkv.contiguous()?.apply_op1_no_bwd(&op).map(Some)
}

#[cfg(test)]
mod tests {
    use super::super::kernels::max_abs_diff;
    use super::*;
    use candle_core::Device;

    /// The largest difference relative to the largest value of `want`.
    fn rel(got: &Tensor, want: &Tensor) -> f32 {
        let m = want.abs().unwrap().max_all().unwrap();
        max_abs_diff(got, want) / m.to_scalar::<f32>().unwrap()
    }

    #[test]
    fn fused_linear_equals_candles_product() {
        let dev = Device::Cpu;
        // A few rows (split inside gemm), many rows (a block per thread) and a small weight.
        for (m, k, n) in [(5, 48, 40), (1100, 64, 96), (300, 32, 16)] {
            let x = Tensor::randn(0f32, 1.0, (1, m, k), &dev).unwrap();
            let w = Tensor::randn(0f32, 1.0, (n, k), &dev).unwrap();
            let b = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
            let plain = x.matmul(&w.t().unwrap().unsqueeze(0).unwrap()).unwrap();
            let biased = plain.broadcast_add(&b).unwrap();
            assert!(rel(&linear(&x, &w, None, Tail::None).unwrap().unwrap(), &plain) < 1e-5);
            assert!(rel(&linear(&x, &w, Some(&b), Tail::None).unwrap().unwrap(), &biased) < 1e-5);
            let gelu = linear(&x, &w, Some(&b), Tail::Gelu).unwrap().unwrap();
            assert!(rel(&gelu, &biased.gelu_erf().unwrap()) < 1e-5);
            assert_eq!(gelu.dims(), &[1, m, n]);
        }
        let x = Tensor::randn(0f32, 1.0, (3, 8), &dev).unwrap();
        let w = Tensor::randn(0f32, 1.0, (4, 7), &dev).unwrap();
        assert!(linear(&x, &w, None, Tail::None).is_err());
        let none = Tensor::zeros((0, 7), candle_core::DType::F32, &dev).unwrap();
        assert_eq!(linear(&none, &w, None, Tail::None).unwrap().unwrap().dims(), &[0, 4]);
    }

    /// DINOv2's attention in candle's ops, from `qkv` `[B, N, 3C]`.
    fn reference(qkv: &Tensor, heads: usize, scale: f64) -> Tensor {
        let (b, n, c3) = qkv.dims3().unwrap();
        let (c, hd) = (c3 / 3, c3 / 3 / heads);
        let qkv = qkv
            .reshape((b, n, 3, heads, hd))
            .unwrap()
            .permute((2, 0, 3, 1, 4))
            .unwrap();
        let [q, k, v] = [0, 1, 2].map(|i| qkv.get(i).unwrap().contiguous().unwrap());
        let s = ((q * scale).unwrap().matmul(&k.t().unwrap())).unwrap();
        let a = candle_nn::ops::softmax_last_dim(&s).unwrap();
        a.matmul(&v)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((b, n, c))
            .unwrap()
    }

    #[test]
    fn fused_attention_equals_candles_ops() {
        let dev = Device::Cpu;
        let (b, n, heads, hd) = (2, 17, 3, 8);
        let qkv = Tensor::randn(0f32, 1.0, (b, n, 3 * heads * hd), &dev).unwrap();
        let scale = 1.0 / (hd as f64).sqrt();
        let want = reference(&qkv, heads, scale);
        let got = attention(&qkv, heads, scale, None).unwrap().unwrap();
        assert_eq!(got.dims(), &[b, n, heads * hd]);
        assert!(rel(&got, &want) < 1e-5, "{}", rel(&got, &want));
        for k in super::super::bf16::every_kernel() {
            let bf = attention(&qkv, heads, scale, Some(k)).unwrap().unwrap();
            assert!(rel(&bf, &want) < 2e-2, "bf16 through {k}: {}", rel(&bf, &want));
        }
        assert!(attention(&qkv.narrow(2, 0, 70).unwrap(), heads, scale, None).is_err());
    }
}
