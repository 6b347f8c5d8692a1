//! The encoder's bf16 products (bf16 operands, f32 accumulation and output) and the kernels that run
//! them: hevpr's own AVX512-BF16 kernel (src/encoder/avx512.rs) on CPUs that have it without AMX, Intel MKL
//! ([`super::mkl`]) elsewhere, AMX included (its tiles are far faster than AVX512-BF16's dot products) and
//! MKL's f32 emulation where the CPU has neither. Operands are rounded to nearest even on every path
//! (f32 inputs below the normal range become zero where the CPU converts them); the summation order
//! differs.

use super::features::Bf16Hardware;
use super::kernels::Strided;
use super::mkl::{self, Mkl};
use half::bf16;
use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;
use std::sync::OnceLock;

/// The environment variable that picks the kernels: `mkl` or `avx512bf16` (unset: by the CPU).
pub const ENV: &str = "HEVPR_BF16_KERNELS";

/// What runs the bf16 products.
pub enum Kernels {
    /// MKL's `cblas_gemm_bf16bf16f32`.
    Mkl(&'static Mkl),
    /// hevpr's `VDPBF16PS` kernel.
    #[cfg(target_arch = "x86_64")]
    Avx512Bf16,
}

impl std::fmt::Display for Kernels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Kernels::Mkl(m) => write!(f, "MKL ({})", m.path),
            #[cfg(target_arch = "x86_64")]
            Kernels::Avx512Bf16 => f.write_str("hevpr's AVX512-BF16 kernel"),
        }
    }
}

/// What a product whose right operand is not packed at load needs between calls: the packing, for
/// hevpr's kernels.
#[derive(Default)]
pub(in crate::encoder) struct Scratch {
    #[cfg(target_arch = "x86_64")]
    pub(in crate::encoder) bf16: super::avx512::Packed<bf16>,
    #[cfg(target_arch = "x86_64")]
    pub(in crate::encoder) f32: super::avx512::Packed<f32>,
}

impl Kernels {
    /// The product `p`; hevpr's kernel packs its `b` into `scratch` first.
    ///
    /// # Safety
    /// `p`'s `a` and `c` must hold the matrices its sizes and strides describe, `c` written by no one
    /// else during the call.
    pub(in crate::encoder) unsafe fn gemm_strided(&self, p: &Strided<bf16>, scratch: &mut Scratch) {
        match self {
            // SAFETY: the caller vouches for a and c; b is a slice that holds its rows or columns.
            Kernels::Mkl(mkl) => unsafe { mkl.gemm_strided(p) },
            // SAFETY: the kernel is chosen only where it runs; the caller vouches for a and c.
            #[cfg(target_arch = "x86_64")]
            Kernels::Avx512Bf16 => unsafe { super::avx512::gemm_packing(p, &mut scratch.bf16) },
        }
    }
}

/// Every kernel this machine runs, for tests that hold each to the same result.
#[cfg(test)]
pub(in crate::encoder) fn every_kernel() -> Vec<&'static Kernels> {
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
    if <bf16 as super::avx512::Operand>::available() {
        return Some(Kernels::Avx512Bf16);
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
pub(in crate::encoder) fn convert(src: &[f32], dst: &mut [bf16]) {
    #[cfg(target_arch = "x86_64")]
    if <bf16 as super::avx512::Operand>::available() {
        // SAFETY: the CPU has AVX512-BF16, checked just above.
        return unsafe { super::avx512::convert(src, dst) };
    }
    dst.convert_from_f32_slice(src)
}
