//! One evaluation, stage by stage: the queries encoded once per heading mode, the search modes and
//! their figures, the height figures, then the report. A localisation stage will be one more of the
//! same shape.

mod index_kinds;
use super::queries::Position;
use super::{
    angle_between, localisation, metrics, report, selfcheck, threshold_key, DefaultLookup, EvalError, EvalOptions,
    HeadingMode, HeightReport, ModeHits, ModeReport, Percentiles, QueryOutcome, QueryRecord, QuerySet, Report,
    SkippedQuery, Timing, HEIGHT_NS, HEIGHT_THRESHOLDS_M, RECALL_NS,
};
use crate::checksum::sha256_hex;
use crate::database::{Manifest, MANIFEST};
use crate::encoder::Encoder;
use crate::error::FileError;
use crate::heading::{Heading, HeadingSource};
use crate::imagery::transform_points;
use crate::localise::{Matcher, Refiner};
use crate::search::{HeightPrior, Locator, LookupOptions, Orientation, QueryBatch, QueryPhoto, Searcher};
use crate::units::Epsg;
use index_kinds::{index_label, search_other_indexes};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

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

/// A set of geotagged photos split into those inside the database's area and, skipped with the
/// reason, those whose GPS position lies outside it. Other sets are kept whole.
fn inside_area(set: &QuerySet, m: &Manifest) -> Result<(QuerySet, Vec<SkippedQuery>), EvalError> {
    let Some([x0, y0, x1, y1]) = m.area_bounds_m.filter(|_| set.format == super::QueryFormat::Photos) else {
        return Ok((set.clone(), Vec::new()));
    };
    let xy = ground_truth(set, Epsg(m.epsg))?;
    let (mut kept, mut outside) = (Vec::new(), Vec::new());
    for (q, (x, y)) in set.queries.iter().zip(xy) {
        if m.area_contains(x, y) {
            kept.push(q.clone());
        } else {
            outside.push(SkippedQuery {
                image: q.image.clone(),
                error: format!(
                    "its GPS position (x {x:.0}, y {y:.0} in EPSG:{}) lies outside the database's area ({x0:.0}, {y0:.0} to {x1:.0}, {y1:.0})",
                    m.epsg
                ),
            });
        }
    }
    Ok((
        QuerySet {
            queries: kept,
            ..set.clone()
        },
        outside,
    ))
}

/// The set's queries inside the database's area encoded, and the set of those kept; every query left
/// out (unreadable, unlabelled, outside the area, refused) is in the encoding's `skipped`, with why.
fn encode_set(
    encoder: &Encoder,
    m: &Manifest,
    set: &QuerySet,
    opts: &EvalOptions,
) -> Result<(Encoded, QuerySet), EvalError> {
    let (inside, outside) = inside_area(set, m)?;
    let mut e = encode(encoder, m.camera, &inside, opts)?;
    e.skipped.extend(outside);
    e.skipped.extend(set.skipped.iter().map(|(image, error)| SkippedQuery {
        image: image.clone(),
        error: error.clone(),
    }));
    let kept = QuerySet {
        queries: std::mem::take(&mut e.kept),
        ..inside
    };
    Ok((e, kept))
}

/// The readable queries encoded once per heading mode.
struct Encoded {
    headings: Vec<HeadingMode>,
    rotations: usize,
    /// By heading mode, every kept query's rows.
    batches: Vec<QueryBatch>,
    /// The queries whose images were read, in order.
    kept: Vec<QueryRecord>,
    skipped: Vec<SkippedQuery>,
    /// The kept queries' photos, for refinement.
    photos: Vec<image::Rgb32FImage>,
    read_s: f64,
    encode_s: f64,
}

/// The heading modes of a run: those asked for, else both when the set has headings, else unknown.
fn heading_modes(set: &QuerySet, opts: &EvalOptions) -> Vec<HeadingMode> {
    if !opts.headings.is_empty() {
        opts.headings.clone()
    } else if set.queries.iter().any(|q| q.yaw.is_some()) {
        vec![HeadingMode::Known, HeadingMode::Unknown]
    } else {
        vec![HeadingMode::Unknown]
    }
}

/// Reads the query images in batches (decoding in parallel) and encodes each once per heading mode.
/// Unreadable images are left out and listed, or stop the run with `fail_fast`.
fn encode(
    encoder: &Encoder,
    camera: crate::camera::Camera,
    set: &QuerySet,
    opts: &EvalOptions,
) -> Result<Encoded, EvalError> {
    let frame = crate::photo::FrameOptions {
        recipe: camera,
        reading: opts.photo,
    };
    let photo_opts = crate::search::PhotoOptions::new(frame, 1);
    let bar = crate::progress::bar(opts.progress, set.queries.len() as u64, "encoding queries");
    let batch = opts.batch_size.max(1);
    let headings = heading_modes(set, opts);
    let rotations = opts.rotations.max(1);
    let orient = |mode: HeadingMode, q: &QueryRecord| match (mode, q.yaw) {
        (HeadingMode::Known, Some(y)) => Orientation::Known(Heading::new(y, HeadingSource::Csv)),
        (HeadingMode::Known, None) => Orientation::Unknown { rotations: 1 },
        (HeadingMode::Unknown, _) => Orientation::Unknown { rotations },
    };
    let prior_of = |q: &QueryRecord| {
        let tolerance_m = opts.height_prior_m?;
        q.height.map(|h| HeightPrior {
            height_m: h.0,
            tolerance_m,
            source: "the query set's height".into(),
        })
    };
    let mut batches: Vec<QueryBatch> = headings
        .iter()
        .map(|_| QueryBatch::encode(encoder, &[], batch))
        .collect::<Result<_, _>>()?;
    let (mut read_s, mut encode_s) = (0.0, 0.0);
    let mut kept = Vec::new();
    let mut kept_photos = Vec::new();
    let mut skipped = Vec::new();
    for chunk in set.queries.chunks(batch) {
        let t = Instant::now();
        let paths: Vec<&Path> = chunk.iter().map(|q| q.image.as_path()).collect();
        let mut photos = Vec::new();
        for (q, r) in chunk.iter().zip(crate::photo::open_photos(&paths)) {
            let framed =
                r.and_then(|p| QueryPhoto::from_photo(p, &photo_opts).map_err(|e| FileError::new(&q.image, e)));
            match framed {
                Ok(p) => {
                    photos.push((q, p));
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
        for (mode, enc) in headings.iter().zip(&mut batches) {
            let oriented: Vec<QueryPhoto> = photos
                .iter()
                .map(|(q, p)| QueryPhoto {
                    image: p.image.clone(),
                    orientation: orient(*mode, q),
                    note: None,
                    framing: p.framing.clone(),
                    prior: prior_of(q),
                    refine: None,
                })
                .collect();
            enc.append(QueryBatch::encode(encoder, &oriented, batch)?);
        }
        encode_s += t.elapsed().as_secs_f64();
        kept_photos.extend(photos.into_iter().map(|(_, p)| p.refine.unwrap_or(p.image)));
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    if kept.is_empty() {
        return Err(FileError::new(&set.source, "no query image could be read").into());
    }
    Ok(Encoded {
        headings,
        rotations,
        batches,
        kept,
        skipped,
        photos: kept_photos,
        read_s,
        encode_s,
    })
}

/// Each point's distance to the nearest tile centre of any level, metres.
fn nearest_tiles(searcher: &Searcher, truth: &[(f64, f64)]) -> Result<Vec<f64>, EvalError> {
    let mut centres = Vec::new();
    for l in searcher.existing_levels() {
        let (lm, _) = searcher.level(l)?;
        centres.extend(lm.rows.iter().map(|r| (r.x, r.y)));
    }
    Ok(truth
        .par_iter()
        .map(|&(x, y)| {
            centres
                .iter()
                .map(|&(cx, cy)| (cx - x).hypot(cy - y))
                .fold(f64::INFINITY, f64::min)
        })
        .collect())
}

/// One search mode: full search or HE-VPR(K), in one heading mode.
struct Mode {
    name: String,
    k: Option<usize>,
    lookup: LookupOptions,
    /// Index of its heading mode.
    heading: usize,
}

/// Full search and HE-VPR(K) for each K, in each heading mode.
fn search_modes(e: &Encoded, ks: &[usize], prior: bool, label: &str) -> Vec<Mode> {
    let top = *RECALL_NS.iter().max().expect("non-empty");
    let mut modes = Vec::new();
    for (hi, &mode) in e.headings.iter().enumerate() {
        let suffix = match mode {
            HeadingMode::Unknown if e.headings.len() > 1 => format!(", heading unknown (R={}){label}", e.rotations),
            _ => label.to_string(),
        };
        let full = LookupOptions {
            heights_top: 1,
            top,
            full: true,
            use_prior: false,
        };
        modes.push(Mode {
            name: format!("full{suffix}"),
            k: None,
            lookup: full,
            heading: hi,
        });
        for &k in ks {
            modes.push(Mode {
                name: format!("HE-VPR({k}){suffix}"),
                k: Some(k),
                lookup: LookupOptions {
                    heights_top: k,
                    full: false,
                    ..full
                },
                heading: hi,
            });
        }
        for &k in ks.iter().filter(|_| prior) {
            modes.push(Mode {
                name: format!("HE-VPR({k}), height prior{suffix}"),
                k: Some(k),
                lookup: LookupOptions {
                    heights_top: k,
                    full: false,
                    use_prior: true,
                    ..full
                },
                heading: hi,
            });
        }
    }
    modes
}

/// What every mode's figures are measured against.
struct Truth<'a> {
    set: &'a QuerySet,
    /// Positions in the database's CRS, metres.
    xy: Vec<(f64, f64)>,
    /// Distance to the nearest tile, metres.
    nearest: Vec<f64>,
}

/// Full search's recall by heading mode and threshold, which each HE-VPR(K)'s ratio divides by.
type FullRecall = BTreeMap<String, Vec<f64>>;

/// Searches every query in one mode, records each query's hits in `outcomes` and returns the mode's
/// figures.
fn run_mode(
    mode: &Mode,
    e: &Encoded,
    (searcher, opts): (&Searcher, &EvalOptions),
    truth: &Truth,
    outcomes: &mut [QueryOutcome],
    full_recall: &mut FullRecall,
) -> Result<ModeReport, EvalError> {
    let n = truth.xy.len();
    let full_bytes = searcher.full_bytes() as f64;
    let mut stage: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    let (mut usage, mut levels_n, mut fallbacks, mut read) = (0.0, 0.0, 0, 0.0);
    let mut heading_errors = Vec::new();
    let answers = e.batches[mode.heading].answer_in_batches(searcher, mode.lookup, opts.batch_size.max(1))?;
    let prior = mode
        .lookup
        .use_prior
        .then(|| metrics::prior_report(&searcher.manifest, &answers, outcomes))
        .flatten();
    for (i, a) in answers.into_iter().enumerate() {
        let (x, y) = truth.xy[i];
        usage += a.bytes_searched as f64 / full_bytes;
        read += a.bytes_loaded as f64;
        levels_n += a.levels_searched.len() as f64;
        fallbacks += a.fallback as usize;
        let enc = a.times.encode_ms;
        for (s, v) in [
            ("encode", enc),
            ("height", a.times.height_ms),
            ("place", a.times.place_ms),
            ("total", enc + a.times.height_ms + a.times.place_ms),
        ] {
            stage.entry(s).or_default().push(v);
        }
        outcomes[i].modes.insert(mode.name.clone(), mode_hits(&a, (x, y)));
        if let (HeadingSource::Estimated, Some(est), Some(yaw)) =
            (a.heading.source, a.heading.deg, truth.set.queries[i].yaw)
        {
            heading_errors.push(angle_between(est, yaw.0));
        }
    }
    let distances: Vec<Vec<f64>> = outcomes
        .iter()
        .map(|o| o.modes[&mode.name].distances_m.clone())
        .collect();
    let mut place_recall = BTreeMap::new();
    let mut ratio = BTreeMap::new();
    for &t in &opts.thresholds_m {
        let pos: Vec<bool> = truth.nearest.iter().map(|&d| d <= t).collect();
        let r = metrics::place_recall(&distances, &pos, &RECALL_NS, t);
        let key = format!("{}/{}", mode.heading, threshold_key(t));
        if mode.k.is_none() {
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
    let heading = e.headings[mode.heading];
    Ok(ModeReport {
        name: mode.name.clone(),
        k: mode.k,
        heading,
        rotations: match heading {
            HeadingMode::Known => 1,
            HeadingMode::Unknown => e.rotations,
        },
        heading_error_deg_mean: (!heading_errors.is_empty())
            .then(|| heading_errors.iter().sum::<f64>() / heading_errors.len() as f64),
        place_recall,
        memory_usage: usage / n as f64,
        index: index_label(searcher),
        bytes_read_mean: read / n as f64,
        performance_ratio: ratio,
        levels_searched_mean: levels_n / n as f64,
        fallbacks,
        latency_ms,
        prior,
    })
}

/// The height figures: recall of the top height hits, their mean error and the confusion matrix of
/// true level against the top hit's.
fn height_report(m: &Manifest, height_hits: &[Vec<f64>], outcomes: &[QueryOutcome]) -> HeightReport {
    let truth_h: Vec<Option<f64>> = outcomes.iter().map(|o| o.height_m).collect();
    let mut recall = BTreeMap::new();
    for t in HEIGHT_THRESHOLDS_M {
        recall.insert(
            threshold_key(t),
            metrics::height_recall(height_hits, &truth_h, &HEIGHT_NS, t),
        );
    }
    let levels_m: Vec<f64> = m.levels.iter().map(|l| l.centre_m).collect();
    let mut confusion = vec![vec![0usize; m.levels.len()]; m.levels.len()];
    let mut outside_levels = 0;
    for o in outcomes {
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
    HeightReport {
        recall,
        mean_abs_error_m: metrics::height_mean_abs_error(height_hits, &truth_h),
        levels_m,
        confusion,
        outside_levels,
    }
}

/// One answer's hits as an outcome: tile ids, the distance of each hit's photo position from the truth
/// `xy`, the levels and bytes searched, the heading.
fn mode_hits(a: &crate::search::Answer, (x, y): (f64, f64)) -> ModeHits {
    ModeHits {
        tile_ids: a.hits.iter().map(|h| h.record.tile_id.clone()).collect(),
        distances_m: a
            .hits
            .iter()
            .map(|h| {
                let (px, py) = a.photo_position(h);
                (px - x).hypot(py - y)
            })
            .collect(),
        levels_searched: a.levels_searched.clone(),
        bytes_searched: a.bytes_searched,
        heading: a.heading,
    }
}

/// Each query's outcome before any mode has searched: its truth and its height hits.
fn blank_outcomes(truth: &Truth, height_hits: &[Vec<f64>]) -> Vec<QueryOutcome> {
    (truth.set.queries.iter().enumerate())
        .map(|(i, q)| QueryOutcome {
            image: q.image.clone(),
            x: truth.xy[i].0,
            y: truth.xy[i].1,
            height_m: q.height.map(|h| h.0),
            yaw_deg: q.yaw.map(|y| y.0),
            nearest_tile_m: truth.nearest[i],
            height_hits_m: height_hits[i].clone(),
            modes: BTreeMap::new(),
            localisation: BTreeMap::new(),
        })
        .collect()
}

/// Every search mode in turn (full search's recall first, which the HE-VPR(K) ratios divide by), each
/// query's hits recorded in `outcomes`, mode names ending in `label`. The two-stage default a database's
/// self-check chose is one of them.
fn search_every_mode(
    e: &Encoded,
    (searcher, opts): (&Searcher, &EvalOptions),
    truth: &Truth,
    outcomes: &mut [QueryOutcome],
    label: &str,
) -> Result<Vec<ModeReport>, EvalError> {
    let mut full_recall = FullRecall::new();
    let mut ks = opts.ks.clone();
    let own = LookupOptions::for_database(&searcher.manifest);
    let chose = searcher.manifest.self_check.is_some() && opts.lookup == DefaultLookup::Database;
    if chose && !own.full && !ks.contains(&own.heights_top) {
        ks.push(own.heights_top);
        ks.sort_unstable();
    }
    search_modes(e, &ks, opts.height_prior_m.is_some(), label)
        .iter()
        .map(|mode| run_mode(mode, e, (searcher, opts), truth, outcomes, &mut full_recall))
        .collect()
}

/// The default lookup and where it came from: the database's, or the one `modes` choose from the
/// queries' `outcomes`.
fn default_lookup(
    searcher: &Searcher,
    (modes, outcomes): (&[ModeReport], &[QueryOutcome]),
    opts: &EvalOptions,
) -> (LookupOptions, String) {
    match opts.lookup {
        DefaultLookup::Database => {
            let l = LookupOptions::for_database(&searcher.manifest);
            let source = match &searcher.manifest.self_check {
                Some(c) => format!("the database's self-check ({} photos, {} realism)", c.photos, c.realism),
                None => "hevpr's default (the database has no self-check)".to_string(),
            };
            (l, source)
        }
        DefaultLookup::Choose { tolerance_points } => {
            let threshold = opts.thresholds_m[0];
            let l = LookupOptions::of(selfcheck::choose(
                &selfcheck::gaps(modes, outcomes, threshold),
                tolerance_points,
            ));
            (l, format!("chosen by this run: the fewest height hits within {tolerance_points} points of full search's R@1 within {threshold} m at a 95% bound, else full search"))
        }
    }
}

/// The localisation stage: each heading mode's `lookup` refined, its figures by mode key, each query's
/// recorded in `outcomes`.
fn localise_modes(
    (searcher, refiner, opts): (&Searcher, (&Refiner, Matcher), &EvalOptions),
    lookup: LookupOptions,
    e: &Encoded,
    truth: &Truth,
    outcomes: &mut [QueryOutcome],
) -> Result<BTreeMap<String, localisation::ModeLocalisation>, EvalError> {
    let truths = localisation::Truths {
        photos: &e.photos,
        xy: &truth.xy,
        height_m: truth.set.queries.iter().map(|q| q.height.map(|h| h.0)).collect(),
        yaw_deg: truth.set.queries.iter().map(|q| q.yaw.map(|y| y.0)).collect(),
    };
    let mut located = BTreeMap::new();
    for (hi, &mode) in e.headings.iter().enumerate() {
        let batch = opts.batch_size.max(1);
        let (per_query, figures) = localisation::run(
            (searcher, refiner),
            &e.batches[hi],
            &truths,
            (lookup, opts.refine),
            batch,
        )?;
        let key = localisation::mode_key(mode).to_string();
        for (o, l) in outcomes.iter_mut().zip(per_query) {
            o.localisation.insert(key.clone(), l);
        }
        located.insert(key, figures);
    }
    Ok(located)
}

/// The report's record of the database: its path, snapshot, manifest checksum, area, levels and size.
fn database_json(searcher: &Searcher, height: &HeightReport) -> serde_json::Value {
    let m = &searcher.manifest;
    let manifest_sha256 = std::fs::read(searcher.db.join(MANIFEST))
        .map(|b| sha256_hex(&b))
        .unwrap_or_default();
    serde_json::json!({
        "path": searcher.db, "snapshot": m.snapshot, "manifest_sha256": manifest_sha256,
        "area": m.area, "epsg": m.epsg, "levels_m": height.levels_m,
        "tiles": m.levels.iter().map(|l| l.tiles).sum::<usize>(), "place_bytes": searcher.full_bytes(),
    })
}

/// The evaluation behind [`super::evaluate`], written into `dir`.
pub(super) fn run(
    locator: &Locator,
    set: &QuerySet,
    dir: &Path,
    opts: &EvalOptions,
    t_all: Instant,
) -> Result<Report, EvalError> {
    let (searcher, encoder) = (locator.searcher(), locator.encoder());
    let m = &searcher.manifest;
    if m.tiles() == 0 {
        let manifest = searcher.db.join(MANIFEST);
        return Err(FileError::new(&manifest, "holds no tiles: there is nothing to evaluate against").into());
    }
    let (e, set) = encode_set(encoder, m, set, opts)?;
    let set = &set;
    let n = set.queries.len();
    let xy = ground_truth(set, Epsg(m.epsg))?;
    let truth = Truth {
        set,
        nearest: nearest_tiles(searcher, &xy)?,
        xy,
    };

    let t_search = Instant::now();
    let max_h = *HEIGHT_NS.iter().max().expect("non-empty");
    // The descriptors written and the height figures: each query's first row in the first heading mode
    // (with a known heading, or as taken, that is its only row).
    let first_rows = e.batches[0].first_rows();
    let height_hits: Vec<Vec<f64>> = searcher
        .height_hits(&first_rows.height, n, max_h)
        .into_iter()
        .map(|hs| hs.into_iter().map(|h| m.levels[h.level].centre_m).collect())
        .collect();
    let mut outcomes = blank_outcomes(&truth, &height_hits);
    let mut modes = search_every_mode(&e, (searcher, opts), &truth, &mut outcomes, "")?;
    modes.extend(search_other_indexes(&e, (searcher, opts), &truth, &mut outcomes)?);
    let search_s = t_search.elapsed().as_secs_f64();
    let height = height_report(m, &height_hits, &outcomes);

    let t_refine = Instant::now();
    let refiner = Refiner::open(&searcher.db, m);
    let (mut lookup, lookup_source) = default_lookup(searcher, (&modes, &outcomes), opts);
    // The refined lookup is the database's own, comparable across runs with and without priors.
    lookup.use_prior = false;
    let matched = (&refiner, opts.matcher.with(encoder));
    let located = localise_modes((searcher, matched, opts), lookup, &e, &truth, &mut outcomes)?;
    let refine_s = t_refine.elapsed().as_secs_f64();

    let no_positive = opts
        .thresholds_m
        .iter()
        .map(|&t| (threshold_key(t), truth.nearest.iter().filter(|&&d| d > t).count()))
        .collect();
    let total_s = t_all.elapsed().as_secs_f64();
    let with_height = outcomes.iter().filter(|o| o.height_m.is_some()).count();
    let report = Report {
        hevpr_version: env!("CARGO_PKG_VERSION").into(),
        command: opts.command.clone(),
        database: database_json(searcher, &height),
        encoder: m.encoder.clone(),
        queries: serde_json::json!({
            "source": set.source, "format": set.format, "count": n, "precision": encoder.precision,
            "with_height": with_height, "labels": set.labels,
        }),
        thresholds_m: opts.thresholds_m.clone(),
        recall_ns: RECALL_NS.to_vec(),
        height_ns: HEIGHT_NS.to_vec(),
        height_thresholds_m: HEIGHT_THRESHOLDS_M.to_vec(),
        no_positive,
        height,
        modes,
        default_lookup: crate::database::LookupDefaults {
            heights_top: lookup.heights_top,
            full: lookup.full,
        },
        default_lookup_source: lookup_source,
        localisation: located,
        calibration: refiner.calibration().clone(),
        calibration_fit: localisation::fit_calibration(
            outcomes.iter().flat_map(|o| o.localisation.values()),
            format!(
                "fitted by hevpr eval on {} ({n} queries, every heading mode)",
                set.source.display()
            ),
        ),
        skipped: e.skipped,
        descriptors_heading: e.headings[0],
        timing: Timing {
            read_s: e.read_s,
            encode_s: e.encode_s,
            search_s,
            refine_s,
            total_s,
            queries_per_s: n as f64 / total_s,
        },
        per_query: outcomes,
    };
    report::write(dir, &report, searcher, encoder, set, &first_rows, opts)?;
    Ok(report)
}
