//! Localisation: the place stage's top candidates refined against the database's map. For each of the
//! top K hits the map around the tile is read from the database's COG at about the photo's ground
//! resolution, matched with the photo (SIFT and Lowe's ratio test), and fitted robustly (a homography,
//! or a similarity when the matches are few). The fit, with the photo's intrinsics, gives the camera's
//! pose: the ground point below it is the position, its yaw the heading, its distance to the map plane
//! the height. The best-supported candidate is the answer, so verification also re-ranks; the answer
//! keeps the retrieval rank it came from, and a calibrated confidence that it lies within 25 m.
//! Candidates are fitted in retrieval order, as many at once as there are threads, and a fit with many
//! inliers settles the answer. A second matcher, DINOv2 patch tokens of the encoder's backbone, is
//! measured against SIFT (`dense`; benches/README.md, "Matchers").
//!
//! Photos that cannot be refined (no map, no texture, too few matches, a degenerate fit) answer with
//! the top tile's centre, `refined: false` and the reason; never with a made-up position.

pub mod calibration;
mod dense;
pub mod features;
pub mod fit;
pub mod pose;
mod reason;
mod view;

pub use calibration::Calibration;
pub use reason::Reason;
pub use view::{HeadingOut, LocalisationView, LocatedView, PositionView, TruthView};

use crate::camera::Camera;
use crate::database::{Manifest, MANIFEST};
use crate::encoder::Encoder;
use crate::heading::{Heading, HeadingSource};
use crate::imagery::{self, GroundWindow, MapRaster};
use crate::search::{Answer, PlaceHit};
use crate::units::{Epsg, Metres};
use features::Features;
use fit::{FitOptions, Model};
use image::Rgb32FImage;
use pose::Mat3;
use rayon::prelude::*;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

/// Candidates refined when a front end is not told: the top 5 hits.
pub const DEFAULT_CANDIDATES: usize = 5;
/// The most candidates a lookup may refine.
pub const MAX_CANDIDATES: usize = 50;
/// The map window read around a candidate, in tile sides: the photo may lie up to half a tile side off
/// the tile's centre, and tilt moves its footprint further.
const WINDOW_SIDES: f64 = 2.5;
/// How close (in tile sides) a hit may lie to a better one of its size before its window is left out.
const WINDOW_OVERLAP: f64 = 0.6;
/// The map is read at up to twice its own resolution, never finer.
const MAP_UPSAMPLE: f64 = 2.0;
/// A map window is read at most this many pixels a side (the working resolution coarsens to keep it):
/// features cost grows with pixels, and a few hundred inliers are as good as thousands.
const MAX_WINDOW_PX: f64 = 288.0;
/// A photo with fewer keypoints than this has no texture to match.
const MIN_PHOTO_FEATURES: usize = 12;
/// A candidate with fewer ratio-test matches than this is not fitted.
const MIN_MATCHES: usize = 8;
/// Inliers a fit needs: a homography, a similarity.
const MIN_INLIERS_HOMOGRAPHY: usize = 12;
const MIN_INLIERS_SIMILARITY: usize = 8;
/// A fit that keeps this many inliers settles the answer: candidates after it are not read. Every fit
/// that passed the checks on 1,161 refined answers of the sample's east half lay within 25 m, and 90%
/// of them kept at least this many (benches/README.md, "Speed").
const SETTLED_INLIERS: usize = 32;
/// A fitted height outside this factor of the candidate level's height is an extreme scale.
const MAX_SCALE_FACTOR: f64 = 3.0;
/// A fitted tilt beyond this is not a downward photo.
const MAX_TILT_DEG: f64 = 30.0;

/// How a photo is matched with the map.
#[derive(Clone, Copy)]
pub enum Matcher<'a> {
    /// SIFT keypoints and Lowe's ratio test: rotation-invariant, the default.
    Sift,
    /// DINOv2 patch tokens of this encoder's backbone, coarse, then refined by correlation; the photo
    /// is turned north-up by the heading its answer was searched with. Slower and less accurate here
    /// (benches/README.md, "Matchers").
    Dense(&'a Encoder),
}

impl Matcher<'_> {
    /// The matcher's name, as [`MatcherChoice`] spells it.
    pub fn name(&self) -> &'static str {
        use crate::choice::Choice;
        match self {
            Matcher::Sift => MatcherChoice::Sift.name(),
            Matcher::Dense(_) => MatcherChoice::Dinov2.name(),
        }
    }
}

/// Which matcher a front end asks for, by name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum MatcherChoice {
    #[default]
    Sift,
    Dinov2,
}

crate::choices!(MatcherChoice {
    Sift => "sift": "SIFT keypoints and Lowe's ratio test (rotation-invariant)",
    Dinov2 => "dinov2": "DINOv2 patch tokens of the database's encoder, then correlation (the photo turned north-up by its heading)",
});

impl MatcherChoice {
    /// The matcher, with `encoder` for the dense one.
    pub fn with(self, encoder: &Encoder) -> Matcher<'_> {
        match self {
            MatcherChoice::Sift => Matcher::Sift,
            MatcherChoice::Dinov2 => Matcher::Dense(encoder),
        }
    }
}

/// Milliseconds per stage of a refinement, summed over its candidates (which run in parallel, so
/// `total` may be less than their sum).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct RefineTimes {
    pub read: f64,
    pub features: f64,
    pub r#match: f64,
    pub fit: f64,
    pub total: f64,
}

/// Where a lookup places the photo, and how far to trust it.
#[derive(Debug, Clone, PartialEq)]
pub struct Localisation {
    pub refined: bool,
    pub reason: Option<Reason>,
    /// The position in the database's CRS (`epsg`), metres, and in WGS 84.
    pub x_m: f64,
    pub y_m: f64,
    pub epsg: u32,
    pub lon: f64,
    pub lat: f64,
    /// The fitted heading when refined; else the heading the photo was searched with.
    pub heading: Heading,
    /// The camera's height above the map: fitted, or the top tile's level.
    pub height_m: f64,
    /// The optical axis' angle from straight down, when refined.
    pub tilt_deg: Option<f64>,
    /// The probability that the position lies within 25 m.
    pub confidence: f64,
    pub model: Option<Model>,
    pub matches: usize,
    pub inliers: usize,
    /// The inliers' RMS transfer error, map pixels, when refined.
    pub rms_px: Option<f64>,
    /// The retrieval rank (1 = the place stage's best) of the candidate the answer comes from.
    pub rank: usize,
    /// The photo's ground footprint in `epsg`: its corners (top left, top right, bottom right, bottom
    /// left) as fitted, or the top tile's square when not refined.
    pub footprint: Vec<[f64; 2]>,
    pub times: RefineTimes,
}

/// What one candidate's fit gave.
#[derive(Debug, Clone)]
struct CandidateFit {
    rank: usize,
    matches: usize,
    result: Result<Fitted, Reason>,
    times: RefineTimes,
}

#[derive(Debug, Clone)]
struct Fitted {
    pose: pose::Pose,
    footprint: Vec<[f64; 2]>,
    model: Model,
    inliers: usize,
    rms_px: f64,
}

/// A database's map opened for refinement, or why it cannot be.
pub struct Refiner {
    epsg: Epsg,
    camera: Camera,
    map: Result<MapSource, Reason>,
    calibration: Calibration,
}

struct MapSource {
    path: PathBuf,
    gsd: Metres,
    /// Opened rasters, one per thread in use (a GDAL dataset is not shared between threads).
    idle: Mutex<Vec<MapRaster>>,
}

impl MapSource {
    fn read(&self, window: &GroundWindow, px: usize) -> Result<(Vec<u8>, f64), String> {
        let raster = self.idle.lock().expect("map pool").pop();
        let raster = match raster {
            Some(r) => r,
            None => MapRaster::open(&self.path).map_err(|e| e.to_string())?,
        };
        let out = raster.read(window, px).map_err(|e| e.to_string());
        self.idle.lock().expect("map pool").push(raster);
        out
    }
}

impl Refiner {
    /// The refiner of the database at `db`: its map when the manifest lists one and it opens (a missing
    /// or unreadable map is the reason its answers are not refined, not an error), and the calibration
    /// its self-check fitted, else the shipped one.
    pub fn open(db: &Path, manifest: &Manifest) -> Refiner {
        let map = match &manifest.map {
            None => Err(Reason::NoMap),
            Some(entry) => {
                let path = db.join(&entry.path);
                match MapRaster::open(&path) {
                    Ok(r) => Ok(MapSource {
                        path,
                        gsd: Metres(r.grid().gsd_m),
                        idle: Mutex::new(vec![r]),
                    }),
                    Err(e) => Err(Reason::MapUnreadable {
                        message: format!("{e} (listed in {})", db.join(MANIFEST).display()),
                    }),
                }
            }
        };
        Refiner {
            epsg: Epsg(manifest.epsg),
            camera: manifest.camera,
            map,
            calibration: (manifest.self_check.as_ref())
                .and_then(|c| c.calibration.clone())
                .unwrap_or_else(Calibration::shipped),
        }
    }

    /// Whether answers can be refined, and why not.
    pub fn available(&self) -> Result<(), &Reason> {
        self.map.as_ref().map(|_| ())
    }

    pub fn calibration(&self) -> &Calibration {
        &self.calibration
    }

    /// Localises `photo` from `answer`: its top `k` hits refined against the map (none with `k` 0).
    pub fn localise(&self, photo: &Rgb32FImage, answer: &Answer, k: usize) -> Localisation {
        self.localise_with(photo, answer, k, Matcher::Sift)
    }

    /// [`Refiner::localise`] with the photo matched by `matcher`.
    pub fn localise_with(&self, photo: &Rgb32FImage, answer: &Answer, k: usize, matcher: Matcher) -> Localisation {
        let t = Instant::now();
        let mut out = self.unrefined(answer);
        let reason = match (&self.map, answer.hits.first()) {
            (_, None) => Reason::NoHits,
            _ if k == 0 => Reason::Off,
            (Err(r), _) => r.clone(),
            (Ok(map), Some(_)) => match self.refine(map, photo, (answer, k), matcher) {
                Ok((best, times)) => {
                    self.apply(&mut out, &best, times);
                    out.times.total = t.elapsed().as_secs_f64() * 1e3;
                    return out;
                }
                Err((reason, times)) => {
                    out.times = times;
                    reason
                }
            },
        };
        out.reason = Some(reason);
        out.times.total = t.elapsed().as_secs_f64() * 1e3;
        out
    }

    /// The recipe camera's focal length in `photo`'s pixels (scaled to its width).
    fn focal_px(&self, photo: &Rgb32FImage) -> f64 {
        self.camera.focal_px.0 * photo.width() as f64 / self.camera.width_px.0
    }

    /// The answer's top tile as a localisation: its centre, or where a tilted photo was taken if it is
    /// the photo's tile.
    fn unrefined(&self, answer: &Answer) -> Localisation {
        let top = answer.hits.first().map(|h| &h.record);
        let (x, y) = answer
            .hits
            .first()
            .map_or((f64::NAN, f64::NAN), |h| answer.photo_position(h));
        let (lon, lat) = match top {
            Some(r) if (x, y) != (r.x, r.y) => {
                imagery::transform_points(self.epsg, Epsg::WGS84, &[(x, y)], Path::new("answer"))
                    .map_or((r.lon, r.lat), |p| p[0])
            }
            Some(r) => (r.lon, r.lat),
            None => (f64::NAN, f64::NAN),
        };
        Localisation {
            refined: false,
            reason: None,
            x_m: x,
            y_m: y,
            epsg: self.epsg.0,
            lon,
            lat,
            heading: answer.heading,
            height_m: top.map_or(f64::NAN, |r| r.height_m),
            tilt_deg: None,
            confidence: self.calibration.unrefined(),
            model: None,
            matches: 0,
            inliers: 0,
            rms_px: None,
            rank: 1,
            footprint: top.map_or(Vec::new(), |r| {
                let h = r.footprint_m / 2.0;
                vec![
                    [r.x - h, r.y + h],
                    [r.x + h, r.y + h],
                    [r.x + h, r.y - h],
                    [r.x - h, r.y - h],
                ]
            }),
            times: RefineTimes::default(),
        }
    }

    fn apply(&self, out: &mut Localisation, best: &CandidateFit, times: RefineTimes) {
        let f = best.result.as_ref().expect("the best candidate fitted");
        let (lon, lat) = imagery::transform_points(
            self.epsg,
            Epsg::WGS84,
            &[(f.pose.x_m, f.pose.y_m)],
            Path::new("(position)"),
        )
        .ok()
        .and_then(|v| v.first().copied())
        .unwrap_or((f64::NAN, f64::NAN));
        *out = Localisation {
            refined: true,
            reason: None,
            x_m: f.pose.x_m,
            y_m: f.pose.y_m,
            epsg: self.epsg.0,
            lon,
            lat,
            heading: Heading {
                deg: Some(f.pose.heading_deg),
                source: HeadingSource::Fitted,
            },
            height_m: f.pose.height_m,
            tilt_deg: Some(f.pose.tilt_deg),
            confidence: self.calibration.refined(f.inliers, f.rms_px, f.model),
            model: Some(f.model),
            matches: best.matches,
            inliers: f.inliers,
            rms_px: Some(f.rms_px),
            rank: best.rank,
            footprint: f.footprint.clone(),
            times,
        };
    }

    /// Refines the answer's top `k` hits, in parallel where the matcher allows; the best-supported fit,
    /// or why none is usable.
    fn refine(
        &self,
        map: &MapSource,
        photo: &Rgb32FImage,
        (answer, k): (&Answer, usize),
        matcher: Matcher,
    ) -> Result<(CandidateFit, RefineTimes), (Reason, RefineTimes)> {
        let hits = &answer.hits[..k.min(answer.hits.len())];
        let (fits, times) = match matcher {
            Matcher::Sift => self.refine_sift(map, photo, hits)?,
            Matcher::Dense(encoder) => {
                let heading = answer.heading.deg.unwrap_or(0.0);
                self.refine_dense(map, photo, hits, (encoder, heading))?
            }
        };
        pick(fits, times)
    }

    /// The candidates' SIFT fits, the photo's features computed once: in retrieval order, as many at
    /// once as there are threads, until one settles the answer.
    fn refine_sift(
        &self,
        map: &MapSource,
        photo: &Rgb32FImage,
        hits: &[PlaceHit],
    ) -> Result<(Vec<CandidateFit>, RefineTimes), (Reason, RefineTimes)> {
        let top = &hits[0];
        let focal = self.focal_px(photo);
        // The working resolution: the photo's own at the top hit's height, coarsened to the map's (up
        // to MAP_UPSAMPLE finer) and to the top hit's window in MAX_WINDOW_PX.
        let photo_gsd = top.record.height_m / focal;
        let gsd = photo_gsd
            .max(map.gsd.0 / MAP_UPSAMPLE)
            .max(WINDOW_SIDES * top.record.footprint_m / MAX_WINDOW_PX);
        let scale = photo_gsd / gsd;
        let t = Instant::now();
        let feats = photo_features(photo, scale);
        let times = RefineTimes {
            features: t.elapsed().as_secs_f64() * 1e3,
            ..RefineTimes::default()
        };
        if feats.len() < MIN_PHOTO_FEATURES {
            return Err((Reason::NoTexture { features: feats.len() }, times));
        }
        let camera = Intrinsics::new(focal, photo, scale);
        let mut fits: Vec<CandidateFit> = Vec::new();
        for round in distinct_windows(hits).chunks(rayon::current_num_threads().max(1)) {
            fits.par_extend(
                round
                    .par_iter()
                    .map(|&i| self.candidate(map, &feats, &camera, gsd, i + 1, &hits[i])),
            );
            let settled = |f: &CandidateFit| f.result.as_ref().is_ok_and(|r| r.inliers >= SETTLED_INLIERS);
            if fits.iter().any(settled) {
                break;
            }
        }
        Ok((fits, times))
    }

    /// One candidate: its map window read, matched and fitted.
    fn candidate(
        &self,
        map: &MapSource,
        photo: &Features,
        cam: &Intrinsics,
        gsd: f64,
        rank: usize,
        hit: &PlaceHit,
    ) -> CandidateFit {
        let mut times = RefineTimes::default();
        let r = &hit.record;
        let px = (WINDOW_SIDES * r.footprint_m / gsd).round().clamp(32.0, MAX_WINDOW_PX);
        let side = px * gsd;
        let window = GroundWindow {
            min_x: Metres(r.x - side / 2.0),
            max_y: Metres(r.y + side / 2.0),
            side: Metres(side),
            epsg: self.epsg,
        };
        let done = |matches: usize, result: Result<Fitted, Reason>, times: RefineTimes| CandidateFit {
            rank,
            matches,
            result,
            times,
        };
        let t = Instant::now();
        let read = map.read(&window, px as usize);
        times.read = t.elapsed().as_secs_f64() * 1e3;
        let (rgb, covered) = match read {
            Ok(v) => v,
            Err(message) => return done(0, Err(Reason::MapUnreadable { message }), times),
        };
        if covered < 0.05 {
            return done(0, Err(Reason::TooFewMatches { best: 0 }), times);
        }
        let t = Instant::now();
        let n = px as usize;
        let win = features::sift(&features::window_grey(&rgb, n), n, n);
        times.features = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        let pairs: Vec<([f64; 2], [f64; 2])> = features::matches(photo, &win)
            .into_iter()
            .map(|(i, j)| (photo.points[i], win.points[j]))
            .collect();
        times.r#match = t.elapsed().as_secs_f64() * 1e3;
        if pairs.len() < MIN_MATCHES {
            return done(pairs.len(), Err(Reason::TooFewMatches { best: pairs.len() }), times);
        }
        let t = Instant::now();
        let result = fit_pose(&pairs, cam, &window, gsd, r.height_m);
        times.fit = t.elapsed().as_secs_f64() * 1e3;
        done(pairs.len(), result, times)
    }
}

/// The photo's camera, and the scale its working copy was matched at.
struct Intrinsics {
    focal: f64,
    cx: f64,
    cy: f64,
    scale: f64,
}

impl Intrinsics {
    /// A camera of focal length `focal` (photo pixels), its principal point at the photo's centre.
    fn new(focal: f64, photo: &Rgb32FImage, scale: f64) -> Intrinsics {
        Intrinsics {
            focal,
            cx: photo.width() as f64 / 2.0,
            cy: photo.height() as f64 / 2.0,
            scale,
        }
    }
}

/// Fits `pairs` (working photo pixels, window pixels) and decomposes the fit into a pose, refusing
/// fits too weak or too strange to trust.
fn fit_pose(
    pairs: &[([f64; 2], [f64; 2])],
    cam: &Intrinsics,
    window: &GroundWindow,
    gsd: f64,
    level_m: f64,
) -> Result<Fitted, Reason> {
    let f = fit::fit(pairs, &FitOptions::default()).ok_or(Reason::TooFewInliers { best: 0 })?;
    let need = match f.model {
        Model::Homography => MIN_INLIERS_HOMOGRAPHY,
        Model::Similarity => MIN_INLIERS_SIMILARITY,
    };
    if f.inlier_count() < need {
        return Err(Reason::TooFewInliers { best: f.inlier_count() });
    }
    // Photo pixels -> working pixels -> window pixels -> ground metres about the window's centre.
    let (ox, oy) = window.centre();
    let to_ground: Mat3 = [
        [gsd, 0.0, window.min_x.0 - ox.0],
        [0.0, -gsd, window.max_y.0 - oy.0],
        [0.0, 0.0, 1.0],
    ];
    let shrink: Mat3 = [[cam.scale, 0.0, 0.0], [0.0, cam.scale, 0.0], [0.0, 0.0, 1.0]];
    let h = pose::mul(&to_ground, &pose::mul(&f.h, &shrink));
    let p = pose::from_homography(&h, cam.focal, cam.cx, cam.cy)
        .map_err(|e| Reason::Degenerate { message: e.to_string() })?;
    if !(level_m / MAX_SCALE_FACTOR..=level_m * MAX_SCALE_FACTOR).contains(&p.height_m) {
        return Err(Reason::Degenerate {
            message: format!(
                "an extreme scale: the fit puts the camera {:.0} m up, the candidate's level is at {level_m:.0} m",
                p.height_m
            ),
        });
    }
    if p.tilt_deg > MAX_TILT_DEG {
        return Err(Reason::Degenerate {
            message: format!("the fit tilts the camera {:.0} degrees off straight down", p.tilt_deg),
        });
    }
    let half = window.side.0 / 2.0;
    if p.x_m.abs() > half || p.y_m.abs() > half {
        return Err(Reason::Degenerate {
            message: "the fit puts the camera outside the candidate's map window".into(),
        });
    }
    let (w, h_px) = (cam.cx * 2.0, cam.cy * 2.0);
    let footprint = [(0.0, 0.0), (w, 0.0), (w, h_px), (0.0, h_px)]
        .iter()
        .filter_map(|&(u, v)| pose::apply(&h, u, v))
        .map(|(x, y)| [x + ox.0, y + oy.0])
        .collect();
    Ok(Fitted {
        footprint,
        pose: pose::Pose {
            x_m: p.x_m + ox.0,
            y_m: p.y_m + oy.0,
            ..p
        },
        model: f.model,
        inliers: f.inlier_count(),
        rms_px: f.rms_px,
    })
}

/// The best-supported of `fits` (most inliers, then the better retrieval rank) with every stage's time
/// added to `times`, or the reason none is usable.
fn pick(fits: Vec<CandidateFit>, mut times: RefineTimes) -> Result<(CandidateFit, RefineTimes), (Reason, RefineTimes)> {
    for f in &fits {
        times.read += f.times.read;
        times.features += f.times.features;
        times.r#match += f.times.r#match;
        times.fit += f.times.fit;
    }
    let best = fits.iter().filter(|f| f.result.is_ok()).max_by(|a, b| {
        let (x, y) = (a.result.as_ref().unwrap(), b.result.as_ref().unwrap());
        x.inliers.cmp(&y.inliers).then(b.rank.cmp(&a.rank))
    });
    match best {
        Some(b) => Ok((b.clone(), times)),
        None => Err((worst_case(&fits), times)),
    }
}

/// The hits whose windows are read, by index: a hit whose centre lies within WINDOW_OVERLAP tile sides
/// of a better hit's of the same size is inside that hit's window, and its fit would be the same.
fn distinct_windows(hits: &[PlaceHit]) -> Vec<usize> {
    let mut kept: Vec<usize> = Vec::new();
    for (i, h) in hits.iter().enumerate() {
        let r = &h.record;
        let covered = kept.iter().any(|&k| {
            let o = &hits[k].record;
            let same_size = (o.footprint_m / r.footprint_m - 1.0).abs() < 0.2;
            same_size && (o.x - r.x).hypot(o.y - r.y) < WINDOW_OVERLAP * r.footprint_m
        });
        if !covered {
            kept.push(i);
        }
    }
    kept
}

/// The reason to give when no candidate fitted: the furthest any got.
fn worst_case(fits: &[CandidateFit]) -> Reason {
    let degenerate = fits.iter().find_map(|f| match &f.result {
        Err(r @ Reason::Degenerate { .. }) => Some(r.clone()),
        _ => None,
    });
    let unreadable = fits.iter().find_map(|f| match &f.result {
        Err(r @ Reason::MapUnreadable { .. }) => Some(r.clone()),
        _ => None,
    });
    let inliers = fits
        .iter()
        .filter_map(|f| match f.result {
            Err(Reason::TooFewInliers { best }) => Some(best),
            _ => None,
        })
        .max();
    let matches = fits.iter().map(|f| f.matches).max().unwrap_or(0);
    degenerate
        .or(unreadable)
        .or(inliers.map(|best| Reason::TooFewInliers { best }))
        .unwrap_or(Reason::TooFewMatches { best: matches })
}

/// The photo's features at `scale` of its size.
fn photo_features(photo: &Rgb32FImage, scale: f64) -> Features {
    let (w, h) = (
        ((photo.width() as f64 * scale).round() as u32).max(8),
        ((photo.height() as f64 * scale).round() as u32).max(8),
    );
    let small = if (w, h) == photo.dimensions() {
        photo.clone()
    } else {
        image::imageops::resize(photo, w, h, image::imageops::FilterType::Triangle)
    };
    let g = features::grey(small.as_raw(), w as usize, h as usize, None);
    let mut f = features::sift(&g, w as usize, h as usize);
    // Working pixels, measured in the photo's working copy; the fit maps them back through `scale`.
    let (sx, sy) = (
        w as f64 / (photo.width() as f64 * scale),
        h as f64 / (photo.height() as f64 * scale),
    );
    for p in &mut f.points {
        *p = [p[0] / sx, p[1] / sy];
    }
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reasons_kind_is_its_json_tag() {
        for r in [
            Reason::Off,
            Reason::NoMap,
            Reason::MapUnreadable { message: "m".into() },
            Reason::NoHits,
            Reason::NoTexture { features: 3 },
            Reason::TooFewMatches { best: 2 },
            Reason::TooFewInliers { best: 5 },
            Reason::Degenerate { message: "d".into() },
        ] {
            assert_eq!(serde_json::to_value(&r).unwrap()["kind"], r.kind(), "{r:?}");
        }
    }
}
