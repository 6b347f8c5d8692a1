//! hevpr's own AVX-512 matrix products, f32 (`VFMADD231PS`) and bf16 (`VDPBF16PS`, which multiplies
//! pairs of bf16 and accumulates in f32, on CPUs with AVX512-BF16: AMD Zen 4 and later, Intel Cooper
//! Lake). MKL does not use AVX512-BF16 on AMD's CPUs (it takes its generic code path there, no faster
//! than its f32 sgemm), so there this kernel is what makes bf16 pay; the f32 one runs the frozen
//! backbone's linear layers from weights laid out once, at load, where the `gemm` crate packs them again
//! at every call (benches/README.md).
//!
//! The right operand is packed once (a linear layer's weights at load, attention's keys and values per
//! head): panels of [`NR`] columns, each a run of k words: one f32, or a pair of bf16
//! `(b[2p][j], b[2p + 1][j])`, so one 512-bit load holds 16 columns' words. The left operand is read in
//! place, a word of a row broadcast per step, except where its rows are a multiple of 4 KiB apart: there
//! they all fall into one set of the L1 cache and evict each other (ViT-B's fc2 in f32, 3072 inputs), so
//! each cache block is first packed into register blocks. An [`MR`] x [`NR`] block of the output stays
//! in registers for a whole depth slice of k ([`KC`] words). Products are sequential: callers spread
//! row blocks over threads.

use super::kernels::Strided;
use half::bf16;
use std::arch::x86_64::*;

/// Output columns per packed panel: two 512-bit registers of f32.
const NR: usize = 32;
/// Output rows per register block: 2 x 12 accumulators, 2 panel loads and a broadcast fit the 32
/// registers.
pub const MR: usize = 12;
/// Rows of the left operand per cache block: their words of one depth slice stay in L2 while every
/// panel passes over them.
const MC: usize = MR * 8;
/// Words of k per depth slice: a panel's slice (48 KiB) stays near while the cache block's rows pass
/// over it, and the block's slice (144 KiB) in L2; slices after the first add into the output.
const KC: usize = 384;

/// An element type the kernels multiply.
pub trait Operand: Copy + Default + Send + Sync + 'static {
    /// Elements per 32-bit word of a packed panel and per step of the kernel.
    const PER_WORD: usize;

    /// Whether this CPU (and its OS) runs the kernel of this type.
    fn available() -> bool;

    /// The word of up to [`Self::PER_WORD`] consecutive elements of a column, zero past `elems`.
    fn word(elems: &[Self]) -> u32;

    /// `acc + a * b` for the word `a` of a row broadcast and the words `b` of 16 columns.
    ///
    /// # Safety
    /// [`Self::available`] must be true.
    unsafe fn multiply_add(acc: __m512, a: i32, b: __m512i) -> __m512;

    /// [`gemm`] compiled for this type's instructions.
    ///
    /// # Safety
    /// As [`gemm`].
    unsafe fn gemm(m: usize, alpha: f32, a: (*const Self, usize), b: &Packed<Self>, c: (*mut f32, usize));
}

impl Operand for f32 {
    const PER_WORD: usize = 1;

    fn available() -> bool {
        std::arch::is_x86_feature_detected!("avx512f")
    }

    fn word(elems: &[f32]) -> u32 {
        elems.first().map_or(0, |x| x.to_bits())
    }

    #[inline(always)]
    unsafe fn multiply_add(acc: __m512, a: i32, b: __m512i) -> __m512 {
        // SAFETY: the caller vouches for AVX-512F.
        unsafe { _mm512_fmadd_ps(_mm512_castsi512_ps(_mm512_set1_epi32(a)), _mm512_castsi512_ps(b), acc) }
    }

    unsafe fn gemm(m: usize, alpha: f32, a: (*const f32, usize), b: &Packed<f32>, c: (*mut f32, usize)) {
        // SAFETY: the caller vouches for the CPU and the matrices.
        unsafe { gemm_f32(m, alpha, a, b, c) }
    }
}

impl Operand for bf16 {
    const PER_WORD: usize = 2;

    fn available() -> bool {
        std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512bf16")
    }

    fn word(elems: &[bf16]) -> u32 {
        let bits = |i: usize| elems.get(i).map_or(0, |x| x.to_bits() as u32);
        bits(0) | bits(1) << 16
    }

    #[inline(always)]
    unsafe fn multiply_add(acc: __m512, a: i32, b: __m512i) -> __m512 {
        // SAFETY: the caller vouches for AVX512-BF16; the casts reinterpret 512 bits.
        unsafe {
            let (a, b): (__m512bh, __m512bh) = std::mem::transmute((_mm512_set1_epi32(a), b));
            _mm512_dpbf16_ps(acc, a, b)
        }
    }

    unsafe fn gemm(m: usize, alpha: f32, a: (*const bf16, usize), b: &Packed<bf16>, c: (*mut f32, usize)) {
        // SAFETY: the caller vouches for the CPU and the matrices.
        unsafe { gemm_bf16(m, alpha, a, b, c) }
    }
}

/// A right operand `b` (`k` x `n`) packed into panels for [`gemm`].
#[derive(Debug, Clone, Default)]
pub struct Packed<T> {
    /// Panel p, word q, column j at `(p * words + q) * NR + j`: elements `PER_WORD * q..` of column j,
    /// the first in the low bits (zero past k or n).
    data: Vec<u32>,
    n: usize,
    k: usize,
    element: std::marker::PhantomData<T>,
}

impl<T: Operand> Packed<T> {
    /// Empties the buffer for a `k` x `n` operand (zero where `k` or `n` leave a word or panel short)
    /// and gives its words per column.
    fn reset(&mut self, k: usize, n: usize) -> usize {
        let words = k.div_ceil(T::PER_WORD);
        self.data.clear();
        self.data.resize(n.div_ceil(NR) * words * NR, 0);
        self.n = n;
        self.k = k;
        words
    }

    /// A linear layer's `weight` (`[out, in]`, row-major) packed as the right operand of `x @ weight^T`.
    pub fn weight(weight: &[T], out_dim: usize, in_dim: usize) -> Packed<T> {
        let mut packed = Packed::default();
        packed.pack_columns(weight, in_dim, in_dim, out_dim);
        packed
    }

    /// Packs the `k` x `n` operand given by its columns: column j is `bt[j * ldb..][..k]` (a linear
    /// layer's weight rows, attention's keys), reusing this buffer.
    pub fn pack_columns(&mut self, bt: &[T], ldb: usize, k: usize, n: usize) {
        let words = self.reset(k, n);
        for j in 0..n {
            let at = (j / NR) * words * NR + j % NR;
            for (q, elems) in bt[j * ldb..][..k].chunks(T::PER_WORD).enumerate() {
                self.data[at + q * NR] = T::word(elems);
            }
        }
    }

    /// Packs the `k` x `n` operand given by its rows: row t is `b[t * ldb..][..n]` (attention's values),
    /// reusing this buffer.
    pub fn pack_rows(&mut self, b: &[T], ldb: usize, k: usize, n: usize) {
        let words = self.reset(k, n);
        let mut elems = [T::default(); 2];
        for q in 0..words {
            let t0 = q * T::PER_WORD;
            let count = (k - t0).min(T::PER_WORD);
            for j in 0..n {
                for (d, e) in elems[..count].iter_mut().enumerate() {
                    *e = b[(t0 + d) * ldb + j];
                }
                self.data[((j / NR) * words + q) * NR + j % NR] = T::word(&elems[..count]);
            }
        }
    }
}

/// `dst = src` rounded to bf16 (nearest even), 32 at a time by `VCVTNE2PS2BF16`, which also takes
/// inputs below f32's normal range as zero.
///
/// # Safety
/// `<bf16 as Operand>::available()` must be true.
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
/// `T::available()` must be true; `a` must hold `m` rows of `b`'s k elements and `c` `m` rows of its n,
/// none of them written by anyone else during the call.
pub unsafe fn gemm<T: Operand>(m: usize, alpha: f32, a: (*const T, usize), b: &Packed<T>, c: (*mut f32, usize)) {
    // SAFETY: the caller vouches for the CPU and the matrices.
    unsafe { T::gemm(m, alpha, a, b, c) }
}

/// The product `p` through [`gemm`], with its `b` packed into `packed` first: a product whose right
/// operand changes at every call, as attention's.
///
/// # Safety
/// As [`gemm`], for `p`'s `a` and `c`.
pub unsafe fn gemm_packing<T: Operand>(p: &Strided<T>, packed: &mut Packed<T>) {
    if p.b_by_columns {
        packed.pack_columns(p.b, p.ldb, p.k, p.n);
    } else {
        packed.pack_rows(p.b, p.ldb, p.k, p.n);
    }
    // SAFETY: the caller vouches for the CPU, a and c; b is packed.
    unsafe { gemm(p.m, p.alpha, (p.a, p.lda), packed, (p.c, p.ldc)) }
}

#[target_feature(enable = "avx512f")]
unsafe fn gemm_f32(m: usize, alpha: f32, a: (*const f32, usize), b: &Packed<f32>, c: (*mut f32, usize)) {
    // SAFETY: as gemm's.
    unsafe { blocks(m, alpha, a, b, c) }
}

#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn gemm_bf16(m: usize, alpha: f32, a: (*const bf16, usize), b: &Packed<bf16>, c: (*mut f32, usize)) {
    // SAFETY: as gemm's.
    unsafe { blocks(m, alpha, a, b, c) }
}

/// The cache and register blocks of [`gemm`], inlined into the entry of each type, which compiles it
/// for that type's instructions: `a` read in place, or packed where its rows are a multiple of 4 KiB
/// apart and so share one L1 set (the module's doc).
#[inline(always)]
unsafe fn blocks<T: Operand>(m: usize, alpha: f32, a: (*const T, usize), b: &Packed<T>, c: (*mut f32, usize)) {
    // SAFETY: the caller's.
    unsafe {
        if m > 1 && (a.1 * std::mem::size_of::<T>()).is_multiple_of(4096) {
            cache_blocks::<T, true>(m, alpha, a, b, c)
        } else {
            cache_blocks::<T, false>(m, alpha, a, b, c)
        }
    }
}

/// [`blocks`] with `a` read in place or `PACKED` by [`pack_a`] per cache block and depth slice.
#[inline(always)]
unsafe fn cache_blocks<T: Operand, const PACKED: bool>(
    m: usize,
    alpha: f32,
    (a, lda): (*const T, usize),
    b: &Packed<T>,
    (c, ldc): (*mut f32, usize),
) {
    let (n, k) = (b.n, b.k);
    let words = k.div_ceil(T::PER_WORD);
    let mut packed_a = if PACKED {
        vec![0u32; m.min(MC).next_multiple_of(MR) * words.min(KC)]
    } else {
        Vec::new()
    };
    // SAFETY: for the whole body, the caller vouches for the CPU; panel p has `words` runs of NR, and the blocks
    // below stay inside a's and c's rows.
    unsafe {
        let alpha = _mm512_set1_ps(alpha);
        for i0 in (0..m).step_by(MC) {
            let rows = (m - i0).min(MC);
            for w0 in (0..words).step_by(KC) {
                let (t0, added) = (w0 * T::PER_WORD, w0 > 0);
                let depth = (k - t0).min(KC * T::PER_WORD);
                let slice = depth.div_ceil(T::PER_WORD);
                if PACKED {
                    pack_a(a.add(i0 * lda + t0), lda, rows, depth, &mut packed_a);
                }
                for p in 0..n.div_ceil(NR) {
                    let cols = (n - p * NR).min(NR);
                    let mask = [lanes(cols), lanes(cols.saturating_sub(16))];
                    let panel = b.data.as_ptr().add((p * words + w0) * NR);
                    let mut i = 0;
                    while i < rows {
                        let r = (rows - i).min(MR);
                        let block = Block {
                            a: if PACKED {
                                packed_a.as_ptr().add(i * slice).cast()
                            } else {
                                a.add((i0 + i) * lda + t0)
                            },
                            lda,
                            k: if PACKED { slice * T::PER_WORD } else { depth },
                            panel,
                            c: c.add((i0 + i) * ldc + p * NR),
                            ldc,
                            mask,
                            alpha,
                            added,
                        };
                        match r {
                            12 => block.run::<12, PACKED>(),
                            11 => block.run::<11, PACKED>(),
                            10 => block.run::<10, PACKED>(),
                            9 => block.run::<9, PACKED>(),
                            8 => block.run::<8, PACKED>(),
                            7 => block.run::<7, PACKED>(),
                            6 => block.run::<6, PACKED>(),
                            5 => block.run::<5, PACKED>(),
                            4 => block.run::<4, PACKED>(),
                            3 => block.run::<3, PACKED>(),
                            2 => block.run::<2, PACKED>(),
                            _ => block.run::<1, PACKED>(),
                        }
                        i += r;
                    }
                }
            }
        }
    }
}

/// Packs `depth` elements of `rows` rows of `a` (`lda` apart) into `dst` as register blocks: block b,
/// word q, row r at `(b * words + q) * MR + r`, a row's last word zero past `depth`.
///
/// # Safety
/// `a` must hold the rows, and `dst` whole register blocks of them.
#[inline(always)]
unsafe fn pack_a<T: Operand>(a: *const T, lda: usize, rows: usize, depth: usize, dst: &mut [u32]) {
    let words = depth.div_ceil(T::PER_WORD);
    let full = depth / T::PER_WORD;
    for r in 0..rows {
        // SAFETY: row r holds `depth` elements, read a word (PER_WORD elements, 4 bytes) at a time.
        unsafe {
            let row = a.add(r * lda);
            let mut at = dst[(r / MR) * words * MR + r % MR..].iter_mut().step_by(MR);
            for (q, d) in at.by_ref().take(full).enumerate() {
                *d = row.add(q * T::PER_WORD).cast::<u32>().read_unaligned();
            }
            if full < words {
                let tail = std::slice::from_raw_parts(row.add(full * T::PER_WORD), depth - full * T::PER_WORD);
                *at.next().expect("a register block holds every word") = T::word(tail);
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

/// One register block of the output: up to MR rows of `a` against one panel, over one depth slice of
/// `k` elements.
struct Block<T> {
    /// The first row: in `a` itself, rows `lda` elements apart, or packed by [`pack_a`] (its register
    /// block, `k` a whole number of words).
    a: *const T,
    lda: usize,
    k: usize,
    panel: *const u32,
    c: *mut f32,
    ldc: usize,
    mask: [u16; 2],
    alpha: __m512,
    /// Whether the block adds to the output (an earlier slice wrote it) rather than writing it.
    added: bool,
}

impl<T: Operand> Block<T> {
    /// Adds word `q` of every row (`word(r)`) times the panel's word `q`.
    #[inline(always)]
    unsafe fn step<const R: usize>(&self, acc: &mut [[__m512; 2]; R], q: usize, word: impl Fn(usize) -> i32) {
        // SAFETY: the panel holds word q of its NR columns; the caller vouches for the CPU.
        unsafe {
            let b0 = _mm512_loadu_si512(self.panel.add(q * NR).cast());
            let b1 = _mm512_loadu_si512(self.panel.add(q * NR + 16).cast());
            for (r, acc) in acc.iter_mut().enumerate() {
                let a = word(r);
                acc[0] = T::multiply_add(acc[0], a, b0);
                acc[1] = T::multiply_add(acc[1], a, b1);
            }
        }
    }

    #[inline(always)]
    unsafe fn run<const R: usize, const PACKED: bool>(&self) {
        // SAFETY: for the whole body, the caller's bounds; a row's last word when k leaves it short is read
        // element by element, so nothing past a row is touched.
        unsafe {
            let mut acc = [[_mm512_setzero_ps(); 2]; R];
            let full = self.k / T::PER_WORD;
            for q in 0..full {
                self.step(&mut acc, q, |r| {
                    if PACKED {
                        self.a.cast::<u32>().add(q * MR + r).read() as i32
                    } else {
                        self.a
                            .add(r * self.lda + T::PER_WORD * q)
                            .cast::<i32>()
                            .read_unaligned()
                    }
                });
            }
            let rest = self.k - full * T::PER_WORD;
            if rest > 0 {
                self.step(&mut acc, full, |r| {
                    let row = std::slice::from_raw_parts(self.a.add(r * self.lda + T::PER_WORD * full), rest);
                    T::word(row) as i32
                });
            }
            for (r, acc) in acc.iter().enumerate() {
                let row = self.c.add(r * self.ldc);
                for (h, acc) in acc.iter().enumerate() {
                    let (at, mask) = (row.add(16 * h), self.mask[h]);
                    if mask == 0 {
                        continue;
                    }
                    let v = if self.added {
                        _mm512_fmadd_ps(*acc, self.alpha, _mm512_maskz_loadu_ps(mask, at))
                    } else {
                        _mm512_mul_ps(*acc, self.alpha)
                    };
                    _mm512_mask_storeu_ps(at, mask, v);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An element from and back to f32, for the tests' reference products.
    trait Exact: Operand {
        fn from_f32(x: f32) -> Self;
        fn to_f64(self) -> f64;
    }

    impl Exact for f32 {
        fn from_f32(x: f32) -> f32 {
            x
        }
        fn to_f64(self) -> f64 {
            self as f64
        }
    }

    impl Exact for bf16 {
        fn from_f32(x: f32) -> bf16 {
            bf16::from_f32(x)
        }
        fn to_f64(self) -> f64 {
            bf16::to_f64(self)
        }
    }

    /// The product in f64 of the operands as the kernel holds them, against the kernel's, over shapes
    /// that leave partial register blocks, partial panels, odd k, several cache blocks and strided rows,
    /// read in place and packed.
    fn the_kernel_multiplies<T: Exact>() {
        if !T::available() {
            eprintln!("skipped: this CPU has no {}", std::any::type_name::<T>());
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
            (30, 40, 1001, 1003, 41),
            // Rows 8 KiB (f32) or 4 KiB (bf16) apart are packed first, here over several cache blocks.
            (130, 70, 1001, 2048, 75),
        ] {
            let a: Vec<T> = (0..m * lda).map(|_| T::from_f32(rnd())).collect();
            let rows: Vec<T> = (0..k * n).map(|_| T::from_f32(rnd())).collect();
            let mut packed = Packed::default();
            packed.pack_rows(&rows, n, k, n);
            // The same operand given by its columns, 3 elements apart beyond k, packs the same.
            let mut columns = vec![T::default(); n * (k + 3)];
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
                    let want: f64 = (0..k).map(|t| a[i * lda + t].to_f64() * rows[t * n + j].to_f64()).sum();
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
    fn the_f32_kernel_multiplies() {
        the_kernel_multiplies::<f32>();
    }

    #[test]
    fn the_bf16_kernel_multiplies_rounded_operands() {
        the_kernel_multiplies::<bf16>();
    }

    #[test]
    fn conversion_rounds_as_the_half_crate() {
        if !bf16::available() {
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
        let w: Vec<f32> = (0..6).map(|v| v as f32).collect();
        let mut p = Packed::<f32>::default();
        p.pack_columns(&w, 3, 3, 2);
        // Word 2 of column 1 is w[1][2].
        assert_eq!(p.data[2 * NR + 1], 5f32.to_bits());
    }
}
