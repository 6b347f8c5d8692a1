//! `hevpr eval`: a labelled query set through full and two-stage search, scored with the paper's metrics
//! (MODEL-SPEC, "Evaluation conventions") into a report folder: report.json, report.md, PNG plots, a
//! picture grid of examples, and the query descriptors (descriptors.parquet) for independent checks.

pub mod metrics;
pub(crate) mod plots;
pub mod queries;
mod report;
pub mod synth;

pub use queries::{QueryFormat, QueryRecord, QuerySet};

use crate::checksum::sha256_hex;
use crate::database::{DatabaseError, EncoderEntry, MANIFEST};
use crate::encoder::preprocess;
use crate::error::FileError;
use crate::heading::{Heading, HeadingSource};
use crate::imagery::transform_points;
use crate::search::{Locator, LookupOptions, Orientation, QueryBatch, QueryPhoto};
use crate::units::Epsg;
use indicatif::{ProgressBar, ProgressStyle};
use queries::Position;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Place recall is reported at these N.
pub const RECALL_NS: [usize; 4] = [1, 5, 10, 20];
/// Height recall is reported at these N.
pub const HEIGHT_NS: [usize; 3] = [1, 5, 10];
/// Height recall thresholds in metres.
pub const HEIGHT_THRESHOLDS_M: [f64; 2] = [50.0, 100.0];

/// An evaluation problem, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Queries(#[from] queries::QueryError),
    #[error(transparent)]
    Database(#[from] DatabaseError),
    #[error(transparent)]
    Imagery(#[from] crate::imagery::ImageryError),
    #[error(transparent)]
    Tiles(#[from] crate::tiles::TilesError),
    #[error(transparent)]
    Encoder(#[from] crate::encoder::EncoderError),
    #[error(transparent)]
    Shard(#[from] crate::shards::ShardError),
    #[error(transparent)]
    File(#[from] FileError),
}

/// What to evaluate and how.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Place recall thresholds in metres.
    pub thresholds_m: Vec<f64>,
    /// K of the two-stage modes.
    pub ks: Vec<usize>,
    pub batch_size: usize,
    pub progress: bool,
    /// Example queries in the picture grid.
    pub examples: usize,
    /// The recipe the database was built from, to read tile pixels for the picture grid.
    pub recipe: Option<PathBuf>,
    /// The command line, recorded in the report.
    pub command: Vec<String>,
    /// Stop at the first query image that cannot be read, instead of leaving it out.
    pub fail_fast: bool,
    /// How headings are used, each a set of modes in the report; empty: `known` and `unknown` when the
    /// set carries headings, else `unknown`.
    pub headings: Vec<HeadingMode>,
    /// Rotations searched for a photo whose heading is unknown (1: as it is).
    pub rotations: usize,
}

/// How an evaluation uses the query set's headings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum HeadingMode {
    /// The set's heading turns each photo north-up (a photo without one is searched as it is).
    Known,
    /// Headings are ignored: each photo is searched at `rotations` rotations.
    Unknown,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            thresholds_m: vec![100.0, 200.0],
            ks: vec![1, 5, 10],
            batch_size: 16,
            progress: false,
            examples: 8,
            recipe: None,
            command: Vec::new(),
            fail_fast: false,
            headings: Vec::new(),
            rotations: 4,
        }
    }
}

/// p50 and p95 of a latency, in milliseconds.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p95: f64,
}

/// One search mode's results.
#[derive(Debug, Clone, Serialize)]
pub struct ModeReport {
    /// `full` or `HE-VPR(K)`, with `, heading unknown (R=N)` when both heading modes are reported.
    pub name: String,
    /// K of the height stage; None for full search.
    pub k: Option<usize>,
    /// How the headings were used.
    pub heading: HeadingMode,
    /// Rotations searched per photo whose heading was not used.
    pub rotations: usize,
    /// Mean angle between the estimated and the true heading, degrees, over queries with both.
    pub heading_error_deg_mean: Option<f64>,
    /// Recall at each of RECALL_NS, by threshold in metres.
    pub place_recall: BTreeMap<String, Vec<f64>>,
    /// Mean over queries of descriptor bytes searched over the full database's.
    pub memory_usage: f64,
    /// (R@1 + R@5 + R@10) over full search's, by threshold.
    pub performance_ratio: BTreeMap<String, Option<f64>>,
    pub levels_searched_mean: f64,
    /// Queries whose predicted levels were all absent, so every level was searched.
    pub fallbacks: usize,
    /// Per stage (encode, height, place, total); encode is a batch's time over its size.
    pub latency_ms: BTreeMap<String, Percentiles>,
}

/// Height estimation results.
#[derive(Debug, Clone, Serialize)]
pub struct HeightReport {
    /// Recall at each of HEIGHT_NS, by threshold in metres.
    pub recall: BTreeMap<String, Vec<f64>>,
    pub mean_abs_error_m: Option<f64>,
    /// Level centres (m) labelling the confusion matrix's rows (truth) and columns (top-1 height hit).
    pub levels_m: Vec<f64>,
    pub confusion: Vec<Vec<usize>>,
    /// Queries with a height outside every level, left out of the matrix.
    pub outside_levels: usize,
}

/// One query's outcome in one mode.
#[derive(Debug, Clone, Serialize)]
pub struct ModeHits {
    pub tile_ids: Vec<String>,
    pub distances_m: Vec<f64>,
    pub levels_searched: Vec<usize>,
    pub bytes_searched: u64,
    /// The heading searched with and its source.
    pub heading: Heading,
}

/// One query's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct QueryOutcome {
    pub image: PathBuf,
    /// Ground truth in the database's metric CRS (metres).
    pub x: f64,
    pub y: f64,
    pub height_m: Option<f64>,
    /// Heading of the photo's top edge, degrees clockwise from north, when the set records it.
    pub yaw_deg: Option<f64>,
    /// Distance to the nearest tile centre of any level, metres.
    pub nearest_tile_m: f64,
    /// Labels (level centre heights, m) of the top height hits.
    pub height_hits_m: Vec<f64>,
    /// By mode name.
    pub modes: BTreeMap<String, ModeHits>,
}

/// Timing of the whole run.
#[derive(Debug, Clone, Serialize)]
pub struct Timing {
    pub read_s: f64,
    pub encode_s: f64,
    pub search_s: f64,
    pub total_s: f64,
    pub queries_per_s: f64,
}

/// Everything `report.json` holds.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub hevpr_version: String,
    pub command: Vec<String>,
    pub database: serde_json::Value,
    pub encoder: EncoderEntry,
    pub queries: serde_json::Value,
    pub thresholds_m: Vec<f64>,
    pub recall_ns: Vec<usize>,
    pub height_ns: Vec<usize>,
    pub height_thresholds_m: Vec<f64>,
    /// Queries without any tile within each threshold, by threshold: left out of place recall.
    pub no_positive: BTreeMap<String, usize>,
    pub height: HeightReport,
    pub modes: Vec<ModeReport>,
    pub timing: Timing,
    /// Query images that could not be read, left out of every figure.
    pub skipped: Vec<SkippedQuery>,
    /// The heading mode whose descriptors descriptors.parquet holds (each query's first row: its only one
    /// unless that mode searched rotations, then rotation 0) and whose height hits the height figures count.
    pub descriptors_heading: HeadingMode,
    pub per_query: Vec<QueryOutcome>,
}

/// A query left out: its image and why.
#[derive(Debug, Clone, Serialize)]
pub struct SkippedQuery {
    pub image: PathBuf,
    pub error: String,
}

/// The angle between two headings, degrees in [0, 180].
fn angle_between(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

/// How report maps key a threshold in metres: `100`, `12.5`.
pub fn threshold_key(m: f64) -> String {
    format!("{m}")
}

/// Ground truth of every query in `epsg`, metres.
fn ground_truth(set: &QuerySet, epsg: Epsg) -> Result<Vec<(f64, f64)>, EvalError> {
    let mut out = vec![(0.0, 0.0); set.queries.len()];
    let mut by_crs: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
    for (i, q) in set.queries.iter().enumerate() {
        let from = match q.position {
            Position::LonLat { .. } => Epsg::WGS84,
            Position::Projected { epsg, .. } => epsg,
        };
        by_crs.entry(from.0).or_default().push(i);
    }
    for (from, idx) in by_crs {
        let pts: Vec<(f64, f64)> = idx
            .iter()
            .map(|&i| match set.queries[i].position {
                Position::LonLat { lon, lat } => (lon.0, lat.0),
                Position::Projected { x, y, .. } => (x.0, y.0),
            })
            .collect();
        for (&i, p) in idx.iter().zip(transform_points(Epsg(from), epsg, &pts, &set.source)?) {
            out[i] = p;
        }
    }
    Ok(out)
}

/// Runs the query set through every mode and writes the report folder `out`. Query images that cannot
/// be read are left out and listed in the report (or stop the run, with `fail_fast`).
pub fn evaluate(locator: &Locator, set: &QuerySet, out: &Path, opts: &EvalOptions) -> Result<Report, EvalError> {
    let t_all = Instant::now();
    let staged = crate::staging::Staged::begin(out, "report.json", "an evaluation report")?;
    let report = run(locator, set, &staged.dir, opts, t_all)?;
    staged.publish()?;
    Ok(report)
}

fn run(locator: &Locator, set: &QuerySet, dir: &Path, opts: &EvalOptions, t_all: Instant) -> Result<Report, EvalError> {
    let (searcher, encoder) = (locator.searcher(), locator.encoder());
    let m = &searcher.manifest;
    if m.tiles() == 0 {
        return Err(FileError::new(
            &searcher.db.join(MANIFEST),
            "holds no tiles: there is nothing to evaluate against",
        )
        .into());
    }
    // Encode in batches; decoding runs in parallel. Unreadable images are left out.
    let bar = if opts.progress {
        let b = ProgressBar::new(set.queries.len() as u64);
        b.set_style(
            ProgressStyle::with_template("encoding queries {bar:40} {pos}/{len} {per_sec} eta {eta}")
                .expect("template"),
        );
        b
    } else {
        ProgressBar::hidden()
    };
    let batch = opts.batch_size.max(1);
    let headings = if !opts.headings.is_empty() {
        opts.headings.clone()
    } else if set.queries.iter().any(|q| q.yaw.is_some()) {
        vec![HeadingMode::Known, HeadingMode::Unknown]
    } else {
        vec![HeadingMode::Unknown]
    };
    let rotations = opts.rotations.max(1);
    let orient = |mode: HeadingMode, q: &QueryRecord| match (mode, q.yaw) {
        (HeadingMode::Known, Some(y)) => Orientation::Known(Heading::new(y, HeadingSource::Csv)),
        (HeadingMode::Known, None) => Orientation::Unknown { rotations: 1 },
        (HeadingMode::Unknown, _) => Orientation::Unknown { rotations },
    };
    let mut encoded: Vec<QueryBatch> = headings
        .iter()
        .map(|_| QueryBatch::encode(encoder, &[], batch))
        .collect::<Result<_, _>>()?;
    let (mut read_s, mut encode_s) = (0.0, 0.0);
    let mut kept = Vec::new();
    let mut skipped = Vec::new();
    for chunk in set.queries.chunks(batch) {
        let t = Instant::now();
        let paths: Vec<&Path> = chunk.iter().map(|q| q.image.as_path()).collect();
        let mut photos = Vec::new();
        for (q, r) in chunk.iter().zip(preprocess::open_photos(&paths)) {
            match r {
                Ok(p) => {
                    photos.push((q, p.image));
                    kept.push(q.clone());
                }
                Err(e) if opts.fail_fast => return Err(e.into()),
                Err(e) => skipped.push(SkippedQuery {
                    image: q.image.clone(),
                    error: e.what,
                }),
            }
        }
        read_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        for (mode, enc) in headings.iter().zip(&mut encoded) {
            let oriented: Vec<QueryPhoto> = photos
                .iter()
                .map(|(q, image)| QueryPhoto {
                    image: image.clone(),
                    orientation: orient(*mode, q),
                    note: None,
                })
                .collect();
            enc.append(QueryBatch::encode(encoder, &oriented, batch)?);
        }
        encode_s += t.elapsed().as_secs_f64();
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    if kept.is_empty() {
        return Err(FileError::new(&set.source, "no query image could be read").into());
    }
    let set = &QuerySet {
        queries: kept,
        ..set.clone()
    };
    let n = set.queries.len();
    let truth = ground_truth(set, Epsg(m.epsg))?;

    // Every tile centre, for positives and distances.
    let levels = searcher.existing_levels();
    let mut centres = Vec::new();
    for &l in &levels {
        let (lm, _) = searcher.level(l)?;
        centres.extend(lm.rows.iter().map(|r| (r.x, r.y)));
    }
    let nearest: Vec<f64> = truth
        .par_iter()
        .map(|&(x, y)| {
            centres
                .iter()
                .map(|&(cx, cy)| (cx - x).hypot(cy - y))
                .fold(f64::INFINITY, f64::min)
        })
        .collect();

    let t_search = Instant::now();
    let label = |l: usize| m.levels[l].centre_m;
    let max_n = *RECALL_NS.iter().max().expect("non-empty");
    let max_h = *HEIGHT_NS.iter().max().expect("non-empty");
    // The descriptors written and the height figures: each query's first row in the first heading mode
    // (with a known heading, or as taken, that is its only row).
    let first_rows = encoded[0].first_rows();
    let height_hits: Vec<Vec<f64>> = searcher
        .height_hits(&first_rows.height, n, max_h)
        .into_iter()
        .map(|hs| hs.into_iter().map(|h| label(h.level)).collect())
        .collect();
    let mut modes: Vec<(String, Option<usize>, LookupOptions, usize)> = Vec::new();
    for (hi, &mode) in headings.iter().enumerate() {
        let suffix = match mode {
            HeadingMode::Unknown if headings.len() > 1 => format!(", heading unknown (R={rotations})"),
            _ => String::new(),
        };
        modes.push((
            format!("full{suffix}"),
            None,
            LookupOptions {
                heights_top: 1,
                top: max_n,
                full: true,
            },
            hi,
        ));
        for &k in &opts.ks {
            modes.push((
                format!("HE-VPR({k}){suffix}"),
                Some(k),
                LookupOptions {
                    heights_top: k,
                    top: max_n,
                    full: false,
                },
                hi,
            ));
        }
    }
    let full_bytes = searcher.full_bytes() as f64;
    let mut outcomes: Vec<QueryOutcome> = (0..n)
        .map(|i| QueryOutcome {
            image: set.queries[i].image.clone(),
            x: truth[i].0,
            y: truth[i].1,
            height_m: set.queries[i].height.map(|h| h.0),
            yaw_deg: set.queries[i].yaw.map(|y| y.0),
            nearest_tile_m: nearest[i],
            height_hits_m: height_hits[i].clone(),
            modes: BTreeMap::new(),
        })
        .collect();
    let mut mode_reports = Vec::new();
    let mut full_recall: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for (name, k, lookup, hi) in &modes {
        let mut stage: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
        let (mut usage, mut levels_n, mut fallbacks) = (0.0, 0.0, 0);
        let mut heading_errors = Vec::new();
        {
            for (i, a) in encoded[*hi]
                .answer_in_batches(searcher, *lookup, batch)?
                .into_iter()
                .enumerate()
            {
                let (x, y) = truth[i];
                usage += a.bytes_searched as f64 / full_bytes;
                levels_n += a.levels_searched.len() as f64;
                fallbacks += a.fallback as usize;
                let e = a.times.encode_ms;
                for (s, v) in [
                    ("encode", e),
                    ("height", a.times.height_ms),
                    ("place", a.times.place_ms),
                    ("total", e + a.times.height_ms + a.times.place_ms),
                ] {
                    stage.entry(s).or_default().push(v);
                }
                outcomes[i].modes.insert(
                    name.clone(),
                    ModeHits {
                        tile_ids: a.hits.iter().map(|h| h.record.tile_id.clone()).collect(),
                        distances_m: a.hits.iter().map(|h| (h.record.x - x).hypot(h.record.y - y)).collect(),
                        levels_searched: a.levels_searched.clone(),
                        bytes_searched: a.bytes_searched,
                        heading: a.heading,
                    },
                );
                if let (HeadingSource::Estimated, Some(est), Some(truth)) =
                    (a.heading.source, a.heading.deg, set.queries[i].yaw)
                {
                    heading_errors.push(angle_between(est, truth.0));
                }
            }
        }
        let distances: Vec<Vec<f64>> = outcomes.iter().map(|o| o.modes[name].distances_m.clone()).collect();
        let mut place_recall = BTreeMap::new();
        let mut ratio = BTreeMap::new();
        for &t in &opts.thresholds_m {
            let pos: Vec<bool> = nearest.iter().map(|&d| d <= t).collect();
            let r = metrics::place_recall(&distances, &pos, &RECALL_NS, t);
            let key = format!("{hi}/{}", threshold_key(t));
            if k.is_none() {
                full_recall.insert(key.clone(), r.clone());
            }
            ratio.insert(threshold_key(t), metrics::performance_ratio(&r, &full_recall[&key]));
            place_recall.insert(threshold_key(t), r);
        }
        let latency_ms = stage
            .into_iter()
            .map(|(s, v)| {
                let p = |q| metrics::percentile(&v, q).unwrap_or(0.0);
                (
                    s.to_string(),
                    Percentiles {
                        p50: p(50.0),
                        p95: p(95.0),
                    },
                )
            })
            .collect();
        mode_reports.push(ModeReport {
            name: name.clone(),
            k: *k,
            heading: headings[*hi],
            rotations: match headings[*hi] {
                HeadingMode::Known => 1,
                HeadingMode::Unknown => rotations,
            },
            heading_error_deg_mean: (!heading_errors.is_empty())
                .then(|| heading_errors.iter().sum::<f64>() / heading_errors.len() as f64),
            place_recall,
            memory_usage: usage / n as f64,
            performance_ratio: ratio,
            levels_searched_mean: levels_n / n as f64,
            fallbacks,
            latency_ms,
        });
    }
    let search_s = t_search.elapsed().as_secs_f64();

    // Height estimation.
    let truth_h: Vec<Option<f64>> = outcomes.iter().map(|o| o.height_m).collect();
    let mut recall = BTreeMap::new();
    for t in HEIGHT_THRESHOLDS_M {
        recall.insert(
            threshold_key(t),
            metrics::height_recall(&height_hits, &truth_h, &HEIGHT_NS, t),
        );
    }
    let levels_m: Vec<f64> = m.levels.iter().map(|l| l.centre_m).collect();
    let mut confusion = vec![vec![0usize; m.levels.len()]; m.levels.len()];
    let mut outside_levels = 0;
    for o in &outcomes {
        let (Some(h), Some(&top)) = (o.height_m, o.height_hits_m.first()) else {
            continue;
        };
        let true_level = m.levels.iter().position(|l| h >= l.min_m && h < l.max_m);
        let predicted = levels_m.iter().position(|&c| c == top);
        match (true_level, predicted) {
            (Some(t), Some(p)) => confusion[t][p] += 1,
            _ => outside_levels += 1,
        }
    }
    let no_positive = opts
        .thresholds_m
        .iter()
        .map(|&t| (threshold_key(t), nearest.iter().filter(|&&d| d > t).count()))
        .collect();

    let manifest_sha256 = std::fs::read(searcher.db.join(MANIFEST))
        .map(|b| sha256_hex(&b))
        .unwrap_or_default();
    let total_s = t_all.elapsed().as_secs_f64();
    let report = Report {
        hevpr_version: env!("CARGO_PKG_VERSION").into(),
        command: opts.command.clone(),
        database: serde_json::json!({
            "path": searcher.db, "snapshot": m.snapshot, "manifest_sha256": manifest_sha256,
            "area": m.area, "epsg": m.epsg, "levels_m": levels_m,
            "tiles": m.levels.iter().map(|l| l.tiles).sum::<usize>(), "place_bytes": searcher.full_bytes(),
        }),
        encoder: m.encoder.clone(),
        queries: serde_json::json!({
            "source": set.source, "format": set.format, "count": n, "precision": encoder.precision,
            "with_height": truth_h.iter().filter(|h| h.is_some()).count(),
        }),
        thresholds_m: opts.thresholds_m.clone(),
        recall_ns: RECALL_NS.to_vec(),
        height_ns: HEIGHT_NS.to_vec(),
        height_thresholds_m: HEIGHT_THRESHOLDS_M.to_vec(),
        no_positive,
        height: HeightReport {
            recall,
            mean_abs_error_m: metrics::height_mean_abs_error(&height_hits, &truth_h),
            levels_m,
            confusion,
            outside_levels,
        },
        modes: mode_reports,
        skipped,
        descriptors_heading: headings[0],
        timing: Timing {
            read_s,
            encode_s,
            search_s,
            total_s,
            queries_per_s: n as f64 / total_s,
        },
        per_query: outcomes,
    };
    report::write(dir, &report, searcher, encoder, set, &first_rows, opts)?;
    Ok(report)
}
