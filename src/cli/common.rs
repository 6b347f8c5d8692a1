//! What several commands share: the database-opening flags, byte counts for people, the flags a library
//! error's remedy needs, and reporting images that failed in a batch.

use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
use clap::Args;
use hevpr::choice::Choice;

use hevpr::encoder::weights::WeightsError;
use hevpr::encoder::EncoderError;
use hevpr::encoder::PrecisionChoice;
use hevpr::error::{Remedy, Setting};
use hevpr::eval::queries::QueryError;
use hevpr::eval::EvalError;
use hevpr::indexer::BuildError;
use hevpr::search::{Locator, LookupError, PhotoOptions};
use hevpr::tiles::TilesError;
use hevpr::train::TrainError;
use std::error::Error;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// The parser of a library [`Choice`]: its names, each with its help, as clap's possible values.
pub fn choice<T: Choice + Send + Sync>() -> impl TypedValueParser<Value = T> {
    PossibleValuesParser::new(T::ALL.iter().map(|c| PossibleValue::new(c.name()).help(c.help())))
        .try_map(|name| T::from_name(&name).ok_or_else(|| format!("unknown value '{name}'")))
}

/// Options shared by the commands that search a database.
#[derive(Args, Debug, Clone)]
#[command(next_help_heading = "Database and encoder")]
pub struct SearchArgs {
    /// The encoder weights the database was built with (checked against its manifest; default: the file
    /// the manifest recorded, else the default model).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Level matrices held in memory at once (least recently used evicted), e.g. 512MiB or 4GiB.
    #[arg(long, default_value = "4GiB", value_name = "BYTES")]
    pub memory_budget: bytesize::ByteSize,
    /// The queries' encoder arithmetic: auto takes bf16 on CPUs with AMX or AVX512-BF16. It may differ
    /// from the database's.
    #[arg(long, value_parser = choice::<PrecisionChoice>(), default_value_t = PrecisionChoice::Auto)]
    pub precision: PrecisionChoice,
    /// With a compact index (hevpr index build): candidates of the code scan re-ranked exactly from the
    /// full descriptors.
    #[arg(long, default_value_t = hevpr::search::DEFAULT_RERANK, value_name = "N", value_parser = clap::value_parser!(u32).range(1..=100_000).map(|v| v as usize))]
    pub rerank: usize,
    /// With an ivf-pq index: inverted lists scanned per lookup (default an eighth of them, at least 8).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..).map(|v| v as usize))]
    pub probes: Option<usize>,
}

impl SearchArgs {
    /// Opens the database with the encoder it was built with.
    pub fn open(&self, db: &Path) -> Result<Locator, LookupError> {
        let precision = self.precision.resolve()?;
        let mut l = Locator::open(db, self.weights.as_deref(), self.memory_budget.as_u64(), precision)?;
        l.searcher_mut().index_params = self.index_params();
        Ok(l)
    }

    /// How lookups search a compact index.
    pub fn index_params(&self) -> hevpr::search::IndexParams {
        hevpr::search::IndexParams {
            rerank: self.rerank,
            probes: self.probes.unwrap_or(0),
        }
    }
}

/// Bytes in binary units, for people.
pub fn human_bytes(b: u64) -> String {
    let units = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = b as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < units.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{b} B")
    } else {
        format!("{v:.1} {}", units[u])
    }
}

/// The library's remedy for `e`, if it is one of the library's errors that has one.
fn remedy(e: &(dyn Error + 'static)) -> Option<Remedy> {
    if let Some(e) = e.downcast_ref::<BuildError>() {
        e.remedy()
    } else if let Some(e) = e.downcast_ref::<TilesError>() {
        e.remedy()
    } else if let Some(e) = e.downcast_ref::<WeightsError>() {
        e.remedy()
    } else if let Some(e) = e.downcast_ref::<EncoderError>() {
        e.remedy()
    } else if let Some(e) = e.downcast_ref::<QueryError>() {
        e.remedy()
    } else if let Some(e) = e.downcast_ref::<LookupError>() {
        e.remedy()
    } else if let Some(e) = e.downcast_ref::<EvalError>() {
        e.remedy()
    } else if let Some(e) = e.downcast_ref::<TrainError>() {
        e.remedy()
    } else {
        None
    }
}

/// A remedy in the command line's terms: the flag that does it.
fn flag_text(r: Remedy) -> &'static str {
    match r {
        Remedy::Overwrite => "pass --force to build over it",
        Remedy::Rebuild => "hevpr build --force does",
        Remedy::AcceptChanges => "--allow-changes accepts it (or --max-drop raises the share)",
        Remedy::StartAfresh => "leave out --resume to start afresh",
        Remedy::Set(s) => match s {
            Setting::MaxTiles => "--max-tiles N raises the limit",
            Setting::WeightsFormat => "with --format",
            Setting::Weights => "give it with --weights",
            Setting::Zone => "with --zone (e.g. 18N)",
            Setting::Precision => "--precision f32 (or auto) runs without it",
            Setting::ImageSize | Setting::Heads => "--image-size and --heads set it",
            Setting::Holdout => "--holdout sets it",
            Setting::PlacesPerBatch => "--places-per-batch sets it",
            Setting::Views => "--views sets it",
            Setting::Steps => "--steps sets it",
            Setting::LearningRate => "--lr sets it",
            Setting::PhotosPerPlace => "--photos-per-place sets it",
            Setting::WorkFolder => "--work sets it",
        },
    }
}

/// The flag that a library error's remedy is, said after its message: the library names no flags.
pub fn with_flag_hint(e: Box<dyn Error>) -> Box<dyn Error> {
    match remedy(e.as_ref()) {
        Some(r) => format!("{e}; {}", flag_text(r)).into(),
        None => e,
    }
}

/// Images of a batch that could not be read: each reported on stderr when it fails, counted for the
/// exit status.
#[derive(Debug, Default)]
pub struct Failures {
    pub images: Vec<(PathBuf, String)>,
}

impl Failures {
    /// Reports one failed image.
    pub fn add(&mut self, path: &Path, error: impl std::fmt::Display) {
        eprintln!("hevpr: {error}");
        self.images.push((path.to_path_buf(), error.to_string()));
    }

    /// The exit status: 0 when every image went through, 1 when some failed and the rest were done.
    pub fn exit_code(&self) -> ExitCode {
        if self.images.is_empty() {
            ExitCode::SUCCESS
        } else {
            eprintln!(
                "hevpr: {} image(s) could not be read; the others were done",
                self.images.len()
            );
            ExitCode::from(1)
        }
    }

    /// As JSON: `[{"image", "error"}]`.
    pub fn to_json(&self) -> serde_json::Value {
        self.images
            .iter()
            .map(|(p, e)| serde_json::json!({"image": p, "error": e}))
            .collect()
    }
}

/// How query photos are framed: their camera and tilt, from their metadata unless told.
#[derive(Args, Debug, Clone)]
#[command(next_help_heading = "Photos")]
pub struct FrameArgs {
    /// The photos' focal length in pixels of the files, before anything their metadata says.
    #[arg(long, value_name = "PX", conflicts_with = "hfov_deg")]
    pub focal_px: Option<f64>,
    /// The photos' horizontal field of view in degrees, before anything their metadata says.
    #[arg(long, value_name = "DEG")]
    pub hfov_deg: Option<f64>,
    /// Read no metadata for framing: every photo is taken as the recipe camera's, looking straight
    /// down, with no heading of its own.
    #[arg(long)]
    pub ignore_metadata: bool,
    /// Photos tilted further off straight down than this are refused, with the reason.
    #[arg(long, value_name = "DEG", default_value_t = hevpr::photo::MAX_TILT_DEG)]
    pub max_tilt_deg: f64,
}

impl FrameArgs {
    /// The focal length given, the tilt limit and whether metadata is read; each flag checked.
    pub fn reading(&self) -> Result<hevpr::photo::PhotoReading, String> {
        use hevpr::photo::FocalGiven;
        use hevpr::units::Degrees;
        let focal = match (self.focal_px, self.hfov_deg) {
            (Some(f), _) => Some(FocalGiven::px(f).map_err(|e| format!("--focal-px: {e}"))?),
            (_, Some(a)) => Some(FocalGiven::hfov(a).map_err(|e| format!("--hfov-deg: {e}"))?),
            _ => None,
        };
        if !(0.0..=89.0).contains(&self.max_tilt_deg) {
            return Err(format!(
                "--max-tilt-deg: {} is not in [0, 89] degrees",
                self.max_tilt_deg
            ));
        }
        Ok(hevpr::photo::PhotoReading {
            focal,
            max_tilt: Degrees(self.max_tilt_deg),
            metadata: !self.ignore_metadata,
        })
    }
}

/// How query photos are read: their framing and height prior.
#[derive(Args, Debug, Clone)]
#[command(next_help_heading = "Photos")]
pub struct PhotoArgs {
    #[command(flatten)]
    pub frame: FrameArgs,
    /// The flight height above the ground in metres: the height stage picks only among the levels
    /// near it.
    #[arg(long, value_name = "M", conflicts_with = "relative_altitude")]
    pub height_m: Option<f64>,
    /// Take each photo's height from its height above take-off (DJI RelativeAltitude).
    #[arg(long)]
    pub relative_altitude: bool,
    /// How far the take-off point lies above the ground the photos see, metres (negative: below).
    #[arg(
        long,
        value_name = "M",
        default_value_t = 0.0,
        allow_negative_numbers = true,
        requires = "relative_altitude"
    )]
    pub takeoff_ground_m: f64,
    /// How far a searched level may lie from the height prior, metres.
    #[arg(long, value_name = "M", default_value_t = hevpr::search::HeightPrior::DEFAULT_TOLERANCE_M)]
    pub height_tolerance_m: f64,
}

impl PhotoArgs {
    /// The options of photos for a database of `camera`, searched at `rotations` rotations when their
    /// heading is unknown; each flag checked.
    pub fn options(&self, camera: hevpr::camera::Camera, rotations: usize) -> Result<PhotoOptions, String> {
        let r = self.frame.reading()?;
        if let Some(h) = self.height_m {
            if !(h.is_finite() && h > 0.0) {
                return Err(format!("--height-m: {h} is not a positive height in metres"));
            }
        }
        let tolerance_ok = self.height_tolerance_m.is_finite() && self.height_tolerance_m >= 0.0;
        if !(tolerance_ok && self.takeoff_ground_m.is_finite()) {
            return Err(
                "--height-tolerance-m must be metres of 0 or more, --takeoff-ground-m a number of metres".into(),
            );
        }
        Ok(PhotoOptions {
            frame: hevpr::photo::FrameOptions {
                recipe: camera,
                reading: r,
            },
            heading: None,
            heading_unknown: false,
            rotations,
            height_m: self.height_m,
            relative_altitude: self.relative_altitude,
            takeoff_above_ground_m: self.takeoff_ground_m,
            prior_tolerance_m: self.height_tolerance_m,
        })
    }
}
