//! A database's self-check: photos simulated from its own imagery with synth-queries' renderer, looked up
//! and refined as `hevpr eval` does, choose the lookup that keeps two-stage search within a tolerance of
//! full search and fit the confidence calibration. The result joins the snapshot's manifest
//! (`self_check`), which every front end reads for its defaults.

use super::synth::{synth_queries, SynthOptions, QUERIES_CSV};
use super::{queries, DefaultLookup, EvalError, EvalOptions, HeadingMode, ModeReport, QueryOutcome, Report};
use crate::database::MANIFEST;
use crate::database::{LookupDefaults, Manifest, SelfCheckEntry, TwoStageCheck};
use crate::error::{AtPath, FileProblem};
use crate::recipe::{Recipe, SelfCheckSpec};
use crate::search::{Locator, LookupOptions};
use crate::units::{Degrees, Metres};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// How far below full search's R@1 (percentage points) the chosen lookup may be.
pub const TOLERANCE_POINTS: f64 = 2.0;
/// The numbers of height hits a check measures (those up to the height database's size).
pub const HEIGHT_HITS: [usize; 9] = [1, 2, 3, 5, 8, 12, 20, 30, 50];
/// Refined answers a calibration needs before it replaces the shipped one.
pub const MIN_CALIBRATION_ANSWERS: usize = 50;
/// Below this share of photos whose top height hit names their level or the next, the check advises
/// training.
pub const HEIGHT_ADVICE_BELOW: f64 = 0.5;
/// The photos' width in pixels, as synth-queries' default.
const PHOTO_WIDTH_PX: u32 = 400;
/// The folder inside the database a check works in, removed when it ends.
const WORK_DIR: &str = ".self-check";

/// What a check simulates.
#[derive(Debug, Clone, Copy)]
pub struct CheckOptions {
    pub spec: SelfCheckSpec,
    pub tolerance_points: f64,
    pub progress: bool,
}

impl CheckOptions {
    /// The recipe's `[self_check]`, at the shipped tolerance.
    pub fn of(recipe: &Recipe, progress: bool) -> CheckOptions {
        CheckOptions {
            spec: recipe.self_check,
            tolerance_points: TOLERANCE_POINTS,
            progress,
        }
    }
}

/// One flight height a photo, spread evenly over the levels' whole range (each at the middle of its
/// share), so that photos fly near the levels' edges, where the height stage confuses neighbours, as
/// often as at their centres.
pub fn heights(m: &Manifest, photos: usize) -> Vec<Metres> {
    let (Some(low), Some(high)) = (m.levels.first(), m.levels.last()) else {
        return Vec::new();
    };
    let (low, span) = (low.min_m, high.max_m - low.min_m);
    let n = photos.max(1);
    (0..n)
        .map(|j| Metres(low + span * (j as f64 + 0.5) / n as f64))
        .collect()
}

/// The place threshold: the larger of 100 m and the farthest a photo centre can lie from every tile of
/// its level ([`crate::tiles::grid_reach`] of the level's stride).
pub fn threshold_m(recipe: &Recipe, m: &Manifest) -> f64 {
    m.levels
        .iter()
        .map(|l| crate::tiles::grid_reach(recipe.stride(Metres(l.footprint_m))).0)
        .fold(100.0, f64::max)
}

/// How sure the choice must be that a lookup is within the tolerance: the one-sided 95% quantile of the
/// normal law, applied to the paired difference of R@1 on the same photos.
pub const CONFIDENCE_Z: f64 = 1.6449;

/// A two-stage lookup's R@1 against full search's on the same photos, percentage points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gap {
    pub heights_top: usize,
    /// Full search's R@1 minus this lookup's.
    pub points: f64,
    /// Its one-sided 95% upper bound: the gap plus [`CONFIDENCE_Z`] standard errors of the paired
    /// difference, the variance counting one more discordant photo each way (so that no discordance on
    /// few photos is not taken as a certainty).
    pub bound_points: f64,
}

/// The gap of every HE-VPR(K) of the first heading mode to that mode's full search, over the photos
/// with a tile within `threshold_m` (those place recall counts); empty without a full search.
pub fn gaps(modes: &[ModeReport], outcomes: &[QueryOutcome], threshold_m: f64) -> Vec<Gap> {
    let Some(first) = modes.first().map(|m| m.heading) else {
        return Vec::new();
    };
    let of_first = || modes.iter().filter(|m| m.heading == first);
    let Some(full) = of_first().find(|m| m.k.is_none()) else {
        return Vec::new();
    };
    let counted: Vec<&QueryOutcome> = outcomes.iter().filter(|o| o.nearest_tile_m <= threshold_m).collect();
    let hit = |o: &QueryOutcome, name: &str| {
        (o.modes.get(name))
            .and_then(|h| h.distances_m.first())
            .is_some_and(|&d| d <= threshold_m) as i32
    };
    let mut out: Vec<Gap> = of_first()
        .filter_map(|m| {
            let d: Vec<f64> = counted
                .iter()
                .map(|o| (hit(o, &full.name) - hit(o, &m.name)) as f64)
                .collect();
            let n = d.len().max(1) as f64;
            let mean = d.iter().sum::<f64>() / n;
            let discordant = d.iter().map(|v| v * v).sum::<f64>() + 2.0;
            let var = (discordant / n - mean * mean).max(0.0);
            Some(Gap {
                heights_top: m.k?,
                points: 100.0 * mean,
                bound_points: 100.0 * (mean + CONFIDENCE_Z * (var / n).sqrt()),
            })
        })
        .collect();
    out.sort_by_key(|g| g.heights_top);
    out
}

/// The default lookup `gaps` choose: the fewest height hits whose gap to full search's R@1 is within
/// `tolerance_points` at its upper bound, else full search.
pub fn choose(gaps: &[Gap], tolerance_points: f64) -> LookupDefaults {
    gaps.iter()
        .filter(|g| g.bound_points <= tolerance_points + 1e-9)
        .min_by_key(|g| g.heights_top)
        .map_or(
            LookupDefaults {
                heights_top: LookupOptions::DEFAULT.heights_top,
                full: true,
            },
            |g| LookupDefaults {
                heights_top: g.heights_top,
                full: false,
            },
        )
}

/// Runs the check of the live snapshot of `locator`'s database, simulating from `recipe`'s imagery, and
/// returns what it measured (not yet recorded: `database::snapshots::record_check` does that).
pub fn run(recipe: &Recipe, locator: &Locator, opts: &CheckOptions) -> Result<SelfCheckEntry, EvalError> {
    let t = Instant::now();
    let searcher = locator.searcher();
    let m = &searcher.manifest;
    let work = searcher.db.join(WORK_DIR);
    let _ = std::fs::remove_dir_all(&work);
    std::fs::create_dir_all(&work).at(&work)?;
    let result = measure(recipe, locator, opts, &work);
    let _ = std::fs::remove_dir_all(&work);
    let (report, threshold) = result?;
    Ok(entry(m, &report, opts, threshold, t.elapsed().as_secs_f64()))
}

/// Simulates the photos into `work` and evaluates them: the report and the place threshold.
fn measure(recipe: &Recipe, locator: &Locator, opts: &CheckOptions, work: &Path) -> Result<(Report, f64), EvalError> {
    let m = &locator.searcher().manifest;
    let photos = work.join("photos");
    let synth = SynthOptions {
        heights: heights(m, opts.spec.photos),
        count: opts.spec.photos,
        width_px: PHOTO_WIDTH_PX,
        max_yaw: Degrees(180.0),
        jitter: 0.15,
        min_valid_fraction: recipe.tiles.min_valid_fraction,
        within: None,
        seed: opts.spec.seed,
        realism: opts.spec.realism.realism(),
        camera: None,
    };
    synth_queries(recipe, None, &photos, &synth)?;
    let set = queries::read(&photos.join(QUERIES_CSV), queries::QueryFormat::Csv, None)?;
    let samples = m.height_shard().map_or(0, |h| h.rows);
    let threshold = threshold_m(recipe, m);
    let eval = EvalOptions {
        thresholds_m: vec![threshold],
        ks: HEIGHT_HITS.into_iter().filter(|&k| k <= samples.max(1)).collect(),
        progress: opts.progress,
        examples: 0,
        headings: vec![HeadingMode::Known],
        lookup: DefaultLookup::Choose {
            tolerance_points: opts.tolerance_points,
        },
        ..EvalOptions::default()
    };
    let report = super::evaluate(locator, &set, &work.join("report"), &eval)?;
    Ok((report, threshold))
}

/// The manifest's record of `report`.
fn entry(m: &Manifest, report: &Report, opts: &CheckOptions, threshold: f64, seconds: f64) -> SelfCheckEntry {
    let key = super::threshold_key(threshold);
    let r1 = |mode: &ModeReport| mode.place_recall[&key][0];
    let full = report.modes.iter().find(|x| x.k.is_none()).map_or(0.0, r1);
    let gaps = gaps(&report.modes, &report.per_query, threshold);
    let two_stage: Vec<TwoStageCheck> = (report.modes.iter())
        .filter_map(|x| {
            let k = x.k?;
            Some(TwoStageCheck {
                heights_top: k,
                recall_at_1: r1(x),
                gap_bound_points: gaps.iter().find(|g| g.heights_top == k)?.bound_points,
                memory_usage: x.memory_usage,
            })
        })
        .collect();
    let confusion = &report.height.confusion;
    let counted: usize = confusion.iter().flatten().sum();
    let near: usize = (confusion.iter().enumerate())
        .flat_map(|(i, row)| row.iter().enumerate().filter(move |(j, _)| i.abs_diff(*j) <= 1))
        .map(|(_, n)| n)
        .sum();
    let height_level_near_at_1 = near as f64 / counted.max(1) as f64;
    let known = report.localisation.get("known");
    let refined_n = report
        .per_query
        .iter()
        .filter(|q| q.localisation.values().any(|l| l.model.is_some()));
    let photos = report.per_query.len();
    let calibration = (refined_n.count() >= MIN_CALIBRATION_ANSWERS)
        .then(|| report.calibration_fit.clone())
        .flatten()
        .map(|c| crate::database::Calibration {
            provenance: format!(
                "fitted by the self-check of snapshot {} on {photos} photos simulated from its own imagery ({} realism, seed {}, heading known, K = {})",
                m.snapshot, opts.spec.realism, opts.spec.seed, known.map_or(0, |l| l.refine)
            ),
            ..c
        });
    let lookup = report.default_lookup;
    SelfCheckEntry {
        created_by: format!("hevpr {}", env!("CARGO_PKG_VERSION")),
        photos,
        seed: opts.spec.seed,
        realism: opts.spec.realism,
        threshold_m: threshold,
        height_level_near_at_1,
        full_recall_at_1: full,
        advice: advice(lookup, height_level_near_at_1, &m.recipe_path),
        two_stage,
        tolerance_points: opts.tolerance_points,
        lookup,
        refined: known.map_or(0.0, |l| l.refined.refined_fraction),
        within_25_m: known.map_or(0.0, |l| l.refined.within_m.get("25").copied().unwrap_or(0.0)),
        calibration,
        seconds,
    }
}

/// Advice when the height stage is what fails: its top hit names the photo's level (or the next) too
/// seldom. (Full search chosen over a working height stage is a bound too wide to certify a two-stage
/// lookup, not a failure: more photos narrow it.)
fn advice(lookup: LookupDefaults, height_level_near_at_1: f64, recipe: &Option<String>) -> Option<String> {
    if height_level_near_at_1 >= HEIGHT_ADVICE_BELOW {
        return None;
    }
    let recipe = recipe.as_deref().unwrap_or("RECIPE");
    Some(format!(
        "the height stage names the photo's level (or the next) for {:.0}% of photos{}: train the branches on this imagery \
         (hevpr train {recipe}), then rebuild with them",
        height_level_near_at_1 * 100.0,
        if lookup.full {
            ", and no number of height hits comes within the tolerance of full search, so lookups search every level"
        } else {
            ""
        }
    ))
}

/// The recipe a database's check simulates from: the one it was built from, at the path it was read
/// from (its imagery paths resolve against it).
pub fn stored_recipe(db: &Path, m: &Manifest) -> Result<Recipe, EvalError> {
    let path = m.recipe_path.as_ref().map_or_else(|| db.join(MANIFEST), PathBuf::from);
    Recipe::parse(&path, &m.recipe).map_err(|e| EvalError::file(&path, format!("the stored recipe: {e}")))
}

/// One line saying what a check measured and chose.
pub fn summary(c: &SelfCheckEntry) -> String {
    let chosen = if c.lookup.full {
        "full search".to_string()
    } else {
        format!("HE-VPR({})", c.lookup.heights_top)
    };
    let at_chosen = (c.two_stage.iter())
        .find(|t| !c.lookup.full && t.heights_top == c.lookup.heights_top)
        .map_or(c.full_recall_at_1, |t| t.recall_at_1);
    format!(
        "self-check: {} simulated photos ({} realism, seed {}): height R@1 within a level {:.1}%, full search R@1 within {:.0} m {:.1}%, {chosen} {:.1}% (the default lookup: the fewest height hits within {} points of full search at a 95% bound, else full search); refined {:.1}%, within 25 m {:.1}%; calibration {}; {:.1} s",
        c.photos,
        c.realism,
        c.seed,
        c.height_level_near_at_1 * 100.0,
        c.threshold_m,
        c.full_recall_at_1 * 100.0,
        at_chosen * 100.0,
        c.tolerance_points,
        c.refined * 100.0,
        c.within_25_m * 100.0,
        if c.calibration.is_some() { "fitted" } else { "the shipped one (too few refined)" },
        c.seconds
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gap(k: usize, bound_points: f64) -> Gap {
        Gap {
            heights_top: k,
            points: bound_points - 1.0,
            bound_points,
        }
    }

    #[test]
    fn choose_takes_the_fewest_height_hits_within_the_tolerance_else_full_search() {
        let gaps = [gap(1, 9.0), gap(3, 2.5), gap(5, 1.5), gap(8, 0.5)];
        let two = |k| LookupDefaults {
            heights_top: k,
            full: false,
        };
        assert_eq!(choose(&gaps, 2.0), two(5));
        assert_eq!(choose(&gaps, 3.0), two(3));
        assert_eq!(choose(&gaps, 10.0), two(1));
        assert!(choose(&gaps, 0.1).full);
        assert!(choose(&[], 2.0).full);
    }

    #[test]
    fn a_gap_is_bounded_by_its_paired_standard_error() {
        use super::super::{ModeHits, Percentiles};
        use std::collections::BTreeMap;
        let mode = |name: &str, k| ModeReport {
            name: name.into(),
            k,
            heading: HeadingMode::Known,
            rotations: 1,
            heading_error_deg_mean: None,
            place_recall: BTreeMap::new(),
            memory_usage: 0.0,
            index: "exact".into(),
            bytes_read_mean: 0.0,
            performance_ratio: BTreeMap::new(),
            levels_searched_mean: 0.0,
            fallbacks: 0,
            latency_ms: BTreeMap::from([("total".into(), Percentiles { p50: 0.0, p95: 0.0 })]),
            prior: None,
        };
        let hits = |d: f64| ModeHits {
            tile_ids: vec![],
            distances_m: vec![d],
            levels_searched: vec![],
            bytes_searched: 0,
            heading: crate::heading::Heading::NONE,
        };
        // 100 photos: full search finds 90, HE-VPR(2) the same 90 but for 4 of them and 2 others.
        let outcomes: Vec<QueryOutcome> = (0..101)
            .map(|i| {
                let full = if i < 90 { 10.0 } else { 500.0 };
                let two = if (4..92).contains(&i) { 10.0 } else { 500.0 };
                QueryOutcome {
                    image: "q.jpg".into(),
                    x: 0.0,
                    y: 0.0,
                    height_m: None,
                    yaw_deg: None,
                    // The last photo has no tile within the threshold and is not counted.
                    nearest_tile_m: if i == 100 { 300.0 } else { 10.0 },
                    height_hits_m: vec![],
                    modes: BTreeMap::from([("full".into(), hits(full)), ("two".into(), hits(two))]),
                    localisation: BTreeMap::new(),
                }
            })
            .collect();
        let g = gaps(&[mode("full", None), mode("two", Some(2))], &outcomes, 100.0);
        assert_eq!(g.len(), 1);
        // d is +1 for 4 photos and -1 for 2: mean 0.02; the variance counts 8 discordant photos.
        assert!((g[0].points - 2.0).abs() < 1e-9, "{g:?}");
        let se = ((0.08f64 - 0.0004) / 100.0).sqrt();
        assert!(
            (g[0].bound_points - 100.0 * (0.02 + CONFIDENCE_Z * se)).abs() < 1e-9,
            "{g:?}"
        );
        assert!(
            gaps(&[mode("two", Some(2))], &outcomes, 100.0).is_empty(),
            "no full search"
        );
    }
}
