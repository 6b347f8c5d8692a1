//! The particle filter of a flight: each particle a position, heading and height, moved by the relative
//! motion measured between frames (or by its own velocity when none was measured), weighted by the
//! absolute fixes that agree with the cloud; fixes that contradict it are rejected as outliers, and a run
//! of rejected fixes that agree with one another re-initialises it.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::Serialize;

/// How the filter moves and trusts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterOptions {
    pub particles: usize,
    /// The fastest the aircraft flies over the ground, metres a second.
    pub max_speed_mps: f64,
    /// The fastest it turns, degrees a second.
    pub max_turn_dps: f64,
    /// A fix farther from the cloud than this many standard deviations (the cloud's and the fix's
    /// together) is an outlier.
    pub gate_sigmas: f64,
    /// This many rejected fixes in a row that agree with one another re-initialise the filter.
    pub reinit_after: usize,
    pub seed: u64,
}

impl Default for FilterOptions {
    fn default() -> Self {
        FilterOptions {
            particles: 2000,
            max_speed_mps: 30.0,
            max_turn_dps: 45.0,
            gate_sigmas: 3.5,
            reinit_after: 3,
            seed: 0,
        }
    }
}

/// The motion between the previous frame and this one, measured in the previous frame's view.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Motion {
    /// This frame's centre seen in the previous frame: ahead of (toward its top edge) and right of the
    /// previous centre, in the previous frame's pixels.
    pub ahead_px: f64,
    pub right_px: f64,
    /// How far this frame's heading turned from the previous one, degrees clockwise.
    pub turn_deg: f64,
    /// This frame's height over the previous one's.
    pub height_ratio: f64,
    /// Ground metres a pixel of the previous view spans, per metre of its height.
    pub metres_per_px_per_m: f64,
    pub inliers: usize,
    /// Where each view's centre (its optical axis) meets the ground from the point below its camera, east
    /// and north per metre of height, before and after: a tilted camera looks ahead of where it is, so the
    /// views' centres move by the cameras' motion and the change of that.
    pub axis_before: [f64; 2],
    pub axis_after: [f64; 2],
}

/// An absolute fix: where a frame's own lookup places it, and how far to trust that.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Fix {
    pub x: f64,
    pub y: f64,
    /// Its standard deviation in each axis, metres.
    pub sigma_m: f64,
    pub heading_deg: Option<f64>,
    pub height_m: Option<f64>,
    /// A tile hit of an unrefined frame rather than a refined position: fused only when it lies within
    /// its own standard deviation of the track, and never re-initialising it (a blank frame's hits are the
    /// same wrong tiles frame after frame).
    pub weak: bool,
}

/// What a frame's output is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FixKind {
    /// From an absolute fix alone: the first, or one the filter re-initialised from.
    Absolute,
    /// An absolute fix fused with the track.
    Fused,
    /// The track moved on without an absolute fix (none, or one rejected).
    Propagated,
    /// No estimate yet: no fix has started the track.
    None,
}

/// The filter's estimate after a frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Estimate {
    pub x: f64,
    pub y: f64,
    pub heading_deg: f64,
    pub height_m: f64,
    /// The radius holding 95% of the position's probability (its larger axis), metres.
    pub error_radius_m: f64,
    pub fix: FixKind,
    /// Which of the frame's fixes it used; None when it used none.
    pub used: Option<usize>,
    /// Fixes it rejected as outliers.
    pub rejected: usize,
    pub reinitialised: bool,
}

#[derive(Debug, Clone, Copy)]
struct Particle {
    x: f64,
    y: f64,
    heading: f64,
    height: f64,
    /// Its velocity over frames without measured motion (east, north, metres a second): it starts as the
    /// track's recent velocity relative to its heading, turns as the frames' recorded headings turn (else
    /// at random) and changes speed at random, so the cloud fans out over what a blank stretch may hide.
    vx: f64,
    vy: f64,
    /// Its climb rate over frames without measured motion, metres a second: the track's recent one.
    vz: f64,
}

/// A flight's particle filter.
pub struct ParticleFilter {
    opts: FilterOptions,
    particles: Vec<Particle>,
    weights: Vec<f64>,
    rng: ChaCha8Rng,
    /// Rejected fixes in a row, with the time each came at.
    rejected: Vec<(f64, Fix)>,
    time_s: f64,
    started: bool,
    /// Frames in a row that offered only weak fixes before the track started.
    weak_only: usize,
    /// The recent estimates (time, x, y, heading, height): the track's velocity and climb carry the
    /// cloud over frames without measured motion.
    recent: std::collections::VecDeque<(f64, f64, f64, f64, f64)>,
    /// Whether the last prediction had no measured motion: the particles fly on at their own velocities.
    coasting: bool,
}

/// How far back the track's velocity is measured, seconds.
const VELOCITY_WINDOW_S: f64 = 5.0;

/// 95% of a 2-D Gaussian lies within this many standard deviations: sqrt of chi-square(2) at 0.95.
const RADIUS_95: f64 = 2.447_746_83;

fn gauss(rng: &mut ChaCha8Rng, sigma: f64) -> f64 {
    if sigma > 0.0 {
        Normal::new(0.0, sigma).map_or(0.0, |n| n.sample(rng))
    } else {
        0.0
    }
}

/// The median of `v`: the mean of the middle two of an even count; 0 for none.
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => 0.0,
        n if n % 2 == 1 => v[n / 2],
        n => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

/// `a - b` in degrees, within -180..180.
pub fn angle_diff(a: f64, b: f64) -> f64 {
    (a - b + 540.0).rem_euclid(360.0) - 180.0
}

/// The ground displacement (east, north, metres) of `p` by the measured motion `m`, which turns it and
/// changes its height.
fn measured_step(p: &mut Particle, m: &Motion, rng: &mut ChaCha8Rng) -> (f64, f64) {
    let scale = m.metres_per_px_per_m * p.height;
    let (ahead, right) = (m.ahead_px * scale, m.right_px * scale);
    let rad = p.heading.to_radians();
    let (dx, dy) = (
        ahead * rad.sin() + right * rad.cos(),
        ahead * rad.cos() - right * rad.sin(),
    );
    let before = p.height;
    p.heading = (p.heading + m.turn_deg + gauss(rng, 1.0 + 0.05 * m.turn_deg.abs())).rem_euclid(360.0);
    p.height *= m.height_ratio * (1.0 + gauss(rng, 0.01));
    let (a, b) = (m.axis_before, m.axis_after);
    (
        dx - (b[0] * p.height - a[0] * before),
        dy - (b[1] * p.height - a[1] * before),
    )
}

impl ParticleFilter {
    pub fn new(opts: FilterOptions) -> ParticleFilter {
        ParticleFilter {
            opts,
            particles: Vec::new(),
            weights: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(opts.seed),
            rejected: Vec::new(),
            time_s: 0.0,
            started: false,
            weak_only: 0,
            recent: std::collections::VecDeque::new(),
            coasting: false,
        }
    }

    /// Seeds the cloud around `f`; a fix without a heading spreads the headings all round.
    fn start(&mut self, f: &Fix, height_m: f64) {
        let n = self.opts.particles.max(1);
        let rng = &mut self.rng;
        self.particles = (0..n)
            .map(|_| Particle {
                x: f.x + gauss(rng, f.sigma_m),
                y: f.y + gauss(rng, f.sigma_m),
                heading: match f.heading_deg {
                    Some(h) => (h + gauss(rng, 5.0)).rem_euclid(360.0),
                    None => rng.random_range(0.0..360.0),
                },
                height: f.height_m.unwrap_or(height_m) * (1.0 + gauss(rng, 0.05)),
                vx: 0.0,
                vy: 0.0,
                vz: 0.0,
            })
            .collect();
        self.weights = vec![1.0 / n as f64; n];
        self.rejected.clear();
        self.recent.clear();
        self.coasting = false;
        self.started = true;
    }

    /// The track's velocity over its recent estimates relative to its heading (ahead, right, metres a
    /// second) and its climb rate (metres a second), each the median over the frames between them (a
    /// corner turned between two frames does not skew it): a turning aircraft keeps them; zero with
    /// fewer than two estimates.
    fn body_velocity(&self) -> (f64, f64, f64) {
        let (mut ahead, mut right, mut climb) = (Vec::new(), Vec::new(), Vec::new());
        for (a, b) in self.recent.iter().zip(self.recent.iter().skip(1)) {
            let dt = b.0 - a.0;
            if dt <= 0.0 {
                continue;
            }
            let h = (a.3 + angle_diff(b.3, a.3) / 2.0).to_radians();
            let (dx, dy) = ((b.1 - a.1) / dt, (b.2 - a.2) / dt);
            ahead.push(dx * h.sin() + dy * h.cos());
            right.push(dx * h.cos() - dy * h.sin());
            climb.push((b.4 - a.4) / dt);
        }
        (median(ahead), median(right), median(climb))
    }

    /// Moves every particle by `dt` seconds: by `motion` when measured, else at its own velocity, turned
    /// by `turn_deg` (the change of the frames' recorded headings) when known.
    fn predict(&mut self, dt: f64, motion: Option<&Motion>, turn_deg: Option<f64>) {
        let (vmax, turn) = (self.opts.max_speed_mps, self.opts.max_turn_dps);
        let (ahead_v, right_v, climb) = self.body_velocity();
        let rng = &mut self.rng;
        for p in &mut self.particles {
            let (dx, dy) = match motion {
                Some(m) => {
                    let (dx, dy) = measured_step(p, m, rng);
                    let spread = 0.03 * dx.hypot(dy) + 0.5 * dt;
                    (dx + gauss(rng, spread), dy + gauss(rng, spread))
                }
                None => {
                    if !self.coasting {
                        let h = p.heading.to_radians();
                        (p.vx, p.vy, p.vz) = (
                            ahead_v * h.sin() + right_v * h.cos(),
                            ahead_v * h.cos() - right_v * h.sin(),
                            climb,
                        );
                    }
                    // Climbing on, less sure a second.
                    p.height = (p.height + p.vz * dt) * (1.0 + gauss(rng, 0.01 * dt));
                    // The recorded turn, else turns of a fifth of the fastest rate a second at random; speed
                    // changes of a tenth a second.
                    let a = match turn_deg {
                        Some(t) => t + gauss(rng, 1.0 + 0.05 * t.abs()),
                        None => gauss(rng, turn * dt / 5.0),
                    };
                    let k = 1.0 + gauss(rng, 0.1 * dt);
                    let (c, s) = (a.to_radians().cos(), a.to_radians().sin());
                    (p.vx, p.vy) = (k * (p.vx * c + p.vy * s), k * (-p.vx * s + p.vy * c));
                    p.heading = (p.heading + a).rem_euclid(360.0);
                    let spread = 1.0 * dt;
                    (p.vx * dt + gauss(rng, spread), p.vy * dt + gauss(rng, spread))
                }
            };
            // No faster than the aircraft flies.
            let d = dx.hypot(dy);
            let k = if d > vmax * dt && d > 0.0 { vmax * dt / d } else { 1.0 };
            p.x += dx * k;
            p.y += dy * k;
        }
        self.coasting = motion.is_none();
    }

    /// The cloud's weighted mean position and covariance (xx, xy, yy).
    fn moments(&self) -> ((f64, f64), (f64, f64, f64)) {
        let (mut mx, mut my) = (0.0, 0.0);
        for (p, w) in self.particles.iter().zip(&self.weights) {
            mx += w * p.x;
            my += w * p.y;
        }
        let (mut xx, mut xy, mut yy) = (0.0, 0.0, 0.0);
        for (p, w) in self.particles.iter().zip(&self.weights) {
            let (dx, dy) = (p.x - mx, p.y - my);
            xx += w * dx * dx;
            xy += w * dx * dy;
            yy += w * dy * dy;
        }
        ((mx, my), (xx, xy, yy))
    }

    /// Weights the cloud by `f` and resamples when few particles carry the weight.
    fn weigh(&mut self, f: &Fix) {
        let s2 = f.sigma_m * f.sigma_m;
        for (p, w) in self.particles.iter().zip(self.weights.iter_mut()) {
            let d2 = (p.x - f.x).powi(2) + (p.y - f.y).powi(2);
            let mut l = (-0.5 * d2 / s2).exp();
            if let Some(h) = f.heading_deg {
                l *= (-0.5 * (angle_diff(p.heading, h) / 10.0).powi(2)).exp();
            }
            *w *= l + 1e-300;
        }
        let total: f64 = self.weights.iter().sum();
        if !(total > 0.0 && total.is_finite()) {
            // No particle agrees: the fix stands alone.
            self.start(f, f.height_m.unwrap_or(self.particles[0].height));
            return;
        }
        self.weights.iter_mut().for_each(|w| *w /= total);
        if let Some(h) = f.height_m {
            self.fuse_height(h, if f.weak { 0.15 } else { 0.04 } * h);
        }
        let ess = 1.0 / self.weights.iter().map(|w| w * w).sum::<f64>();
        if ess < self.particles.len() as f64 / 2.0 {
            self.resample();
        }
    }

    /// Fuses a height `h` of standard deviation `sigma` (metres) into the cloud's heights as a Kalman
    /// update of their spread, not as a weight: a cloud whose height went stale over a blank stretch
    /// lies so far from the fix that every weight would vanish alike.
    fn fuse_height(&mut self, h: f64, sigma: f64) {
        let mean: f64 = self
            .particles
            .iter()
            .zip(&self.weights)
            .map(|(p, w)| w * p.height)
            .sum();
        let var: f64 = (self.particles.iter().zip(&self.weights))
            .map(|(p, w)| w * (p.height - mean).powi(2))
            .sum::<f64>()
            .max((0.02 * mean).powi(2));
        let k = var / (var + sigma * sigma);
        self.particles.iter_mut().for_each(|p| p.height += k * (h - p.height));
    }

    /// Systematic resampling.
    fn resample(&mut self) {
        let n = self.particles.len();
        let step = 1.0 / n as f64;
        let mut u = self.rng.random_range(0.0..step);
        let (mut i, mut c) = (0, self.weights[0]);
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            while u > c && i + 1 < n {
                i += 1;
                c += self.weights[i];
            }
            out.push(self.particles[i]);
            u += step;
        }
        self.particles = out;
        self.weights = vec![step; n];
    }

    /// Whether the last rejected fixes in a row agree with one another: each within reach of the one
    /// before at the fastest speed.
    fn rejected_agree(&self) -> bool {
        let n = self.opts.reinit_after.max(1);
        self.rejected.len() >= n
            && self.rejected[self.rejected.len() - n..].windows(2).all(|w| {
                let ((t0, a), (t1, b)) = (w[0], w[1]);
                let reach = self.opts.max_speed_mps * (t1 - t0) + 3.0 * (a.sigma_m + b.sigma_m);
                (a.x - b.x).hypot(a.y - b.y) <= reach
            })
    }

    /// The estimate before any fix started the track.
    fn none() -> Estimate {
        Estimate {
            x: f64::NAN,
            y: f64::NAN,
            heading_deg: f64::NAN,
            height_m: f64::NAN,
            error_radius_m: f64::INFINITY,
            fix: FixKind::None,
            used: None,
            rejected: 0,
            reinitialised: false,
        }
    }

    /// The filter after a frame `dt` seconds after the previous one, its `motion` since then, its
    /// absolute `fixes` (best first) and the turn its recorded heading made since the frame before (the
    /// metadata's, which turns the track over frames without measured motion). `height_m` seeds the
    /// height when no fix gives one.
    pub fn step(
        &mut self,
        dt: f64,
        motion: Option<&Motion>,
        fixes: &[Fix],
        turn_deg: Option<f64>,
        height_m: f64,
    ) -> Estimate {
        self.time_s += dt.max(0.0);
        if !self.started {
            // A refined fix starts the track; tile hits only when frame after frame offers nothing better.
            let strong = fixes.iter().position(|f| !f.weak);
            if strong.is_none() && !fixes.is_empty() {
                self.weak_only += 1;
            }
            let pick = strong.or_else(|| (self.weak_only > self.opts.reinit_after).then_some(0));
            return match pick.filter(|&i| i < fixes.len()) {
                Some(i) => {
                    self.start(&fixes[i], height_m);
                    self.estimate(FixKind::Absolute, Some(i), 0, false)
                }
                None => ParticleFilter::none(),
            };
        }
        self.predict(dt.max(0.0), motion, turn_deg);
        let ((mx, my), (xx, _, yy)) = self.moments();
        let cloud = ((xx + yy) / 2.0).sqrt();
        let mut rejected = 0;
        for (i, f) in fixes.iter().enumerate() {
            let d = (f.x - mx).hypot(f.y - my);
            let gate = self.opts.gate_sigmas * (cloud * cloud + f.sigma_m * f.sigma_m).sqrt();
            if d <= gate && (!f.weak || d <= f.sigma_m) {
                self.weigh(f);
                self.rejected.clear();
                return self.estimate(FixKind::Fused, Some(i), rejected, false);
            }
            rejected += 1;
        }
        if let Some(best) = fixes.iter().find(|f| !f.weak) {
            self.rejected.push((self.time_s, *best));
            if self.rejected_agree() {
                self.start(best, height_m);
                return self.estimate(FixKind::Absolute, Some(0), rejected, true);
            }
        }
        self.estimate(FixKind::Propagated, None, rejected, false)
    }

    fn estimate(&mut self, fix: FixKind, used: Option<usize>, rejected: usize, reinitialised: bool) -> Estimate {
        let e = self.moments_estimate(fix, used, rejected, reinitialised);
        self.recent
            .push_back((self.time_s, e.x, e.y, e.heading_deg, e.height_m));
        while self
            .recent
            .front()
            .is_some_and(|&(t, ..)| self.time_s - t > VELOCITY_WINDOW_S)
        {
            self.recent.pop_front();
        }
        e
    }

    fn moments_estimate(&self, fix: FixKind, used: Option<usize>, rejected: usize, reinitialised: bool) -> Estimate {
        let ((x, y), (xx, xy, yy)) = self.moments();
        let (mut s, mut c, mut h) = (0.0, 0.0, 0.0);
        for (p, w) in self.particles.iter().zip(&self.weights) {
            s += w * p.heading.to_radians().sin();
            c += w * p.heading.to_radians().cos();
            h += w * p.height;
        }
        // The larger eigenvalue of the covariance.
        let big = (xx + yy) / 2.0 + (((xx - yy) / 2.0).powi(2) + xy * xy).sqrt();
        Estimate {
            x,
            y,
            heading_deg: s.atan2(c).to_degrees().rem_euclid(360.0),
            height_m: h,
            error_radius_m: RADIUS_95 * big.max(0.0).sqrt(),
            fix,
            used,
            rejected,
            reinitialised,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fix(x: f64, y: f64) -> Fix {
        Fix {
            x,
            y,
            sigma_m: 5.0,
            heading_deg: Some(0.0),
            height_m: Some(200.0),
            weak: false,
        }
    }

    /// A frame flying north at 10 m/s, seen in a view of 0.5 m a pixel at 200 m.
    fn north() -> Motion {
        Motion {
            ahead_px: 20.0,
            right_px: 0.0,
            turn_deg: 0.0,
            height_ratio: 1.0,
            metres_per_px_per_m: 0.5 / 200.0,
            inliers: 100,
            axis_before: [0.0; 2],
            axis_after: [0.0; 2],
        }
    }

    #[test]
    fn motion_alone_carries_the_track_and_a_far_fix_is_rejected() {
        let mut f = ParticleFilter::new(FilterOptions::default());
        assert_eq!(f.step(0.0, None, &[], None, 200.0).fix, FixKind::None);
        assert_eq!(f.step(1.0, None, &[fix(0.0, 0.0)], None, 200.0).fix, FixKind::Absolute);
        for _ in 0..10 {
            f.step(1.0, Some(&north()), &[], None, 200.0);
        }
        let e = f.step(1.0, Some(&north()), &[fix(3000.0, -2000.0)], None, 200.0);
        assert_eq!((e.fix, e.rejected), (FixKind::Propagated, 1));
        assert!(e.x.abs() < 15.0 && (e.y - 110.0).abs() < 15.0, "{e:?}");
        // A good fix is fused and narrows the cloud.
        let before = e.error_radius_m;
        let e = f.step(1.0, Some(&north()), &[fix(1.0, 121.0)], None, 200.0);
        assert_eq!(e.fix, FixKind::Fused);
        assert!(e.error_radius_m < before && (e.y - 120.0).abs() < 5.0, "{e:?}");
    }

    #[test]
    fn agreeing_rejected_fixes_reinitialise_it() {
        let mut f = ParticleFilter::new(FilterOptions::default());
        f.step(0.0, None, &[fix(0.0, 0.0)], None, 200.0);
        let mut last = None;
        for k in 0..3 {
            last = Some(f.step(1.0, Some(&north()), &[fix(2000.0, 10.0 * k as f64)], None, 200.0));
        }
        let e = last.unwrap();
        assert!(e.reinitialised && e.fix == FixKind::Absolute, "{e:?}");
        assert!((e.x - 2000.0).abs() < 20.0);
    }

    #[test]
    fn without_motion_the_cloud_keeps_its_velocity_and_widens() {
        let mut f = ParticleFilter::new(FilterOptions::default());
        f.step(0.0, None, &[fix(0.0, 0.0)], None, 200.0);
        for _ in 0..5 {
            f.step(1.0, Some(&north()), &[], None, 200.0);
        }
        let r0 = f.step(1.0, Some(&north()), &[], None, 200.0).error_radius_m;
        let mut e = None;
        for _ in 0..10 {
            e = Some(f.step(1.0, None, &[], None, 200.0));
        }
        let e = e.unwrap();
        assert!((e.y - 160.0).abs() < 30.0, "kept flying north: {e:?}");
        assert!(e.error_radius_m > r0);
    }

    #[test]
    fn without_motion_the_cloud_turns_with_the_recorded_heading() {
        let mut f = ParticleFilter::new(FilterOptions::default());
        f.step(0.0, None, &[fix(0.0, 0.0)], None, 200.0);
        for _ in 0..5 {
            f.step(1.0, Some(&north()), &[], Some(0.0), 200.0);
        }
        // Blank frames over a right turn to the east, then ten seconds east.
        let mut e = None;
        for t in [30.0; 3].into_iter().chain([0.0; 10]) {
            e = Some(f.step(1.0, None, &[], Some(t), 200.0));
        }
        let e = e.unwrap();
        assert!(e.x > 100.0 && (e.y - 50.0).abs() < 25.0, "turned east: {e:?}");
        assert!(angle_diff(e.heading_deg, 90.0).abs() < 5.0, "{e:?}");
    }
}
