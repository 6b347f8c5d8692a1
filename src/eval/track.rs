//! Evaluation of tracks: a flight's per-frame answers beside its fused track, against the truth of its
//! flight CSV (`image, time_s, x, y, epsg`, optional `yaw_deg` and `dropout`, as `hevpr synth-flight`
//! writes): errors, the shares within 25 and 50 m, the heading error, the time to the first fix and the
//! frames needed to recover after each dropout.

use super::metrics::percentile;
use super::EvalError;
use crate::error::FileError;
use crate::track::filter::{angle_diff, FixKind};
use crate::track::TrackFrame;
use crate::units::Epsg;
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// After a dropout a track has recovered at its first frame within this many metres of the truth.
pub const RECOVERED_WITHIN_M: f64 = 25.0;

/// One frame's row of a flight CSV.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TruthRow {
    pub time_s: Option<f64>,
    /// Where the frame was taken, in the CSV's CRS (metres).
    pub xy: Option<(f64, f64)>,
    /// Its heading, degrees clockwise from north.
    pub yaw_deg: Option<f64>,
    /// Whether the frame is blank or unmatchable (water, cloud).
    pub dropout: bool,
}

/// A flight CSV: each frame's row by file name, and the CRS of its positions.
#[derive(Debug, Clone)]
pub struct FlightCsv {
    pub path: PathBuf,
    /// The file names in the CSV's order.
    pub images: Vec<String>,
    pub rows: HashMap<String, TruthRow>,
    pub epsg: Option<Epsg>,
}

/// Whether `path` is a flight CSV: a CSV whose header has `image` and `time_s`.
pub fn is_flight_csv(path: &Path) -> bool {
    csv::Reader::from_path(path)
        .and_then(|mut r| r.headers().cloned())
        .is_ok_and(|h| h.iter().any(|c| c.trim() == "image") && h.iter().any(|c| c.trim() == "time_s"))
}

impl FlightCsv {
    /// Reads `path`; errors name the file, the row and the column.
    pub fn read(path: &Path) -> Result<FlightCsv, EvalError> {
        let err = |what: String| EvalError::File(FileError::new(path, what));
        let mut r = csv::Reader::from_path(path).map_err(|e| err(e.to_string()))?;
        let head = r.headers().map_err(|e| err(e.to_string()))?.clone();
        let col = |n: &str| head.iter().position(|h| h.trim() == n);
        let image = col("image").ok_or_else(|| err("no image column".into()))?;
        let [t, x, y, epsg, yaw, drop] = ["time_s", "x", "y", "epsg", "yaw_deg", "dropout"].map(col);
        let mut out = FlightCsv {
            path: path.to_path_buf(),
            images: Vec::new(),
            rows: HashMap::new(),
            epsg: None,
        };
        for (i, row) in r.records().enumerate() {
            let row = row.map_err(|e| err(format!("row {}: {e}", i + 2)))?;
            let num = |c: Option<usize>, what: &str| -> Result<Option<f64>, EvalError> {
                match c.and_then(|c| row.get(c)).map(str::trim).filter(|v| !v.is_empty()) {
                    None => Ok(None),
                    Some(v) => v
                        .parse::<f64>()
                        .ok()
                        .filter(|v| v.is_finite())
                        .map(Some)
                        .ok_or_else(|| err(format!("row {}: {what}: {v:?} is not a number", i + 2))),
                }
            };
            if let Some(code) = num(epsg, "epsg")? {
                let code = Epsg(code as u32);
                if out.epsg.is_some_and(|e| e != code) {
                    return Err(err(format!(
                        "row {}: epsg: {code}, where earlier rows say {}",
                        i + 2,
                        out.epsg.unwrap_or(code)
                    )));
                }
                out.epsg = Some(code);
            }
            let name = row.get(image).unwrap_or_default().trim().to_string();
            let truth = TruthRow {
                time_s: num(t, "time_s")?,
                xy: num(x, "x")?.zip(num(y, "y")?),
                yaw_deg: num(yaw, "yaw_deg")?,
                dropout: num(drop, "dropout")?.is_some_and(|d| d != 0.0),
            };
            out.images.push(name.clone());
            out.rows.insert(name, truth);
        }
        Ok(out)
    }

    /// Each frame's time by file name, where the CSV gives it.
    pub fn times(&self) -> HashMap<String, f64> {
        (self.rows.iter())
            .filter_map(|(n, r)| Some((n.clone(), r.time_s?)))
            .collect()
    }

    /// Each frame's image, beside the CSV.
    pub fn frames(&self) -> Vec<PathBuf> {
        let dir = self.path.parent().unwrap_or(Path::new("."));
        self.images.iter().map(|n| dir.join(n)).collect()
    }

    /// The truth row of `frame`, by its file name.
    pub fn row(&self, frame: &Path) -> Option<&TruthRow> {
        self.rows.get(&frame.file_name()?.to_string_lossy().into_owned())
    }
}

/// Errors in metres (or degrees) of some frames: their mean, median, p95 (numpy's) and maximum.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Spread {
    pub count: usize,
    pub mean: f64,
    pub median: f64,
    pub p95: f64,
    pub max: f64,
}

impl Spread {
    pub fn of(v: &[f64]) -> Option<Spread> {
        Some(Spread {
            count: v.len(),
            mean: v.iter().sum::<f64>() / v.len() as f64,
            median: percentile(v, 50.0)?,
            p95: percentile(v, 95.0)?,
            max: v.iter().copied().fold(0.0, f64::max),
        })
    }
}

/// One side of the report: each frame's own answers, or the fused track.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Side {
    /// Frames with a truth that this side placed.
    pub placed: usize,
    pub error_m: Option<Spread>,
    /// Shares of the frames with a truth (placed or not) within 25 and 50 m.
    pub within_25m: f64,
    pub within_50m: f64,
    /// |heading - the truth's yaw|, degrees, over the placed frames with both.
    pub heading_error_deg: Option<Spread>,
    /// Seconds from the first frame to the first fix: the first refined answer, or the track's first
    /// estimate.
    pub first_fix_s: Option<f64>,
    /// Seconds to the first frame within 50 m.
    pub first_within_50m_s: Option<f64>,
}

/// One dropout of the flight, and how many frames after it each side needed to come within
/// [`RECOVERED_WITHIN_M`] (0: the first frame after it); `None`: it never did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Recovery {
    pub first_frame: usize,
    pub frames: usize,
    pub per_frame_after: Option<usize>,
    pub fused_after: Option<usize>,
}

/// A track scored against its flight's truth.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrackReport {
    pub frames: usize,
    pub with_truth: usize,
    pub per_frame: Side,
    pub fused: Side,
    pub recovered_within_m: f64,
    pub recoveries: Vec<Recovery>,
}

/// Each frame's (time, error in metres when placed, heading error in degrees when known) on one side.
type Column = Vec<(f64, Option<f64>, Option<f64>)>;

fn side(col: &Column, first_fix_s: Option<f64>) -> Side {
    let errors: Vec<f64> = col.iter().filter_map(|c| c.1).collect();
    let headings: Vec<f64> = col.iter().filter_map(|c| c.2).collect();
    let share = |m: f64| errors.iter().filter(|&&e| e <= m).count() as f64 / col.len().max(1) as f64;
    Side {
        placed: errors.len(),
        error_m: Spread::of(&errors),
        within_25m: share(25.0),
        within_50m: share(50.0),
        heading_error_deg: Spread::of(&headings),
        first_fix_s,
        first_within_50m_s: col.iter().find(|c| c.1.is_some_and(|e| e <= 50.0)).map(|c| c.0),
    }
}

/// Scores `frames` (a track, in time order) against `truth`.
pub fn score(frames: &[TrackFrame], truth: &FlightCsv) -> TrackReport {
    let (mut own, mut fused, mut dropout): (Column, Column, Vec<bool>) = Default::default();
    let (mut own_fix, mut fused_fix) = (None, None);
    for f in frames {
        let Some(row) = truth.row(&f.image) else { continue };
        let Some((x, y)) = row.xy else { continue };
        let heading_err = |h: Option<f64>| Some(angle_diff(h?, row.yaw_deg?).abs());
        let a = f.absolute.as_ref().filter(|a| a.x.is_finite());
        if a.is_some_and(|a| a.refined) {
            own_fix = own_fix.or(Some(f.time_s));
        }
        own.push((
            f.time_s,
            a.map(|a| (a.x - x).hypot(a.y - y)),
            heading_err(a.and_then(|a| a.heading_deg)),
        ));
        let e = &f.estimate;
        let placed = e.fix != FixKind::None && e.x.is_finite();
        if placed {
            fused_fix = fused_fix.or(Some(f.time_s));
        }
        fused.push((
            f.time_s,
            placed.then(|| (e.x - x).hypot(e.y - y)),
            heading_err(placed.then_some(e.heading_deg)),
        ));
        dropout.push(row.dropout);
    }
    let after =
        |col: &Column, from: usize| (col[from..].iter()).position(|c| c.1.is_some_and(|e| e <= RECOVERED_WITHIN_M));
    let mut recoveries = Vec::new();
    let mut i = 0;
    while i < dropout.len() {
        if !dropout[i] {
            i += 1;
            continue;
        }
        let start = i;
        while i < dropout.len() && dropout[i] {
            i += 1;
        }
        recoveries.push(Recovery {
            first_frame: start,
            frames: i - start,
            per_frame_after: after(&own, i),
            fused_after: after(&fused, i),
        });
    }
    TrackReport {
        frames: frames.len(),
        with_truth: own.len(),
        per_frame: side(&own, own_fix),
        fused: side(&fused, fused_fix),
        recovered_within_m: RECOVERED_WITHIN_M,
        recoveries,
    }
}

/// The report in a few lines: the per-frame answers beside the fused track, and the frames each dropout
/// took to recover.
pub fn summary(r: &TrackReport) -> String {
    let line = |s: &Side| {
        let e = s.error_m.map_or("none placed".into(), |e| {
            format!(
                "mean {:.1} m, median {:.1}, p95 {:.1}, max {:.1}",
                e.mean, e.median, e.p95, e.max
            )
        });
        let h = (s.heading_error_deg).map_or(String::new(), |h| {
            format!("; heading off {:.1} deg at the mean", h.mean)
        });
        format!(
            "{} placed, {e}; {:.1}% within 25 m, {:.1}% within 50 m{h}",
            s.placed,
            100.0 * s.within_25m,
            100.0 * s.within_50m
        )
    };
    let mut out = format!(
        "against the CSV's truth ({} frames):\n  per-frame answers: {}\n  fused track:       {}",
        r.with_truth,
        line(&r.per_frame),
        line(&r.fused)
    );
    if !r.recoveries.is_empty() {
        let n = |v: Option<usize>| v.map_or("never".into(), |v| v.to_string());
        let each: Vec<String> = (r.recoveries.iter())
            .map(|d| format!("{} (per-frame {})", n(d.fused_after), n(d.per_frame_after)))
            .collect();
        out.push_str(&format!(
            "\n  frames after each dropout until within {} m: {}",
            r.recovered_within_m,
            each.join(", ")
        ));
    }
    out
}

/// Each frame's truth from `csv` (by its file name), `None` where it has none.
pub fn truth_of(frames: &[TrackFrame], csv: Option<&FlightCsv>) -> Vec<Option<(f64, f64)>> {
    (frames.iter())
        .map(|f| csv.and_then(|c| c.row(&f.image)).and_then(|r| r.xy))
        .collect()
}

fn spread_cell(s: Option<Spread>, unit: &str) -> String {
    s.map_or("-".into(), |s| {
        format!("{:.1} / {:.1} / {:.1} / {:.1} {unit}", s.mean, s.median, s.p95, s.max)
    })
}

fn seconds(s: Option<f64>) -> String {
    s.map_or("never".into(), |s| format!("{s:.1} s"))
}

/// The report as Markdown: a table of both sides, then the dropouts.
pub fn markdown(r: &TrackReport, title: &str) -> String {
    let (a, b) = (&r.per_frame, &r.fused);
    let mut out = format!(
        "# {title}\n\n{} frames, {} with a truth.\n\n| | per-frame answers | fused track |\n|---|---|---|\n",
        r.frames, r.with_truth
    );
    let rows = [
        ("placed", a.placed.to_string(), b.placed.to_string()),
        (
            "error mean / median / p95 / max",
            spread_cell(a.error_m, "m"),
            spread_cell(b.error_m, "m"),
        ),
        (
            "within 25 m",
            format!("{:.1}%", 100.0 * a.within_25m),
            format!("{:.1}%", 100.0 * b.within_25m),
        ),
        (
            "within 50 m",
            format!("{:.1}%", 100.0 * a.within_50m),
            format!("{:.1}%", 100.0 * b.within_50m),
        ),
        (
            "heading error mean / median / p95 / max",
            spread_cell(a.heading_error_deg, "deg"),
            spread_cell(b.heading_error_deg, "deg"),
        ),
        ("time to the first fix", seconds(a.first_fix_s), seconds(b.first_fix_s)),
        (
            "time to the first frame within 50 m",
            seconds(a.first_within_50m_s),
            seconds(b.first_within_50m_s),
        ),
    ];
    for (k, x, y) in rows {
        out.push_str(&format!("| {k} | {x} | {y} |\n"));
    }
    if r.recoveries.is_empty() {
        out.push_str("\nThe flight CSV marks no dropouts.\n");
    } else {
        out.push_str(&format!(
            "\nFrames after each dropout until within {} m (0: the first frame after it):\n\n| dropout | frames | per-frame | fused |\n|---|---|---|---|\n",
            r.recovered_within_m
        ));
        let n = |v: Option<usize>| v.map_or("never".into(), |v| v.to_string());
        for d in &r.recoveries {
            out.push_str(&format!(
                "| from frame {} | {} | {} | {} |\n",
                d.first_frame,
                d.frames,
                n(d.per_frame_after),
                n(d.fused_after)
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::filter::Estimate;

    fn frame(name: &str, t: f64, own: f64, fused: f64) -> TrackFrame {
        TrackFrame {
            image: PathBuf::from(name),
            time_s: t,
            estimate: Estimate {
                x: fused,
                y: 0.0,
                heading_deg: 10.0,
                height_m: 200.0,
                error_radius_m: 10.0,
                fix: FixKind::Fused,
                used: None,
                rejected: 0,
                reinitialised: false,
            },
            absolute: Some(crate::track::Absolute {
                x: own,
                y: 0.0,
                heading_deg: None,
                height_m: 200.0,
                confidence: 1.0,
                refined: own < 100.0,
                reason: None,
                fixes: Vec::new(),
            }),
            motion: None,
            problems: Vec::new(),
        }
    }

    #[test]
    fn a_dropout_and_its_recovery_are_counted_on_each_side() {
        let dir = std::env::temp_dir().join(format!("hevpr-track-eval-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("flight.csv");
        let mut csv = String::from("image,time_s,x,y,epsg,yaw_deg,dropout\n");
        for i in 0..10 {
            csv.push_str(&format!("f{i}.jpg,{i},0,0,32618,0,{}\n", u8::from((3..6).contains(&i))));
        }
        std::fs::write(&p, csv).unwrap();
        let truth = FlightCsv::read(&p).unwrap();
        // Own answers 1 km off in the dropout and the frame after it; the track 60 m off in it, then back.
        let frames: Vec<TrackFrame> = (0..10)
            .map(|i| {
                let own = if (3..7).contains(&i) { 1000.0 } else { 2.0 };
                let fused = if (3..6).contains(&i) { 60.0 } else { 4.0 };
                frame(&format!("f{i}.jpg"), i as f64, own, fused)
            })
            .collect();
        let r = score(&frames, &truth);
        assert_eq!((r.frames, r.with_truth), (10, 10));
        assert_eq!(
            r.recoveries,
            vec![Recovery {
                first_frame: 3,
                frames: 3,
                per_frame_after: Some(1),
                fused_after: Some(0)
            }]
        );
        assert_eq!((r.per_frame.within_50m, r.fused.within_50m), (0.6, 0.7));
        assert_eq!(r.fused.error_m.unwrap().max, 60.0);
        assert_eq!(r.fused.heading_error_deg.unwrap().mean, 10.0);
        assert!(r.per_frame.heading_error_deg.is_none());
        assert_eq!((r.per_frame.first_fix_s, r.fused.first_fix_s), (Some(0.0), Some(0.0)));
        let md = markdown(&r, "t");
        assert!(md.contains("| from frame 3 | 3 | 1 | 0 |"), "{md}");
        std::fs::write(&p, "image,time_s,epsg\na.jpg,0,32618\nb.jpg,1,4326\n").unwrap();
        let e = FlightCsv::read(&p).unwrap_err().to_string();
        assert!(e.contains("flight.csv") && e.contains("row 3: epsg"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
