//! Inverted lists (FAISS's IndexIVF): a coarse quantiser of `lists` unit centroids learned by spherical
//! k-means; each descriptor is filed under the centroid of largest inner product, and a lookup scans only
//! the lists of its `probes` best centroids.

use super::kmeans::{self, Metric};
use crate::kernel::products_into;
use rayon::prelude::*;

/// Lloyd iterations of the coarse quantiser: its centroids only spread the lists, and each iteration
/// over 65,536 descriptors of 8448 dims into 1,024 lists is a 0.6 TFLOP product.
const ITERATIONS: usize = 10;

/// A coarse quantiser.
#[derive(Debug, Clone, PartialEq)]
pub struct CoarseQuantiser {
    pub dims: usize,
    pub lists: usize,
    /// Row-major `lists` x `dims`, unit length.
    pub centroids: Vec<f32>,
}

impl CoarseQuantiser {
    /// Learns `lists` centroids from `rows` with `seed`; needs at least `lists` rows.
    pub fn train(rows: &[f32], dims: usize, lists: usize, seed: u64) -> CoarseQuantiser {
        CoarseQuantiser {
            dims,
            lists,
            centroids: kmeans::train(rows, dims, lists, ITERATIONS, Metric::Spherical, seed, true),
        }
    }

    /// The list of each row.
    pub fn assign(&self, rows: &[f32]) -> Vec<u32> {
        kmeans::assign(rows, self.dims, &self.centroids, self.lists, Metric::Spherical, true)
            .into_iter()
            .map(|(l, _)| l)
            .collect()
    }

    /// The query's inner product with every centroid.
    pub fn scores(&self, query: &[f32]) -> Vec<f32> {
        const BLOCK: usize = 64;
        let mut s = vec![0f32; self.lists];
        // Centroids are tens of megabytes read once per query: both cores share the reading.
        s.par_chunks_mut(BLOCK).enumerate().for_each(|(b, out)| {
            let rows = out.len();
            let c = &self.centroids[b * BLOCK * self.dims..(b * BLOCK + rows) * self.dims];
            products_into(out, query, 1, c, rows, self.dims);
        });
        s
    }

    /// Centroid `list`.
    pub fn centroid(&self, list: usize) -> &[f32] {
        &self.centroids[list * self.dims..(list + 1) * self.dims]
    }

    /// Each row less the centroid of its list.
    pub fn residuals(&self, rows: &[f32], lists: &[u32]) -> Vec<f32> {
        let mut out = rows.to_vec();
        for (row, &l) in out.chunks_exact_mut(self.dims).zip(lists) {
            for (v, c) in row.iter_mut().zip(self.centroid(l as usize)) {
                *v -= c;
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn rows_are_filed_under_their_best_centroid() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let dims = 12;
        let rows: Vec<f32> = (0..400 * dims).map(|_| rng.random_range(-1.0..1.0)).collect();
        let q = CoarseQuantiser::train(&rows, dims, 8, 3);
        let lists = q.assign(&rows);
        for (row, &l) in rows.chunks_exact(dims).zip(&lists).take(50) {
            let s = q.scores(row);
            assert!(s.iter().all(|&v| v <= s[l as usize] + 1e-4));
        }
        let r = q.residuals(&rows, &lists);
        for (i, c) in q.centroid(lists[0] as usize).iter().enumerate() {
            assert!((r[i] + c - rows[i]).abs() < 1e-6);
        }
        // Every list is used.
        let mut used = lists.clone();
        used.sort_unstable();
        used.dedup();
        assert_eq!(used.len(), 8);
    }
}
