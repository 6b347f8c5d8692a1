//! Confidence: the probability that a localisation lies within 25 m, as a logistic function of what its
//! fit says (inliers, their residual, the model), fitted by maximum likelihood on simulated queries with
//! known positions.

use super::fit::Model;
pub use crate::database::Calibration;

/// The distance a confidence is the probability of being within.
pub const WITHIN_M: f64 = 25.0;

impl Calibration {
    /// The calibration shipped with hevpr (see `provenance`).
    pub fn shipped() -> Calibration {
        Calibration {
            refined: [1.1278196785207968, 3.472827948693217, 0.3213799348367593, 0.0],
            unrefined: 1.0 / 85.0,
            provenance: "fitted by hevpr eval (benches/README.md, \"Localisation\") on 400 simulated photos of the \
                         sample's west half, not the east half the targets are measured on (200 mild, 200 hard \
                         realism, seeds 41 and 42, 150-550 m), both heading modes, the default model, K = 5: \
                         717 of 800 answers refined, none beyond 25 m; 0 of 83 unrefined ones within 25 m"
                .into(),
        }
    }

    /// The confidence of a refined answer.
    pub fn refined(&self, inliers: usize, rms_px: f64, model: Model) -> f64 {
        sigmoid(dot(&self.refined, &features(inliers, rms_px, model)))
    }

    /// The confidence of an unrefined answer.
    pub fn unrefined(&self) -> f64 {
        self.unrefined
    }

    /// The maximum-likelihood calibration of `samples` (a refined answer's inliers, RMS and model, and
    /// whether it lay within 25 m) and of the unrefined answers' hits (`unrefined_within` of
    /// `unrefined_total`); None without refined answers. Refined answers that are all within 25 m (or all
    /// beyond) give a steep law, kept finite by a small ridge.
    pub fn fit(
        samples: &[(usize, f64, Model, bool)],
        unrefined_within: usize,
        unrefined_total: usize,
        provenance: String,
    ) -> Option<Calibration> {
        if samples.is_empty() {
            return None;
        }
        let x: Vec<[f64; 4]> = samples.iter().map(|s| features(s.0, s.1, s.2)).collect();
        let y: Vec<f64> = samples.iter().map(|s| if s.3 { 1.0 } else { 0.0 }).collect();
        let mut w = [0.0; 4];
        // Newton's method with a small ridge, so separable data and an unused column stay finite.
        for _ in 0..50 {
            let mut g = [0.0; 4];
            let mut hess = [[0.0; 4]; 4];
            for (xi, yi) in x.iter().zip(&y) {
                let p = sigmoid(dot(&w, xi));
                for a in 0..4 {
                    g[a] += (p - yi) * xi[a];
                    for b in 0..4 {
                        hess[a][b] += p * (1.0 - p) * xi[a] * xi[b];
                    }
                }
            }
            for a in 0..4 {
                g[a] += 1e-3 * w[a];
                hess[a][a] += 1e-3;
            }
            let step = solve4(hess, g)?;
            let mut change = 0.0;
            for a in 0..4 {
                w[a] -= step[a];
                change += step[a].abs();
            }
            if change < 1e-9 {
                break;
            }
        }
        Some(Calibration {
            refined: w,
            unrefined: (unrefined_within + 1) as f64 / (unrefined_total + 2) as f64,
            provenance,
        })
    }
}

fn features(inliers: usize, rms_px: f64, model: Model) -> [f64; 4] {
    [
        1.0,
        (1.0 + inliers as f64).ln(),
        rms_px,
        if model == Model::Similarity { 1.0 } else { 0.0 },
    ]
}

fn dot(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn sigmoid(z: f64) -> f64 {
    1.0 / (1.0 + (-z).exp())
}

/// Solves `a x = b` by Gaussian elimination with partial pivoting.
fn solve4(mut a: [[f64; 4]; 4], mut b: [f64; 4]) -> Option<[f64; 4]> {
    for c in 0..4 {
        let p = (c..4).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
        if a[p][c].abs() < 1e-12 {
            return None;
        }
        a.swap(c, p);
        b.swap(c, p);
        let pivot = a[c];
        for r in c + 1..4 {
            let f = a[r][c] / pivot[c];
            for (x, p) in a[r].iter_mut().zip(&pivot).skip(c) {
                *x -= f * p;
            }
            b[r] -= f * b[c];
        }
    }
    let mut x = [0.0; 4];
    for c in (0..4).rev() {
        x[c] = (b[c] - (c + 1..4).map(|k| a[c][k] * x[k]).sum::<f64>()) / a[c][c];
    }
    Some(x)
}

/// Expected calibration error of (confidence, outcome) pairs in ten equal-width bins.
pub fn ece(pairs: &[(f64, bool)]) -> f64 {
    if pairs.is_empty() {
        return 0.0;
    }
    let mut bins = [(0.0, 0.0, 0usize); 10];
    for &(p, y) in pairs {
        let b = ((p * 10.0) as usize).min(9);
        bins[b].0 += p;
        bins[b].1 += if y { 1.0 } else { 0.0 };
        bins[b].2 += 1;
    }
    bins.iter()
        .filter(|b| b.2 > 0)
        .map(|&(p, y, _)| (p - y).abs() / pairs.len() as f64)
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn fit_recovers_a_logistic_law_and_is_calibrated_on_it() {
        let truth = Calibration {
            refined: [-5.0, 2.0, -0.5, -1.0],
            unrefined: 0.0,
            provenance: String::new(),
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let samples: Vec<_> = (0..4000)
            .map(|i| {
                let (n, rms) = (rng.random_range(5..200), rng.random_range(0.3..3.0));
                let m = if i % 4 == 0 {
                    Model::Similarity
                } else {
                    Model::Homography
                };
                let y = rng.random::<f64>() < truth.refined(n, rms, m);
                (n, rms, m, y)
            })
            .collect();
        let c = Calibration::fit(&samples, 3, 10, "test".into()).unwrap();
        for (a, b) in c.refined.iter().zip(truth.refined) {
            assert!((a - b).abs() < 0.5, "{:?}", c.refined);
        }
        assert_eq!(c.unrefined, 4.0 / 12.0);
        let pairs: Vec<(f64, bool)> = samples.iter().map(|s| (c.refined(s.0, s.1, s.2), s.3)).collect();
        assert!(ece(&pairs) < 0.03, "{}", ece(&pairs));
        assert!(Calibration::fit(&[], 0, 0, String::new()).is_none());
    }

    #[test]
    fn ece_of_overconfidence() {
        let pairs: Vec<(f64, bool)> = (0..100).map(|i| (0.95, i % 2 == 0)).collect();
        assert!((ece(&pairs) - 0.45).abs() < 1e-9);
    }
}
