//! A frozen linear layer whose weights are laid out once, at load, for the kernel that runs it: hevpr's
//! AVX-512 f32 kernel (src/encoder/avx512.rs), its AVX512-BF16 kernel or MKL's bf16 product (both through
//! [`super::bf16`]'s choice). The f32 weights are not kept, and there is no backward pass: the frozen
//! backbone and inference use it, training's layers are candle's.

use super::bf16::{to_bf16, Kernels};
use super::kernels::{assume_init, contiguous_f32, finish_rows, output, written, Strided, Tail};
use super::mkl::Mkl;
use candle_core::{bail, CpuStorage, CustomOp1, Layout, Result, Shape};
use half::bf16;
use rayon::prelude::*;
use std::mem::MaybeUninit;
use std::sync::Arc;

/// A weight in the form its kernel reads.
enum Weight {
    /// `[out, in]` row-major bf16, for MKL.
    Mkl(&'static Mkl, Vec<bf16>),
    /// bf16 panels, for hevpr's AVX512-BF16 kernel.
    #[cfg(target_arch = "x86_64")]
    Bf16(super::avx512::Packed<bf16>),
    /// f32 panels, for hevpr's AVX-512 kernel.
    #[cfg(target_arch = "x86_64")]
    F32(super::avx512::Packed<f32>),
}

/// `x @ w^T + bias` for a `w` laid out at load. Its `with_tail` fuses a GELU into the pass that adds the
/// bias.
pub struct PackedLinear {
    weight: Arc<Weight>,
    bias: Option<Arc<Vec<f32>>>,
    out_dim: usize,
    in_dim: usize,
    tail: Tail,
}

impl PackedLinear {
    /// The layer of `weight` (`[out, in]`, row-major) and `bias` (`[out]`) in bf16, on `kernels`.
    pub fn bf16(
        kernels: &'static Kernels,
        weight: &[f32],
        bias: Option<Vec<f32>>,
        out_dim: usize,
        in_dim: usize,
    ) -> PackedLinear {
        assert_eq!(weight.len(), out_dim * in_dim);
        let weight = to_bf16(weight);
        let weight = match kernels {
            Kernels::Mkl(m) => Weight::Mkl(m, weight),
            #[cfg(target_arch = "x86_64")]
            Kernels::Avx512Bf16 => Weight::Bf16(super::avx512::Packed::weight(&weight, out_dim, in_dim)),
        };
        PackedLinear::of(weight, bias, out_dim, in_dim)
    }

    /// Whether this CPU runs [`PackedLinear::f32`]'s kernel (AVX-512).
    pub fn f32_runs() -> bool {
        #[cfg(target_arch = "x86_64")]
        return <f32 as super::avx512::Operand>::available();
        #[cfg(not(target_arch = "x86_64"))]
        false
    }

    /// The same layer in f32 on hevpr's AVX-512 kernel; None where this CPU has no AVX-512.
    pub fn f32(weight: &[f32], bias: Option<Vec<f32>>, out_dim: usize, in_dim: usize) -> Option<PackedLinear> {
        assert_eq!(weight.len(), out_dim * in_dim);
        #[cfg(target_arch = "x86_64")]
        if PackedLinear::f32_runs() {
            let packed = super::avx512::Packed::weight(weight, out_dim, in_dim);
            return Some(PackedLinear::of(Weight::F32(packed), bias, out_dim, in_dim));
        }
        None
    }

    fn of(weight: Weight, bias: Option<Vec<f32>>, out_dim: usize, in_dim: usize) -> PackedLinear {
        PackedLinear {
            weight: Arc::new(weight),
            bias: bias.map(Arc::new),
            out_dim,
            in_dim,
            tail: Tail::None,
        }
    }

    /// The same layer (its weights shared) followed by `tail`.
    pub(in crate::encoder) fn with_tail(&self, tail: Tail) -> PackedLinear {
        PackedLinear {
            weight: Arc::clone(&self.weight),
            bias: self.bias.clone(),
            out_dim: self.out_dim,
            in_dim: self.in_dim,
            tail,
        }
    }

    /// `y = tail(x @ w^T + bias)` for `x` `m` x k (`m` from its length), over row blocks on rayon's
    /// threads; `product` writes a block's `x @ w^T` whole.
    fn rows<T: Sync>(&self, x: &[T], y: &mut [MaybeUninit<f32>], product: impl Fn(&[T], &mut [f32]) + Sync) {
        let (k, n) = (self.in_dim, self.out_dim);
        let (mut x, mut y) = (x, y);
        let mut blocks = Vec::new();
        for rows in block_rows(x.len() / k) {
            let (xc, xr) = x.split_at(rows * k);
            let (yc, yr) = std::mem::take(&mut y).split_at_mut(rows * n);
            blocks.push((xc, yc));
            (x, y) = (xr, yr);
        }
        blocks.into_par_iter().for_each(|(xc, yc)| {
            // SAFETY: `product` writes every element of its block.
            let yc = unsafe { written(yc) };
            product(xc, yc);
            finish_rows(yc, n, self.bias.as_deref().map(Vec::as_slice), self.tail);
        });
    }
}

/// Rows per register block of hevpr's kernels.
#[cfg(target_arch = "x86_64")]
const WHOLE: usize = super::avx512::MR;
#[cfg(not(target_arch = "x86_64"))]
const WHOLE: usize = 1;

/// The rows of each parallel block, in order: two blocks per thread where each keeps 32 rows, in whole
/// register blocks of hevpr's kernels shared out evenly, so that each half of the blocks (rayon's first
/// split) holds half the rows. ViT-B's 257 rows at batch 1 were 72 + 72 | 72 + 41 on two threads; they
/// are 60 + 72 | 60 + 65.
fn block_rows(m: usize) -> impl Iterator<Item = usize> {
    let threads = rayon::current_num_threads().max(1);
    let whole = m.div_ceil(WHOLE);
    let blocks = (2 * threads).min(m / 32).max(1).min(whole);
    let end = move |b: usize| (b * whole / blocks * WHOLE).min(m);
    (0..blocks).map(move |b| end(b + 1) - end(b))
}

impl CustomOp1 for PackedLinear {
    fn name(&self) -> &'static str {
        "frozen-linear"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "linear")?;
        let dims = l.shape().dims();
        if dims.last() != Some(&self.in_dim) {
            bail!("linear: input {:?} does not end in {}", dims, self.in_dim)
        }
        let (k, n) = (self.in_dim, self.out_dim);
        if k == 0 {
            bail!("linear: a layer without inputs")
        }
        let m = x.len() / k;
        let mut y = output(m * n);
        match &*self.weight {
            // SAFETY: xc is mc x k, the weight n x k and yc mc x n; with beta = 0 MKL writes all of yc.
            Weight::Mkl(mkl, w) => self.rows(&to_bf16(x), &mut y, |xc, yc| unsafe {
                mkl.gemm_strided(&Strided {
                    m: xc.len() / k,
                    n,
                    k,
                    alpha: 1.0,
                    a: xc.as_ptr(),
                    lda: k,
                    b: w,
                    ldb: k,
                    b_by_columns: true,
                    c: yc.as_mut_ptr(),
                    ldc: n,
                })
            }),
            #[cfg(target_arch = "x86_64")]
            Weight::Bf16(w) => self.rows(&to_bf16(x), &mut y, |xc, yc| {
                // SAFETY: the weight exists only where its kernel is available; xc is mc x k, yc mc x n.
                unsafe { super::avx512::gemm(xc.len() / k, 1.0, (xc.as_ptr(), k), w, (yc.as_mut_ptr(), n)) }
            }),
            #[cfg(target_arch = "x86_64")]
            Weight::F32(w) => self.rows(x, &mut y, |xc, yc| {
                // SAFETY: as for bf16: the weight exists only where the kernel runs; xc is mc x k, yc mc x n.
                unsafe { super::avx512::gemm(xc.len() / k, 1.0, (xc.as_ptr(), k), w, (yc.as_mut_ptr(), n)) }
            }),
        }
        // SAFETY: the blocks cover y, and each was written whole.
        let y = unsafe { assume_init(y) };
        let mut out = dims.to_vec();
        *out.last_mut().expect("checked above") = n;
        Ok((CpuStorage::F32(y), Shape::from(out)))
    }
}

#[cfg(test)]
mod tests {
    use super::super::bf16::every_kernel;
    use super::*;
    use candle_core::{Device, Tensor};

    fn case() -> (Tensor, Tensor, Vec<f32>) {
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
        (x, w, (0..n).map(|j| j as f32 / 10.0).collect())
    }

    fn reference(x: &Tensor, w: &Tensor, b: &[f32]) -> Tensor {
        let b = Tensor::new(b, x.device()).unwrap();
        x.matmul(&w.t().unwrap()).unwrap().broadcast_add(&b).unwrap()
    }

    /// Each bf16 kernel this machine has against candle's f32 product of the rounded operands.
    #[test]
    fn every_available_bf16_kernel_makes_the_same_layer() {
        let (x, w, b) = case();
        let want = reference(&x, &w, &b);
        let (n, k) = w.dims2().unwrap();
        let wv: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
        for kernels in every_kernel() {
            let op = PackedLinear::bf16(kernels, &wv, Some(b.clone()), n, k);
            let got = x.apply_op1_no_bwd(&op).unwrap();
            let diff = super::super::kernels::max_abs_diff(&got, &want);
            assert!(diff < 1e-4, "{kernels}: {diff}");
        }
    }

    /// The blocks cover the rows in whole register blocks, and each half of them (rayon's first split)
    /// holds half the rows, to within a register block.
    #[test]
    fn row_blocks_share_the_rows_evenly() {
        assert_eq!(block_rows(0).count(), 0);
        assert_eq!(block_rows(20).collect::<Vec<_>>(), [20]);
        for m in [1, 31, 64, 257, 301, 4112] {
            let rows: Vec<usize> = block_rows(m).collect();
            assert_eq!(rows.iter().sum::<usize>(), m, "{m}: {rows:?}");
            assert!(rows[..rows.len() - 1].iter().all(|r| r % WHOLE == 0), "{m}: {rows:?}");
            let (first, second) = rows.split_at(rows.len() / 2);
            let (a, b) = (first.iter().sum::<usize>(), second.iter().sum::<usize>());
            assert!(a.abs_diff(b) <= WHOLE || rows.len() == 1, "{m}: {rows:?}");
        }
    }

    /// The f32 layer and its GELU tail against candle's ops, on a 3-D input.
    #[test]
    fn the_f32_layer_is_candles() {
        let (x, w, b) = case();
        let (n, k) = w.dims2().unwrap();
        let wv: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
        let Some(op) = PackedLinear::f32(&wv, Some(b.clone()), n, k) else {
            eprintln!("skipped: this CPU has no AVX-512");
            return;
        };
        let want = reference(&x, &w, &b).gelu_erf().unwrap().reshape((7, 43, n)).unwrap();
        let got = x
            .reshape((7, 43, k))
            .unwrap()
            .apply_op1_no_bwd(&op.with_tail(Tail::Gelu))
            .unwrap();
        assert_eq!(got.dims(), &[7, 43, n]);
        let diff = super::super::kernels::max_abs_diff(&got, &want);
        assert!(diff < 1e-4, "{diff}");
    }
}
