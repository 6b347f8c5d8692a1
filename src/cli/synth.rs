//! `hevpr synth-queries`: simulated drone photos with the CSV `hevpr eval` reads.

use super::common::choice;
use super::CliResult;
use clap::Args;
use hevpr::camera::Camera;
use hevpr::eval::synth::{synth_queries, SynthOptions};
use hevpr::levels::MAX_HEIGHT_M;
use hevpr::recipe::Recipe;
use hevpr::render::{Realism, RealismLevel};
use hevpr::units::{Degrees, Metres, Pixels};
use std::path::PathBuf;
use std::process::ExitCode;

/// Simulate drone photos at chosen heights: random positions in the mission area, random yaw, the
/// camera's frame, photometric jitter, and as much tilt, colour, season, blur, noise and compression as
/// --realism and its flags say; writes q0000.jpg... and queries.csv (with each photo's changes).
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
    /// Camera image width in pixels [default: the recipe's, 4000 for an imagery SOURCE]. With a recipe it
    /// makes photos of another camera than the recipe's.
    #[arg(long)]
    pub camera_width_px: Option<f64>,
    /// Camera image height in pixels [default: the recipe's, 3000 for an imagery SOURCE].
    #[arg(long)]
    pub camera_height_px: Option<f64>,
    /// Camera horizontal field of view in degrees [default: the recipe's, 70 for an imagery SOURCE].
    /// With a recipe it makes photos of another camera than the recipe's, their focal length in EXIF.
    #[arg(long)]
    pub hfov_deg: Option<f64>,
    #[command(flatten)]
    pub realism: RealismArgs,
}

/// How far the photos differ from the map: a preset, and any of its parts set apart.
#[derive(Args, Debug)]
#[command(next_help_heading = "Realism (each photo draws its own changes up to these)")]
pub struct RealismArgs {
    /// The preset the flags below start from.
    #[arg(long, value_parser = choice::<RealismLevel>(), default_value_t = RealismLevel::None)]
    pub realism: RealismLevel,
    /// Largest camera pitch and roll, degrees, rendered as a true perspective view.
    #[arg(long)]
    pub tilt_deg: Option<f64>,
    /// Largest colour cast: each channel's gain in 1 +- this.
    #[arg(long)]
    pub colour_cast: Option<f64>,
    /// Largest haze: the fraction of a bright veil blended in.
    #[arg(long)]
    pub haze: Option<f64>,
    /// Largest season shift: hue rotation in degrees, with saturation and brightness in 1 +- this / 100.
    #[arg(long)]
    pub season_deg: Option<f64>,
    /// Largest Gaussian blur sigma, photo pixels.
    #[arg(long)]
    pub blur_px: Option<f64>,
    /// Largest defocus disc radius, photo pixels.
    #[arg(long)]
    pub defocus_px: Option<f64>,
    /// Largest sensor noise standard deviation (0..1 units).
    #[arg(long)]
    pub noise: Option<f64>,
    /// Lowest JPEG quality (photos are saved at a quality from this to 90).
    #[arg(long)]
    pub jpeg_quality: Option<u8>,
}

impl RealismArgs {
    /// The preset with the flags given, each checked against its range.
    pub fn realism(&self) -> Result<Realism, String> {
        let mut r = self.realism.realism();
        let set = |flag: &str, v: Option<f64>, max: f64, to: &mut f64| -> Result<(), String> {
            match v {
                Some(v) if !(0.0..=max).contains(&v) => Err(format!("--{flag}: {v} is not in [0, {max}]")),
                Some(v) => {
                    *to = v;
                    Ok(())
                }
                None => Ok(()),
            }
        };
        set("tilt-deg", self.tilt_deg, 30.0, &mut r.tilt.0)?;
        set("colour-cast", self.colour_cast, 0.5, &mut r.colour_cast)?;
        set("haze", self.haze, 0.8, &mut r.haze)?;
        set("season-deg", self.season_deg, 60.0, &mut r.season_deg)?;
        set("blur-px", self.blur_px, 10.0, &mut r.blur_px)?;
        set("defocus-px", self.defocus_px, 10.0, &mut r.defocus_px)?;
        set("noise", self.noise, 0.2, &mut r.noise)?;
        if let Some(q) = self.jpeg_quality {
            if !(5..=90).contains(&q) {
                return Err(format!("--jpeg-quality: {q} is not in [5, 90]"));
            }
            r.jpeg_quality = q;
        }
        Ok(r)
    }
}

/// The photos' camera when the flags make it differ from the recipe's.
fn photo_camera(a: &SynthArgs, recipe: &Recipe, is_recipe: bool) -> Result<Option<Camera>, String> {
    if !is_recipe || (a.camera_width_px.is_none() && a.camera_height_px.is_none() && a.hfov_deg.is_none()) {
        return Ok(None);
    }
    let r = recipe.camera();
    let w = a.camera_width_px.unwrap_or(r.width_px.0);
    let h = a.camera_height_px.unwrap_or(r.height_px.0);
    let hfov = a.hfov_deg.unwrap_or(r.hfov().0);
    if !(w >= 16.0 && h >= 16.0 && hfov > 1.0 && hfov < 179.0) {
        return Err(format!(
            "--camera-width-px, --camera-height-px, --hfov-deg: {w} x {h} px at {hfov} degrees is not a camera"
        ));
    }
    Ok(Some(Camera::from_hfov(Pixels(w), Pixels(h), Degrees(hfov))))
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
            a.camera_width_px.unwrap_or(4000.0),
            a.camera_height_px.unwrap_or(3000.0),
            a.hfov_deg.unwrap_or(70.0),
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
        realism: a.realism.realism()?,
        camera: photo_camera(&a, &recipe, is_recipe)?,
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
