//! `hevpr track`: follow a whole flight, each frame's answer fused with the motion between frames.

use super::common::{PhotoArgs, SearchArgs};
use super::CliResult;
use clap::Args;
use hevpr::eval::track::{score, summary, truth_of, FlightCsv};
use hevpr::localise::{Refiner, DEFAULT_CANDIDATES};
use hevpr::search::{LookupOptions, DEFAULT_ROTATIONS};
use hevpr::track::filter::{FilterOptions, FixKind};
use hevpr::track::{order, output, track, TrackOptions};
use hevpr::units::Epsg;
use std::path::PathBuf;
use std::process::ExitCode;

/// Follow a flight: its frames in time order (EXIF time, else the CSV's time column, else the file
/// names at --fps), each looked up and refined, the motion between frames measured by matching each with
/// the one before, and both fused by a particle filter; a position, heading, height, error radius and fix
/// type (absolute, fused, propagated) a frame. With --out: track.csv, track.geojson, track.gpx and
/// track.png (the track over the map).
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
    /// The folder for track.csv, track.geojson, track.gpx and track.png.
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

pub fn run(a: TrackArgs) -> CliResult {
    if !(a.fps > 0.0 && a.max_speed_mps > 0.0 && a.max_turn_dps > 0.0 && a.particles > 0) {
        return Err("--fps, --max-speed-mps and --max-turn-dps must be positive, --particles at least 1".into());
    }
    let csv = a.csv.as_deref().map(FlightCsv::read).transpose()?;
    let times = csv.as_ref().map(FlightCsv::times);
    let flight = order(&a.frames, times.as_ref(), a.fps);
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
    if let Some(c) = csv.as_ref().filter(|c| c.epsg.is_some_and(|e| e != epsg)) {
        return Err(format!(
            "{}: epsg: the truth is in {}, the database in {epsg}",
            c.path.display(),
            c.epsg.unwrap_or(epsg)
        )
        .into());
    }
    if let Some(dir) = &a.out {
        let truth = truth_of(&frames, csv.as_ref());
        if let Some(note) = output::write(dir, (&a.db, &searcher.manifest), &frames, &truth, flight.start_s)? {
            eprintln!("hevpr: {note}");
        }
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
                "wrote {}/{{{}, {}, {}, {}}}",
                dir.display(),
                output::TRACK_CSV,
                output::TRACK_GEOJSON,
                output::TRACK_GPX,
                output::TRACK_PNG
            );
        }
        if let Some(c) = csv.as_ref().filter(|c| c.rows.values().any(|r| r.xy.is_some())) {
            println!("{}", summary(&score(&frames, c)));
        }
    }
    Ok(if problems > 0 {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    })
}
