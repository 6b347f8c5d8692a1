//! Exact inner-product kernels over descriptor matrices, and the bounded top-N.

use crate::shards::DescriptorMatrix;
use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;
use std::collections::BinaryHeap;

/// Rows scored per parallel task: large enough to amortise the task, small enough to spread over cores
/// and, widened to f32 at 8448 dims, to stay within a core's L2 share.
const ROWS_PER_TASK: usize = 64;

/// Rows per gemm call in a batch: enough for gemm's blocking to pay, few enough to spread over cores.
const BATCH_ROWS_PER_TASK: usize = 256;

/// Independent partial sums of [`dot`]: a single running sum is a chain of dependent adds the compiler
/// may not reorder, which bounds a scan by add latency instead of memory bandwidth.
const LANES: usize = 32;

/// The inner product of two equal-length slices, in `LANES` partial sums the compiler vectorises.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..LANES {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Inner products of `query` with every row of `m`. One query is a matrix-vector product bound by memory
/// bandwidth, so rows stream through [`dot`] or `dot_f16`: no kernel crate in the tree offers a mixed
/// f16 x f32 dot, and a gemm call per row costs more than the row.
pub fn scores(m: &DescriptorMatrix, query: &[f32]) -> Vec<f32> {
    let dims = m.dims();
    assert_eq!(query.len(), dims, "query has {} dims, the matrix {dims}", query.len());
    let dot = |row: &[f32]| dot(row, query);
    let mut out = vec![0f32; m.rows()];
    match m {
        DescriptorMatrix::F32 { values, .. } => {
            out.par_chunks_mut(ROWS_PER_TASK).enumerate().for_each(|(c, chunk)| {
                for (k, s) in chunk.iter_mut().enumerate() {
                    let r = c * ROWS_PER_TASK + k;
                    *s = dot(&values[r * dims..(r + 1) * dims]);
                }
            });
        }
        DescriptorMatrix::F16 { values, .. } => {
            out.par_chunks_mut(ROWS_PER_TASK).enumerate().for_each(|(c, chunk)| {
                for (k, s) in chunk.iter_mut().enumerate() {
                    let r = c * ROWS_PER_TASK + k;
                    *s = dot_f16(&values[r * dims..(r + 1) * dims], query);
                }
            });
        }
    }
    out
}

/// The inner product of f16 values with f32 values. On x86-64 with F16C and FMA the widening is fused
/// into the multiply-add, so the f16 matrix is read once at memory speed; `half` converts whole slices
/// only, which costs a store and a reload of every row. Elsewhere rows are widened through `half`.
pub fn dot_f16(a: &[half::f16], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2")
        && std::arch::is_x86_feature_detected!("fma")
        && std::arch::is_x86_feature_detected!("f16c")
    {
        // SAFETY: the CPU has the features the function is compiled for, and the lengths are equal.
        return unsafe { dot_f16_avx2(a, b) };
    }
    let mut wide = vec![0f32; a.len()];
    a.convert_to_f32_slice(&mut wide);
    dot(&wide, b)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn dot_f16_avx2(a: &[half::f16], b: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let n = a.len();
    let (pa, pb) = (a.as_ptr() as *const u16, b.as_ptr());
    let mut acc = [_mm256_setzero_ps(); 4];
    let mut i = 0;
    while i + 32 <= n {
        for (j, acc) in acc.iter_mut().enumerate() {
            // SAFETY: i + 8 * j + 8 <= i + 32 <= n, and both slices hold n elements.
            let (h, w) = unsafe {
                (
                    _mm_loadu_si128(pa.add(i + 8 * j) as *const __m128i),
                    _mm256_loadu_ps(pb.add(i + 8 * j)),
                )
            };
            *acc = _mm256_fmadd_ps(_mm256_cvtph_ps(h), w, *acc);
        }
        i += 32;
    }
    let s = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
    let mut lanes = [0f32; 8];
    // SAFETY: `lanes` holds the 8 floats stored.
    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), s) };
    let mut total: f32 = lanes.iter().sum();
    for k in i..n {
        total += a[k].to_f32() * b[k];
    }
    total
}

/// `dst` (row-major `rows` x `cols`) = `lhs` (row-major `rows` x `dims`) times the transpose of `rhs`
/// (row-major `cols` x `dims`): every pair's inner product, by the `gemm` crate on this thread.
///
/// # Panics
/// When a slice is shorter than its shape.
pub fn products_into(dst: &mut [f32], lhs: &[f32], rows: usize, rhs: &[f32], cols: usize, dims: usize) {
    assert!(dst.len() >= rows * cols && lhs.len() >= rows * dims && rhs.len() >= cols * dims);
    // SAFETY: dst is rows x cols (row stride cols), lhs rows x dims (row stride dims), and rhs is read as
    // its transpose (element (k, j) at j * dims + k); the assert keeps every element within its slice.
    unsafe {
        gemm::gemm(
            rows,
            cols,
            dims,
            dst.as_mut_ptr(),
            1,
            cols as isize,
            false,
            lhs.as_ptr(),
            1,
            dims as isize,
            rhs.as_ptr(),
            dims as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// Inner products of `q` queries (row-major, `q x dims`) with every row of `m`, query-major: element
/// `i * rows + r` scores query `i` against row `r`. Several queries are one matrix product per block of
/// rows through the `gemm` crate, so each row is read from memory once for the whole batch; f16 blocks
/// are widened to f32 first.
pub fn scores_batch(m: &DescriptorMatrix, queries: &[f32], q: usize) -> Vec<f32> {
    let (rows, dims) = (m.rows(), m.dims());
    if rows == 0 {
        return Vec::new();
    }
    assert_eq!(
        queries.len(),
        q * dims,
        "{} query values for {q} queries of {dims} dims",
        queries.len()
    );
    if q == 1 {
        return scores(m, queries);
    }
    const ROWS_PER_TASK: usize = BATCH_ROWS_PER_TASK;
    // Row-major by database row (rows x q), so each task owns a contiguous slice of the output.
    let mut by_row = vec![0f32; rows * q];
    let block = |values: &[f32], dst: &mut [f32]| {
        let nb = dst.len() / q;
        products_into(dst, values, nb, queries, q, dims)
    };
    match m {
        DescriptorMatrix::F32 { values, .. } => {
            by_row
                .par_chunks_mut(ROWS_PER_TASK * q)
                .enumerate()
                .for_each(|(c, dst)| {
                    let r0 = c * ROWS_PER_TASK;
                    let nb = dst.len() / q;
                    block(&values[r0 * dims..(r0 + nb) * dims], dst);
                });
        }
        DescriptorMatrix::F16 { values, .. } => {
            by_row.par_chunks_mut(ROWS_PER_TASK * q).enumerate().for_each_init(
                || vec![0f32; ROWS_PER_TASK * dims],
                |buf, (c, dst)| {
                    let r0 = c * ROWS_PER_TASK;
                    let nb = dst.len() / q;
                    let wide = &mut buf[..nb * dims];
                    values[r0 * dims..(r0 + nb) * dims].convert_to_f32_slice(wide);
                    block(wide, dst);
                },
            );
        }
    }
    let mut out = vec![0f32; rows * q];
    for (r, row) in by_row.chunks_exact(q).enumerate() {
        for (i, &s) in row.iter().enumerate() {
            out[i * rows + r] = s;
        }
    }
    out
}

#[derive(PartialEq)]
struct Hit(f32, usize);

impl Eq for Hit {}

impl PartialOrd for Hit {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Hit {
    // Reversed, so the heap's top is the worst kept hit; ties keep the lower row.
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        other.0.total_cmp(&self.0).then(self.1.cmp(&other.1))
    }
}

/// The `n` best (row, score) pairs, best first, by a heap bounded at `n`.
pub fn top_n(scores: &[f32], n: usize) -> Vec<(usize, f32)> {
    let mut heap = BinaryHeap::with_capacity(n + 1);
    for (i, &s) in scores.iter().enumerate() {
        // Rows come in ascending order, so one that does not beat the worst kept (ties keep the lower
        // row) would be popped at once: most rows of a long scan never touch the heap.
        if heap.len() == n
            && heap
                .peek()
                .is_some_and(|w: &Hit| s.total_cmp(&w.0) != std::cmp::Ordering::Greater)
        {
            continue;
        }
        heap.push(Hit(s, i));
        if heap.len() > n {
            heap.pop();
        }
    }
    let mut v: Vec<(usize, f32)> = heap.into_iter().map(|Hit(s, i)| (i, s)).collect();
    v.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matrices(rows: usize, dims: usize) -> (Vec<f32>, DescriptorMatrix, DescriptorMatrix) {
        let v: Vec<f32> = (0..rows * dims)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) / 100.0)
            .collect();
        let f32m = DescriptorMatrix::F32 {
            rows,
            dims,
            values: v.clone(),
        };
        let f16m = DescriptorMatrix::F16 {
            rows,
            dims,
            values: v.iter().map(|&x| half::f16::from_f32(x)).collect(),
        };
        (v, f32m, f16m)
    }

    fn plain(v: &[f32], dims: usize, q: &[f32]) -> Vec<f32> {
        v.chunks_exact(dims)
            .map(|row| row.iter().zip(q).map(|(a, b)| a * b).sum())
            .collect()
    }

    #[test]
    fn top_n_is_exact_and_ordered() {
        let s = [0.1, 0.9, -0.3, 0.9, 0.5, 0.7];
        assert_eq!(top_n(&s, 3), vec![(1, 0.9), (3, 0.9), (5, 0.7)]);
        assert_eq!(top_n(&s, 10).len(), 6);
        assert!(top_n(&s, 0).is_empty());
        // Against a full sort, with many ties and a NaN.
        let mut many: Vec<f32> = (0..5000).map(|i| ((i * 7919) % 97) as f32 / 8.0).collect();
        many[4321] = f32::NAN;
        let mut sorted: Vec<(usize, f32)> = many.iter().copied().enumerate().collect();
        sorted.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        for n in [1, 7, 100, 5000] {
            let got = top_n(&many, n);
            assert_eq!(got.len(), n);
            assert!(got
                .iter()
                .zip(&sorted)
                .all(|(g, w)| g.0 == w.0 && g.1.total_cmp(&w.1).is_eq()));
        }
    }

    #[test]
    fn f16_and_f32_scores_agree_with_a_plain_dot() {
        let (rows, dims) = (700, 40);
        let (v, f32m, f16m) = matrices(rows, dims);
        let q: Vec<f32> = (0..dims).map(|i| (i as f32 - 20.0) / 40.0).collect();
        let want = plain(&v, dims, &q);
        for (a, b) in scores(&f32m, &q).iter().zip(&want) {
            assert!((a - b).abs() < 1e-5);
        }
        for (a, b) in scores(&f16m, &q).iter().zip(&want) {
            assert!((a - b).abs() < 1e-2);
        }
    }

    #[test]
    fn a_batch_equals_its_queries_one_by_one() {
        // 131 rows: two full blocks and a ragged one.
        let (rows, dims, nq) = (131, 33, 5);
        let (v, f32m, f16m) = matrices(rows, dims);
        let qs: Vec<f32> = (0..nq * dims).map(|i| ((i * 13 % 29) as f32 - 14.0) / 30.0).collect();
        for (m, tol) in [(&f32m, 1e-5), (&f16m, 1e-2)] {
            let got = scores_batch(m, &qs, nq);
            assert_eq!(got.len(), rows * nq);
            for i in 0..nq {
                let want = plain(&v, dims, &qs[i * dims..(i + 1) * dims]);
                let one = scores(m, &qs[i * dims..(i + 1) * dims]);
                for r in 0..rows {
                    assert!((got[i * rows + r] - want[r]).abs() < tol, "query {i} row {r}");
                    assert!((got[i * rows + r] - one[r]).abs() < 1e-4, "query {i} row {r}");
                }
            }
        }
    }
}
