//! `hevpr synth-queries`: simulated drone photos with the CSV `hevpr eval` reads.

use super::CliResult;
use clap::Args;
use hevpr::eval::synth::{synth_queries, SynthOptions};
use hevpr::levels::MAX_HEIGHT_M;
use hevpr::recipe::Recipe;
use hevpr::units::{Degrees, Metres};
use std::path::PathBuf;
use std::process::ExitCode;

/// Simulate nadir drone photos at chosen heights: random centres in the mission area, random yaw, the
/// camera's frame and photometric jitter; writes q0000.jpg... and queries.csv.
///
/// Example: hevpr synth-queries recipes/sample.toml --heights 150,300,450 --count 30 --out build/queries
#[derive(Args, Debug)]
pub struct SynthArgs {
    /// A recipe (camera, area and imagery), or an imagery file (then give the camera flags).
    pub source: PathBuf,
    /// Flight heights in metres, used in turn.
    #[arg(long, value_delimiter = ',', required = true)]
    pub heights: Vec<f64>,
    /// Queries to make.
    #[arg(long, default_value_t = 20)]
    pub count: usize,
    /// The output folder (replaced whole when the run ends).
    #[arg(long)]
    pub out: PathBuf,
    /// Cut the photos from this raster instead (another source or date over the recipe's area).
    #[arg(long)]
    pub imagery: Option<PathBuf>,
    /// Photo width in pixels; the height follows the camera's aspect.
    #[arg(long, default_value_t = 400)]
    pub width_px: u32,
    /// Yaw is uniform in [-max, max] degrees.
    #[arg(long, default_value_t = 180.0)]
    pub max_yaw_deg: f64,
    /// Photometric jitter strength (0 for none).
    #[arg(long, default_value_t = 0.15)]
    pub jitter: f64,
    /// Frames with fewer valid pixels are redrawn elsewhere.
    #[arg(long, default_value_t = 0.98)]
    pub min_valid_fraction: f64,
    /// Keep every frame inside this part of the mission area: east, west, north, south (its halves) or
    /// MIN_X,MIN_Y,MAX_X,MAX_Y in metres in the planning CRS.
    #[arg(long, value_parser = clap::value_parser!(hevpr::tiles::Region))]
    pub within: Option<hevpr::tiles::Region>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Camera image width in pixels, for an imagery SOURCE.
    #[arg(long, default_value_t = 4000.0)]
    pub camera_width_px: f64,
    /// Camera image height in pixels, for an imagery SOURCE.
    #[arg(long, default_value_t = 3000.0)]
    pub camera_height_px: f64,
    /// Camera horizontal field of view in degrees, for an imagery SOURCE.
    #[arg(long, default_value_t = 70.0)]
    pub hfov_deg: f64,
}

pub fn run(a: SynthArgs) -> CliResult {
    if a.heights.iter().any(|&h| !(h > 0.0 && Metres(h) <= MAX_HEIGHT_M)) {
        return Err(format!("--heights: heights must be positive metres up to {}", MAX_HEIGHT_M).into());
    }
    if !(0.0..=1.0).contains(&a.jitter) || !(0.0..=1.0).contains(&a.min_valid_fraction) {
        return Err("--jitter and --min-valid-fraction must lie in [0, 1]".into());
    }
    let is_recipe = a.source.extension().is_some_and(|e| e == "toml");
    let recipe = if is_recipe {
        Recipe::load(&a.source)?
    } else {
        let path = std::fs::canonicalize(&a.source).map_err(|e| format!("{}: {e}", a.source.display()))?;
        let top = a.heights.iter().copied().fold(0.0, f64::max);
        let text = format!(
            "[area]\nname = \"synth\"\n[[imagery]]\npath = {:?}\n[camera]\nwidth_px = {}\nheight_px = {}\nhfov_deg = {}\n[levels]\nmin_height_m = 1\nmax_height_m = {}\ninterval_m = 50\n",
            path.display().to_string(),
            a.camera_width_px,
            a.camera_height_px,
            a.hfov_deg,
            top + 50.0
        );
        Recipe::parse(&path.with_extension("synth.toml"), &text)?
    };
    let opts = SynthOptions {
        heights: a.heights.iter().map(|&h| Metres(h)).collect(),
        count: a.count,
        width_px: a.width_px,
        max_yaw: Degrees(a.max_yaw_deg),
        jitter: a.jitter,
        min_valid_fraction: a.min_valid_fraction,
        within: a.within,
        seed: a.seed,
    };
    let made = synth_queries(&recipe, a.imagery.as_deref(), &a.out, &opts)?;
    println!(
        "{} simulated queries at {:?} m in {} ({})",
        made.len(),
        a.heights,
        a.out.display(),
        hevpr::eval::synth::QUERIES_CSV
    );
    Ok(ExitCode::SUCCESS)
}
