//! `hevpr train`: trains the Mona adapters and heads of both branches for a mission area from its own
//! imagery, with ground it never trains on held out, as the paper trains them: multi-similarity loss over
//! pairs picked by the multi-similarity miner, P places x K views per batch, AdamW. The backbone (and each
//! branch's LN_a) stays frozen, so it runs once per view into a memory-mapped f16 cache ([`cache`]) and a
//! step costs only the branches.
//!
//! A run (`TrainRun` in run.rs) goes by stages: the start weights, the ground (training and validation
//! places), the caches, the loop, the trained weights, the report. It writes the weights (an ordinary
//! project weights file with its training provenance) and, beside them, `<stem>.report/`: the loss and
//! validation curves, the history, validation queries simulated inside the holdout, and an evaluation of
//! the untrained and the trained weights on databases of the holdout (holdout.rs). Its work folder holds
//! the cache and the checkpoints that a resumed run continues from.

mod batches;
pub mod cache;
mod curves;
mod holdout;
pub mod loss;
pub mod optim;
mod run;
mod trainee;
pub mod views;

pub use trainee::Trainee;

use crate::encoder::weights::WeightsError;
use crate::encoder::{EncoderError, Precision};
use crate::error::{FileError, FileProblem, Remedy, Setting};
use crate::recipe::Recipe;
use crate::tiles::Region;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Which branches a run trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BranchChoice {
    /// The height branch and its GeM head.
    He,
    /// The place branch and its SALAD head.
    Vpr,
    Both,
}

crate::choices!(BranchChoice {
    He => "he": "the height branch and its GeM head",
    Vpr => "vpr": "the place branch and its SALAD head",
    Both => "both": "both branches",
});

impl BranchChoice {
    fn he(self) -> bool {
        self != BranchChoice::Vpr
    }

    fn vpr(self) -> bool {
        self != BranchChoice::He
    }
}

/// A training problem, naming the file or the setting.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    File(#[from] FileError),
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error(transparent)]
    Encoder(#[from] EncoderError),
    #[error(transparent)]
    Imagery(#[from] crate::imagery::ImageryError),
    #[error(transparent)]
    Tiles(#[from] crate::tiles::TilesError),
    #[error(transparent)]
    Recipe(#[from] crate::recipe::RecipeError),
    #[error(transparent)]
    Build(#[from] crate::indexer::BuildError),
    #[error(transparent)]
    Eval(#[from] crate::eval::EvalError),
    #[error(transparent)]
    Lookup(#[from] crate::search::LookupError),
    #[error("training: {0}")]
    Model(#[from] candle_core::Error),
    /// The loss became NaN or infinite.
    #[error("the loss diverged at step {step} ({loss}); the last good checkpoint ({checkpoint}) is kept: resume from it with a lower learning rate")]
    Diverged { step: usize, loss: f32, checkpoint: String },
    /// A batch size that cannot make pairs.
    #[error("{what} is {have}; training needs at least {need}")]
    TooSmall {
        what: &'static str,
        have: usize,
        need: usize,
        setting: Setting,
    },
    /// A learning rate that is not a positive number.
    #[error("the learning rate {lr} is not a positive number")]
    LearningRate { lr: f64 },
    /// Fewer cached photos per place than a batch takes views of it.
    #[error("{photos} cached photos per place cannot give {views} views (the tile and K - 1 photos)")]
    TooFewPhotos { photos: usize, views: usize },
    /// The held-out ground leaves nothing to train or validate on.
    #[error("{}: the holdout {holdout} {problem}", recipe.display())]
    Holdout {
        recipe: PathBuf,
        holdout: String,
        problem: String,
    },
    /// The training ground holds fewer places than a batch takes.
    #[error("{}: the training ground outside the holdout {holdout} holds {have} places, fewer than the {need} places per batch", recipe.display())]
    TooFewPlaces {
        recipe: PathBuf,
        holdout: String,
        have: usize,
        need: usize,
    },
    /// The view cache could not grow (a full disk, most often).
    #[error("{}: {error} (the cache holds {views} views of {view_mb:.1} MB; free space or put the work folder elsewhere)", path.display())]
    CacheWrite {
        path: PathBuf,
        views: usize,
        view_mb: f64,
        error: String,
    },
    /// The checkpoint to resume from was written by another run.
    #[error("{}: was written by a run with other weights, recipe or options: resume with the same ones, or start afresh", path.display())]
    OtherRun { path: PathBuf },
}

impl TrainError {
    /// What the user can change to get past this error.
    pub fn remedy(&self) -> Option<Remedy> {
        match self {
            TrainError::Diverged { .. } | TrainError::LearningRate { .. } => Some(Remedy::Set(Setting::LearningRate)),
            TrainError::TooSmall { setting, .. } => Some(Remedy::Set(*setting)),
            TrainError::TooFewPhotos { .. } => Some(Remedy::Set(Setting::PhotosPerPlace)),
            TrainError::Holdout { .. } => Some(Remedy::Set(Setting::Holdout)),
            TrainError::TooFewPlaces { .. } => Some(Remedy::Set(Setting::PlacesPerBatch)),
            TrainError::OtherRun { .. } => Some(Remedy::StartAfresh),
            TrainError::CacheWrite { .. } => Some(Remedy::Set(Setting::WorkFolder)),
            TrainError::File(_) | TrainError::Imagery(_) | TrainError::Recipe(_) | TrainError::Model(_) => None,
            TrainError::Weights(e) => e.remedy(),
            TrainError::Encoder(e) => e.remedy(),
            TrainError::Tiles(e) => e.remedy(),
            TrainError::Build(e) => e.remedy(),
            TrainError::Eval(e) => e.remedy(),
            TrainError::Lookup(e) => e.remedy(),
        }
    }
}

/// The optimiser's schedule.
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    pub steps: usize,
    /// P: places per place-branch batch.
    pub places_per_batch: usize,
    /// K: views per place in a batch (the tile and K - 1 photos).
    pub views: usize,
    /// AdamW's learning rate.
    pub lr: f64,
    /// AdamW's weight decay.
    pub weight_decay: f64,
    /// Seed of the places, views, batches and dropout masks.
    pub seed: u64,
    /// Steps between checkpoints.
    pub checkpoint_every: usize,
    /// Steps between validations on the holdout's cached views.
    pub val_every: usize,
    /// Adapter and SALAD dropout as the authors train; off for exact comparisons.
    pub dropout: bool,
}

impl Schedule {
    /// The paper's 32 x 2 batches, 600 steps of AdamW at 1e-4.
    pub const DEFAULT: Schedule = Schedule {
        steps: 600,
        places_per_batch: 32,
        views: 2,
        lr: 1e-4,
        weight_decay: 0.01,
        seed: 0,
        checkpoint_every: 100,
        val_every: 100,
        dropout: true,
    };
}

/// What a run draws from the imagery: places, their photos and the final evaluation's queries.
#[derive(Debug, Clone, PartialEq)]
pub struct Sampling {
    /// Training places drawn per level.
    pub places_per_level: usize,
    /// Photos cached per training place (each batch takes K - 1 of them).
    pub photos_per_place: usize,
    /// Validation places per level, inside the holdout.
    pub val_places_per_level: usize,
    /// Simulated queries of the final evaluation (0: no evaluation).
    pub eval_queries: usize,
    /// Train for photos whose heading is known (small residual) or not (any).
    pub heading_known: bool,
    /// How far training and validation photos, and the final evaluation's queries, differ from the map.
    pub realism: crate::render::RealismLevel,
}

impl Sampling {
    /// 60 places a level with 3 photos each, 16 validation places a level, 300 evaluation queries, heading
    /// known, no realism.
    pub const DEFAULT: Sampling = Sampling {
        places_per_level: 60,
        photos_per_place: 3,
        val_places_per_level: 16,
        eval_queries: 300,
        heading_known: true,
        realism: crate::render::RealismLevel::None,
    };
}

/// How a run trains.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// The trained weights file.
    pub out: PathBuf,
    /// Cache and checkpoints; `<out stem>.work` beside `out` by default.
    pub work: PathBuf,
    /// The weights training starts from; the recipe's encoder weights when `None`.
    pub init: Option<PathBuf>,
    pub branch: BranchChoice,
    /// Ground never rendered for training, with a guard band around it.
    pub holdout: Region,
    pub schedule: Schedule,
    pub sampling: Sampling,
    /// Continue from the work folder's checkpoint.
    pub resume: bool,
    /// Images per encoder batch of the cache pass and the evaluation.
    pub batch_size: usize,
    /// The backbone pass's arithmetic for the cache and the final evaluation; training itself is f32.
    pub precision: Precision,
    pub progress: bool,
    /// The command line that started the run, recorded in the evaluation reports.
    pub command: Vec<String>,
}

impl TrainOptions {
    /// The defaults: [`Schedule::DEFAULT`], [`Sampling::DEFAULT`], both branches, holdout east.
    pub fn new(out: &Path) -> TrainOptions {
        TrainOptions {
            out: out.to_path_buf(),
            work: work_dir(out),
            init: None,
            branch: BranchChoice::Both,
            holdout: Region::East,
            schedule: Schedule::DEFAULT,
            sampling: Sampling::DEFAULT,
            resume: false,
            batch_size: 16,
            precision: Precision::F32,
            progress: true,
            command: Vec::new(),
        }
    }

    /// Why these options cannot train, before anything is read.
    fn check(&self) -> Result<(), TrainError> {
        let s = &self.schedule;
        let small = |what, have, need, setting| TrainError::TooSmall {
            what,
            have,
            need,
            setting,
        };
        if s.places_per_batch < 2 {
            return Err(small(
                "the places per batch",
                s.places_per_batch,
                2,
                Setting::PlacesPerBatch,
            ));
        }
        if s.views < 2 {
            return Err(small("the views per place", s.views, 2, Setting::Views));
        }
        if s.steps == 0 {
            return Err(small("the number of steps", 0, 1, Setting::Steps));
        }
        if !(s.lr.is_finite() && s.lr > 0.0) {
            return Err(TrainError::LearningRate { lr: s.lr });
        }
        if self.sampling.photos_per_place + 1 < s.views {
            return Err(TrainError::TooFewPhotos {
                photos: self.sampling.photos_per_place,
                views: s.views,
            });
        }
        Ok(())
    }
}

/// `<out stem>.work` beside `out`.
pub fn work_dir(out: &Path) -> PathBuf {
    sibling(out, "work")
}

/// `<out stem>.report` beside `out`.
pub fn report_dir(out: &Path) -> PathBuf {
    sibling(out, "report")
}

fn sibling(out: &Path, what: &str) -> PathBuf {
    let stem = out
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    out.with_file_name(format!("{stem}.{what}"))
}

/// One logged step.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepLog {
    pub step: usize,
    pub place_loss: Option<f32>,
    pub height_loss: Option<f32>,
    /// Mined positive and negative pairs of the place batch.
    pub place_pairs: (usize, usize),
    pub height_pairs: (usize, usize),
}

/// One validation on the cached holdout views.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ValLog {
    pub step: usize,
    /// Photos whose nearest validation tile (place descriptor) lies within 100 m; None when the place
    /// branch is not trained.
    pub place_r1_100m: Option<f64>,
    /// Photos whose nearest validation tile (height descriptor) is of their level; None when the height
    /// branch is not trained.
    pub height_r1_level: Option<f64>,
}

/// What a run did.
#[derive(Debug, Clone, Serialize)]
pub struct TrainSummary {
    pub steps: usize,
    pub train_places: usize,
    pub val_places: usize,
    pub train_views: usize,
    pub val_views: usize,
    pub cache_bytes: u64,
    pub cache_s: f64,
    pub train_s: f64,
    pub steps_per_s: f64,
    pub views_per_s: f64,
    pub mean_places_per_batch: f64,
    pub guard_m: f64,
    pub final_place_loss: Option<f32>,
    pub final_height_loss: Option<f32>,
    pub history: Vec<StepLog>,
    pub validation: Vec<ValLog>,
    /// The evaluation summary table (markdown), when run.
    pub evaluation: Option<String>,
}

/// Trains and writes the weights file, its report and (unless turned off) the evaluation.
pub fn train(recipe: &Recipe, opts: &TrainOptions) -> Result<TrainSummary, TrainError> {
    opts.check()?;
    let out_dir = opts
        .out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !out_dir.is_dir() {
        return Err(TrainError::file(
            &opts.out,
            format!("cannot write: {} is not a directory", out_dir.display()),
        ));
    }
    let work = work_dir(&opts.out);
    let created = !work.exists();
    std::fs::create_dir_all(&work).map_err(|e| {
        TrainError::file(
            &opts.out,
            format!("cannot create the run's work folder {}: {e}", work.display()),
        )
    })?;
    let result = run::TrainRun::start(recipe, opts).and_then(run::TrainRun::finish);
    if result.is_err() && created && holds_no_file(&work) {
        // Nothing a resume could reuse was made.
        let _ = std::fs::remove_dir_all(&work);
    }
    result
}

/// Whether a folder tree holds folders only.
fn holds_no_file(dir: &Path) -> bool {
    std::fs::read_dir(dir).is_ok_and(|entries| {
        entries
            .filter_map(|e| e.ok())
            .all(|e| e.path().is_dir() && holds_no_file(&e.path()))
    })
}
