//! `hevpr synth-flight`: the frames of one simulated flight, with flight.csv of the truth.

use super::synth::RealismArgs;
use super::CliResult;
use clap::Args;
use hevpr::eval::flight::{synth_flight, FlightOptions, FlightPath, FLIGHT_CSV};
use hevpr::levels::MAX_HEIGHT_M;
use hevpr::recipe::Recipe;
use hevpr::units::Metres;
use std::path::PathBuf;
use std::process::ExitCode;

/// Simulate a flight over the mission area: a lawnmower survey, a straight transit or a random smooth
/// path at a steady speed, the camera facing the way it flies, the height swelling between MIN and MAX,
/// each frame as much changed as --realism says, and stretches of blank frames (water, cloud); writes
/// f00000.jpg... (with a drone's metadata) and flight.csv (image, time_s, x, y, epsg, height_m, yaw_deg,
/// pitch_deg, roll_deg, dropout).
///
/// Example: hevpr synth-flight recipes/sample.toml --within east --frames 200 --realism hard --out build/flight
#[derive(Args, Debug)]
pub struct FlightArgs {
    /// The recipe: its camera, area and imagery.
    pub recipe: PathBuf,
    /// The output folder (replaced whole when the run ends).
    #[arg(long)]
    pub out: PathBuf,
    /// The path's shape: lawnmower, transit or random.
    #[arg(long, default_value = "lawnmower")]
    pub path: FlightPath,
    /// Frames to make.
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
    /// Frames a second.
    #[arg(long, default_value_t = 1.0)]
    pub fps: f64,
    /// Ground speed, metres a second.
    #[arg(long, default_value_t = 12.0)]
    pub speed_mps: f64,
    /// The lowest and highest flight height in metres: MIN,MAX.
    #[arg(long, default_value = "150,550", value_parser = parse_heights)]
    pub heights: (f64, f64),
    /// Stretches of blank frames: COUNT:FRAMES (for example 2:20).
    #[arg(long, default_value = "0:0", value_parser = parse_dropouts)]
    pub dropouts: (usize, usize),
    /// Keep every frame inside this part of the mission area: east, west, north, south (its halves) or
    /// MIN_X,MIN_Y,MAX_X,MAX_Y in metres in the planning CRS.
    #[arg(long, value_parser = clap::value_parser!(hevpr::tiles::Region))]
    pub within: Option<hevpr::tiles::Region>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Frame width in pixels; the height follows the camera's aspect.
    #[arg(long, default_value_t = 400)]
    pub width_px: u32,
    #[command(flatten)]
    pub realism: RealismArgs,
}

/// Two values joined by `sep`, each parsed as `T` (`what` names them in errors).
fn parse_pair<T: std::str::FromStr>(s: &str, sep: char, what: &str) -> Result<(T, T), String> {
    let (a, b) = s.split_once(sep).ok_or_else(|| format!("give {what}"))?;
    let n = |v: &str| v.trim().parse::<T>().map_err(|_| format!("{v:?}: give {what}"));
    Ok((n(a)?, n(b)?))
}

fn parse_heights(s: &str) -> Result<(f64, f64), String> {
    parse_pair(s, ',', "MIN,MAX in metres, for example 150,550")
}

fn parse_dropouts(s: &str) -> Result<(usize, usize), String> {
    parse_pair(s, ':', "COUNT:FRAMES as whole numbers, for example 2:20")
}

pub fn run(a: FlightArgs) -> CliResult {
    let (lo, hi) = a.heights;
    if !(lo > 0.0 && hi >= lo && Metres(hi) <= MAX_HEIGHT_M) {
        return Err(format!("--heights: {lo},{hi} is not MIN,MAX with 0 < MIN <= MAX <= {MAX_HEIGHT_M}").into());
    }
    if !(a.fps > 0.0 && a.fps <= 120.0 && (0.0..=100.0).contains(&a.speed_mps)) {
        return Err("--fps must lie in (0, 120] frames a second and --speed-mps in [0, 100] metres a second".into());
    }
    let recipe = Recipe::load(&a.recipe)?;
    let opts = FlightOptions {
        path: a.path,
        frames: a.frames,
        fps: a.fps,
        speed_mps: a.speed_mps,
        heights: (Metres(lo), Metres(hi)),
        realism: a.realism.realism()?,
        dropouts: a.dropouts,
        within: a.within,
        seed: a.seed,
        width_px: a.width_px,
    };
    let made = synth_flight(&recipe, &a.out, &opts)?;
    let dropped = made.iter().filter(|f| f.dropout).count();
    println!(
        "{} frames over {:.0} s ({dropped} blank) in {} ({FLIGHT_CSV})",
        made.len(),
        made.last().map_or(0.0, |f| f.time_s),
        a.out.display()
    );
    Ok(ExitCode::SUCCESS)
}
