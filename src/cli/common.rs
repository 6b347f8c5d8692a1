//! What several commands share: the database-opening flags, byte counts for people, the flags a library
//! error's remedy needs, and reporting images that failed in a batch.

use clap::Args;
use hevpr::build::BuildError;
use hevpr::encoder::weights::WeightsError;
use hevpr::encoder::PrecisionChoice;
use hevpr::eval::queries::QueryError;
use hevpr::search::{Locator, LookupError};
use hevpr::tiles::TilesError;
use std::error::Error;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Options shared by the commands that search a database.
#[derive(Args, Debug, Clone)]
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
    #[arg(long, value_enum, default_value_t = PrecisionChoice::Auto)]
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

/// The flag that a library error's remedy is, said after its message: the library names no flags.
pub fn with_flag_hint(e: Box<dyn Error>) -> Box<dyn Error> {
    let hint = if let Some(b) = e.downcast_ref::<BuildError>() {
        match b {
            BuildError::OtherDatabase { .. } => Some("pass --force to build over it"),
            BuildError::NeedsRebuild { .. } => Some("hevpr build --force does"),
            BuildError::Refused { .. } => Some("--allow-changes accepts it (or --max-drop raises the share)"),
            BuildError::Tiles(TilesError::TooManyTiles { .. }) => Some("--max-tiles N raises the limit"),
            _ => None,
        }
    } else if let Some(t) = e.downcast_ref::<TilesError>() {
        match t {
            TilesError::TooManyTiles { .. } => Some("--max-tiles N raises the limit"),
            _ => None,
        }
    } else if let Some(w) = e.downcast_ref::<WeightsError>() {
        match w {
            WeightsError::UnknownFormat { .. } => Some("with --format"),
            _ => None,
        }
    } else if let Some(q) = e.downcast_ref::<QueryError>() {
        match q {
            QueryError::NoZone { .. } => Some("with --zone (e.g. 18N)"),
            _ => None,
        }
    } else if let Some(l) = e.downcast_ref::<LookupError>() {
        match l {
            LookupError::WrongEncoder { .. } | LookupError::WrongDims { .. } | LookupError::NoWeights { .. } => {
                Some("give it with --weights")
            }
            _ => None,
        }
    } else {
        None
    };
    match hint {
        Some(h) => format!("{e}; {h}").into(),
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
