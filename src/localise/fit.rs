//! Robust fits of matched points: a homography by kornia-3d's RANSAC with its 4-point solver and a DLT
//! refit on the inliers, or, when the matches are too few for one, a similarity (scale, rotation,
//! shift) by the same RANSAC driver with a 2-point solver.

use super::pose::Mat3;
use kornia_3d::ransac::estimators::HomographyEstimator;
use kornia_3d::ransac::{self, Estimator, Match2d2d, RansacConfig, Sampler, ThresholdConsensus};
use kornia_algebra::{Mat3F64, Vec2F64};
use rand::seq::index;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Which model a fit is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Model {
    Homography,
    Similarity,
}

/// A fit of photo points to map points.
#[derive(Debug, Clone)]
pub struct Fit {
    pub model: Model,
    /// Photo points to map points.
    pub h: Mat3,
    /// Which matches it keeps.
    pub inliers: Vec<bool>,
    /// The inliers' root-mean-square transfer error, in map pixels.
    pub rms_px: f64,
}

impl Fit {
    pub fn inlier_count(&self) -> usize {
        self.inliers.iter().filter(|&&b| b).count()
    }
}

/// How fits are made.
#[derive(Debug, Clone, Copy)]
pub struct FitOptions {
    /// A match is an inlier when it lands within this many map pixels of where the model sends it.
    pub threshold_px: f64,
    pub max_iters: u32,
    /// Fewer matches than this are fitted with a similarity instead of a homography.
    pub homography_min_matches: usize,
    pub seed: u64,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            threshold_px: 3.0,
            max_iters: 2000,
            homography_min_matches: 16,
            seed: 0,
        }
    }
}

/// Fits `pairs` (photo point, map point): a homography when there are enough of them and it keeps at
/// least as many as a similarity would need, else a similarity; None when neither finds a model.
pub fn fit(pairs: &[([f64; 2], [f64; 2])], opts: &FitOptions) -> Option<Fit> {
    let samples: Vec<Match2d2d> = pairs
        .iter()
        .map(|(a, b)| Match2d2d::new(Vec2F64::new(a[0], a[1]), Vec2F64::new(b[0], b[1])))
        .collect();
    let cfg = RansacConfig {
        max_iters: opts.max_iters,
        confidence: 0.999,
        inlier_threshold: opts.threshold_px * opts.threshold_px,
        ..RansacConfig::default()
    };
    let consensus = ThresholdConsensus {
        threshold: cfg.inlier_threshold,
    };
    let mut sampler = Seeded(ChaCha8Rng::seed_from_u64(opts.seed));
    if samples.len() >= opts.homography_min_matches {
        let r = ransac::run(&HomographyEstimator, &consensus, &mut sampler, &samples, &cfg);
        if let Some(m) = r.model {
            if let Some(f) = polish(&HomographyEstimator, m, &samples, &cfg, Model::Homography, to_rows) {
                return Some(f);
            }
        }
    }
    if samples.len() > SimilarityEstimator::SAMPLE_SIZE {
        let r = ransac::run(&SimilarityEstimator, &consensus, &mut sampler, &samples, &cfg);
        if let Some(m) = r.model {
            return polish(&SimilarityEstimator, m, &samples, &cfg, Model::Similarity, |m| *m);
        }
    }
    None
}

/// Refits `model` on its inliers twice (the inlier set grows as the model improves).
fn polish<E: Estimator<Sample = Match2d2d>>(
    est: &E,
    mut model: E::Model,
    samples: &[Match2d2d],
    cfg: &RansacConfig,
    kind: Model,
    rows: impl Fn(&E::Model) -> Mat3,
) -> Option<Fit> {
    let mut residuals = vec![0.0; samples.len()];
    let mut inliers = vec![false; samples.len()];
    for round in 0..3 {
        est.residual_batch(&model, samples, &mut residuals);
        for (i, r) in inliers.iter_mut().zip(&residuals) {
            *i = *r < cfg.inlier_threshold;
        }
        if round == 2 {
            break;
        }
        let kept: Vec<Match2d2d> = samples
            .iter()
            .zip(&inliers)
            .filter(|(_, &k)| k)
            .map(|(s, _)| *s)
            .collect();
        let mut out = Vec::new();
        est.refit(&kept, &mut out);
        match out.pop() {
            Some(m) => model = m,
            None => break,
        }
    }
    let n = inliers.iter().filter(|&&b| b).count();
    if n < E::SAMPLE_SIZE + 1 {
        return None;
    }
    let sq: f64 = residuals.iter().zip(&inliers).filter(|(_, &k)| k).map(|(r, _)| r).sum();
    Some(Fit {
        model: kind,
        h: rows(&model),
        inliers,
        rms_px: (sq / n as f64).sqrt(),
    })
}

fn to_rows(m: &Mat3F64) -> Mat3 {
    let c = m.to_cols_array();
    [[c[0], c[3], c[6]], [c[1], c[4], c[7]], [c[2], c[5], c[8]]]
}

/// Draws minimal samples from a seeded generator, so fits repeat exactly.
struct Seeded(ChaCha8Rng);

impl Sampler for Seeded {
    fn sample(&mut self, n: usize, out: &mut [usize]) {
        let drawn = index::sample(&mut self.0, n, out.len());
        for (slot, i) in out.iter_mut().zip(drawn.iter()) {
            *slot = i;
        }
    }
}

/// A similarity from two matches: x2 = s R x1 + t, solved in closed form; refitted by least squares
/// (Umeyama) on more.
struct SimilarityEstimator;

impl Estimator for SimilarityEstimator {
    type Model = Mat3;
    type Sample = Match2d2d;
    const SAMPLE_SIZE: usize = 2;

    fn fit(&self, samples: &[Match2d2d], out: &mut Vec<Mat3>) {
        if let Some(m) = similarity(samples) {
            out.push(m);
        }
    }

    fn residual(&self, m: &Mat3, s: &Match2d2d) -> f64 {
        let x = m[0][0] * s.x1.x + m[0][1] * s.x1.y + m[0][2] - s.x2.x;
        let y = m[1][0] * s.x1.x + m[1][1] * s.x1.y + m[1][2] - s.x2.y;
        x * x + y * y
    }

    fn refit(&self, inliers: &[Match2d2d], out: &mut Vec<Mat3>) {
        self.fit(inliers, out);
    }
}

/// The least-squares similarity of two or more matches (as complex numbers: x2 = a x1 + b).
fn similarity(s: &[Match2d2d]) -> Option<Mat3> {
    let n = s.len() as f64;
    let mean = |f: &dyn Fn(&Match2d2d) -> Vec2F64| {
        let (x, y) = s.iter().map(f).fold((0.0, 0.0), |(x, y), v| (x + v.x, y + v.y));
        (x / n, y / n)
    };
    let (m1, m2) = (mean(&|m| m.x1), mean(&|m| m.x2));
    let (mut re, mut im, mut var) = (0.0, 0.0, 0.0);
    for m in s {
        let (ax, ay) = (m.x1.x - m1.0, m.x1.y - m1.1);
        let (bx, by) = (m.x2.x - m2.0, m.x2.y - m2.1);
        re += ax * bx + ay * by;
        im += ax * by - ay * bx;
        var += ax * ax + ay * ay;
    }
    if var < 1e-9 {
        return None;
    }
    let (a, b) = (re / var, im / var);
    let t = (m2.0 - (a * m1.0 - b * m1.1), m2.1 - (b * m1.0 + a * m1.1));
    let m = [[a, -b, t.0], [b, a, t.1], [0.0, 0.0, 1.0]];
    m.iter().flatten().all(|v| v.is_finite()).then_some(m)
}

/// A homography as kornia's matrix type, for tests that build one.
#[cfg(test)]
fn from_rows(h: &Mat3) -> Mat3F64 {
    use kornia_algebra::Vec3F64;
    Mat3F64::from_cols(
        Vec3F64::new(h[0][0], h[1][0], h[2][0]),
        Vec3F64::new(h[0][1], h[1][1], h[2][1]),
        Vec3F64::new(h[0][2], h[1][2], h[2][2]),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::localise::pose::apply;
    use rand::Rng;

    #[test]
    fn homography_with_outliers_is_recovered() {
        let truth: Mat3 = [[0.9, -0.2, 30.0], [0.25, 1.1, -12.0], [2e-4, -1e-4, 1.0]];
        assert_eq!(to_rows(&from_rows(&truth)), truth);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut pairs = Vec::new();
        for i in 0..200 {
            let p = [rng.random_range(0.0..400.0), rng.random_range(0.0..300.0)];
            let q = if i % 3 == 0 {
                [rng.random_range(0.0..600.0), rng.random_range(0.0..600.0)]
            } else {
                let (x, y) = apply(&truth, p[0], p[1]).unwrap();
                [x + rng.random_range(-0.5..0.5), y + rng.random_range(-0.5..0.5)]
            };
            pairs.push((p, q));
        }
        let f = fit(&pairs, &FitOptions::default()).unwrap();
        assert_eq!(f.model, Model::Homography);
        assert!(f.inlier_count() >= 130, "{}", f.inlier_count());
        for (x, y) in [(0.0, 0.0), (400.0, 300.0), (200.0, 150.0)] {
            let (a, b) = (apply(&truth, x, y).unwrap(), apply(&f.h, x, y).unwrap());
            assert!((a.0 - b.0).hypot(a.1 - b.1) < 0.5, "{a:?} {b:?}");
        }
    }

    #[test]
    fn few_matches_fit_a_similarity() {
        let (s, t) = (1.7f64, 0.6f64);
        let truth: Mat3 = [
            [s * t.cos(), -s * t.sin(), 5.0],
            [s * t.sin(), s * t.cos(), 9.0],
            [0.0, 0.0, 1.0],
        ];
        let pairs: Vec<_> = [
            (10.0, 20.0),
            (200.0, 40.0),
            (90.0, 250.0),
            (300.0, 280.0),
            (150.0, 150.0),
            (30.0, 200.0),
        ]
        .iter()
        .map(|&(x, y)| {
            let (u, v) = apply(&truth, x, y).unwrap();
            ([x, y], [u, v])
        })
        .chain([([1.0, 1.0], [500.0, 3.0])])
        .collect();
        let f = fit(&pairs, &FitOptions::default()).unwrap();
        assert_eq!(f.model, Model::Similarity);
        assert_eq!(f.inlier_count(), 6);
        assert!((f.h[0][0] - truth[0][0]).abs() < 1e-9 && (f.h[1][2] - truth[1][2]).abs() < 1e-9);
    }

    #[test]
    fn nothing_consistent_fits_nothing() {
        let pairs = vec![([0.0, 0.0], [5.0, 5.0]), ([1.0, 0.0], [9.0, 2.0])];
        assert!(fit(&pairs, &FitOptions::default()).is_none());
    }
}
