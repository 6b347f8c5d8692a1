//! Tracks: a flight's frames in time order, each frame's absolute answer (its lookup, refined against the
//! map) fused with the motion measured from the frame before by a particle filter, into a position,
//! heading, height and error radius a frame, with the fix type and the absolute answer it used.

pub mod filter;
pub mod motion;
pub mod output;
pub mod plot;

use crate::error::FileError;
use crate::localise::{Localisation, Reason, Refiner};
use crate::photo::{open_photos, read_meta};
use crate::search::{Answer, Locator, LookupOptions, PhotoOptions, QueryBatch, QueryPhoto};
use filter::{angle_diff, Estimate, FilterOptions, Fix, FixKind, Motion, ParticleFilter};
use motion::FrameFeatures;
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// How a flight is tracked.
#[derive(Debug, Clone)]
pub struct TrackOptions {
    pub filter: FilterOptions,
    pub lookup: LookupOptions,
    /// Candidates of each frame's lookup refined against the map.
    pub refine: usize,
    /// Frames encoded together.
    pub batch: usize,
    /// Hits of an unrefined frame offered to the filter as candidate positions.
    pub candidates: usize,
}

impl Default for TrackOptions {
    /// The filter's defaults, the database's lookup, 5 candidates refined, batches of 8, 3 tile hits.
    fn default() -> Self {
        TrackOptions {
            filter: FilterOptions::default(),
            lookup: LookupOptions::DEFAULT,
            refine: crate::localise::DEFAULT_CANDIDATES,
            batch: 8,
            candidates: 3,
        }
    }
}

/// One frame to track: its image and when it was taken.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameIn {
    pub path: PathBuf,
    /// Seconds from the flight's first frame.
    pub time_s: f64,
}

/// Where the frames' times came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TimeSource {
    /// EXIF DateTimeOriginal, every frame's, all different.
    Exif,
    /// The CSV's time column.
    Csv,
    /// The file names' order at the given frame rate.
    Names,
}

/// Seconds since 1970 of a photo's time: EXIF's `YYYY:MM:DD HH:MM:SS`, or `YYYY-MM-DDTHH:MM:SS` as
/// `PhotoMeta::time` gives it.
pub fn exif_seconds(t: &str) -> Option<f64> {
    let n: Vec<i64> = t
        .split([':', ' ', '-', 'T'])
        .map(|p| p.trim().parse().ok())
        .collect::<Option<_>>()?;
    let [y, mo, d, h, mi, s] = n[..] else { return None };
    if !(1..=12).contains(&mo) || !(1..=31).contains(&d) || h > 23 || mi > 59 || s > 60 {
        return None;
    }
    // Days from the civil date (Howard Hinnant's algorithm).
    let y = if mo <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * (if mo > 2 { mo - 3 } else { mo + 9 }) + 2) / 5 + d - 1;
    let days = era * 146_097 + (yoe * 365 + yoe / 4 - yoe / 100 + doy) - 719_468;
    Some((days * 86_400 + h * 3600 + mi * 60 + s) as f64)
}

/// The frames of a flight in time order, and where their times came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Flight {
    pub frames: Vec<FrameIn>,
    pub times: TimeSource,
    /// When the first frame was taken, seconds since 1970 (UTC as the camera's clock says); 0 when the
    /// times are not the camera's.
    pub start_s: f64,
}

/// The frames in time order: by EXIF time when every frame has one and no two share it, else by the
/// CSV's times (keyed by file name) when it gives every frame's, else by name at `fps` frames a second.
pub fn order(paths: &[PathBuf], csv_times: Option<&HashMap<String, f64>>, fps: f64) -> Flight {
    let name = |p: &Path| {
        p.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let exif: Option<Vec<f64>> = paths
        .iter()
        .map(|p| read_meta(p).ok().and_then(|m| m.time).and_then(|t| exif_seconds(&t)))
        .collect();
    let distinct = |ts: &[f64]| {
        let mut s = ts.to_vec();
        s.sort_by(f64::total_cmp);
        s.windows(2).all(|w| w[0] != w[1])
    };
    let csv: Option<Vec<f64>> = csv_times.and_then(|c| paths.iter().map(|p| c.get(&name(p)).copied()).collect());
    let (times, source) = match (exif, csv) {
        (Some(t), _) if distinct(&t) => (t, TimeSource::Exif),
        (_, Some(t)) => (t, TimeSource::Csv),
        _ => {
            let mut sorted: Vec<&PathBuf> = paths.iter().collect();
            sorted.sort_by_key(|p| name(p));
            let frames = sorted
                .into_iter()
                .enumerate()
                .map(|(i, p)| FrameIn {
                    path: p.clone(),
                    time_s: i as f64 / fps,
                })
                .collect();
            return Flight {
                frames,
                times: TimeSource::Names,
                start_s: 0.0,
            };
        }
    };
    let mut frames: Vec<FrameIn> = paths
        .iter()
        .zip(&times)
        .map(|(p, &t)| FrameIn {
            path: p.clone(),
            time_s: t,
        })
        .collect();
    frames.sort_by(|a, b| {
        a.time_s
            .total_cmp(&b.time_s)
            .then_with(|| name(&a.path).cmp(&name(&b.path)))
    });
    let t0 = frames.first().map_or(0.0, |f| f.time_s);
    frames.iter_mut().for_each(|f| f.time_s -= t0);
    Flight {
        frames,
        times: source,
        start_s: if source == TimeSource::Exif { t0 } else { 0.0 },
    }
}

/// The absolute answer a frame's own lookup gave.
#[derive(Debug, Clone, Serialize)]
pub struct Absolute {
    pub x: f64,
    pub y: f64,
    pub heading_deg: Option<f64>,
    pub height_m: f64,
    pub confidence: f64,
    pub refined: bool,
    /// Why it was not refined.
    pub reason: Option<String>,
    /// The fixes offered to the filter (the refined position, or the top hits' positions).
    pub fixes: Vec<Fix>,
}

/// One frame of a track.
#[derive(Debug, Clone, Serialize)]
pub struct TrackFrame {
    pub image: PathBuf,
    pub time_s: f64,
    #[serde(flatten)]
    pub estimate: Estimate,
    /// The frame's own answer, when it could be looked up.
    pub absolute: Option<Absolute>,
    /// The motion measured from the frame before, when it matched.
    pub motion: Option<Motion>,
    /// What went wrong with the frame (it did not decode, time went backwards, a gap), if anything.
    pub problems: Vec<String>,
}

/// The standard deviation of a refined fix of `confidence` (the probability of lying within 25 m).
fn refined_sigma_m(confidence: f64) -> f64 {
    if confidence >= 0.9 {
        5.0
    } else if confidence >= 0.5 {
        12.0
    } else {
        30.0
    }
}

/// The fixes of a frame's answer: its refined position, else its top hits (none for a frame with nothing
/// to match, whose hits say nothing).
fn fixes_of(answer: &Answer, l: &Localisation, candidates: usize) -> Vec<Fix> {
    if l.refined {
        return vec![Fix {
            x: l.x_m,
            y: l.y_m,
            sigma_m: refined_sigma_m(l.confidence),
            heading_deg: l.heading.deg,
            height_m: Some(l.height_m),
            weak: false,
        }];
    }
    if matches!(l.reason, Some(Reason::NoTexture { .. })) {
        return Vec::new();
    }
    answer
        .hits
        .iter()
        .take(candidates)
        .map(|h| {
            let (x, y) = answer.photo_position(h);
            Fix {
                x,
                y,
                sigma_m: h.record.footprint_m / 3.0,
                heading_deg: answer.heading.deg,
                height_m: Some(h.record.height_m),
                weak: true,
            }
        })
        .collect()
}

/// What a frame brought: its photo, lookup and refinement, or why it has none.
struct Looked {
    photo: QueryPhoto,
    answer: Answer,
    localisation: Localisation,
}

/// Looks `frames` up in batches: each frame's photo, answer and refinement, or its problem.
fn look_up(
    (locator, refiner): (&Locator, &Refiner),
    frames: &[FrameIn],
    photo_opts: &PhotoOptions,
    opts: &TrackOptions,
) -> Result<Vec<Result<Looked, String>>, crate::search::LookupError> {
    let mut out = Vec::with_capacity(frames.len());
    for chunk in frames.chunks(opts.batch.max(1)) {
        let paths: Vec<&Path> = chunk.iter().map(|f| f.path.as_path()).collect();
        // The frames that framed, in order, and each frame's place among them or its problem.
        let mut good = Vec::new();
        let mut slots: Vec<Result<(), String>> = Vec::with_capacity(chunk.len());
        for (r, p) in open_photos(&paths).into_iter().zip(&paths) {
            let framed = r.map_err(|e| e.to_string()).and_then(|photo| {
                QueryPhoto::from_photo(photo, photo_opts).map_err(|e| FileError::new(p, e).to_string())
            });
            slots.push(framed.map(|photo| good.push(photo)));
        }
        let q = QueryBatch::encode(locator.encoder(), &good, opts.batch.max(1))?;
        let answers = q.answer(locator.searcher(), &vec![opts.lookup; q.len()])?;
        let mut looked = good.into_iter().zip(answers).map(|(photo, answer)| {
            let localisation = refiner.localise(photo.refine_view(), &answer, opts.refine);
            Looked {
                photo,
                answer,
                localisation,
            }
        });
        for slot in slots {
            out.push(slot.map(|()| looked.next().expect("one answer a framed frame")));
        }
    }
    Ok(out)
}

/// A track being followed, frame by frame: the filter, the previous frame's features, and the last time.
pub struct Tracker {
    filter: ParticleFilter,
    camera: crate::camera::Camera,
    /// The height a track starts from when its first fix gives none: the middle level's.
    default_height: f64,
    candidates: usize,
    /// The database's area (min x, min y, max x, max y, metres), where its manifest records it.
    area_m: Option<[f64; 4]>,
    prev: Option<(FrameFeatures, f64, [f64; 2])>,
    /// The previous frame's recorded heading, degrees.
    prev_heading: Option<f64>,
    last_time: Option<f64>,
}

/// A frame as looked up: the view refinement matched (the frame framed for the recipe camera), its
/// answer and its refinement.
pub struct LookedUp<'a> {
    pub view: &'a image::Rgb32FImage,
    pub answer: &'a Answer,
    pub localisation: &'a Localisation,
}

impl Tracker {
    /// A new track over the database of `manifest`.
    pub fn new(manifest: &crate::database::Manifest, opts: &TrackOptions) -> Tracker {
        Tracker {
            filter: ParticleFilter::new(opts.filter),
            camera: manifest.camera,
            default_height: manifest
                .levels
                .get(manifest.levels.len() / 2)
                .map_or(100.0, |l| l.centre_m),
            candidates: opts.candidates,
            area_m: manifest.area_bounds_m,
            prev: None,
            prev_heading: None,
            last_time: None,
        }
    }

    /// The track after the frame `image` taken at `time_s`, as looked up (or why it could not be).
    pub fn push(&mut self, image: &Path, time_s: f64, frame: Result<LookedUp, String>) -> TrackFrame {
        let mut problems = Vec::new();
        let dt = match self.last_time {
            Some(t) if time_s < t => {
                problems.push(format!(
                    "taken {:.3} s before the frame before it: out of time order",
                    t - time_s
                ));
                0.0
            }
            Some(t) => time_s - t,
            None => 0.0,
        };
        if dt > MAX_GAP_S {
            problems.push(format!("{dt:.1} s after the frame before it: a gap in the flight"));
        }
        self.last_time = Some(time_s.max(self.last_time.unwrap_or(time_s)));
        let mut turn_deg = None;
        let (absolute, motion, fixes) = match frame {
            Ok(l) => {
                let heading = recorded_heading(l.answer);
                let turn_recorded = heading.zip(self.prev_heading).map(|(b, a)| angle_diff(b, a));
                (turn_deg, self.prev_heading) = (turn_recorded, heading);
                // A frame its refinement found nothing to match in (water, cloud) measures no motion
                // either: what matches there is noise and the warp's edges.
                let textured = !matches!(l.localisation.reason, Some(Reason::NoTexture { .. }));
                let features = textured.then(|| FrameFeatures::of(l.view));
                let axis = l.answer.framing.as_ref().map_or([0.0; 2], |f| f.ground_ahead);
                let motion = self
                    .prev
                    .as_ref()
                    .zip(features.as_ref())
                    .filter(|_| dt <= MAX_GAP_S)
                    .and_then(|((p, mpp, before), cur)| {
                        motion::between(p, cur, *mpp).map(|m| Motion {
                            axis_before: *before,
                            axis_after: axis,
                            ..m
                        })
                    })
                    // A measured turn the recorded headings contradict is a false match.
                    .filter(|m| turn_recorded.is_none_or(|t| angle_diff(m.turn_deg, t).abs() <= MAX_TURN_MISMATCH_DEG));
                let mpp = self.camera.footprint_width(crate::units::Metres(1.0)).0 / l.view.width() as f64;
                self.prev = features.map(|f| (f, mpp, axis));
                let fixes = fixes_of(l.answer, l.localisation, self.candidates);
                let lz = l.localisation;
                let absolute = Absolute {
                    x: lz.x_m,
                    y: lz.y_m,
                    heading_deg: lz.heading.deg,
                    height_m: lz.height_m,
                    confidence: lz.confidence,
                    refined: lz.refined,
                    reason: lz.reason.as_ref().map(|r| r.to_string()),
                    fixes: fixes.clone(),
                };
                (Some(absolute), motion, fixes)
            }
            Err(e) => {
                problems.push(e);
                (self.prev, self.prev_heading) = (None, None);
                (None, None, Vec::new())
            }
        };
        let estimate = self
            .filter
            .step(dt, motion.as_ref(), &fixes, turn_deg, self.default_height);
        if estimate.fix == FixKind::None && fixes.is_empty() && problems.is_empty() {
            problems.push("no absolute fix yet to start the track".into());
        }
        if let Some(out) = self.area_m.and_then(|a| outside_m(a, estimate.x, estimate.y)) {
            problems.push(format!(
                "the track is {out:.0} m outside the database's area: the map cannot place it there"
            ));
        }
        TrackFrame {
            image: image.to_path_buf(),
            time_s,
            estimate,
            absolute,
            motion,
            problems,
        }
    }
}

/// The heading a frame's lookup took from what was recorded with it (its metadata, the CSV, or given),
/// not one estimated from its pixels.
fn recorded_heading(answer: &Answer) -> Option<f64> {
    use crate::heading::HeadingSource as S;
    matches!(answer.heading.source, S::Explicit | S::Xmp | S::Exif | S::Csv)
        .then_some(answer.heading.deg)
        .flatten()
}

/// How far (`x`, `y`) lies outside `area` (min x, min y, max x, max y), metres; `None` inside it or
/// when not placed.
fn outside_m([x0, y0, x1, y1]: [f64; 4], x: f64, y: f64) -> Option<f64> {
    let out = (x0 - x).max(x - x1).max(y0 - y).max(y - y1);
    (out > 0.0).then_some(out)
}

/// A measured turn farther than this from the recorded headings' is not used, degrees.
const MAX_TURN_MISMATCH_DEG: f64 = 20.0;

/// A longer wait between frames is a gap: the motion between them is not measured.
const MAX_GAP_S: f64 = 10.0;

/// Tracks `frames` (in time order): each frame looked up and refined, its motion from the frame before
/// measured, and both fused by the particle filter. A frame that cannot be read is said in its
/// `problems` and propagated over; the track goes on.
pub fn track(
    (locator, refiner): (&Locator, &Refiner),
    frames: &[FrameIn],
    photo_opts: &PhotoOptions,
    opts: &TrackOptions,
) -> Result<Vec<TrackFrame>, crate::search::LookupError> {
    let looked = look_up((locator, refiner), frames, photo_opts, opts)?;
    let mut tracker = Tracker::new(&locator.searcher().manifest, opts);
    Ok(frames
        .iter()
        .zip(looked)
        .map(|(f, l)| {
            let frame = l.as_ref().map_err(Clone::clone).map(|l| LookedUp {
                view: l.photo.refine_view(),
                answer: &l.answer,
                localisation: &l.localisation,
            });
            tracker.push(&f.path, f.time_s, frame)
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_track_off_the_area_is_measured_from_its_edge() {
        let area = [0.0, 0.0, 100.0, 50.0];
        assert_eq!(outside_m(area, 50.0, 25.0), None);
        assert_eq!(outside_m(area, 130.0, 25.0), Some(30.0));
        assert_eq!(outside_m(area, 50.0, -5.0), Some(5.0));
        assert_eq!(outside_m(area, f64::NAN, 0.0), None);
    }

    #[test]
    fn exif_times_count_seconds() {
        let a = exif_seconds("2026:06:01 10:00:00").unwrap();
        let b = exif_seconds("2026:06:02 10:00:01").unwrap();
        assert_eq!(b - a, 86_401.0);
        assert_eq!(exif_seconds("1970:01:01 00:00:00"), Some(0.0));
        assert!(exif_seconds("2026:13:01 10:00:00").is_none() && exif_seconds("soon").is_none());
    }
}
