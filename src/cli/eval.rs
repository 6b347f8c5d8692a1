//! `hevpr eval`: offline evaluation of a labelled query set.

use super::common::choice;
use super::common::{FrameArgs, SearchArgs};
use super::CliResult;
use clap::Args;
use hevpr::eval::track::{markdown, score, summary, truth_of, FlightCsv};
use hevpr::eval::{evaluate, queries, EvalOptions, HeadingMode, QueryFormat};
use hevpr::localise::MatcherChoice;
use hevpr::localise::Refiner;
use hevpr::search::{HeightPrior, LookupOptions, PhotoOptions};
use hevpr::search::{DEFAULT_ROTATIONS, MAX_ROTATIONS};
use hevpr::staging::{write_atomic, Staged};
use hevpr::track::{order, output, track, TrackOptions};
use hevpr::units::Epsg;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Score a labelled query set with full and two-stage search: place and height recall, memory usage,
/// performance ratio, latency; writes a report folder (report.json, report.md, PNG plots). A flight is
/// tracked instead: its per-frame answers beside the fused track, with the track's files.
///
/// Example: hevpr eval build/sample-db samples/queries/queries.csv --recipe recipes/sample.toml --out build/sample-eval
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// The database directory.
    pub db: PathBuf,
    /// The query set: a CSV file (hevpr's columns or UAV-VisLoc's) or a folder of named images; or a
    /// flight (a CSV with a time_s column, or its folder holding flight.csv), tracked.
    pub queries: PathBuf,
    /// The query set's layout.
    #[arg(long, value_parser = choice::<QueryFormat>(), default_value_t = QueryFormat::Auto)]
    pub format: QueryFormat,
    /// UTM zone of VPR-methods-evaluation names (e.g. 18N, 33S or EPSG:32618), when the names lack it.
    #[arg(long, value_parser = parse_zone)]
    pub zone: Option<Epsg>,
    #[command(flatten)]
    pub search: SearchArgs,
    /// The report folder (replaced whole when the run ends).
    #[arg(long, default_value = "eval-report")]
    pub out: PathBuf,
    /// Place recall thresholds in metres.
    #[arg(long, value_delimiter = ',', default_value = "100,200")]
    pub thresholds: Vec<f64>,
    /// K of the two-stage modes.
    #[arg(long, value_delimiter = ',', default_value = "1,5,10")]
    pub ks: Vec<usize>,
    /// Place index kinds searched beside the database's own, each by its own modes, for example
    /// exact,pq,ivf-pq: a compact kind the database lacks is trained in memory on its descriptors.
    #[arg(long, value_delimiter = ',', value_parser = choice::<hevpr::quantise::IndexKind>())]
    pub index: Vec<hevpr::quantise::IndexKind>,
    /// The recipe the database was built from: its imagery gives the tiles of the picture grid.
    #[arg(long)]
    pub recipe: Option<PathBuf>,
    /// Example queries in the picture grid.
    #[arg(long, default_value_t = 8)]
    pub examples: usize,
    /// Queries per encoder batch.
    #[arg(long, default_value_t = 16)]
    pub batch_size: usize,
    /// No progress bar.
    #[arg(short, long)]
    pub quiet: bool,
    /// Stop at the first query image that cannot be read (by default it is reported and left out).
    #[arg(long)]
    pub fail_fast: bool,
    /// How the set's headings are used, each its own rows of the report: known (the photo turned
    /// north-up by its heading) and unknown (a rotation search). Default: both when the set has
    /// headings, else unknown.
    #[arg(long, value_parser = choice::<HeadingMode>(), value_delimiter = ',')]
    pub heading: Vec<HeadingMode>,
    /// Rotations searched for a photo whose heading is unknown (1: as taken).
    #[arg(long, default_value_t = DEFAULT_ROTATIONS as u16, value_parser = clap::value_parser!(u16).range(1..=MAX_ROTATIONS as i64))]
    pub rotations: u16,
    /// Candidates of the default lookup refined against the database's map (0: none, retrieval only).
    #[arg(long, value_name = "K", default_value_t = hevpr::localise::DEFAULT_CANDIDATES, value_parser = parse_refine)]
    pub refine: usize,
    /// How photos are matched with the map when refined.
    #[arg(long, value_parser = choice::<MatcherChoice>(), default_value_t = MatcherChoice::Sift)]
    pub matcher: MatcherChoice,
    #[command(flatten)]
    pub photos: EvalPhotoArgs,
}

/// How the query photos are framed, and the labels of sets that lack them.
#[derive(Args, Debug)]
#[command(next_help_heading = "Photos")]
pub struct EvalPhotoArgs {
    #[command(flatten)]
    pub frame: FrameArgs,
    /// The flight height of photos whose set does not give one (geotagged photos, VPAir, AerialVL),
    /// before their height above take-off.
    #[arg(long, value_name = "M")]
    pub height_m: Option<f64>,
    /// How far the take-off point lies above the ground geotagged photos see, metres (negative: below).
    #[arg(long, value_name = "M", default_value_t = 0.0, allow_negative_numbers = true)]
    pub takeoff_ground_m: f64,
    /// Add HE-VPR(K) modes whose height stage picks only among the levels within this many metres of
    /// each photo's height label (a height prior, as from an altimeter).
    #[arg(long, value_name = "TOLERANCE_M", num_args = 0..=1, default_missing_value = "25")]
    pub height_prior: Option<f64>,
}

impl EvalPhotoArgs {
    fn reading(&self) -> Result<hevpr::photo::PhotoReading, String> {
        match (self.height_m, self.height_prior) {
            (Some(h), _) if !(h.is_finite() && h > 0.0) => {
                return Err(format!("--height-m: {h} is not a positive height"))
            }
            (_, Some(t)) if !(t.is_finite() && t >= 0.0) => {
                return Err(format!("--height-prior: {t} is not metres of 0 or more"))
            }
            _ => {}
        }
        if !self.takeoff_ground_m.is_finite() {
            return Err("--takeoff-ground-m: not a number of metres".into());
        }
        self.frame.reading()
    }
}

/// A flight: its frames tracked, per-frame answers beside the fused track, into the report folder
/// (report.json, report.md and the track's files).
fn run_flight(a: &EvalArgs, csv_path: &Path) -> CliResult {
    let csv = FlightCsv::read(csv_path)?;
    let locator = a.search.open(&a.db)?;
    let searcher = locator.searcher();
    let m = &searcher.manifest;
    if let Some(e) = csv.epsg.filter(|&e| e != Epsg(m.epsg)) {
        return Err(format!(
            "{}: epsg: the truth is in {e}, the database in EPSG:{}",
            csv_path.display(),
            m.epsg
        )
        .into());
    }
    let photo_opts = PhotoOptions {
        frame: hevpr::photo::FrameOptions {
            recipe: m.camera,
            reading: a.photos.reading()?,
        },
        heading: None,
        heading_unknown: false,
        rotations: a.rotations as usize,
        height_m: None,
        relative_altitude: a.photos.height_prior.is_some(),
        takeoff_above_ground_m: a.photos.takeoff_ground_m,
        prior_tolerance_m: a.photos.height_prior.unwrap_or(HeightPrior::DEFAULT_TOLERANCE_M),
    };
    let flight = order(&csv.frames(), Some(&csv.times()), 1.0);
    let refiner = Refiner::open(&a.db, m);
    let opts = TrackOptions {
        lookup: LookupOptions::for_database(m),
        refine: a.refine,
        ..TrackOptions::default()
    };
    let t = std::time::Instant::now();
    let frames = track((&locator, &refiner), &flight.frames, &photo_opts, &opts)?;
    let secs = t.elapsed().as_secs_f64();
    let report = score(&frames, &csv);
    let staged = Staged::begin(&a.out, "report.json", "an evaluation report")?;
    let truth = truth_of(&frames, Some(&csv));
    let note = output::write(&staged.dir, (&a.db, m), &frames, &truth, flight.start_s)?;
    let json = serde_json::json!({
        "command": std::env::args().collect::<Vec<_>>(), "db": a.db, "flight": csv_path,
        "times": flight.times, "seconds": secs, "frames_per_s": frames.len() as f64 / secs.max(1e-9),
        "refine": a.refine, "track": report,
    });
    write_atomic(
        &staged.dir.join("report.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    let title = format!("Track of {}", csv_path.display());
    write_atomic(&staged.dir.join("report.md"), markdown(&report, &title).as_bytes())?;
    staged.publish()?;
    for f in frames.iter().filter(|f| !f.problems.is_empty()) {
        eprintln!("hevpr: {}: {}", f.image.display(), f.problems.join("; "));
    }
    println!(
        "a flight of {} frames ({:?} times) tracked in {secs:.1} s ({:.2} frames/s); report in {}",
        frames.len(),
        flight.times,
        frames.len() as f64 / secs.max(1e-9),
        a.out.display()
    );
    if let Some(note) = note {
        eprintln!("hevpr: {note}");
    }
    println!("{}", summary(&report));
    Ok(ExitCode::SUCCESS)
}

/// `--refine K`: 0 to MAX_CANDIDATES.
pub fn parse_refine(s: &str) -> Result<usize, String> {
    let k: usize = s.parse().map_err(|_| format!("{s:?} is not a number of candidates"))?;
    if k > hevpr::localise::MAX_CANDIDATES {
        return Err(format!(
            "{k} is more than {} candidates",
            hevpr::localise::MAX_CANDIDATES
        ));
    }
    Ok(k)
}

/// A UTM zone as `18N`/`18S` or an EPSG code.
fn parse_zone(s: &str) -> Result<Epsg, String> {
    if let Some(code) = s.strip_prefix("EPSG:").or_else(|| s.strip_prefix("epsg:")) {
        return code.parse().map(Epsg).map_err(|_| format!("{s:?} is not an EPSG code"));
    }
    let (num, hemi) = s.split_at(s.len().saturating_sub(1));
    let zone: u32 = num
        .parse()
        .map_err(|_| format!("{s:?} is not a UTM zone like 18N or 33S"))?;
    if !(1..=60).contains(&zone) {
        return Err(format!("{s:?}: UTM zones are 1 to 60"));
    }
    match hemi {
        "N" | "n" => Ok(Epsg(32600 + zone)),
        "S" | "s" => Ok(Epsg(32700 + zone)),
        _ => Err(format!("{s:?} is not a UTM zone like 18N or 33S")),
    }
}

pub fn run(a: EvalArgs) -> CliResult {
    if a.batch_size == 0 || a.thresholds.iter().any(|t| !(t.is_finite() && *t > 0.0)) || a.ks.contains(&0) {
        return Err("--batch-size and --ks must be at least 1, --thresholds positive metres".into());
    }
    if let Some(csv) = queries::flight_csv(&a.queries, a.format)? {
        return run_flight(&a, &csv);
    }
    let reading = a.photos.reading()?;
    let labels = hevpr::eval::formats::PhotoLabels {
        height_m: a.photos.height_m,
        takeoff_above_ground_m: a.photos.takeoff_ground_m,
    };
    let set = queries::read_with(&a.queries, a.format, a.zone, &labels)?;
    let locator = a.search.open(&a.db)?;
    let opts = EvalOptions {
        thresholds_m: a.thresholds.clone(),
        ks: a.ks.clone(),
        batch_size: a.batch_size,
        progress: !a.quiet,
        examples: a.examples,
        recipe: a.recipe.clone(),
        command: std::env::args().collect(),
        fail_fast: a.fail_fast,
        headings: a.heading.clone(),
        rotations: a.rotations as usize,
        refine: a.refine,
        matcher: a.matcher,
        lookup: hevpr::eval::DefaultLookup::Database,
        photo: reading,
        height_prior_m: a.photos.height_prior,
        index_kinds: a.index.clone(),
        index_spec: None,
    };
    let r = evaluate(&locator, &set, &a.out, &opts)?;
    for s in &r.skipped {
        eprintln!("hevpr: {}: {}", s.image.display(), s.error);
    }
    let t0 = hevpr::eval::threshold_key(r.thresholds_m[0]);
    println!(
        "{} queries ({:?}) against {} in {:.1} s ({:.2} queries/s); report in {}",
        r.queries["count"].as_u64().unwrap_or_default(),
        set.format,
        a.db.display(),
        r.timing.total_s,
        r.timing.queries_per_s,
        a.out.display()
    );
    println!(
        "{:<48} {:>8} {:>8} {:>8} {:>8} {:>9} {:>8} {:>9}",
        "mode",
        format!("R@1 {t0}m"),
        "R@5",
        "R@10",
        "R@20",
        "memory",
        "ratio",
        "heading"
    );
    for m in &r.modes {
        let rec = &m.place_recall[&t0];
        println!(
            "{:<48} {:>8.1} {:>8.1} {:>8.1} {:>8.1} {:>8.1}% {:>8} {:>9}",
            m.name,
            100.0 * rec[0],
            100.0 * rec[1],
            100.0 * rec[2],
            100.0 * rec[3],
            100.0 * m.memory_usage,
            m.performance_ratio[&t0].map_or("-".into(), |v| format!("{v:.3}")),
            m.heading_error_deg_mean
                .map_or("-".into(), |e| format!("{e:.0} deg off"))
        );
    }
    let h = &r.height;
    println!(
        "height: R@1 {:.1}% within 50 m, {:.1}% within 100 m, mean error {}",
        100.0 * h.recall["50"][0],
        100.0 * h.recall["100"][0],
        h.mean_abs_error_m.map_or("-".into(), |e| format!("{e:.1} m"))
    );
    if r.skipped.is_empty() {
        Ok(ExitCode::SUCCESS)
    } else {
        eprintln!(
            "hevpr: {} query image(s) were left out of the report (unreadable, unlabelled or refused, each said above)",
            r.skipped.len()
        );
        Ok(ExitCode::from(1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zones() {
        assert_eq!(parse_zone("18N"), Ok(Epsg(32618)));
        assert_eq!(parse_zone("33s"), Ok(Epsg(32733)));
        assert_eq!(parse_zone("EPSG:32610"), Ok(Epsg(32610)));
        assert!(parse_zone("61N").is_err());
        assert!(parse_zone("18X").is_err());
    }
}
