//! Seeded k-means (Lloyd's iterations from a k-means++ seeding, or from random rows for the coarse
//! quantiser), the clustering both codebooks are
//! learned by: by squared distance for product-quantisation subspaces, and spherical (unit centroids,
//! nearest by inner product) for the inverted lists' coarse centroids, as FAISS clusters an
//! inner-product index. Assignments are matrix products through [`crate::kernel::products_into`].

use crate::kernel::products_into;
use rand::SeedableRng;
use rayon::prelude::*;

/// Rows assigned per matrix product: enough for gemm's blocking, few enough to spread over cores.
const ROWS_PER_TASK: usize = 512;

/// How rows are compared with centroids.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Metric {
    /// Nearest by squared Euclidean distance.
    L2,
    /// Nearest by inner product, centroids kept at unit length.
    Spherical,
}

/// The nearest centroid of each row (row-major `rows.len() / dims` x `dims`) among `k` centroids, and
/// its score: the squared distance less the row's own squared norm (L2), or the inner product.
/// Parallel over blocks of rows when `parallel`.
pub fn assign(
    rows: &[f32],
    dims: usize,
    centroids: &[f32],
    k: usize,
    metric: Metric,
    parallel: bool,
) -> Vec<(u32, f32)> {
    let n = rows.len() / dims;
    let norms: Vec<f32> = centroids
        .chunks_exact(dims)
        .map(|c| c.iter().map(|v| v * v).sum())
        .collect();
    let block = |chunk: &[f32]| {
        let nb = chunk.len() / dims;
        let mut s = vec![0f32; nb * k];
        products_into(&mut s, chunk, nb, centroids, k, dims);
        s.chunks_exact(k)
            .map(|row| {
                let mut best = (0u32, f32::INFINITY);
                for (j, &p) in row.iter().enumerate() {
                    let d = match metric {
                        Metric::L2 => norms[j] - 2.0 * p,
                        Metric::Spherical => -p,
                    };
                    if d < best.1 {
                        best = (j as u32, d);
                    }
                }
                match metric {
                    Metric::L2 => best,
                    Metric::Spherical => (best.0, -best.1),
                }
            })
            .collect::<Vec<_>>()
    };
    if n == 0 {
        return Vec::new();
    }
    if parallel {
        rows.par_chunks(ROWS_PER_TASK * dims).flat_map_iter(block).collect()
    } else {
        rows.chunks(ROWS_PER_TASK * dims).flat_map(block).collect()
    }
}

/// `k` centroids (row-major `k` x `dims`) of `rows` after `iterations` of Lloyd's algorithm, seeded by
/// k-means++ for squared distances and by `k` distinct rows for the spherical metric, drawn with `seed`.
/// A cluster left empty restarts at the row farthest from its own centroid, so every centroid stays in
/// use. Needs at least `k` rows.
pub fn train(
    rows: &[f32],
    dims: usize,
    k: usize,
    iterations: usize,
    metric: Metric,
    seed: u64,
    parallel: bool,
) -> Vec<f32> {
    let n = rows.len() / dims;
    assert!(n >= k && k > 0, "k-means of {n} rows into {k} clusters");
    let mut centroids = match metric {
        Metric::L2 => plus_plus(rows, dims, k, seed),
        Metric::Spherical => random_rows(rows, dims, k, seed),
    };
    for _ in 0..iterations {
        let a = assign(rows, dims, &centroids, k, metric, parallel);
        let mut sums = vec![0f64; k * dims];
        let mut counts = vec![0usize; k];
        for (i, &(c, _)) in a.iter().enumerate() {
            let c = c as usize;
            counts[c] += 1;
            for (s, &v) in sums[c * dims..(c + 1) * dims]
                .iter_mut()
                .zip(&rows[i * dims..(i + 1) * dims])
            {
                *s += v as f64;
            }
        }
        // Rows farthest from their centroid first: where an empty cluster restarts.
        let mut far: Vec<usize> = (0..n).collect();
        let cost = |i: usize| match metric {
            Metric::L2 => a[i].1,
            Metric::Spherical => -a[i].1,
        };
        far.sort_by(|&x, &y| cost(y).total_cmp(&cost(x)).then(x.cmp(&y)));
        let mut next_far = far.into_iter();
        for c in 0..k {
            let dst = &mut centroids[c * dims..(c + 1) * dims];
            if counts[c] == 0 {
                let i = next_far.next().expect("n >= k rows");
                dst.copy_from_slice(&rows[i * dims..(i + 1) * dims]);
            } else {
                for (d, s) in dst.iter_mut().zip(&sums[c * dims..(c + 1) * dims]) {
                    *d = (s / counts[c] as f64) as f32;
                }
            }
        }
        if metric == Metric::Spherical {
            normalise_rows(&mut centroids, dims);
        }
    }
    centroids
}

/// k-means++ seeding (Arthur and Vassilvitskii 2007), for the small codebooks of subspaces: the first
/// centroid a random row, each next one a row drawn with probability proportional to its squared
/// distance from the nearest chosen so far, so that well-separated clusters each get one.
fn plus_plus(rows: &[f32], dims: usize, k: usize, seed: u64) -> Vec<f32> {
    use rand::Rng;
    let n = rows.len() / dims;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let row = |i: usize| &rows[i * dims..(i + 1) * dims];
    let mut centroids: Vec<f32> = row(rng.random_range(0..n)).to_vec();
    let update = |near: &mut [f64], c: &[f32]| {
        for (i, d) in near.iter_mut().enumerate() {
            let e: f32 = row(i).iter().zip(c).map(|(a, b)| (a - b) * (a - b)).sum();
            *d = d.min(e as f64);
        }
    };
    let mut near = vec![f64::INFINITY; n];
    update(&mut near, &centroids[..dims]);
    for _ in 1..k {
        let total: f64 = near.iter().sum();
        let pick = if total > 0.0 {
            let mut target = rng.random_range(0.0..total);
            near.iter()
                .position(|&d| {
                    target -= d;
                    target < 0.0
                })
                .unwrap_or(n - 1)
        } else {
            rng.random_range(0..n)
        };
        let c = row(pick).to_vec();
        update(&mut near, &c);
        centroids.extend_from_slice(&c);
    }
    centroids
}

/// `k` distinct rows drawn with `seed`, unit length: the coarse quantiser's seeding (as FAISS's), where
/// k-means++'s k passes over high-dimensional rows would cost more than the iterations.
fn random_rows(rows: &[f32], dims: usize, k: usize, seed: u64) -> Vec<f32> {
    let n = rows.len() / dims;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut picks: Vec<usize> = rand::seq::index::sample(&mut rng, n, k).into_vec();
    picks.sort_unstable();
    let mut c: Vec<f32> = picks
        .iter()
        .flat_map(|&i| rows[i * dims..(i + 1) * dims].iter().copied())
        .collect();
    normalise_rows(&mut c, dims);
    c
}

fn normalise_rows(m: &mut [f32], dims: usize) {
    for row in m.chunks_exact_mut(dims) {
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        if norm > 0.0 {
            row.iter_mut().for_each(|v| *v /= norm);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    /// Rows around `k` well-separated centres.
    fn blobs(k: usize, per: usize, dims: usize, seed: u64) -> (Vec<f32>, Vec<usize>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let centres: Vec<f32> = (0..k * dims).map(|_| rng.random_range(-10.0..10.0)).collect();
        let (mut rows, mut truth) = (Vec::new(), Vec::new());
        for i in 0..k * per {
            let c = i % k;
            truth.push(c);
            rows.extend((0..dims).map(|d| centres[c * dims + d] + rng.random_range(-0.1..0.1)));
        }
        (rows, truth)
    }

    #[test]
    fn finds_separated_clusters() {
        let (k, dims) = (6, 5);
        let (rows, truth) = blobs(k, 40, dims, 3);
        let c = train(&rows, dims, k, 15, Metric::L2, 1, false);
        let a = assign(&rows, dims, &c, k, Metric::L2, true);
        // Every true cluster maps to one centroid and no two to the same.
        let mut map = vec![None; k];
        for (i, &(got, _)) in a.iter().enumerate() {
            let m = map[truth[i]].get_or_insert(got);
            assert_eq!(*m, got, "row {i} split from its cluster");
        }
        let mut used: Vec<u32> = map.into_iter().map(|m| m.unwrap()).collect();
        used.sort_unstable();
        used.dedup();
        assert_eq!(used.len(), k);
    }

    #[test]
    fn seeded_and_parallel_runs_agree() {
        let (rows, _) = blobs(4, 300, 7, 9);
        let a = train(&rows, 7, 8, 5, Metric::L2, 42, false);
        assert_eq!(a, train(&rows, 7, 8, 5, Metric::L2, 42, true));
        assert_ne!(a, train(&rows, 7, 8, 5, Metric::L2, 43, false));
    }

    #[test]
    fn spherical_centroids_are_unit_and_assign_by_inner_product() {
        let (rows, _) = blobs(3, 50, 4, 5);
        let c = train(&rows, 4, 3, 10, Metric::Spherical, 0, false);
        for row in c.chunks_exact(4) {
            let n: f32 = row.iter().map(|v| v * v).sum();
            assert!((n - 1.0).abs() < 1e-4);
        }
        for (i, &(got, score)) in assign(&rows, 4, &c, 3, Metric::Spherical, false).iter().enumerate() {
            let r = &rows[i * 4..i * 4 + 4];
            let ip = |j: usize| c[j * 4..j * 4 + 4].iter().zip(r).map(|(a, b)| a * b).sum::<f32>();
            assert!((ip(got as usize) - score).abs() < 1e-3);
            assert!((0..3).all(|j| ip(j) <= score + 1e-3));
        }
    }
}
