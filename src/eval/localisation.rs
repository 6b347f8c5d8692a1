//! The localisation stage of an evaluation: each query's default lookup refined against the map, in each
//! heading mode, its position, heading and height errors beside those of the retrieval-only answer (the
//! top tile's centre, the searched heading, the tile's level), and the confidence's calibration.

use super::{angle_between, metrics, HeadingMode, Percentiles};
use crate::localise::{calibration, Calibration, Localisation, Matcher, Reason, Refiner};
use crate::search::{Answer, LookupOptions, QueryBatch, Searcher};
use image::Rgb32FImage;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;

/// Distances the report counts answers within, metres.
pub const WITHIN_M: [f64; 4] = [5.0, 10.0, 25.0, 50.0];
/// The confidence above which answers are taken as sure.
pub const SURE: f64 = 0.9;

/// One query's localisation in one heading mode: the refined answer and the retrieval-only one.
#[derive(Debug, Clone, Serialize)]
pub struct LocalisationOutcome {
    pub refined: AnswerErrors,
    pub retrieval_only: AnswerErrors,
    /// Why the answer was not refined.
    pub reason: Option<String>,
    pub reason_kind: Option<Reason>,
    pub inliers: usize,
    pub matches: usize,
    pub model: Option<crate::localise::fit::Model>,
    pub rms_px: Option<f64>,
    /// The retrieval rank of the candidate the answer came from.
    pub rank: usize,
    /// The photo's ground footprint as refined (the top tile's square when not refined): its corners
    /// in the database's CRS, metres.
    pub footprint: Vec<[f64; 2]>,
    pub refine_ms: f64,
    /// Refinement time by stage, summed over candidates.
    pub refine_stages_ms: crate::localise::RefineTimes,
}

/// An answer's position and how far it is from the truth.
#[derive(Debug, Clone, Serialize)]
pub struct AnswerErrors {
    pub x: f64,
    pub y: f64,
    pub error_m: f64,
    pub heading_deg: Option<f64>,
    pub heading_error_deg: Option<f64>,
    pub height_m: f64,
    /// |estimate - truth| / truth.
    pub height_error_fraction: Option<f64>,
    pub confidence: f64,
    /// Whether this answer was refined (always false for the retrieval-only one).
    pub refined: bool,
}

/// Summary figures of one kind of answer in one heading mode.
#[derive(Debug, Clone, Serialize)]
pub struct Figures {
    pub error_m: Spread,
    /// Fractions of all queries within each distance, keyed `"5"`, `"10"`, `"25"`, `"50"`.
    pub within_m: BTreeMap<String, f64>,
    pub heading_error_deg: Option<Quantiles>,
    pub height_error_fraction: Option<Median>,
    pub confidence: ConfidenceFigures,
    /// The share of queries refined.
    pub refined_fraction: f64,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct Spread {
    pub median: f64,
    pub mean: f64,
    pub p90: f64,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct Quantiles {
    pub median: f64,
    pub p90: f64,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct Median {
    pub median: f64,
}

/// How well the confidence (the probability of lying within 25 m) is calibrated.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ConfidenceFigures {
    /// Of the answers with confidence >= 0.9, the share within 25 m (None when there are none).
    #[serde(rename = "precision_at_0.9")]
    pub precision_at_sure: Option<f64>,
    /// The share of all answers with confidence >= 0.9.
    #[serde(rename = "coverage_at_0.9")]
    pub coverage_at_sure: f64,
    /// Expected calibration error, ten bins.
    pub ece: f64,
}

/// One heading mode's localisation figures.
#[derive(Debug, Clone, Serialize)]
pub struct ModeLocalisation {
    /// The lookup refined: its height hits (or full search) and place hits.
    pub heights_top: usize,
    pub full: bool,
    pub top: usize,
    /// Candidates refined (K).
    pub refine: usize,
    /// How photos were matched with the map: `sift` or `dinov2`.
    pub matcher: &'static str,
    pub refined: Figures,
    pub retrieval_only: Figures,
    /// Refinement time per query, milliseconds.
    pub refine_ms: Percentiles,
    /// Unrefined answers by reason.
    pub reasons: BTreeMap<String, usize>,
}

/// What the stage needs of each query: its photo, truth position, height and heading.
pub struct Truths<'a> {
    pub photos: &'a [Rgb32FImage],
    pub xy: &'a [(f64, f64)],
    pub height_m: Vec<Option<f64>>,
    pub yaw_deg: Vec<Option<f64>>,
}

/// Refines every query's answer of `lookup` in one heading mode; per query outcomes and the mode's
/// figures.
pub fn run(
    (searcher, (refiner, matcher)): (&Searcher, (&Refiner, Matcher)),
    batch: &QueryBatch,
    truths: &Truths,
    (lookup, k): (LookupOptions, usize),
    batch_size: usize,
) -> Result<(Vec<LocalisationOutcome>, ModeLocalisation), crate::database::DatabaseError> {
    let answers: Vec<Answer> = batch.answer_in_batches(searcher, lookup, batch_size)?;
    // Queries one after another, each refining its candidates in parallel: the per-query time is a
    // lookup's, as a user sees it.
    let located: Vec<Localisation> = answers
        .iter()
        .enumerate()
        .map(|(i, a)| refiner.localise_with(&truths.photos[i], a, k, matcher))
        .collect();
    let outcomes: Vec<LocalisationOutcome> = (0..answers.len())
        .into_par_iter()
        .map(|i| {
            let l = &located[i];
            let plain = refiner.localise(&truths.photos[i], &answers[i], 0);
            LocalisationOutcome {
                refined: errors(l, truths, i),
                retrieval_only: errors(&plain, truths, i),
                reason: l.reason.as_ref().map(|r| r.to_string()),
                reason_kind: l.reason.clone(),
                inliers: l.inliers,
                matches: l.matches,
                model: l.model,
                rms_px: l.rms_px,
                rank: l.rank,
                footprint: l.footprint.clone(),
                refine_ms: l.times.total,
                refine_stages_ms: l.times,
            }
        })
        .collect();
    let refine_times: Vec<f64> = outcomes.iter().map(|o| o.refine_ms).collect();
    let mut reasons = BTreeMap::new();
    for o in &outcomes {
        if let Some(r) = &o.reason_kind {
            *reasons.entry(r.kind().to_string()).or_insert(0) += 1;
        }
    }
    let p = |q| metrics::percentile(&refine_times, q).unwrap_or(0.0);
    let mode = ModeLocalisation {
        heights_top: lookup.heights_top,
        full: lookup.full,
        top: lookup.top,
        refine: k,
        matcher: matcher.name(),
        refined: figures(outcomes.iter().map(|o| &o.refined)),
        retrieval_only: figures(outcomes.iter().map(|o| &o.retrieval_only)),
        refine_ms: Percentiles {
            p50: p(50.0),
            p95: p(95.0),
        },
        reasons,
    };
    Ok((outcomes, mode))
}

fn errors(l: &Localisation, t: &Truths, i: usize) -> AnswerErrors {
    let (x, y) = t.xy[i];
    AnswerErrors {
        x: l.x_m,
        y: l.y_m,
        error_m: (l.x_m - x).hypot(l.y_m - y),
        heading_deg: l.heading.deg,
        heading_error_deg: match (l.heading.deg, t.yaw_deg[i]) {
            (Some(a), Some(b)) => Some(angle_between(a, b)),
            _ => None,
        },
        height_m: l.height_m,
        height_error_fraction: t.height_m[i].map(|h| (l.height_m - h).abs() / h),
        confidence: l.confidence,
        refined: l.refined,
    }
}

/// The figures of a set of answers.
pub fn figures<'a>(answers: impl Iterator<Item = &'a AnswerErrors>) -> Figures {
    let a: Vec<&AnswerErrors> = answers.collect();
    let n = a.len().max(1) as f64;
    let err: Vec<f64> = a
        .iter()
        .map(|e| {
            if e.error_m.is_finite() {
                e.error_m
            } else {
                f64::INFINITY
            }
        })
        .collect();
    let finite: Vec<f64> = err.iter().copied().filter(|e| e.is_finite()).collect();
    let q = |v: &[f64], p| metrics::percentile(v, p).unwrap_or(f64::NAN);
    let headings: Vec<f64> = a.iter().filter_map(|e| e.heading_error_deg).collect();
    let heights: Vec<f64> = a.iter().filter_map(|e| e.height_error_fraction).collect();
    let within = |d: f64| err.iter().filter(|&&e| e <= d).count() as f64 / n;
    let pairs: Vec<(f64, bool)> = a
        .iter()
        .map(|e| (e.confidence, e.error_m <= calibration::WITHIN_M))
        .collect();
    let sure: Vec<&(f64, bool)> = pairs.iter().filter(|p| p.0 >= SURE).collect();
    Figures {
        error_m: Spread {
            median: q(&err, 50.0),
            mean: finite.iter().sum::<f64>() / finite.len().max(1) as f64,
            p90: q(&err, 90.0),
        },
        within_m: WITHIN_M.iter().map(|&d| (super::threshold_key(d), within(d))).collect(),
        heading_error_deg: (!headings.is_empty()).then(|| Quantiles {
            median: q(&headings, 50.0),
            p90: q(&headings, 90.0),
        }),
        height_error_fraction: (!heights.is_empty()).then(|| Median {
            median: q(&heights, 50.0),
        }),
        confidence: ConfidenceFigures {
            precision_at_sure: (!sure.is_empty())
                .then(|| sure.iter().filter(|p| p.1).count() as f64 / sure.len() as f64),
            coverage_at_sure: sure.len() as f64 / n,
            ece: calibration::ece(&pairs),
        },
        refined_fraction: a.iter().filter(|e| e.refined).count() as f64 / n,
    }
}

/// The report's key of a heading mode.
pub fn mode_key(m: HeadingMode) -> &'static str {
    match m {
        HeadingMode::Known => "known",
        HeadingMode::Unknown => "unknown",
    }
}

/// A confidence calibration fitted on `outcomes` (every heading mode's), with `provenance`; None when
/// they hold no refined answers both within and beyond 25 m.
pub fn fit_calibration<'a>(
    outcomes: impl Iterator<Item = &'a LocalisationOutcome>,
    provenance: String,
) -> Option<Calibration> {
    let mut samples = Vec::new();
    let (mut plain_within, mut plain) = (0, 0);
    for o in outcomes {
        match (o.model, o.rms_px) {
            (Some(m), Some(rms)) => samples.push((o.inliers, rms, m, o.refined.error_m <= calibration::WITHIN_M)),
            _ => {
                plain += 1;
                plain_within += (o.refined.error_m <= calibration::WITHIN_M) as usize;
            }
        }
    }
    Calibration::fit(&samples, plain_within, plain, provenance)
}
