//! Compact place codes: codebooks learned from a database's own descriptors by seeded k-means
//! ([`kmeans`]), product-quantisation codes of a fixed number of bytes per tile ([`pq`]), optionally
//! filed in inverted lists under a coarse quantiser ([`ivf`], residuals coded, as FAISS's IndexIVFPQ),
//! and the SIMD asymmetric-distance scan that scores them against an unquantised query ([`scan()`]).
//! This module is the arithmetic only: the codes' files are `crate::shards`', the manifest's entry
//! `crate::database`'s, building them `crate::indexer`'s and searching them `crate::search`'s.

pub mod ivf;
pub mod kmeans;
pub mod pq;
pub mod scan;

pub use crate::choice::IndexKind;
pub use ivf::CoarseQuantiser;
pub use pq::{ProductQuantiser, CENTROIDS};
pub use scan::{scan, scan_with, ScanPath};

use rand::seq::index::sample;
use rand::SeedableRng;

/// At most this many descriptors train the codebooks (FAISS's 256 per centroid of a subspace).
pub const MAX_TRAINING_ROWS: usize = 256 * CENTROIDS;

/// Why codebooks cannot be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QuantiseError {
    #[error(
        "{bytes} bytes per tile does not split {dims} dimensions into equal subspaces of one byte each{}",
        budgets(near)
    )]
    Unsplittable {
        dims: usize,
        bytes: usize,
        near: Vec<usize>,
    },
    #[error("{rows} descriptors are too few to train the codebooks: they need at least {need}")]
    TooFewRows { rows: usize, need: usize },
    #[error("{lists} inverted lists: need at least 1")]
    NoLists { lists: usize },
}

fn budgets(near: &[usize]) -> String {
    if near.is_empty() {
        String::new()
    } else {
        let v: Vec<String> = near.iter().map(|b| b.to_string()).collect();
        format!(" (budgets that split it nearby: {})", v.join(", "))
    }
}

/// How a compact index is made (a recipe's `[index]`, or `hevpr index build`'s flags).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IndexSpec {
    pub kind: IndexKind,
    /// Code bytes per tile: one per product-quantisation subspace.
    pub bytes_per_tile: usize,
    /// Inverted lists (ivf-pq only).
    pub lists: usize,
    /// Seed of the training sample and of every k-means.
    pub seed: u64,
}

impl IndexSpec {
    /// 256 bytes per tile: 66 times smaller than an 8448-D f16 descriptor.
    pub const DEFAULT_BYTES_PER_TILE: usize = 256;
    /// Lists unless told: about the square root of a region's tile count, as FAISS's guidelines.
    pub const DEFAULT_LISTS: usize = 1024;

    /// The spec as an index records it: one list without inverted lists.
    pub fn normalised(self) -> IndexSpec {
        IndexSpec {
            lists: if self.kind == IndexKind::IvfPq { self.lists } else { 1 },
            ..self
        }
    }

    /// The lists a database of `tiles` gets when none are named: `DEFAULT_LISTS`, fewer where each
    /// list would hold under 39 training rows (FAISS's warning threshold).
    pub fn lists_for(tiles: usize) -> usize {
        (tiles.min(MAX_TRAINING_ROWS) / 39).clamp(1, IndexSpec::DEFAULT_LISTS)
    }
}

/// Trained codebooks: the product quantiser, and for ivf-pq the coarse quantiser its residuals are of.
#[derive(Debug, Clone, PartialEq)]
pub struct Codebooks {
    pub kind: IndexKind,
    pub pq: ProductQuantiser,
    pub coarse: Option<CoarseQuantiser>,
}

/// A query against codebooks: its product table and, for ivf-pq, its score against every list's
/// centroid (the part of a residual code's score the table does not hold).
#[derive(Debug, Clone)]
pub struct QueryTables {
    pub table: Vec<f32>,
    pub list_scores: Vec<f32>,
}

impl QueryTables {
    /// The bias a code of `list` adds to its table sum.
    pub fn bias(&self, list: u32) -> f32 {
        self.list_scores.get(list as usize).copied().unwrap_or(0.0)
    }
}

/// The rows of row-major `rows` (of `dims`) that train codebooks: every row when there are at most
/// [`MAX_TRAINING_ROWS`], else that many drawn with `seed`, in their order.
pub fn training_rows(n: usize, seed: u64) -> Vec<usize> {
    if n <= MAX_TRAINING_ROWS {
        return (0..n).collect();
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut v = sample(&mut rng, n, MAX_TRAINING_ROWS).into_vec();
    v.sort_unstable();
    v
}

impl Codebooks {
    /// Learns codebooks of `spec` from `rows` (row-major, `dims` each). `spec.kind` must not be exact.
    pub fn train(rows: &[f32], dims: usize, spec: IndexSpec) -> Result<Codebooks, QuantiseError> {
        ProductQuantiser::check_split(dims, spec.bytes_per_tile)?;
        let n = rows.len() / dims;
        let coarse = match spec.kind {
            IndexKind::IvfPq => {
                if spec.lists == 0 {
                    return Err(QuantiseError::NoLists { lists: 0 });
                }
                if n < spec.lists.max(CENTROIDS) {
                    return Err(QuantiseError::TooFewRows {
                        rows: n,
                        need: spec.lists.max(CENTROIDS),
                    });
                }
                Some(CoarseQuantiser::train(rows, dims, spec.lists, spec.seed))
            }
            _ => None,
        };
        let pq = match &coarse {
            Some(c) => {
                let residuals = c.residuals(rows, &c.assign(rows));
                ProductQuantiser::train(&residuals, dims, spec.bytes_per_tile, spec.seed)?
            }
            None => ProductQuantiser::train(rows, dims, spec.bytes_per_tile, spec.seed)?,
        };
        Ok(Codebooks {
            kind: spec.kind,
            pq,
            coarse,
        })
    }

    pub fn dims(&self) -> usize {
        self.pq.dims
    }

    pub fn bytes_per_tile(&self) -> usize {
        self.pq.subspaces
    }

    pub fn lists(&self) -> usize {
        self.coarse.as_ref().map_or(1, |c| c.lists)
    }

    /// The list and code of each row: list 0 for every row without inverted lists.
    pub fn encode(&self, rows: &[f32]) -> (Vec<u32>, Vec<u8>) {
        match &self.coarse {
            Some(c) => {
                let lists = c.assign(rows);
                let codes = self.pq.encode(&c.residuals(rows, &lists));
                (lists, codes)
            }
            None => (vec![0; rows.len() / self.dims()], self.pq.encode(rows)),
        }
    }

    /// The vector a (list, code) stands for.
    pub fn decode(&self, list: u32, code: &[u8]) -> Vec<f32> {
        let mut v = self.pq.decode(code);
        if let Some(c) = &self.coarse {
            for (x, y) in v.iter_mut().zip(c.centroid(list as usize)) {
                *x += y;
            }
        }
        v
    }

    /// The share of the rows' energy their codes lose: the mean squared error over the mean squared
    /// norm. Rising on new tiles against its value at training time is the drift that makes codebooks
    /// stale.
    pub fn relative_error(&self, rows: &[f32], lists: &[u32], codes: &[u8]) -> f64 {
        let m = self.bytes_per_tile();
        let decoded = lists.iter().zip(codes.chunks_exact(m)).map(|(&l, c)| self.decode(l, c));
        energy_lost(rows, self.dims(), decoded)
    }

    /// A query's tables.
    pub fn query(&self, q: &[f32]) -> QueryTables {
        QueryTables {
            table: self.pq.table(q),
            list_scores: self.coarse.as_ref().map_or_else(Vec::new, |c| c.scores(q)),
        }
    }

    /// Bytes the codebooks hold in memory.
    pub fn bytes(&self) -> u64 {
        4 * (self.pq.centroids.len() + self.coarse.as_ref().map_or(0, |c| c.centroids.len())) as u64
    }
}

/// The mean squared error of `decoded` against `rows` (row-major, `dims` each) over the rows' mean squared
/// norm; 0 for rows of no energy.
pub(crate) fn energy_lost(rows: &[f32], dims: usize, decoded: impl Iterator<Item = Vec<f32>>) -> f64 {
    let (mut err, mut norm) = (0f64, 0f64);
    for (row, back) in rows.chunks_exact(dims).zip(decoded) {
        for (a, b) in row.iter().zip(back) {
            err += ((a - b) as f64).powi(2);
            norm += (*a as f64).powi(2);
        }
    }
    if norm > 0.0 {
        err / norm
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    fn unit_rows(n: usize, dims: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut v: Vec<f32> = (0..n * dims).map(|_| rng.random_range(-1.0..1.0)).collect();
        for row in v.chunks_exact_mut(dims) {
            let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt();
            row.iter_mut().for_each(|x| *x /= norm);
        }
        v
    }

    #[test]
    fn ivf_pq_scores_equal_their_decoded_vectors_and_rank_near_exact() {
        let (n, dims) = (2000, 32);
        let rows = unit_rows(n, dims, 1);
        let spec = IndexSpec {
            kind: IndexKind::IvfPq,
            bytes_per_tile: 8,
            lists: 8,
            seed: 3,
        };
        let books = Codebooks::train(&rows, dims, spec).unwrap();
        let (lists, codes) = books.encode(&rows);
        assert!(lists.iter().all(|&l| l < 8));
        let q = &rows[..dims];
        let t = books.query(q);
        let mut scores = vec![0f32; n];
        for (i, s) in scores.iter_mut().enumerate() {
            let mut one = [0f32];
            scan(&t.table, &codes[i * 8..(i + 1) * 8], 8, t.bias(lists[i]), &mut one);
            *s = one[0];
            if i < 30 {
                let d: f32 = books
                    .decode(lists[i], &codes[i * 8..(i + 1) * 8])
                    .iter()
                    .zip(q)
                    .map(|(a, b)| a * b)
                    .sum();
                assert!((d - *s).abs() < 1e-4);
            }
        }
        // The query is row 0: its own code is among the best few of 2,000.
        let better = scores.iter().filter(|&&s| s > scores[0]).count();
        assert!(better < 20, "{better} codes outscore the query's own");
        let e = books.relative_error(&rows, &lists, &codes);
        assert!(e > 0.0 && e < 0.8, "{e}");
    }

    #[test]
    fn seeds_decide_the_training_sample_and_small_sets_use_every_row() {
        assert_eq!(training_rows(10, 1), (0..10).collect::<Vec<_>>());
        let a = training_rows(MAX_TRAINING_ROWS * 3, 1);
        assert_eq!(a.len(), MAX_TRAINING_ROWS);
        assert_eq!(a, training_rows(MAX_TRAINING_ROWS * 3, 1));
        assert_ne!(a, training_rows(MAX_TRAINING_ROWS * 3, 2));
        assert!(a.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn lists_follow_the_tile_count() {
        assert_eq!(IndexSpec::lists_for(2837), 72);
        assert_eq!(IndexSpec::lists_for(10), 1);
        assert_eq!(IndexSpec::lists_for(5_000_000), 1024);
    }
}
