//! `hevpr track`: follow a whole flight, each frame's answer fused with the motion between frames.

use super::common::{PhotoArgs, SearchArgs};
use super::CliResult;
use clap::Args;
use hevpr::eval::metrics::percentile;
use hevpr::localise::{Refiner, DEFAULT_CANDIDATES};
use hevpr::search::{LookupOptions, DEFAULT_ROTATIONS};
use hevpr::track::filter::{FilterOptions, FixKind};
use hevpr::track::{order, output, track, TrackFrame, TrackOptions};
use hevpr::units::Epsg;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Follow a flight: its frames in time order (EXIF time, else the CSV's time column, else the file
/// names at --fps), each looked up and refined, the motion between frames measured by matching each with
/// the one before, and both fused by a particle filter; a position, heading, height, error radius and fix
/// type (absolute, fused, propagated) a frame. With --out: track.csv, track.geojson and track.gpx.
///
/// Example: hevpr track build/sample-db build/flight/*.jpg --csv build/flight/flight.csv --out build/track
#[derive(Args, Debug)]
#[command(next_help_heading = "Track")]
pub struct TrackArgs {
    /// The database directory.
    pub db: PathBuf,
    /// The flight's frames (JPEG, PNG, TIFF), in any order.
    #[arg(required = true)]
    pub frames: Vec<PathBuf>,
    /// A CSV with an `image` column and `time_s` (the frames' times when their EXIF has none), and `x`,
    /// `y` (the truth in the database's CRS: each frame's error is then reported).
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Frames a second, for frames timed by their names.
    #[arg(long, default_value_t = 1.0)]
    pub fps: f64,
    /// The folder for track.csv, track.geojson and track.gpx.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print JSON: every frame's estimate, its own answer and the motion measured.
    #[arg(long)]
    pub json: bool,
    /// Candidates of each frame's lookup refined against the map.
    #[arg(long, value_name = "K", default_value_t = DEFAULT_CANDIDATES, value_parser = super::eval::parse_refine)]
    pub refine: usize,
    /// The fastest the aircraft flies over the ground, metres a second.
    #[arg(long, default_value_t = FilterOptions::default().max_speed_mps)]
    pub max_speed_mps: f64,
    /// The fastest it turns, degrees a second.
    #[arg(long, default_value_t = FilterOptions::default().max_turn_dps)]
    pub max_turn_dps: f64,
    /// Particles of the filter.
    #[arg(long, default_value_t = FilterOptions::default().particles)]
    pub particles: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub search: SearchArgs,
    #[command(flatten)]
    pub photo: PhotoArgs,
}

/// The CSV's times and truths by file name.
type CsvRows = (HashMap<String, f64>, HashMap<String, (f64, f64)>);

fn read_csv(path: &Path) -> Result<CsvRows, String> {
    let err = |what: String| format!("{}: {what}", path.display());
    let mut r = csv::Reader::from_path(path).map_err(|e| err(e.to_string()))?;
    let head = r.headers().map_err(|e| err(e.to_string()))?.clone();
    let col = |n: &str| head.iter().position(|h| h.trim() == n);
    let image = col("image").ok_or_else(|| err("no image column".into()))?;
    let (t, x, y) = (col("time_s"), col("x"), col("y"));
    let (mut times, mut truth) = (HashMap::new(), HashMap::new());
    for (i, row) in r.records().enumerate() {
        let row = row.map_err(|e| err(format!("row {}: {e}", i + 2)))?;
        let name = row.get(image).unwrap_or_default().to_string();
        let num = |c: Option<usize>, what: &str| -> Result<Option<f64>, String> {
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
        if let Some(v) = num(t, "time_s")? {
            times.insert(name.clone(), v);
        }
        if let (Some(x), Some(y)) = (num(x, "x")?, num(y, "y")?) {
            truth.insert(name, (x, y));
        }
    }
    Ok((times, truth))
}

/// Mean, median, 95th percentile (numpy's, as `hevpr eval` reports them) and maximum of `e`, and the shares
/// within 25 and 50 m.
fn spread(e: &[f64]) -> String {
    let (Some(median), Some(p95)) = (percentile(e, 50.0), percentile(e, 95.0)) else {
        return "none placed".into();
    };
    let within = |m: f64| 100.0 * e.iter().filter(|&&v| v <= m).count() as f64 / e.len() as f64;
    format!(
        "mean {:.1} m, median {median:.1}, p95 {p95:.1}, max {:.1}; {:.1}% within 25 m, {:.1}% within 50 m",
        e.iter().sum::<f64>() / e.len() as f64,
        e.iter().copied().fold(0.0, f64::max),
        within(25.0),
        within(50.0)
    )
}

/// Per-frame answers against the fused track, over the frames with a truth.
fn report(frames: &[TrackFrame], truth: &HashMap<String, (f64, f64)>) {
    let (mut alone, mut fused, mut counted) = (Vec::new(), Vec::new(), 0);
    for f in frames {
        let name = f
            .image
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let Some(&(x, y)) = truth.get(&name) else { continue };
        counted += 1;
        if let Some(a) = f.absolute.as_ref().filter(|a| a.x.is_finite()) {
            alone.push((a.x - x).hypot(a.y - y));
        }
        if f.estimate.x.is_finite() {
            fused.push((f.estimate.x - x).hypot(f.estimate.y - y));
        }
    }
    println!("against the CSV's truth ({counted} frames):");
    println!("  per-frame answers: {} placed, {}", alone.len(), spread(&alone));
    println!("  fused track:       {} placed, {}", fused.len(), spread(&fused));
}

pub fn run(a: TrackArgs) -> CliResult {
    if !(a.fps > 0.0 && a.max_speed_mps > 0.0 && a.max_turn_dps > 0.0 && a.particles > 0) {
        return Err("--fps, --max-speed-mps and --max-turn-dps must be positive, --particles at least 1".into());
    }
    let (times, truth) = match &a.csv {
        Some(p) => read_csv(p)?,
        None => Default::default(),
    };
    let flight = order(&a.frames, a.csv.as_ref().map(|_| &times), a.fps);
    let locator = a.search.open(&a.db)?;
    let searcher = locator.searcher();
    let photo_opts = a.photo.options(searcher.manifest.camera, DEFAULT_ROTATIONS)?;
    let refiner = Refiner::open(&a.db, &searcher.manifest);
    let opts = TrackOptions {
        filter: FilterOptions {
            particles: a.particles,
            max_speed_mps: a.max_speed_mps,
            max_turn_dps: a.max_turn_dps,
            seed: a.seed,
            ..FilterOptions::default()
        },
        lookup: LookupOptions::for_database(&searcher.manifest),
        refine: a.refine,
        batch: 8,
        candidates: 3,
    };
    let t = std::time::Instant::now();
    let frames = track((&locator, &refiner), &flight.frames, &photo_opts, &opts)?;
    let secs = t.elapsed().as_secs_f64();
    let epsg = Epsg(searcher.manifest.epsg);
    if let Some(dir) = &a.out {
        output::write(dir, &frames, epsg, flight.start_s)?;
    }
    let problems = frames.iter().filter(|f| !f.problems.is_empty()).count();
    for f in frames.iter().filter(|f| !f.problems.is_empty()) {
        eprintln!("hevpr: {}: {}", f.image.display(), f.problems.join("; "));
    }
    if a.json {
        let out = serde_json::json!({
            "db": a.db, "epsg": epsg.0, "times": flight.times, "start_s": flight.start_s, "frames": frames,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        let count = |k: FixKind| frames.iter().filter(|f| f.estimate.fix == k).count();
        println!(
            "{} frames ({:?} times) in {secs:.1} s ({:.2} frames/s): {} absolute, {} fused, {} propagated, {} before the first fix",
            frames.len(),
            flight.times,
            frames.len() as f64 / secs.max(1e-9),
            count(FixKind::Absolute),
            count(FixKind::Fused),
            count(FixKind::Propagated),
            count(FixKind::None)
        );
        if let Some(dir) = &a.out {
            println!(
                "wrote {}/{{{}, {}, {}}}",
                dir.display(),
                output::TRACK_CSV,
                output::TRACK_GEOJSON,
                output::TRACK_GPX
            );
        }
        if !truth.is_empty() {
            report(&frames, &truth);
        }
    }
    Ok(if problems > 0 {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    })
}
