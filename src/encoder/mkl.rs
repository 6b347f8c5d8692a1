//! bf16 matrix products through Intel MKL's `cblas_gemm_bf16bf16f32`: bf16 operands, f32 accumulation
//! and output. MKL runs it on AMX tiles or AVX512-BF16 where the CPU has them and emulates it in f32
//! elsewhere, so every x86-64 CPU rounds the operands the same way; speed and summation order differ.
//!
//! The library is opened at run time (`$HEVPR_MKL`, else `libmkl_rt.so.3` or `.so.2` on the loader's
//! path): a build needs nothing from MKL, and a machine without it keeps the f32 path.
//! scripts/setup.sh installs PyPI's `mkl` wheel into build/venv-mkl. MKL runs sequentially; the row
//! blocks of one product, and the heads of attention, are spread over rayon's threads like candle's own.

use super::kernels::contiguous_f32;
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape};
use half::bf16;
use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;
use std::ffi::c_int;
use std::sync::{Arc, OnceLock};

/// The environment variable naming MKL's runtime library (`libmkl_rt.so.*`).
pub const ENV: &str = "HEVPR_MKL";

const ROW_MAJOR: c_int = 101;
const NO_TRANS: c_int = 111;
const TRANS: c_int = 112;
const THREADING_SEQUENTIAL: c_int = 1;

type GemmBf16 = unsafe extern "C" fn(
    layout: c_int,
    transa: c_int,
    transb: c_int,
    m: i64,
    n: i64,
    k: i64,
    alpha: f32,
    a: *const u16,
    lda: i64,
    b: *const u16,
    ldb: i64,
    beta: f32,
    c: *mut f32,
    ldc: i64,
);

/// The opened library and its bf16 product.
pub struct Mkl {
    gemm: GemmBf16,
    /// Where it was opened from.
    pub path: String,
    _lib: libloading::Library,
}

// SAFETY: the function pointer is a plain C symbol of a library kept open as long as `Mkl` lives, and
// MKL's sequential layer is reentrant.
unsafe impl Send for Mkl {}
unsafe impl Sync for Mkl {}

static MKL: OnceLock<std::result::Result<Mkl, String>> = OnceLock::new();

/// MKL, opened on first use; the error says where it was looked for.
pub fn mkl() -> std::result::Result<&'static Mkl, String> {
    MKL.get_or_init(open).as_ref().map_err(Clone::clone)
}

fn open() -> std::result::Result<Mkl, String> {
    let candidates: Vec<String> = match std::env::var(ENV) {
        Ok(p) if !p.is_empty() => vec![p],
        _ => vec!["libmkl_rt.so.3".into(), "libmkl_rt.so.2".into()],
    };
    let mut tried = Vec::new();
    for path in &candidates {
        // SAFETY: loading MKL runs its initialisers, which only set up its dispatch tables.
        match unsafe { libloading::Library::new(path) } {
            Ok(lib) => return Mkl::from_library(lib, path),
            Err(e) => tried.push(format!("{path}: {e}")),
        }
    }
    Err(format!(
        "Intel MKL (for bf16) could not be opened ({}); run scripts/setup.sh, or set {ENV} to a libmkl_rt.so",
        tried.join("; ")
    ))
}

impl Mkl {
    fn from_library(lib: libloading::Library, path: &str) -> std::result::Result<Mkl, String> {
        // SAFETY: the signatures are MKL's documented C prototypes (mkl_cblas.h, mkl_service.h).
        unsafe {
            let layer: libloading::Symbol<unsafe extern "C" fn(c_int) -> c_int> = lib
                .get(b"MKL_Set_Threading_Layer\0")
                .map_err(|e| format!("{path}: {e}"))?;
            layer(THREADING_SEQUENTIAL);
            let gemm: libloading::Symbol<GemmBf16> = lib
                .get(b"cblas_gemm_bf16bf16f32\0")
                .map_err(|e| format!("{path}: no bf16 product (MKL 2020 or newer has one): {e}"))?;
            let gemm = *gemm;
            Ok(Mkl {
                gemm,
                path: path.to_string(),
                _lib: lib,
            })
        }
    }

    /// `c[m, n] = a[m, k] @ op(b)` with `op(b) = b^T` for `b` stored `[n, k]` (`b_transposed`), else
    /// `b` stored `[k, n]`; every matrix row-major and dense.
    fn gemm(&self, a: &[bf16], b: &[bf16], c: &mut [f32], (m, n, k): (usize, usize, usize), b_transposed: bool) {
        assert!(a.len() >= m * k && b.len() >= n * k && c.len() >= m * n);
        let (transb, ldb) = if b_transposed { (TRANS, k) } else { (NO_TRANS, n) };
        // SAFETY: the slices hold the m x k, k x n and m x n matrices the leading dimensions describe.
        unsafe {
            (self.gemm)(
                ROW_MAJOR,
                NO_TRANS,
                transb,
                m as i64,
                n as i64,
                k as i64,
                1.0,
                a.as_ptr().cast(),
                k as i64,
                b.as_ptr().cast(),
                ldb as i64,
                0.0,
                c.as_mut_ptr(),
                n as i64,
            )
        }
    }
}

/// f32 to bf16, rounding to nearest even.
pub fn to_bf16(x: &[f32]) -> Vec<bf16> {
    let mut out = vec![bf16::ZERO; x.len()];
    out.par_chunks_mut(1 << 14)
        .zip(x.par_chunks(1 << 14))
        .for_each(|(o, i)| o.convert_from_f32_slice(i));
    out
}

/// Rows per parallel block: enough blocks for every thread, none so small that MKL's kernels starve.
fn block_rows(m: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    m.div_ceil(threads * 2).max(32)
}

/// `x @ w^T + bias` with `w` held in bf16: a linear layer whose weights were converted once, at load.
pub struct Linear {
    mkl: &'static Mkl,
    weight: Arc<Vec<bf16>>,
    bias: Option<Arc<Vec<f32>>>,
    out_dim: usize,
    in_dim: usize,
}

impl Linear {
    /// The layer of `weight` (`[out, in]`, row-major) and `bias` (`[out]`).
    pub fn new(mkl: &'static Mkl, weight: &[f32], bias: Option<Vec<f32>>, out_dim: usize, in_dim: usize) -> Linear {
        assert_eq!(weight.len(), out_dim * in_dim);
        Linear {
            mkl,
            weight: Arc::new(to_bf16(weight)),
            bias: bias.map(Arc::new),
            out_dim,
            in_dim,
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
        let m = x.len() / k;
        let xb = to_bf16(x);
        let mut y = vec![0f32; m * n];
        let rows = block_rows(m);
        y.par_chunks_mut(rows * n)
            .zip(xb.par_chunks(rows * k))
            .for_each(|(yc, xc)| {
                let mc = xc.len() / k;
                self.mkl.gemm(xc, &self.weight, yc, (mc, n, k), true);
                if let Some(b) = &self.bias {
                    for row in yc.chunks_exact_mut(n) {
                        row.iter_mut().zip(b.iter()).for_each(|(v, b)| *v += b);
                    }
                }
            });
        let mut out = dims.to_vec();
        *out.last_mut().expect("checked above") = n;
        Ok((CpuStorage::F32(y), Shape::from(out)))
    }
}

/// A batched product of two activations, both rounded to bf16 per call: `[G, M, K] @ [G, N, K]^T` when
/// `b_transposed`, else `[G, M, K] @ [G, K, N]` (attention's scores and its weighted values).
pub struct BatchMatmul {
    mkl: &'static Mkl,
    b_transposed: bool,
}

impl BatchMatmul {
    /// `a @ b^T` (`b_transposed`) or `a @ b`.
    pub fn new(mkl: &'static Mkl, b_transposed: bool) -> BatchMatmul {
        BatchMatmul { mkl, b_transposed }
    }
}

impl CustomOp2 for BatchMatmul {
    fn name(&self) -> &'static str {
        "bf16-batch-matmul"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (a, b) = (
            contiguous_f32(s1, l1, "bf16 matmul")?,
            contiguous_f32(s2, l2, "bf16 matmul")?,
        );
        let (da, db) = (l1.shape().dims(), l2.shape().dims());
        if da.len() < 3 || da.len() != db.len() || da[..da.len() - 2] != db[..db.len() - 2] {
            bail!("bf16 matmul: batch shapes {da:?} and {db:?} differ")
        }
        let r = da.len();
        let (m, k) = (da[r - 2], da[r - 1]);
        let n = if self.b_transposed { db[r - 2] } else { db[r - 1] };
        let kb = if self.b_transposed { db[r - 1] } else { db[r - 2] };
        if kb != k {
            bail!("bf16 matmul: inner sizes {k} and {kb} differ ({da:?}, {db:?})")
        }
        let (ab, bb) = (to_bf16(a), to_bf16(b));
        let mut c = vec![0f32; a.len() / k * n];
        c.par_chunks_mut(m * n)
            .zip(ab.par_chunks(m * k).zip(bb.par_chunks(n * k)))
            .for_each(|(cg, (ag, bg))| self.mkl.gemm(ag, bg, cg, (m, n, k), self.b_transposed));
        let mut out = da.to_vec();
        out[r - 1] = n;
        Ok((CpuStorage::F32(c), Shape::from(out)))
    }
}
