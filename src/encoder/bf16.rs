//! The encoder's bf16 products (bf16 operands, f32 accumulation and output) and the kernels that run
//! them: hevpr's own AVX512-BF16 kernel (src/encoder/dpbf16.rs) on CPUs that have it without AMX, Intel MKL
//! ([`super::mkl`]) elsewhere, AMX included (its tiles are far faster than AVX512-BF16's dot products) and
//! MKL's f32 emulation where the CPU has neither. Operands are rounded to nearest even on every path
//! (f32 inputs below the normal range become zero where the CPU converts them); the summation order
//! differs.

use super::kernels::{assume_init, contiguous_f32, finish_rows, output, written, Tail};
use super::mkl::{self, Mkl};
use super::precision::Bf16Hardware;
use candle_core::{bail, CpuStorage, CustomOp1, Layout, Result, Shape};
use half::bf16;
use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;
use std::sync::{Arc, OnceLock};

/// The environment variable that picks the kernels: `mkl` or `avx512bf16` (unset: by the CPU).
pub const ENV: &str = "HEVPR_BF16_KERNELS";

/// What runs the bf16 products.
pub enum Kernels {
    /// MKL's `cblas_gemm_bf16bf16f32`.
    Mkl(&'static Mkl),
    /// hevpr's `VDPBF16PS` kernel.
    #[cfg(target_arch = "x86_64")]
    Dpbf16,
}

impl std::fmt::Display for Kernels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Kernels::Mkl(m) => write!(f, "MKL ({})", m.path),
            #[cfg(target_arch = "x86_64")]
            Kernels::Dpbf16 => f.write_str("hevpr's AVX512-BF16 kernel"),
        }
    }
}

/// What a product whose right operand is not packed at load needs between calls: the packing, for
/// hevpr's kernel.
#[derive(Default)]
pub(super) struct Scratch {
    #[cfg(target_arch = "x86_64")]
    packed: super::dpbf16::Packed,
}

impl Kernels {
    /// `c[m, n] = alpha * a[m, k] @ b` with `a`'s rows `lda` apart and `c`'s `ldc` apart; `b` is given by
    /// its columns (`b_by_columns`: column j is `b[j * ldb..][..k]`) or by its rows (row t is
    /// `b[t * ldb..][..n]`). hevpr's kernel packs `b` into `scratch` first.
    ///
    /// # Safety
    /// `a` must hold `m` rows of `k` and `c` `m` rows of `n`, `c` written by no one else during the call.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn gemm_strided(
        &self,
        (m, n, k): (usize, usize, usize),
        alpha: f32,
        (a, lda): (*const bf16, usize),
        (b, ldb): (&[bf16], usize),
        b_by_columns: bool,
        (c, ldc): (*mut f32, usize),
        scratch: &mut Scratch,
    ) {
        match self {
            // SAFETY: the caller vouches for a and c; b is a slice that holds its rows or columns.
            Kernels::Mkl(mkl) => unsafe {
                mkl.gemm_strided((m, n, k), alpha, (a, lda), (b.as_ptr(), ldb), b_by_columns, (c, ldc))
            },
            #[cfg(target_arch = "x86_64")]
            Kernels::Dpbf16 => {
                let packed = &mut scratch.packed;
                if b_by_columns {
                    packed.pack_columns(b, ldb, k, n);
                } else {
                    packed.pack_rows(b, ldb, k, n);
                }
                // SAFETY: the kernel is chosen only where it runs; the caller vouches for a and c.
                unsafe { super::dpbf16::gemm(m, alpha, (a, lda), packed, (c, ldc)) }
            }
        }
    }
}

/// Every kernel this machine runs, for tests that hold each to the same result.
#[cfg(test)]
pub(super) fn every_kernel() -> Vec<&'static Kernels> {
    let mut found: Vec<&'static Kernels> = Vec::new();
    if let Ok(m) = mkl::mkl() {
        found.push(Box::leak(Box::new(Kernels::Mkl(m))));
    }
    if let Some(k) = own_kernel() {
        found.push(Box::leak(Box::new(k)));
    }
    if found.is_empty() {
        eprintln!("skipped: neither MKL nor AVX512-BF16 here");
    }
    found
}

static KERNELS: OnceLock<std::result::Result<Kernels, String>> = OnceLock::new();

/// The kernels of this process, chosen on first use; the error says what was looked for.
pub fn kernels() -> std::result::Result<&'static Kernels, String> {
    KERNELS.get_or_init(choose).as_ref().map_err(Clone::clone)
}

fn choose() -> std::result::Result<Kernels, String> {
    match std::env::var(ENV).unwrap_or_default().as_str() {
        "mkl" => mkl::mkl().map(Kernels::Mkl),
        "avx512bf16" => own_kernel().ok_or_else(|| format!("{ENV}=avx512bf16: this CPU has no AVX512-BF16")),
        "" => match own_kernel() {
            Some(k) if !Bf16Hardware::detect().amx => Ok(k),
            _ => mkl::mkl().map(Kernels::Mkl),
        },
        other => Err(format!("{ENV}={other}: expected mkl or avx512bf16")),
    }
}

/// hevpr's kernel, where this CPU runs it.
fn own_kernel() -> Option<Kernels> {
    #[cfg(target_arch = "x86_64")]
    if super::dpbf16::available() {
        return Some(Kernels::Dpbf16);
    }
    None
}

/// f32 to bf16, rounding to nearest even, on rayon's threads.
pub fn to_bf16(x: &[f32]) -> Vec<bf16> {
    let mut out = vec![bf16::ZERO; x.len()];
    out.par_chunks_mut(1 << 14)
        .zip(x.par_chunks(1 << 14))
        .for_each(|(o, i)| convert(i, o));
    out
}

/// `dst = src` in bf16, rounding to nearest even: AVX512-BF16's conversion where the CPU has it (it also
/// takes inputs below f32's normal range as zero, as the bf16 products do), else the `half` crate's.
pub(super) fn convert(src: &[f32], dst: &mut [bf16]) {
    #[cfg(target_arch = "x86_64")]
    if super::dpbf16::available() {
        // SAFETY: the CPU has AVX512-BF16, checked just above.
        return unsafe { super::dpbf16::convert(src, dst) };
    }
    dst.convert_from_f32_slice(src)
}

/// Rows per parallel block: enough blocks for every thread, none so small that the kernels starve.
fn block_rows(m: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    m.div_ceil(threads * 2).max(32)
}

/// A weight in the form its kernels read.
enum Weight {
    /// `[out, in]` row-major, for MKL.
    Rows(&'static Mkl, Vec<bf16>),
    /// Packed panels, for hevpr's kernel.
    #[cfg(target_arch = "x86_64")]
    Packed(super::dpbf16::Packed),
}

/// `x @ w^T + bias` with `w` held in bf16: a linear layer whose weights were converted once, at load.
/// Its `with_tail` fuses a GELU into the pass that adds the bias.
pub struct Linear {
    weight: Arc<Weight>,
    bias: Option<Arc<Vec<f32>>>,
    out_dim: usize,
    in_dim: usize,
    tail: Tail,
}

impl Linear {
    /// The layer of `weight` (`[out, in]`, row-major) and `bias` (`[out]`).
    pub fn new(
        kernels: &'static Kernels,
        weight: &[f32],
        bias: Option<Vec<f32>>,
        out_dim: usize,
        in_dim: usize,
    ) -> Linear {
        assert_eq!(weight.len(), out_dim * in_dim);
        let weight = to_bf16(weight);
        let weight = match kernels {
            Kernels::Mkl(m) => Weight::Rows(m, weight),
            #[cfg(target_arch = "x86_64")]
            Kernels::Dpbf16 => {
                let mut packed = super::dpbf16::Packed::default();
                packed.pack_columns(&weight, in_dim, in_dim, out_dim);
                Weight::Packed(packed)
            }
        };
        Linear {
            weight: Arc::new(weight),
            bias: bias.map(Arc::new),
            out_dim,
            in_dim,
            tail: Tail::None,
        }
    }

    /// The same layer (its weights shared) followed by `tail`.
    pub(super) fn with_tail(&self, tail: Tail) -> Linear {
        Linear {
            weight: Arc::clone(&self.weight),
            bias: self.bias.clone(),
            out_dim: self.out_dim,
            in_dim: self.in_dim,
            tail,
        }
    }

    /// `y = x @ w^T` for `x` `mc` x k and `y` `mc` x n, both dense.
    fn product(&self, x: &[bf16], y: &mut [f32]) {
        let (k, n) = (self.in_dim, self.out_dim);
        let mc = x.len() / k;
        match &*self.weight {
            // SAFETY: x is mc x k, the weight n x k and y mc x n; with beta = 0 MKL writes all of y.
            Weight::Rows(m, w) => unsafe {
                m.gemm_strided(
                    (mc, n, k),
                    1.0,
                    (x.as_ptr(), k),
                    (w.as_ptr(), k),
                    true,
                    (y.as_mut_ptr(), n),
                )
            },
            // SAFETY: the kernel exists only where `available()`; x is mc x k and y mc x n.
            #[cfg(target_arch = "x86_64")]
            Weight::Packed(w) => unsafe { super::dpbf16::gemm(mc, 1.0, (x.as_ptr(), k), w, (y.as_mut_ptr(), n)) },
        }
    }
}

impl CustomOp1 for Linear {
    fn name(&self) -> &'static str {
        "bf16-linear"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "bf16 linear")?;
        let dims = l.shape().dims();
        if dims.last() != Some(&self.in_dim) {
            bail!("bf16 linear: input {:?} does not end in {}", dims, self.in_dim)
        }
        let (k, n) = (self.in_dim, self.out_dim);
        if k == 0 {
            bail!("bf16 linear: a layer without inputs")
        }
        let m = x.len() / k;
        let xb = to_bf16(x);
        let mut y = output(m * n);
        let rows = block_rows(m);
        y.par_chunks_mut(rows * n)
            .zip(xb.par_chunks(rows * k))
            .for_each(|(yc, xc)| {
                // SAFETY: `product` writes every element of its block.
                let yc = unsafe {
                    let yc = written(yc);
                    self.product(xc, yc);
                    yc
                };
                finish_rows(yc, n, self.bias.as_deref().map(Vec::as_slice), self.tail);
            });
        // SAFETY: the blocks cover y, and each was written whole.
        let y = unsafe { assume_init(y) };
        let mut out = dims.to_vec();
        *out.last_mut().expect("checked above") = n;
        Ok((CpuStorage::F32(y), Shape::from(out)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    /// Each kernel this machine has against candle's f32 product of the rounded operands.
    #[test]
    fn every_available_kernel_makes_the_same_layer() {
        let dev = Device::Cpu;
        let (m, k, n) = (301, 70, 45);
        let round = |t: &Tensor| {
            t.to_dtype(candle_core::DType::BF16)
                .unwrap()
                .to_dtype(candle_core::DType::F32)
                .unwrap()
        };
        let x = round(&Tensor::randn(0f32, 1.0, (m, k), &dev).unwrap());
        let w = round(&Tensor::randn(0f32, 1.0, (n, k), &dev).unwrap());
        let b: Vec<f32> = (0..n).map(|j| j as f32 / 10.0).collect();
        let want = x
            .matmul(&w.t().unwrap())
            .unwrap()
            .broadcast_add(&Tensor::new(b.as_slice(), &dev).unwrap())
            .unwrap();
        let wv: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
        for kernels in every_kernel() {
            let op = Linear::new(kernels, &wv, Some(b.clone()), n, k);
            let got = x.apply_op1_no_bwd(&op).unwrap();
            let diff = super::super::kernels::max_abs_diff(&got, &want);
            assert!(diff < 1e-4, "{kernels}: {diff}");
        }
    }
}
