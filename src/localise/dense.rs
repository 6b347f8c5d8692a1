//! The second matcher, measured against SIFT (benches/README.md, "Matchers"): DINOv2 patch tokens from
//! hevpr's own backbone. Coarse: the photo, turned north-up by the heading it was searched with, and
//! each candidate's map window are encoded at the model's input size (the window in crops of it); mutual
//! nearest patch tokens, fitted robustly on patch centres. Fine: the photo warped by that fit, point by
//! point, against the map by normalised cross-correlation, whose sub-pixel peaks are fitted again as
//! SIFT's matches are. DINOv2's tokens are not rotation-invariant, so the photo is turned first.

use super::fit::{self, FitOptions};
use super::pose::{self, Mat3};
use super::{
    distinct_windows, features, fit_pose, CandidateFit, Fitted, Intrinsics, MapSource, Reason, RefineTimes,
    MIN_MATCHES, MIN_PHOTO_FEATURES, WINDOW_SIDES,
};
use crate::encoder::preprocess::{self, MEAN};
use crate::encoder::Encoder;
use crate::imagery::GroundWindow;
use crate::search::PlaceHit;
use crate::units::Metres;
use candle_core::{Tensor, D};
use image::Rgb32FImage;
use rayon::prelude::*;
use std::time::Instant;

/// The backbone block whose tokens are matched, counted back from the last: the fifth of ViT-S/14's
/// twelve. Measured on 20 hard-realism photos (benches/README.md, "Matchers"): 7 back from the last
/// placed 95% within 25 m, 8 back 85%, 9 back 65%; the last blocks' tokens describe the whole image more
/// than their own patch (2 back and nearer placed 5-10% of those photos).
const TOKEN_BLOCK_FROM_END: usize = 7;
/// A window is read at this many model inputs a side.
pub const WINDOW_CROPS: usize = 2;
/// A patch is matched when this much of it lies inside the turned photo.
const MIN_PATCH_INSIDE: f64 = 0.75;
/// Mutual nearest tokens are kept when their cosine similarity reaches this.
const MIN_SIMILARITY: f32 = 0.5;
/// The coarse fit's inlier threshold, in patches.
const COARSE_THRESHOLD_PATCHES: f64 = 0.75;
/// Fine points: a grid every this many working pixels, each a template of twice the radius plus one.
const FINE_STEP_PX: usize = 12;
const TEMPLATE_RADIUS_PX: i64 = 8;
/// How far (working pixels) the fine search looks around the coarse fit's prediction.
const SEARCH_RADIUS_PX: i64 = 8;
/// A fine point is kept when its correlation peak reaches this.
const MIN_CORRELATION: f64 = 0.6;
/// A template with a grey standard deviation below this (0..255) has no texture to correlate.
const MIN_TEMPLATE_STD: f64 = 6.0;

/// Grey pixels of a square or rectangular image, row-major.
pub(super) struct Grey {
    pub w: usize,
    pub h: usize,
    pub v: Vec<f32>,
}

impl Grey {
    fn at(&self, x: f64, y: f64) -> Option<f64> {
        // Continuous coordinates: a pixel's centre at +0.5.
        let (x, y) = (x - 0.5, y - 0.5);
        if x < 0.0 || y < 0.0 || x > (self.w - 1) as f64 || y > (self.h - 1) as f64 {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.w - 1), (y0 + 1).min(self.h - 1));
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let p = |xx: usize, yy: usize| self.v[yy * self.w + xx] as f64;
        let top = p(x0, y0) + (p(x1, y0) - p(x0, y0)) * fx;
        let bottom = p(x0, y1) + (p(x1, y1) - p(x0, y1)) * fx;
        Some(top + (bottom - top) * fy)
    }
}

/// Patch tokens of one image with the patch centres they stand for.
pub(super) struct Tokens {
    /// Unit vectors, `dim` each.
    pub v: Vec<f32>,
    pub dim: usize,
    /// Each token's patch centre: working photo pixels, or window pixels.
    pub at: Vec<[f64; 2]>,
}

impl Tokens {
    pub fn len(&self) -> usize {
        self.at.len()
    }
}

/// The photo's side of the dense matcher: its working copy in grey, and its canvas for the model.
pub(super) struct PhotoSide {
    pub grey: Grey,
    canvas: Rgb32FImage,
    /// Which of the canvas's patches lie inside the photo.
    inside: Vec<bool>,
    heading_rad: f64,
}

impl PhotoSide {
    /// The photo at `scale` of its size (its working copy), turned north-up by `heading_deg` into a
    /// canvas of `size` pixels filled with the model's mean colour.
    pub fn new(photo: &Rgb32FImage, scale: f64, heading_deg: f64, size: usize, patch: usize) -> PhotoSide {
        let (w, h) = (
            ((photo.width() as f64 * scale).round() as u32).max(8),
            ((photo.height() as f64 * scale).round() as u32).max(8),
        );
        let work = image::imageops::resize(photo, w, h, image::imageops::FilterType::Triangle);
        let grey = Grey {
            w: w as usize,
            h: h as usize,
            v: features::grey(work.as_raw(), w as usize, h as usize, None),
        };
        let t = heading_deg.to_radians();
        let mut side = PhotoSide {
            grey,
            canvas: Rgb32FImage::new(size as u32, size as u32),
            inside: Vec::new(),
            heading_rad: t,
        };
        let (ww, wh) = (w as f64, h as f64);
        let mut on_photo = vec![false; size * size];
        for (u, v, px) in side.canvas.enumerate_pixels_mut() {
            let (c, r) = working_of(t, size, ww, wh, u as f64 + 0.5, v as f64 + 0.5);
            let inside = (0.0..ww).contains(&c) && (0.0..wh).contains(&r);
            on_photo[v as usize * size + u as usize] = inside;
            px.0 = if inside {
                preprocess::bilinear(&work, c, r)
            } else {
                MEAN
            };
        }
        let g = size / patch;
        side.inside = (0..g * g)
            .map(|i| {
                let (pu, pv) = ((i % g) * patch, (i / g) * patch);
                let n = (0..patch * patch)
                    .filter(|&k| on_photo[(pv + k / patch) * size + pu + k % patch])
                    .count();
                n as f64 >= MIN_PATCH_INSIDE * (patch * patch) as f64
            })
            .collect();
        side
    }

    /// The canvas point (u, v) in working photo pixels.
    fn working(&self, u: f64, v: f64) -> [f64; 2] {
        let (c, r) = working_of(
            self.heading_rad,
            self.canvas.width() as usize,
            self.grey.w as f64,
            self.grey.h as f64,
            u,
            v,
        );
        [c, r]
    }
}

/// Where canvas point (u, v) of a north-up canvas of `size` pixels lies in a `w` x `h` working photo
/// whose top edge faces `t` radians clockwise from north (preprocess::north_up's turn).
fn working_of(t: f64, size: usize, w: f64, h: f64, u: f64, v: f64) -> (f64, f64) {
    let (du, dv) = (u - size as f64 / 2.0, v - size as f64 / 2.0);
    (
        w / 2.0 + du * t.cos() + dv * t.sin(),
        h / 2.0 - du * t.sin() + dv * t.cos(),
    )
}

/// The tokens of the photo's canvas and of each window (RGB, `WINDOW_CROPS` model inputs a side), from
/// one backbone pass; a window pixel with no map (all zero) leaves its patch out.
pub(super) fn encode(encoder: &Encoder, photo: &PhotoSide, windows: &[&[u8]]) -> Result<(Tokens, Vec<Tokens>), String> {
    let size = encoder.config.image_size;
    let patch = encoder.config.patch;
    let g = size / patch;
    let px = size * WINDOW_CROPS;
    let mut data = preprocess::normalise(&photo.canvas);

    let mut covered: Vec<Vec<bool>> = Vec::new();
    for rgb in windows {
        let full = Rgb32FImage::from_fn(px as u32, px as u32, |x, y| {
            let i = (y as usize * px + x as usize) * 3;
            image::Rgb([rgb[i], rgb[i + 1], rgb[i + 2]].map(|v| v as f32 / 255.0))
        });
        for cy in 0..WINDOW_CROPS {
            for cx in 0..WINDOW_CROPS {
                let crop =
                    image::imageops::crop_imm(&full, (cx * size) as u32, (cy * size) as u32, size as u32, size as u32);
                data.extend(preprocess::normalise(&crop.to_image()));
                covered.push(
                    (0..g * g)
                        .map(|i| {
                            let (x, y) = (
                                cx * size + (i % g) * patch + patch / 2,
                                cy * size + (i / g) * patch + patch / 2,
                            );
                            rgb[(y * px + x) * 3..(y * px + x) * 3 + 3].iter().any(|&v| v > 0)
                        })
                        .collect(),
                );
            }
        }
    }
    let b = 1 + windows.len() * WINDOW_CROPS * WINDOW_CROPS;
    let t = Tensor::from_vec(data, (b, 3, size, size), encoder.device()).map_err(|e| e.to_string())?;
    let n = encoder.config.depth.saturating_sub(TOKEN_BLOCK_FROM_END);
    let x = encoder.model().block(&t, n).map_err(|e| e.to_string())?;
    let rows = unit_tokens(&x).map_err(|e| e.to_string())?;
    let dim = rows.len() / (b * g * g);
    let row = |img: usize, i: usize| &rows[(img * g * g + i) * dim..(img * g * g + i + 1) * dim];
    let centre = |i: usize| {
        (
            (i % g * patch) as f64 + patch as f64 / 2.0,
            (i / g * patch) as f64 + patch as f64 / 2.0,
        )
    };
    let mut p = Tokens {
        v: Vec::new(),
        dim,
        at: Vec::new(),
    };
    for i in (0..g * g).filter(|&i| photo.inside[i]) {
        p.v.extend_from_slice(row(0, i));
        let (u, v) = centre(i);
        p.at.push(photo.working(u, v));
    }
    let per = WINDOW_CROPS * WINDOW_CROPS;
    let wins = (0..windows.len())
        .map(|wi| {
            let mut t = Tokens {
                v: Vec::new(),
                dim,
                at: Vec::new(),
            };
            for c in 0..per {
                let img = 1 + wi * per + c;
                let (ox, oy) = ((c % WINDOW_CROPS * size) as f64, (c / WINDOW_CROPS * size) as f64);
                for i in (0..g * g).filter(|&i| covered[wi * per + c][i]) {
                    t.v.extend_from_slice(row(img, i));
                    let (u, v) = centre(i);
                    t.at.push([ox + u, oy + v]);
                }
            }
            t
        })
        .collect();
    Ok((p, wins))
}

/// The patch tokens (class token dropped) of `[B, 1 + g * g, C]` block outputs, each normalised over
/// its channels (a layer norm without its affine part), less the batch's mean token at its grid
/// position, and then to unit length, row-major. Without that mean, tokens carry where in the input they
/// lie strongly enough that a photo's patches match the window's at the same grid position.
fn unit_tokens(x: &Tensor) -> candle_core::Result<Vec<f32>> {
    let n = x.dim(1)?;
    let t = x.narrow(1, 1, n - 1)?;
    let t = t.broadcast_sub(&t.mean_keepdim(D::Minus1)?)?;
    let t = t.broadcast_div(&t.sqr()?.mean_keepdim(D::Minus1)?.sqrt()?.clamp(1e-6, f32::MAX)?)?;
    let t = t.broadcast_sub(&t.mean_keepdim(0)?)?;
    let t = t.broadcast_div(&t.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.clamp(1e-6, f32::MAX)?)?;
    t.flatten_all()?.to_vec1()
}

/// Mutual nearest tokens of `a` and `b` by cosine similarity: (index in a, index in b).
pub(super) fn mutual_nearest(a: &Tokens, b: &Tokens) -> Vec<(usize, usize)> {
    let (n, m, d) = (a.len(), b.len(), a.dim);
    if n == 0 || m == 0 {
        return Vec::new();
    }
    let mut sim = vec![0f32; n * m];
    crate::search::products_into(&mut sim, &a.v, n, &b.v, m, d);
    let best_in_b: Vec<usize> = sim.chunks(m).map(argmax).collect();
    let mut best_in_a = vec![(0usize, f32::MIN); m];
    for (i, row) in sim.chunks(m).enumerate() {
        for (j, &s) in row.iter().enumerate() {
            if s > best_in_a[j].1 {
                best_in_a[j] = (i, s);
            }
        }
    }
    best_in_b
        .iter()
        .enumerate()
        .filter(|&(i, &j)| best_in_a[j].0 == i && sim[i * m + j] >= MIN_SIMILARITY)
        .map(|(i, &j)| (i, j))
        .collect()
}

fn argmax(row: &[f32]) -> usize {
    row.iter()
        .enumerate()
        .max_by(|x, y| x.1.total_cmp(y.1))
        .map_or(0, |(j, _)| j)
}

/// The coarse fit of matched patch centres (working photo pixels to window pixels), None when it finds
/// no model.
pub(super) fn coarse(photo: &Tokens, window: &Tokens, pairs: &[(usize, usize)], patch: usize) -> Option<fit::Fit> {
    let pts: Vec<([f64; 2], [f64; 2])> = pairs.iter().map(|&(i, j)| (photo.at[i], window.at[j])).collect();
    let opts = FitOptions {
        threshold_px: COARSE_THRESHOLD_PATCHES * patch as f64,
        ..FitOptions::default()
    };
    fit::fit(&pts, &opts)
}

/// Fine matches (working photo pixels, window pixels): on a grid over the photo, each point's
/// template, warped by the coarse fit `h` into the window, correlated with the window around where `h`
/// sends it; the sub-pixel peaks of the textured, well-correlated points.
pub(super) fn fine(photo: &Grey, window: &Grey, h: &Mat3) -> Vec<([f64; 2], [f64; 2])> {
    let Some(inv) = pose::inverse(h) else {
        return Vec::new();
    };
    let (r, s) = (TEMPLATE_RADIUS_PX, SEARCH_RADIUS_PX);
    let side = (2 * r + 1) as usize;
    // The window around a point, read once: every offset's patch is a part of it.
    let reach = (2 * (r + s) + 1) as usize;
    let n = (2 * s + 1) as usize;
    let (mut tpl, mut win) = (vec![0f64; side * side], vec![0f64; side * side]);
    let mut region: Vec<Option<f64>> = vec![None; reach * reach];
    let mut scores = vec![f64::MIN; n * n];
    let mut out = Vec::new();
    for p in grid(photo) {
        let Some(q) = pose::apply(h, p[0], p[1]) else { continue };
        let (qx, qy) = (q.0.round(), q.1.round());
        let from_photo = |dx: i64, dy: i64| {
            let src = pose::apply(&inv, qx + dx as f64, qy + dy as f64)?;
            photo.at(src.0, src.1)
        };
        if !fill(&mut tpl, from_photo) {
            continue;
        }
        let Some(tn) = zero_mean(&mut tpl) else { continue };
        let c = r + s;
        for (k, v) in region.iter_mut().enumerate() {
            let (dx, dy) = ((k % reach) as i64 - c, (k / reach) as i64 - c);
            *v = window.at(qx + dx as f64, qy + dy as f64);
        }
        for (k, sc) in scores.iter_mut().enumerate() {
            let (ox, oy) = ((k % n) as i64 - s, (k / n) as i64 - s);
            let at = |dx: i64, dy: i64| region[((dy + oy + c) as usize) * reach + (dx + ox + c) as usize];
            *sc = match fill(&mut win, at).then(|| zero_mean(&mut win)).flatten() {
                Some(wn) => tpl.iter().zip(&win).map(|(a, b)| a * b).sum::<f64>() / (tn * wn),
                None => f64::MIN,
            };
        }
        if let Some(m) = peak(&scores, n) {
            out.push((p, [qx + m[0] - s as f64, qy + m[1] - s as f64]));
        }
    }
    out
}

/// The fine grid's points on the working photo.
fn grid(photo: &Grey) -> impl Iterator<Item = [f64; 2]> + '_ {
    (FINE_STEP_PX / 2..photo.h).step_by(FINE_STEP_PX).flat_map(move |y| {
        (FINE_STEP_PX / 2..photo.w)
            .step_by(FINE_STEP_PX)
            .map(move |x| [x as f64, y as f64])
    })
}

/// Fills a square template (offsets -r..=r from its centre, row by row) from `sample`; false when a
/// sample is missing.
fn fill(tpl: &mut [f64], sample: impl Fn(i64, i64) -> Option<f64>) -> bool {
    let side = (tpl.len() as f64).sqrt() as usize;
    let r = (side / 2) as i64;
    for (k, t) in tpl.iter_mut().enumerate() {
        match sample((k % side) as i64 - r, (k / side) as i64 - r) {
            Some(v) => *t = v,
            None => return false,
        }
    }
    true
}

/// The sub-pixel position (offset column, row from the search area's corner) of the best of `n` x `n`
/// correlation scores, when it reaches MIN_CORRELATION inside the area's border.
fn peak(scores: &[f64], n: usize) -> Option<[f64; 2]> {
    let best = argmax_f64(scores);
    let (bx, by) = (best % n, best / n);
    if scores[best] < MIN_CORRELATION || bx == 0 || by == 0 || bx == n - 1 || by == n - 1 {
        return None;
    }
    let vertex = |a: f64, c: f64, b: f64| {
        let d = a - 2.0 * c + b;
        if d.abs() < 1e-12 {
            0.0
        } else {
            (0.5 * (a - b) / d).clamp(-0.5, 0.5)
        }
    };
    let ox = vertex(scores[best - 1], scores[best], scores[best + 1]);
    let oy = vertex(scores[best - n], scores[best], scores[best + n]);
    Some([bx as f64 + ox, by as f64 + oy])
}

/// Subtracts the mean; the remaining norm, None when the values are too flat to correlate.
fn zero_mean(v: &mut [f64]) -> Option<f64> {
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    let mut ss = 0.0;
    for x in v.iter_mut() {
        *x -= mean;
        ss += *x * *x;
    }
    let std = (ss / v.len() as f64).sqrt();
    (std >= MIN_TEMPLATE_STD).then(|| ss.sqrt())
}

fn argmax_f64(v: &[f64]) -> usize {
    v.iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(i, _)| i)
}

/// A candidate's window as read: the hit's index, the window, its pixels and coverage or why not.
type WindowRead = (usize, GroundWindow, Result<(Vec<u8>, f64), String>);
/// A candidate to match: the hit's index, its window, the window's pixels and tokens or why not.
type Job<'a> = (usize, &'a GroundWindow, Result<(&'a [u8], Tokens), Reason>);

impl super::Refiner {
    /// Each candidate's dense fit: the windows read (in parallel), the photo and every window encoded
    /// in one backbone pass, then each window matched and fitted (in parallel).
    pub(super) fn refine_dense(
        &self,
        map: &MapSource,
        photo: &Rgb32FImage,
        hits: &[PlaceHit],
        (encoder, heading_deg): (&Encoder, f64),
    ) -> Result<(Vec<CandidateFit>, RefineTimes), (Reason, RefineTimes)> {
        let mut times = RefineTimes::default();
        let (size, patch) = (encoder.config.image_size, encoder.config.patch);
        let px = size * WINDOW_CROPS;
        let focal = self.focal_px(photo);
        // Every window spans WINDOW_SIDES of the top hit's tile at one resolution, the photo's working
        // copy at the same: DINOv2's tokens are not scale-invariant.
        let top = &hits[0].record;
        let gsd = WINDOW_SIDES * top.footprint_m / px as f64;
        let scale = top.height_m / focal / gsd;
        let t = Instant::now();
        let side = PhotoSide::new(photo, scale, heading_deg, size, patch);
        let textured = textured_points(&side.grey);
        times.features = t.elapsed().as_secs_f64() * 1e3;
        if textured < MIN_PHOTO_FEATURES {
            return Err((Reason::NoTexture { features: textured }, times));
        }
        let t = Instant::now();
        let reads: Vec<WindowRead> = distinct_windows(hits)
            .into_par_iter()
            .map(|i| {
                let r = &hits[i].record;
                let window = GroundWindow {
                    min_x: Metres(r.x - px as f64 * gsd / 2.0),
                    max_y: Metres(r.y + px as f64 * gsd / 2.0),
                    side: Metres(px as f64 * gsd),
                    epsg: self.epsg,
                };
                let read = map.read(&window, px);
                (i, window, read)
            })
            .collect();
        times.read = t.elapsed().as_secs_f64() * 1e3;
        let usable: Vec<&[u8]> = reads
            .iter()
            .filter_map(|(_, _, r)| r.as_ref().ok().filter(|(_, c)| *c >= 0.05).map(|(v, _)| v.as_slice()))
            .collect();
        let t = Instant::now();
        let (ptoks, wtoks) =
            encode(encoder, &side, &usable).map_err(|message| (Reason::MapUnreadable { message }, times))?;
        times.features += t.elapsed().as_secs_f64() * 1e3;
        let camera = Intrinsics::new(focal, photo, scale);
        // Working pixels of the rounded working copy, to the unrounded scale the fit maps back through.
        let fix = [
            photo.width() as f64 * scale / side.grey.w as f64,
            photo.height() as f64 * scale / side.grey.h as f64,
        ];
        let mut next = wtoks.into_iter();
        let jobs: Vec<Job> = reads
            .iter()
            .map(|(i, window, read)| {
                let job = match read {
                    Err(message) => Err(Reason::MapUnreadable {
                        message: message.clone(),
                    }),
                    Ok((_, c)) if *c < 0.05 => Err(Reason::TooFewMatches { best: 0 }),
                    Ok((rgb, _)) => Ok((rgb.as_slice(), next.next().expect("a window's tokens"))),
                };
                (*i, window, job)
            })
            .collect();
        let fits = jobs
            .into_par_iter()
            .map(|(i, window, job)| {
                let ctx = DenseCandidate {
                    photo: (&side, &ptoks),
                    camera: &camera,
                    fix,
                    patch,
                    px,
                    gsd,
                };
                ctx.fit(i + 1, &hits[i], window, job)
            })
            .collect();
        Ok((fits, times))
    }
}

/// What every candidate of one photo shares.
struct DenseCandidate<'a> {
    photo: (&'a PhotoSide, &'a Tokens),
    camera: &'a Intrinsics,
    fix: [f64; 2],
    patch: usize,
    px: usize,
    gsd: f64,
}

impl DenseCandidate<'_> {
    /// One window: matched coarse, refined, fitted.
    fn fit(
        &self,
        rank: usize,
        hit: &PlaceHit,
        window: &GroundWindow,
        job: Result<(&[u8], Tokens), Reason>,
    ) -> CandidateFit {
        let mut times = RefineTimes::default();
        let done = |matches: usize, result: Result<Fitted, Reason>, times: RefineTimes| CandidateFit {
            rank,
            matches,
            result,
            times,
        };
        let (rgb, tokens) = match job {
            Ok(v) => v,
            Err(r) => return done(0, Err(r), times),
        };
        let t = Instant::now();
        let (side, ptoks) = self.photo;
        let pairs = mutual_nearest(ptoks, &tokens);
        if pairs.len() < MIN_MATCHES {
            times.r#match = t.elapsed().as_secs_f64() * 1e3;
            return done(pairs.len(), Err(Reason::TooFewMatches { best: pairs.len() }), times);
        }
        let Some(c) = coarse(ptoks, &tokens, &pairs, self.patch) else {
            times.r#match = t.elapsed().as_secs_f64() * 1e3;
            return done(pairs.len(), Err(Reason::TooFewInliers { best: 0 }), times);
        };
        let win = Grey {
            w: self.px,
            h: self.px,
            v: features::window_grey(rgb, self.px),
        };
        let fine_pairs: Vec<([f64; 2], [f64; 2])> = fine(&side.grey, &win, &c.h)
            .into_iter()
            .map(|(p, m)| ([p[0] * self.fix[0], p[1] * self.fix[1]], m))
            .collect();
        times.r#match = t.elapsed().as_secs_f64() * 1e3;
        if fine_pairs.len() < MIN_MATCHES {
            return done(
                fine_pairs.len(),
                Err(Reason::TooFewMatches { best: fine_pairs.len() }),
                times,
            );
        }
        let t = Instant::now();
        let result = fit_pose(&fine_pairs, self.camera, window, self.gsd, hit.record.height_m);
        times.fit = t.elapsed().as_secs_f64() * 1e3;
        done(fine_pairs.len(), result, times)
    }
}

/// How many fine-grid templates of the photo have texture to correlate.
fn textured_points(photo: &Grey) -> usize {
    let side = (2 * TEMPLATE_RADIUS_PX + 1) as usize;
    let mut tpl = vec![0f64; side * side];
    grid(photo)
        .filter(|p| {
            fill(&mut tpl, |dx, dy| photo.at(p[0] + dx as f64, p[1] + dy as f64)) && zero_mean(&mut tpl).is_some()
        })
        .count()
}
