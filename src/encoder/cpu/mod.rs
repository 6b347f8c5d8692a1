//! The encoder's CPU compute: what the CPU offers ([`features`]), the matrix-product kernels (hevpr's
//! AVX-512 f32 and AVX512-BF16 kernels in `avx512.rs`, Intel MKL's bf16 product in [`mkl`], the choice
//! between them in [`bf16`]), linear layers packed once for them ([`packed`]), and candle custom ops that
//! fuse the work around the products into them (`products.rs`, `norms.rs`, `kernels.rs`, `adapters.rs`,
//! `heads.rs`). Nothing here knows the network; the model composes these ops.

pub(in crate::encoder) mod adapters;
#[cfg(target_arch = "x86_64")]
mod avx512;
pub mod bf16;
pub mod features;
pub(in crate::encoder) mod heads;
pub(in crate::encoder) mod kernels;
pub mod mkl;
pub(in crate::encoder) mod norms;
pub mod packed;
pub(in crate::encoder) mod products;

pub use features::Bf16Hardware;
