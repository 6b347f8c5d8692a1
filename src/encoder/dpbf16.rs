//! hevpr's own bf16 matrix product for CPUs with AVX512-BF16 but no AMX (AMD Zen 4 and later, Intel
//! Cooper Lake): `VDPBF16PS` multiplies pairs of bf16 and accumulates in f32. MKL does not use it on
//! AMD's CPUs (it takes its generic code path there, no faster than its f32 sgemm), so on those this
//! kernel is what makes bf16 pay (benches/README.md).
//!
//! The right operand is packed once (a linear layer's weights at load, attention's keys and values per
//! head): panels of [`NR`] columns, each a run of k pairs `(b[2p][j], b[2p + 1][j])`, so one 512-bit load
//! holds 16 columns' pairs. The left operand is read in place, a pair of a row broadcast per step; a
//! [`MR`] x [`NR`] block of the output stays in registers for the whole of k. Products are sequential:
//! callers spread row blocks over threads.

use half::bf16;
use std::arch::x86_64::*;

/// Output columns per packed panel: two 512-bit registers of f32.
pub const NR: usize = 32;
/// Output rows per register block: 2 x 12 accumulators, 2 panel loads and a broadcast fit the 32
/// registers.
const MR: usize = 12;
/// Rows of the left operand per cache block: their pairs stay in L2 while every panel passes over them.
const MC: usize = MR * 8;

/// Whether this CPU (and its OS) runs the kernel.
pub fn available() -> bool {
    std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512bf16")
}

/// A right operand `b` (`k` x `n`) packed into panels for [`gemm`].
#[derive(Debug, Clone, Default)]
pub struct Packed {
    /// Panel p, pair q, column j at `(p * pairs + q) * NR + j`: `b[2q][j]` in the low half, `b[2q + 1][j]`
    /// in the high half (zero past k or n).
    data: Vec<u32>,
    n: usize,
    k: usize,
}

impl Packed {
    /// Empties the buffer for a `k` x `n` operand (zero where `k` or `n` leave a pair or panel short).
    fn reset(&mut self, k: usize, n: usize) -> usize {
        let pairs = k.div_ceil(2);
        self.data.clear();
        self.data.resize(n.div_ceil(NR) * pairs * NR, 0);
        self.n = n;
        self.k = k;
        pairs
    }

    /// Packs the `k` x `n` operand given by its columns: column j is `bt[j * ldb..][..k]` (a linear
    /// layer's weight rows, attention's keys), reusing this buffer.
    pub fn pack_columns(&mut self, bt: &[bf16], ldb: usize, k: usize, n: usize) {
        let pairs = self.reset(k, n);
        for j in 0..n {
            let column = &bt[j * ldb..][..k];
            let at = (j / NR) * pairs * NR + j % NR;
            for (q, pair) in column.chunks_exact(2).enumerate() {
                self.data[at + q * NR] = pair[0].to_bits() as u32 | (pair[1].to_bits() as u32) << 16;
            }
            if k % 2 == 1 {
                self.data[at + (k / 2) * NR] = column[k - 1].to_bits() as u32;
            }
        }
    }

    /// Packs the `k` x `n` operand given by its rows: row t is `b[t * ldb..][..n]` (attention's values),
    /// reusing this buffer.
    pub fn pack_rows(&mut self, b: &[bf16], ldb: usize, k: usize, n: usize) {
        let pairs = self.reset(k, n);
        for q in 0..pairs {
            let lo = &b[2 * q * ldb..][..n];
            let hi = (2 * q + 1 < k).then(|| &b[(2 * q + 1) * ldb..][..n]);
            for j in 0..n {
                let h = hi.map_or(0, |h| h[j].to_bits() as u32);
                self.data[((j / NR) * pairs + q) * NR + j % NR] = lo[j].to_bits() as u32 | h << 16;
            }
        }
    }
}

/// `dst = src` rounded to bf16 (nearest even), 32 at a time by `VCVTNE2PS2BF16`, which also takes
/// inputs below f32's normal range as zero.
///
/// # Safety
/// [`available`] must be true.
#[target_feature(enable = "avx512f,avx512bf16")]
pub unsafe fn convert(src: &[f32], dst: &mut [bf16]) {
    assert_eq!(src.len(), dst.len(), "bf16 conversion of unequal slices");
    let mut rest = src.chunks_exact(32);
    for (s, d) in rest.by_ref().zip(dst.chunks_exact_mut(32)) {
        // SAFETY: s holds 32 floats and d 32 bf16.
        unsafe {
            let lo = _mm512_loadu_ps(s.as_ptr());
            let hi = _mm512_loadu_ps(s.as_ptr().add(16));
            let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
            _mm512_storeu_si512(d.as_mut_ptr().cast(), v);
        }
    }
    let done = src.len() - rest.remainder().len();
    for (d, s) in dst[done..].iter_mut().zip(rest.remainder()) {
        *d = bf16::from_f32(*s);
    }
}

/// `c[m, n] = alpha * a[m, k] @ b`, with `a`'s rows `lda` elements apart and `c`'s `ldc` apart.
///
/// # Safety
/// [`available`] must be true; `a` must hold `m` rows of `b`'s k elements and `c` `m` rows of its n,
/// none of them written by anyone else during the call.
pub unsafe fn gemm(m: usize, alpha: f32, (a, lda): (*const bf16, usize), b: &Packed, (c, ldc): (*mut f32, usize)) {
    // SAFETY: the caller vouches for the CPU and the matrices.
    unsafe { gemm_avx512(m, alpha, (a.cast(), lda), b, (c, ldc)) }
}

#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn gemm_avx512(m: usize, alpha: f32, (a, lda): (*const u16, usize), b: &Packed, (c, ldc): (*mut f32, usize)) {
    let (n, k) = (b.n, b.k);
    let pairs = k.div_ceil(2);
    let alpha = _mm512_set1_ps(alpha);
    for i0 in (0..m).step_by(MC) {
        let rows = (m - i0).min(MC);
        for p in 0..n.div_ceil(NR) {
            let cols = (n - p * NR).min(NR);
            let mask = [lanes(cols), lanes(cols.saturating_sub(16))];
            // SAFETY: panel p has `pairs` runs of NR; the blocks below stay inside a's and c's rows.
            unsafe {
                let panel = b.data.as_ptr().add(p * pairs * NR);
                let mut i = 0;
                while i < rows {
                    let r = (rows - i).min(MR);
                    let block = Block {
                        a: a.add((i0 + i) * lda),
                        lda,
                        k,
                        panel,
                        c: c.add((i0 + i) * ldc + p * NR),
                        ldc,
                        mask,
                        alpha,
                    };
                    match r {
                        12 => block.run::<12>(),
                        11 => block.run::<11>(),
                        10 => block.run::<10>(),
                        9 => block.run::<9>(),
                        8 => block.run::<8>(),
                        7 => block.run::<7>(),
                        6 => block.run::<6>(),
                        5 => block.run::<5>(),
                        4 => block.run::<4>(),
                        3 => block.run::<3>(),
                        2 => block.run::<2>(),
                        _ => block.run::<1>(),
                    }
                    i += r;
                }
            }
        }
    }
}

/// A mask of the first `count` of 16 lanes.
fn lanes(count: usize) -> u16 {
    if count >= 16 {
        u16::MAX
    } else {
        (1u16 << count) - 1
    }
}

/// One register block of the output: up to MR rows of `a` against one panel.
struct Block {
    a: *const u16,
    lda: usize,
    k: usize,
    panel: *const u32,
    c: *mut f32,
    ldc: usize,
    mask: [u16; 2],
    alpha: __m512,
}

impl Block {
    /// Adds pair `q` of every row (`pair(r)`, two bf16 in one i32) times the panel's pair `q`.
    #[inline(always)]
    unsafe fn step<const R: usize>(&self, acc: &mut [[__m512; 2]; R], q: usize, pair: impl Fn(usize) -> i32) {
        // SAFETY: the panel holds pair q of its NR columns.
        unsafe {
            let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(self.panel.add(q * NR).cast()));
            let b1: __m512bh = std::mem::transmute(_mm512_loadu_si512(self.panel.add(q * NR + 16).cast()));
            for (r, acc) in acc.iter_mut().enumerate() {
                let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair(r)));
                acc[0] = _mm512_dpbf16_ps(acc[0], av, b0);
                acc[1] = _mm512_dpbf16_ps(acc[1], av, b1);
            }
        }
    }

    #[inline(always)]
    unsafe fn run<const R: usize>(&self) {
        // SAFETY (whole body): the caller's bounds; a row's last pair when k is odd is read as one
        // element, so nothing past a row is touched.
        unsafe {
            let mut acc = [[_mm512_setzero_ps(); 2]; R];
            let full = self.k / 2;
            for q in 0..full {
                self.step(&mut acc, q, |r| {
                    self.a.add(r * self.lda + 2 * q).cast::<i32>().read_unaligned()
                });
            }
            if self.k % 2 == 1 {
                self.step(&mut acc, full, |r| *self.a.add(r * self.lda + 2 * full) as i32);
            }
            for (r, acc) in acc.iter().enumerate() {
                let row = self.c.add(r * self.ldc);
                _mm512_mask_storeu_ps(row, self.mask[0], _mm512_mul_ps(acc[0], self.alpha));
                if self.mask[1] != 0 {
                    _mm512_mask_storeu_ps(row.add(16), self.mask[1], _mm512_mul_ps(acc[1], self.alpha));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rounded(x: f32) -> f32 {
        bf16::from_f32(x).to_f32()
    }

    /// The product of the rounded operands in f64, against the kernel's, over shapes that leave
    /// partial register blocks, partial panels, odd k, several cache blocks and strided rows.
    #[test]
    fn the_kernel_multiplies_rounded_operands() {
        if !available() {
            eprintln!("skipped: this CPU has no AVX512-BF16");
            return;
        }
        let mut seed = 7u64;
        let mut rnd = move || {
            seed = seed
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        for (m, n, k, lda, ldc) in [
            (1, 1, 1, 1, 1),
            (13, 33, 7, 9, 40),
            (197, 64, 197, 200, 70),
            (250, 96, 384, 384, 96),
        ] {
            let a: Vec<bf16> = (0..m * lda).map(|_| bf16::from_f32(rnd())).collect();
            let bt: Vec<f32> = (0..k * n).map(|_| rnd()).collect();
            let rows: Vec<bf16> = bt.iter().map(|&x| bf16::from_f32(x)).collect();
            let mut packed = Packed::default();
            packed.pack_rows(&rows, n, k, n);
            // The same operand given by its columns, 3 elements apart beyond k, packs the same.
            let mut columns = vec![bf16::ZERO; n * (k + 3)];
            for t in 0..k {
                for j in 0..n {
                    columns[j * (k + 3) + t] = rows[t * n + j];
                }
            }
            let mut by_columns = Packed::default();
            by_columns.pack_columns(&columns, k + 3, k, n);
            assert_eq!(by_columns.data, packed.data, "({m}, {n}, {k})");
            let mut c = vec![f32::NAN; m * ldc];
            // SAFETY: available, and the buffers are m x lda, k x n and m x ldc.
            unsafe { gemm(m, 0.5, (a.as_ptr(), lda), &packed, (c.as_mut_ptr(), ldc)) };
            for i in 0..m {
                for j in 0..ldc {
                    let got = c[i * ldc + j];
                    if j >= n {
                        assert!(got.is_nan(), "column {j} past n = {n} was written");
                        continue;
                    }
                    let want: f64 = (0..k)
                        .map(|t| a[i * lda + t].to_f64() * rounded(bt[t * n + j]) as f64)
                        .sum();
                    assert!(
                        (got as f64 - 0.5 * want).abs() < 1e-5 * k as f64,
                        "({m}, {n}, {k}) at ({i}, {j}): {got} against {}",
                        0.5 * want
                    );
                }
            }
        }
    }

    #[test]
    fn conversion_rounds_as_the_half_crate() {
        if !available() {
            return;
        }
        let src: Vec<f32> = (0..100).map(|i| (i as f32 - 50.0) * 1.001_953_1 + 1e-3).collect();
        let mut got = vec![bf16::ZERO; src.len()];
        // SAFETY: available.
        unsafe { convert(&src, &mut got) };
        let want: Vec<bf16> = src.iter().map(|&x| bf16::from_f32(x)).collect();
        assert_eq!(got, want);
    }

    #[test]
    fn a_weight_packs_as_its_transpose() {
        let w: Vec<bf16> = (0..15).map(|v| bf16::from_f32(v as f32)).collect();
        let mut p = Packed::default();
        p.pack_columns(&w, 5, 5, 3);
        assert_eq!((p.n, p.k), (3, 5));
        // Pair 1 of column 2 holds w[2][2] and w[2][3]; pair 2 w[2][4] and a zero past k.
        let at = |q: usize, j: usize| p.data[q * NR + j];
        assert_eq!(
            at(1, 2),
            bf16::from_f32(12.0).to_bits() as u32 | (bf16::from_f32(13.0).to_bits() as u32) << 16
        );
        assert_eq!(at(2, 2), bf16::from_f32(14.0).to_bits() as u32);
        assert_eq!(at(0, 3), 0, "columns past n are zero");
    }
}
