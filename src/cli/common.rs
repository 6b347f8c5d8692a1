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
use hevpr::search::{Locator, LookupError};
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
}

impl SearchArgs {
    /// Opens the database with the encoder it was built with.
    pub fn open(&self, db: &Path) -> Result<Locator, LookupError> {
        let precision = self.precision.resolve()?;
        Locator::open(db, self.weights.as_deref(), self.memory_budget.as_u64(), precision)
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
