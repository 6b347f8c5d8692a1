//! bf16 matrix products through Intel MKL's `cblas_gemm_bf16bf16f32`: bf16 operands, f32 accumulation
//! and output. MKL runs it on AMX tiles or AVX512-BF16 where the CPU has them and emulates it in f32
//! elsewhere, so every x86-64 CPU rounds the operands the same way; speed and summation order differ.
//!
//! The library is opened at run time (`$HEVPR_MKL`, else `libmkl_rt.so.3` or `.so.2` on the loader's
//! path): a build needs nothing from MKL, and a machine without it keeps the f32 path.
//! scripts/setup.sh installs PyPI's `mkl` wheel into build/venv-mkl. MKL runs sequentially; the row
//! blocks of one product, and the heads of attention, are spread over rayon's threads (see
//! [`super::bf16`]).

use super::kernels::Strided;
use half::bf16;
use std::ffi::c_int;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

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
// SAFETY: as for Send: the library stays open and its product may run on several threads at once.
unsafe impl Sync for Mkl {}

static MKL: OnceLock<std::result::Result<Mkl, String>> = OnceLock::new();

/// MKL, opened on first use; the error says where it was looked for.
pub fn mkl() -> std::result::Result<&'static Mkl, String> {
    MKL.get_or_init(open).as_ref().map_err(Clone::clone)
}

/// Where MKL is looked for without `$HEVPR_MKL`, as the default weights are: the checkout's
/// build/venv-mkl (where scripts/setup.sh installs it), then the per-user data folder's
/// `hevpr/venv-mkl`, then the loader's path.
fn installed_candidates() -> Vec<String> {
    let venv = |root: PathBuf| root.join("lib/libmkl_rt.so.3").display().to_string();
    let mut out = vec![venv(Path::new(env!("CARGO_MANIFEST_DIR")).join("build/venv-mkl"))];
    let data = std::env::var_os("XDG_DATA_HOME")
        .filter(|p| !p.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".local/share")));
    if let Some(d) = data {
        out.push(venv(d.join("hevpr/venv-mkl")));
    }
    out.extend(["libmkl_rt.so.3".into(), "libmkl_rt.so.2".into()]);
    out
}

fn open() -> std::result::Result<Mkl, String> {
    // Detection asks Linux for AMX's tile data before MKL first looks for it.
    super::features::Bf16Hardware::detect();
    let candidates: Vec<String> = match std::env::var(ENV) {
        Ok(p) if !p.is_empty() => vec![p],
        _ => installed_candidates(),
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

    /// The product `p` (`cblas_gemm_bf16bf16f32`, row-major; `b` given by its columns is `b^T` stored
    /// `[n, k]`).
    ///
    /// # Safety
    /// `p`'s `a` and `c` must hold the matrices its sizes and strides describe, and `c` must not be
    /// written by anyone else during the call.
    pub(in crate::encoder) unsafe fn gemm_strided(&self, p: &Strided<bf16>) {
        let transb = if p.b_by_columns { TRANS } else { NO_TRANS };
        // SAFETY: the caller vouches for the matrices.
        unsafe {
            (self.gemm)(
                ROW_MAJOR,
                NO_TRANS,
                transb,
                p.m as i64,
                p.n as i64,
                p.k as i64,
                p.alpha,
                p.a.cast(),
                p.lda as i64,
                p.b.as_ptr().cast(),
                p.ldb as i64,
                0.0,
                p.c,
                p.ldc as i64,
            )
        }
    }
}
