//! `hevpr eval`: a labelled query set through full and two-stage search, scored with the paper's metrics
//! (the HE-VPR paper's evaluation conventions) into a report folder: report.json, report.md, PNG plots, a
//! picture grid of examples, and the query descriptors (descriptors.parquet) for independent checks.

pub mod flight;
pub mod formats;
pub mod localisation;
pub mod metrics;
mod plots;
pub mod queries;
mod report;
mod run;
pub mod selfcheck;
pub mod synth;
pub mod track;

pub use queries::{QueryFormat, QueryRecord, QuerySet};

use crate::database::{DatabaseError, EncoderEntry, LookupDefaults};
use crate::error::FileError;
use crate::heading::Heading;
use crate::search::Locator;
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

impl EvalError {
    /// What the user can change to get past this error.
    pub fn remedy(&self) -> Option<crate::error::Remedy> {
        match self {
            EvalError::Queries(e) => e.remedy(),
            EvalError::Tiles(e) => e.remedy(),
            EvalError::Encoder(e) => e.remedy(),
            _ => None,
        }
    }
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
    /// Candidates of the default lookup refined against the map (0: none).
    pub refine: usize,
    /// How refinement matches photos with the map.
    pub matcher: crate::localise::MatcherChoice,
    /// Which lookup is the default one, whose answers are refined.
    pub lookup: DefaultLookup,
    /// How the photos' metadata is read (their camera, tilt), for the database's camera.
    pub photo: crate::photo::PhotoReading,
    /// Add HE-VPR(K) modes whose height stage is restricted to each photo's height label (the query set's
    /// height, or the photo's height above take-off) within this tolerance, metres.
    pub height_prior_m: Option<f64>,
    /// Place index kinds searched beside the database's own, each with its own modes: `exact` scans the
    /// full descriptors; a compact kind the database lacks is trained in memory on its descriptors (the
    /// database's budget and seed, else `index_spec`'s).
    pub index_kinds: Vec<crate::quantise::IndexKind>,
    /// Bytes per tile, lists and seed of an index trained in memory.
    pub index_spec: Option<crate::quantise::IndexSpec>,
}

/// The lookup an evaluation takes as the default one: the lookup its localisation stage refines.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DefaultLookup {
    /// The database's: what its self-check chose, else hevpr's default.
    Database,
    /// The fewest height hits among the modes run whose R@1 (at the first threshold, in the first heading
    /// mode) lies within this many percentage points of full search's, else full search: what a
    /// self-check chooses.
    Choose { tolerance_points: f64 },
}

/// How an evaluation uses the query set's headings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum HeadingMode {
    /// The set's heading turns each photo north-up (a photo without one is searched as it is).
    Known,
    /// Headings are ignored: each photo is searched at `rotations` rotations.
    Unknown,
}

crate::choices!(HeadingMode {
    Known => "known": "the set's heading turns each photo north-up",
    Unknown => "unknown": "headings ignored: each photo is searched at several rotations",
});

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
            rotations: crate::search::DEFAULT_ROTATIONS,
            refine: crate::localise::DEFAULT_CANDIDATES,
            matcher: crate::localise::MatcherChoice::Sift,
            lookup: DefaultLookup::Database,
            photo: crate::photo::PhotoReading::default(),
            height_prior_m: None,
            index_kinds: Vec::new(),
            index_spec: None,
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
    /// Mean over queries of descriptor bytes searched (codes scanned and full descriptors re-ranked,
    /// with a compact index) over the full database's descriptors: the paper's memory measure.
    pub memory_usage: f64,
    /// The place index searched: `exact`, or a compact one (kind, bytes per tile, lists, re-ranked).
    pub index: String,
    /// Mean bytes a lookup read from files: level data loaded into memory and the short list's full
    /// descriptors.
    pub bytes_read_mean: f64,
    /// (R@1 + R@5 + R@10) over full search's, by threshold.
    pub performance_ratio: BTreeMap<String, Option<f64>>,
    pub levels_searched_mean: f64,
    /// Queries whose predicted levels were all absent, so every level was searched.
    pub fallbacks: usize,
    /// Per stage (encode, height, place, total); encode is a batch's time over its size.
    pub latency_ms: BTreeMap<String, Percentiles>,
    /// In a mode restricted by height priors: how often each pick holds the photo's true level.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub prior: Option<PriorReport>,
}

/// The levels of a mode with height priors against the height stage's own, over queries with a prior
/// and a true height inside the levels.
#[derive(Debug, Clone, Serialize)]
pub struct PriorReport {
    pub tolerance_m: f64,
    pub queries: usize,
    /// Share of queries whose true level is among the levels the prior allowed.
    pub true_level_in_prior: f64,
    /// Share of queries whose true level is among the levels searched (the prior's, picked by the
    /// height stage).
    pub true_level_searched: f64,
    /// Share of queries whose true level is among the levels the height stage picks on its own.
    pub true_level_in_height_stage: f64,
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
    /// The default lookup refined, by heading mode (`known`, `unknown`).
    pub localisation: BTreeMap<String, localisation::LocalisationOutcome>,
}

impl QueryOutcome {
    /// The localisation the report shows for this query: the known-heading one, else the first.
    pub fn shown_localisation(&self) -> Option<&localisation::LocalisationOutcome> {
        (self.localisation.get("known")).or_else(|| self.localisation.values().next())
    }
}

/// Timing of the whole run.
#[derive(Debug, Clone, Serialize)]
pub struct Timing {
    pub read_s: f64,
    pub encode_s: f64,
    pub search_s: f64,
    pub refine_s: f64,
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
    /// The default lookup: the one refined, and where it came from.
    pub default_lookup: LookupDefaults,
    pub default_lookup_source: String,
    /// Position, heading and height of the default lookup's answers, refined and retrieval only, by
    /// heading mode (`known`, `unknown`).
    pub localisation: BTreeMap<String, localisation::ModeLocalisation>,
    /// The confidence calibration the answers used.
    pub calibration: crate::localise::Calibration,
    /// A calibration fitted on this run's own answers: to ship from held-out queries, never to judge
    /// this run's confidence by.
    pub calibration_fit: Option<crate::localise::Calibration>,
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

/// Runs the query set through every mode and writes the report folder `out`. Query images that cannot
/// be read are left out and listed in the report (or stop the run, with `fail_fast`).
pub fn evaluate(locator: &Locator, set: &QuerySet, out: &Path, opts: &EvalOptions) -> Result<Report, EvalError> {
    let t_all = Instant::now();
    let staged = crate::staging::Staged::begin(out, "report.json", "an evaluation report")?;
    let report = run::run(locator, set, &staged.dir, opts, t_all)?;
    staged.publish()?;
    Ok(report)
}
