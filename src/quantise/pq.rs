//! Product quantisation (Jégou, Douze and Schmid 2011, as FAISS's IndexPQ): a descriptor is cut into
//! `subspaces` equal runs of dimensions, and each run is replaced by the index of its nearest of 256
//! centroids learned by k-means on that run, one byte per subspace. A query is not quantised: its inner
//! product with a code is the sum, over subspaces, of a table of its products with every centroid
//! (asymmetric distance computation), read by [`super::scan()`].

use super::kmeans::{self, Metric};
use super::QuantiseError;
use crate::kernel::products_into;
use rayon::prelude::*;

/// Centroids per subspace: one byte per subspace code.
pub const CENTROIDS: usize = 256;

/// Lloyd iterations per subspace codebook (FAISS's default for its clustering is 25).
const ITERATIONS: usize = 25;

/// Rows encoded per task.
const ROWS_PER_TASK: usize = 256;

/// A product quantiser: `subspaces` codebooks of [`CENTROIDS`] centroids of `dims / subspaces` values.
#[derive(Debug, Clone, PartialEq)]
pub struct ProductQuantiser {
    pub dims: usize,
    pub subspaces: usize,
    /// Row-major `subspaces` x [`CENTROIDS`] x `sub_dims()`.
    pub centroids: Vec<f32>,
}

impl ProductQuantiser {
    /// The dimensions of one subspace.
    pub fn sub_dims(&self) -> usize {
        self.dims / self.subspaces
    }

    /// Checks that `dims` splits into `subspaces` equal runs: the budget of one byte per subspace.
    pub fn check_split(dims: usize, subspaces: usize) -> Result<(), QuantiseError> {
        if subspaces == 0 || !dims.is_multiple_of(subspaces) {
            let near: Vec<usize> = (1..=dims.min(4096))
                .filter(|s| dims.is_multiple_of(*s) && (subspaces / 2..=subspaces * 2).contains(s))
                .collect();
            return Err(QuantiseError::Unsplittable {
                dims,
                bytes: subspaces,
                near,
            });
        }
        Ok(())
    }

    /// Learns the codebooks from `rows` (row-major, `dims` values each), one k-means per subspace with
    /// seed `seed + subspace`. Needs at least [`CENTROIDS`] rows.
    pub fn train(rows: &[f32], dims: usize, subspaces: usize, seed: u64) -> Result<ProductQuantiser, QuantiseError> {
        ProductQuantiser::check_split(dims, subspaces)?;
        let n = rows.len() / dims;
        if n < CENTROIDS {
            return Err(QuantiseError::TooFewRows {
                rows: n,
                need: CENTROIDS,
            });
        }
        let sub = dims / subspaces;
        let books: Vec<Vec<f32>> = (0..subspaces)
            .into_par_iter()
            .map(|s| {
                let block = sub_block(rows, dims, s * sub, sub);
                kmeans::train(
                    &block,
                    sub,
                    CENTROIDS,
                    ITERATIONS,
                    Metric::L2,
                    seed.wrapping_add(s as u64),
                    false,
                )
            })
            .collect();
        Ok(ProductQuantiser {
            dims,
            subspaces,
            centroids: books.concat(),
        })
    }

    /// Codebook `s`: [`CENTROIDS`] x `sub_dims()`.
    fn book(&self, s: usize) -> &[f32] {
        let len = CENTROIDS * self.sub_dims();
        &self.centroids[s * len..(s + 1) * len]
    }

    /// The codes of `rows` (row-major), `subspaces` bytes each: every run's nearest centroid.
    pub fn encode(&self, rows: &[f32]) -> Vec<u8> {
        let (dims, sub, m) = (self.dims, self.sub_dims(), self.subspaces);
        let mut codes = vec![0u8; rows.len() / dims * m];
        codes
            .par_chunks_mut(ROWS_PER_TASK * m)
            .zip(rows.par_chunks(ROWS_PER_TASK * dims))
            .for_each(|(out, chunk)| {
                for s in 0..m {
                    let block = sub_block(chunk, dims, s * sub, sub);
                    for (i, (c, _)) in kmeans::assign(&block, sub, self.book(s), CENTROIDS, Metric::L2, false)
                        .into_iter()
                        .enumerate()
                    {
                        out[i * m + s] = c as u8;
                    }
                }
            });
        codes
    }

    /// The vector a code stands for.
    pub fn decode(&self, code: &[u8]) -> Vec<f32> {
        let sub = self.sub_dims();
        code.iter()
            .enumerate()
            .flat_map(|(s, &c)| self.book(s)[c as usize * sub..(c as usize + 1) * sub].iter().copied())
            .collect()
    }

    /// The query's inner product with every centroid of every subspace: `subspaces` x [`CENTROIDS`],
    /// so that a code's score is the sum of one entry per subspace.
    pub fn table(&self, query: &[f32]) -> Vec<f32> {
        let sub = self.sub_dims();
        let mut t = vec![0f32; self.subspaces * CENTROIDS];
        // The codebooks are megabytes read once per query: both cores share the reading.
        t.par_chunks_exact_mut(CENTROIDS)
            .enumerate()
            .with_min_len(16)
            .for_each(|(s, out)| products_into(out, &query[s * sub..(s + 1) * sub], 1, self.book(s), CENTROIDS, sub));
        t
    }

    /// Mean squared error of the codes of `rows` against the rows, over their mean squared norm: the
    /// share of the descriptors' energy the codes lose.
    pub fn relative_error(&self, rows: &[f32], codes: &[u8]) -> f64 {
        super::energy_lost(
            rows,
            self.dims,
            codes.chunks_exact(self.subspaces).map(|c| self.decode(c)),
        )
    }
}

/// Columns `start..start + len` of row-major `rows` of `dims`, as their own row-major matrix.
fn sub_block(rows: &[f32], dims: usize, start: usize, len: usize) -> Vec<f32> {
    rows.chunks_exact(dims)
        .flat_map(|r| r[start..start + len].iter().copied())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    pub(crate) fn random_rows(n: usize, dims: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n * dims).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    #[test]
    fn codes_score_like_their_decoded_vectors() {
        let (n, dims, m) = (600, 24, 6);
        let rows = random_rows(n, dims, 1);
        let pq = ProductQuantiser::train(&rows, dims, m, 5).unwrap();
        let codes = pq.encode(&rows);
        assert_eq!(codes.len(), n * m);
        let q = random_rows(1, dims, 2);
        let t = pq.table(&q);
        for (i, code) in codes.chunks_exact(m).enumerate().take(50) {
            let by_table: f32 = code
                .iter()
                .enumerate()
                .map(|(s, &c)| t[s * CENTROIDS + c as usize])
                .sum();
            let decoded: f32 = pq.decode(code).iter().zip(&q).map(|(a, b)| a * b).sum();
            assert!((by_table - decoded).abs() < 1e-4, "row {i}");
        }
        // Each subspace code is the nearest centroid: no other centroid is closer to the row's run.
        let sub = pq.sub_dims();
        for (row, code) in rows.chunks_exact(dims).zip(codes.chunks_exact(m)).take(20) {
            for s in 0..m {
                let run = &row[s * sub..(s + 1) * sub];
                let d = |c: usize| -> f32 {
                    pq.book(s)[c * sub..(c + 1) * sub]
                        .iter()
                        .zip(run)
                        .map(|(a, b)| (a - b).powi(2))
                        .sum()
                };
                let best = d(code[s] as usize);
                assert!((0..CENTROIDS).all(|c| d(c) >= best - 1e-4));
            }
        }
        // Far better than one centroid for everything: the codes keep most of the energy.
        assert!(
            pq.relative_error(&rows, &codes) < 0.6,
            "{}",
            pq.relative_error(&rows, &codes)
        );
    }

    #[test]
    fn refuses_budgets_the_dimension_cannot_split_and_too_few_rows() {
        let rows = random_rows(300, 10, 1);
        match ProductQuantiser::train(&rows, 10, 3, 0) {
            Err(QuantiseError::Unsplittable {
                dims: 10,
                bytes: 3,
                near,
            }) => assert_eq!(near, vec![1, 2, 5]),
            other => panic!("{other:?}"),
        }
        let few = random_rows(100, 10, 1);
        assert!(matches!(
            ProductQuantiser::train(&few, 10, 5, 0),
            Err(QuantiseError::TooFewRows { rows: 100, need: 256 })
        ));
    }
}
