//! The motion between consecutive frames: each frame's SIFT features (computed once), matched with the
//! previous frame's and fitted by the localisation's robust estimator; the fit carries this frame's
//! centre, top and scale into the previous frame, which gives how far it moved, turned and climbed.

use super::filter::Motion;
use crate::localise::features::{grey, matches, sift, Features};
use crate::localise::fit::{fit, FitOptions};
use crate::localise::pose::apply;
use image::Rgb32FImage;

/// Fewer inliers than this and no motion is measured (a blank frame, or one that shares too little).
const MIN_INLIERS: usize = 12;
/// The point above the centre that gives the turn and the scale, pixels.
const PROBE_PX: f64 = 50.0;

/// One frame's features, with its view's size.
#[derive(Debug, Clone)]
pub struct FrameFeatures {
    features: Features,
    width: f64,
    height: f64,
}

impl FrameFeatures {
    /// The features of `view` (the frame as the recipe camera would take it).
    pub fn of(view: &Rgb32FImage) -> FrameFeatures {
        let (w, h) = (view.width() as usize, view.height() as usize);
        FrameFeatures {
            features: sift(&grey(view.as_raw(), w, h, None), w, h),
            width: w as f64,
            height: h as f64,
        }
    }

    pub fn len(&self) -> usize {
        self.features.len()
    }

    pub fn is_empty(&self) -> bool {
        self.features.is_empty()
    }
}

/// How `cur` moved from `prev` (`prev`'s view spanning `metres_per_px_per_m` ground metres a pixel per
/// metre of height), or `None` when too little matches; the views' axes are left straight down.
pub fn between(prev: &FrameFeatures, cur: &FrameFeatures, metres_per_px_per_m: f64) -> Option<Motion> {
    let pairs: Vec<([f64; 2], [f64; 2])> = matches(&cur.features, &prev.features)
        .into_iter()
        .map(|(i, j)| (cur.features.points[i], prev.features.points[j]))
        .collect();
    if pairs.len() < MIN_INLIERS {
        return None;
    }
    let f = fit(&pairs, &FitOptions::default())?;
    let inliers = f.inlier_count();
    if inliers < MIN_INLIERS {
        return None;
    }
    let (cx, cy) = (cur.width / 2.0, cur.height / 2.0);
    let (ax, ay) = apply(&f.h, cx, cy)?;
    let (bx, by) = apply(&f.h, cx, cy - PROBE_PX)?;
    let (vx, vy) = (bx - ax, by - ay);
    // The scale from a square a third of the view wide around the centre (the homography's scale at one
    // point is noisy): its area in the previous view.
    let half = cur.width.min(cur.height) / 6.0;
    let corners =
        [(-half, -half), (half, -half), (half, half), (-half, half)].map(|(dx, dy)| apply(&f.h, cx + dx, cy + dy));
    let mut area = 0.0;
    for k in 0..4 {
        let (p, q) = (corners[k]?, corners[(k + 1) % 4]?);
        area += p.0 * q.1 - q.0 * p.1;
    }
    let scale = (area.abs() / 2.0).sqrt() / (2.0 * half);
    if !(0.33..=3.0).contains(&scale) {
        return None;
    }
    Some(Motion {
        ahead_px: prev.height / 2.0 - ay,
        right_px: ax - prev.width / 2.0,
        // The current frame's up, seen in the previous frame, clockwise from that frame's up.
        turn_deg: vx.atan2(-vy).to_degrees(),
        height_ratio: scale,
        metres_per_px_per_m,
        inliers,
        axis_before: [0.0; 2],
        axis_after: [0.0; 2],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A textured image of 240 x 180, its content shifted by (`dx`, `dy`) pixels.
    fn texture(dx: f64, dy: f64) -> Rgb32FImage {
        Rgb32FImage::from_fn(240, 180, |x, y| {
            let (u, v) = (x as f64 + dx, y as f64 + dy);
            let t = ((u * 0.21).sin() * (v * 0.17).cos()
                + (u * 0.05 + v * 0.09).sin() * 0.7
                + ((u * v) * 0.0011).sin() * 0.5)
                * 0.25
                + 0.5;
            let t = t as f32;
            image::Rgb([t, (t * 0.8 + 0.1).min(1.0), 1.0 - t])
        })
    }

    #[test]
    fn a_frame_moved_ahead_measures_its_shift() {
        let prev = FrameFeatures::of(&texture(0.0, 0.0));
        // The next frame sees the ground 12 px further toward the previous frame's top edge.
        let cur = FrameFeatures::of(&texture(0.0, -12.0));
        assert!(prev.len() > 30, "{} features", prev.len());
        let m = between(&prev, &cur, 0.01).expect("matched");
        assert!((m.ahead_px - 12.0).abs() < 1.0 && m.right_px.abs() < 1.0, "{m:?}");
        assert!(m.turn_deg.abs() < 1.0 && (m.height_ratio - 1.0).abs() < 0.02, "{m:?}");
        let blank = FrameFeatures::of(&Rgb32FImage::from_pixel(240, 180, image::Rgb([0.5, 0.5, 0.5])));
        assert!(between(&prev, &blank, 0.01).is_none());
    }
}
