//! Local features: SIFT (kornia-imgproc's port of OpenCV's) on a contrast-stretched grey image, and
//! Lowe's ratio test between two sets.

use kornia_imgproc::features::{sift_detect_and_compute, FirstOctave, SiftConfig, SiftWorkspace, DESCR_LEN};

/// Keypoints (continuous pixel coordinates: a pixel's centre at +0.5) and their 128-D descriptors.
#[derive(Debug, Clone, Default)]
pub struct Features {
    pub points: Vec<[f64; 2]>,
    pub descriptors: Vec<f32>,
}

impl Features {
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// The most keypoints kept per image (the strongest).
pub const MAX_FEATURES: usize = 1000;
/// Images whose shorter side is below this are doubled before the scale space is built, as OpenCV
/// does for all; larger ones start at their own resolution, about a quarter of the work.
const DOUBLE_BELOW_PX: usize = 200;
/// Lowe's ratio: a match is kept when its nearest descriptor is this much closer than the second.
pub const RATIO: f32 = 0.85;

/// Grey levels 0..255 of an RGB image (0..1 per channel, `w` x `h`, row-major), stretched so that its
/// 1st and 99th percentiles span the range: haze and a dim exposure keep their texture. `mask` marks
/// pixels to leave out of the percentiles (outside the map's coverage).
pub fn grey(rgb: &[f32], w: usize, h: usize, mask: Option<&[bool]>) -> Vec<f32> {
    let g: Vec<f32> = (0..w * h)
        .map(|p| 0.299 * rgb[p * 3] + 0.587 * rgb[p * 3 + 1] + 0.114 * rgb[p * 3 + 2])
        .collect();
    let mut kept: Vec<f32> = match mask {
        Some(m) => g.iter().zip(m).filter(|(_, &k)| k).map(|(v, _)| *v).collect(),
        None => g.clone(),
    };
    if kept.len() < 16 {
        return g.iter().map(|v| v * 255.0).collect();
    }
    kept.sort_by(f32::total_cmp);
    let (lo, hi) = (kept[kept.len() / 100], kept[kept.len() * 99 / 100]);
    let span = (hi - lo).max(1e-3);
    g.iter().map(|v| ((v - lo) / span).clamp(0.0, 1.0) * 255.0).collect()
}

/// [`grey`] of a map window read as RGB bytes (`n` x `n`), its pixels without map (all zero) left out
/// of the stretch.
pub fn window_grey(rgb: &[u8], n: usize) -> Vec<f32> {
    let mask: Vec<bool> = rgb.chunks(3).map(|p| p.iter().any(|&v| v > 0)).collect();
    let rgbf: Vec<f32> = rgb.iter().map(|&v| v as f32 / 255.0).collect();
    grey(&rgbf, n, n, Some(&mask))
}

/// SIFT keypoints and descriptors of a grey image (0..255), a small image doubled first.
pub fn sift(grey: &[f32], w: usize, h: usize) -> Features {
    let cfg = SiftConfig {
        n_features: MAX_FEATURES,
        // OpenCV's 0.04 loses most keypoints of a hazy, blurred photo; matches decide what is kept.
        contrast_threshold: 0.02,
        ..SiftConfig::default()
    };
    let mut ws = SiftWorkspace::new();
    // The only errors are a buffer shorter than w x h and an image too small for one octave: no features.
    let first = if w.min(h) < DOUBLE_BELOW_PX {
        FirstOctave::Double
    } else {
        FirstOctave::Native
    };
    match sift_detect_and_compute(&mut ws, grey, w, h, &cfg, first, usize::MAX, false) {
        Ok(f) => Features {
            points: f
                .keypoints
                .iter()
                .map(|k| [k.x as f64 + 0.5, k.y as f64 + 0.5])
                .collect(),
            descriptors: f.descriptors,
        },
        Err(_) => Features::default(),
    }
}

/// Pairs (index in `a`, index in `b`) that pass the ratio test on squared L2 distances, as
/// kornia-imgproc's `sift_match_descriptors` decides them, with the distances from one matrix product
/// (|x|^2 + |y|^2 - 2 x.y): 2 ms where its scan took 116 per photo (benches/README.md, "Localisation").
pub fn matches(a: &Features, b: &Features) -> Vec<(usize, usize)> {
    let (n, m, d) = (a.len(), b.len(), DESCR_LEN);
    if n == 0 || m == 0 || a.descriptors.len() < n * d || b.descriptors.len() < m * d {
        return Vec::new();
    }
    let mut dots = vec![0f32; n * m];
    crate::search::products_into(&mut dots, &a.descriptors, n, &b.descriptors, m, d);
    let sq = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>();
    let nb: Vec<f32> = b.descriptors.chunks(d).take(m).map(sq).collect();
    let ratio2 = RATIO * RATIO;
    let mut out = Vec::new();
    for (i, row) in dots.chunks(m).enumerate() {
        let na = sq(&a.descriptors[i * d..(i + 1) * d]);
        let (mut best, mut second, mut best_j) = (f32::MAX, f32::MAX, 0);
        for (j, (&dot, &nbj)) in row.iter().zip(&nb).enumerate() {
            let dist = (na + nbj - 2.0 * dot).max(0.0);
            if dist < best {
                second = best;
                best = dist;
                best_j = j;
            } else if dist < second {
                second = dist;
            }
        }
        if second == f32::MAX || best < ratio2 * second {
            out.push((i, best_j));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stretch_spans_the_range_and_flat_images_have_no_features() {
        let rgb: Vec<f32> = (0..64 * 64)
            .flat_map(|p| [0.4 + 0.1 * ((p % 64) as f32 / 63.0); 3])
            .collect();
        let g = grey(&rgb, 64, 64, None);
        let (lo, hi) = g.iter().fold((f32::MAX, f32::MIN), |(l, h), &v| (l.min(v), h.max(v)));
        assert!(lo < 3.0 && hi > 252.0, "{lo} {hi}");
        assert!(sift(&vec![128.0; 64 * 64], 64, 64).is_empty());
    }

    #[test]
    fn matches_are_kornias_ratio_test() {
        let mut s = 7u64;
        let mut desc = |n: usize| -> Vec<f32> {
            (0..n * DESCR_LEN)
                .map(|_| {
                    s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    ((s >> 33) % 64) as f32
                })
                .collect()
        };
        let b = desc(300);
        // Half of a's descriptors are b's with a little noise, half are new.
        let mut a = desc(200);
        for i in 0..100 {
            for k in 0..DESCR_LEN {
                a[i * DESCR_LEN + k] = b[(i * 3) * DESCR_LEN + k] + (k % 3) as f32;
            }
        }
        let fa = Features {
            points: vec![[0.0; 2]; 200],
            descriptors: a.clone(),
        };
        let fb = Features {
            points: vec![[0.0; 2]; 300],
            descriptors: b.clone(),
        };
        let ours = matches(&fa, &fb);
        let theirs: Vec<(usize, usize)> =
            kornia_imgproc::features::sift_match_descriptors(&a, 200, &b, 300, RATIO, false)
                .into_iter()
                .map(|[i, j]| (i as usize, j as usize))
                .collect();
        assert_eq!(ours, theirs);
        assert!(ours.len() >= 100 && ours[..100].iter().enumerate().all(|(i, &(k, j))| k == i && j == 3 * i));
    }
}
