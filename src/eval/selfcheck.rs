//! A database's self-check: photos simulated from its own imagery with synth-queries' renderer, looked up
//! and refined as `hevpr eval` does, choose the lookup that keeps two-stage search within a tolerance of
//! full search and fit the confidence calibration. The result joins the snapshot's manifest
//! (`self_check`), which every front end reads for its defaults.

use super::synth::{synth_queries, SynthOptions, QUERIES_CSV};
use super::{queries, DefaultLookup, EvalError, EvalOptions, HeadingMode, ModeReport, Report};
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

/// Three flight heights a level, at a sixth, a half and five sixths of its range, so photos fly between
/// the level centres as well as at them.
pub fn heights(m: &Manifest) -> Vec<Metres> {
    m.levels
        .iter()
        .flat_map(|l| [1.0, 3.0, 5.0].map(|s| Metres(l.min_m + (l.max_m - l.min_m) * s / 6.0)))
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

/// The default lookup `modes` choose: the fewest height hits whose R@1 within `threshold` (the first
/// heading mode's) lies within `tolerance_points` of full search's, else full search.
pub fn choose(modes: &[ModeReport], threshold: &str, tolerance_points: f64) -> LookupDefaults {
    let full_search = LookupDefaults {
        heights_top: LookupOptions::DEFAULT.heights_top,
        full: true,
    };
    let Some(first) = modes.first().map(|m| m.heading) else {
        return full_search;
    };
    let r1 = |m: &ModeReport| m.place_recall.get(threshold).and_then(|r| r.first().copied());
    let of_first = || modes.iter().filter(|m| m.heading == first);
    let Some(full) = of_first().find(|m| m.k.is_none()).and_then(r1) else {
        return full_search;
    };
    let mut two: Vec<(usize, f64)> = of_first().filter_map(|m| Some((m.k?, r1(m)?))).collect();
    two.sort_by_key(|t| t.0);
    two.iter()
        .find(|(_, r)| (full - r) * 100.0 <= tolerance_points + 1e-9)
        .map_or(full_search, |&(k, _)| LookupDefaults {
            heights_top: k,
            full: false,
        })
}

/// Runs the check of the live snapshot of `locator`'s database, simulating from `recipe`'s imagery, and
/// returns what it measured (not yet recorded: [`record`] does that).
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
        heights: heights(m),
        count: opts.spec.photos,
        width_px: PHOTO_WIDTH_PX,
        max_yaw: Degrees(180.0),
        jitter: 0.15,
        min_valid_fraction: recipe.tiles.min_valid_fraction,
        within: None,
        seed: opts.spec.seed,
        realism: opts.spec.realism.realism(),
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
    let two_stage: Vec<TwoStageCheck> = (report.modes.iter())
        .filter_map(|x| {
            Some(TwoStageCheck {
                heights_top: x.k?,
                recall_at_1: r1(x),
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
                m.snapshot, opts.spec.realism, opts.spec.seed, report.localisation.get("known").map_or(0, |l| l.refine)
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

/// Advice when the height stage is what fails: the check fell back to full search, or the top height
/// hit names the photo's level too seldom.
fn advice(lookup: LookupDefaults, height_level_near_at_1: f64, recipe: &Option<String>) -> Option<String> {
    if !lookup.full && height_level_near_at_1 >= HEIGHT_ADVICE_BELOW {
        return None;
    }
    let recipe = recipe.as_deref().unwrap_or("RECIPE");
    Some(format!(
        "the height stage names the photo's level (or the next) for {:.0}% of photos{}: train the branches on this imagery \
         (hevpr train {recipe} --out W.safetensors), then rebuild with them",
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
        "self-check: {} simulated photos ({} realism, seed {}): height R@1 within a level {:.1}%, full search R@1 within {:.0} m {:.1}%, {chosen} {:.1}% (the default lookup: the fewest height hits within {} points, else full search); refined {:.1}%, within 25 m {:.1}%; calibration {}; {:.1} s",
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
    use std::collections::BTreeMap;

    fn mode(k: Option<usize>, heading: HeadingMode, r1: f64) -> ModeReport {
        ModeReport {
            name: String::new(),
            k,
            heading,
            rotations: 1,
            heading_error_deg_mean: None,
            place_recall: BTreeMap::from([("100".to_string(), vec![r1, 1.0, 1.0, 1.0])]),
            memory_usage: 0.0,
            performance_ratio: BTreeMap::new(),
            levels_searched_mean: 0.0,
            fallbacks: 0,
            latency_ms: BTreeMap::new(),
        }
    }

    #[test]
    fn choose_takes_the_fewest_height_hits_within_the_tolerance_else_full_search() {
        let known = HeadingMode::Known;
        let modes = [
            mode(None, known, 0.90),
            mode(Some(1), known, 0.80),
            mode(Some(5), known, 0.885),
            mode(Some(3), known, 0.87),
            // The other heading mode does not count.
            mode(None, HeadingMode::Unknown, 0.5),
            mode(Some(1), HeadingMode::Unknown, 0.5),
        ];
        let pick = |tol| choose(&modes, "100", tol);
        assert_eq!(
            pick(2.0),
            LookupDefaults {
                heights_top: 5,
                full: false
            }
        );
        assert_eq!(
            pick(3.0),
            LookupDefaults {
                heights_top: 3,
                full: false
            }
        );
        assert_eq!(
            pick(10.0),
            LookupDefaults {
                heights_top: 1,
                full: false
            }
        );
        assert!(pick(1.0).full);
        assert!(choose(&modes, "200", 2.0).full, "an unmeasured threshold");
        assert!(choose(&[], "100", 2.0).full);
    }
}
