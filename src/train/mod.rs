//! `hevpr train`: trains the Mona adapters and heads of both branches for a mission area from its own
//! imagery, with ground it never trains on held out, as the paper trains them: multi-similarity loss over
//! pairs picked by the multi-similarity miner, P places x K views per batch, AdamW. The backbone (and each
//! branch's LN_a) stays frozen, so it runs once per view into a memory-mapped f16 cache ([`cache`]) and a
//! step costs only the branches.
//!
//! A run writes the weights (an ordinary project weights file with its training provenance) and, beside
//! them, `<stem>.report/`: the loss and validation curves, the history, validation queries simulated inside
//! the holdout, and an evaluation of the untrained and the trained weights on databases of the holdout.
//! Its work folder holds the cache and the checkpoints that `--resume` continues from.

pub mod cache;
mod curves;
pub mod loss;
pub mod optim;
pub mod views;

use crate::encoder::weights::{self, Training, Weights, WeightsError};
use crate::encoder::{Branches, Config, Dropout, Encoder, EncoderError, Precision};
use crate::error::{AtPath, FileError, FileProblem};
use crate::imagery::Mosaic;
use crate::levels::Level;
use crate::recipe::Recipe;
use crate::tiles::Region;
use cache::{Cache, CacheWriter, RecordShape};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use indicatif::{ProgressBar, ProgressStyle};
use loss::MultiSimilarity;
use optim::AdamW;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;
use views::{Ground, PhotoStyle, Place};

/// Which branches a run trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum BranchChoice {
    /// The height branch and its GeM head.
    He,
    /// The place branch and its SALAD head.
    Vpr,
    Both,
}

impl BranchChoice {
    fn he(self) -> bool {
        self != BranchChoice::Vpr
    }

    fn vpr(self) -> bool {
        self != BranchChoice::He
    }
}

/// A training problem, naming the file or the option.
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
    Build(#[from] crate::build::BuildError),
    #[error(transparent)]
    Eval(#[from] crate::eval::EvalError),
    #[error(transparent)]
    Lookup(#[from] crate::search::LookupError),
    #[error("training: {0}")]
    Model(#[from] candle_core::Error),
    /// The loss became NaN or infinite.
    #[error("the loss diverged at step {step} ({loss}); the last good checkpoint ({checkpoint}) is kept: resume from it with a lower --lr")]
    Diverged { step: usize, loss: f32, checkpoint: String },
    /// Options that cannot train.
    #[error("{0}")]
    Options(String),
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
    pub steps: usize,
    /// P: places per place-branch batch.
    pub places_per_batch: usize,
    /// K: views per place in a batch (the tile and K - 1 photos).
    pub views: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub seed: u64,
    /// Continue from the work folder's checkpoint.
    pub resume: bool,
    /// Train for photos whose heading is known (small residual) or not (any).
    pub heading_known: bool,
    /// Training places drawn per level.
    pub places_per_level: usize,
    /// Photos cached per training place (each batch takes K - 1 of them).
    pub photos_per_place: usize,
    /// Validation places per level, inside the holdout.
    pub val_places_per_level: usize,
    pub checkpoint_every: usize,
    pub val_every: usize,
    /// Simulated queries of the final evaluation (0: no evaluation).
    pub eval_queries: usize,
    /// Adapter and SALAD dropout as the authors train; off for exact comparisons.
    pub dropout: bool,
    pub batch_size: usize,
    /// The backbone pass's arithmetic for the cache and the final evaluation; training itself is f32.
    pub precision: Precision,
    pub progress: bool,
}

impl TrainOptions {
    /// The defaults: the paper's 32 x 2 batches, holdout east.
    pub fn new(out: &Path) -> TrainOptions {
        TrainOptions {
            out: out.to_path_buf(),
            work: work_dir(out),
            init: None,
            branch: BranchChoice::Both,
            holdout: Region::East,
            steps: 600,
            places_per_batch: 32,
            views: 2,
            lr: 1e-4,
            weight_decay: 0.01,
            seed: 0,
            resume: false,
            heading_known: true,
            places_per_level: 60,
            photos_per_place: 3,
            val_places_per_level: 16,
            checkpoint_every: 100,
            val_every: 100,
            eval_queries: 300,
            dropout: true,
            batch_size: 16,
            precision: Precision::F32,
            progress: true,
        }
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

/// The trained variables, in name order, and the branches built over them.
pub struct Trainee {
    pub branches: Branches,
    pub vars: Vec<(String, Var)>,
}

fn trained(name: &str, choice: BranchChoice) -> bool {
    let branch = if name.starts_with("branches.he.") {
        choice.he()
    } else if name.starts_with("branches.vpr.") {
        choice.vpr()
    } else {
        false
    };
    branch && !name.contains(".norm_a.")
}

impl Trainee {
    /// Variables for the tensors `choice` trains (adapters and heads; never LN_a or the backbone); the
    /// rest of `tensors` stays constant.
    pub fn new(cfg: &Config, tensors: &HashMap<String, Tensor>, choice: BranchChoice) -> candle_core::Result<Trainee> {
        let mut map = HashMap::new();
        let mut vars = Vec::new();
        for (name, t) in tensors {
            if trained(name, choice) {
                let v = Var::from_tensor(&t.to_dtype(DType::F32)?)?;
                map.insert(name.clone(), v.as_tensor().clone());
                vars.push((name.clone(), v));
            } else if name.starts_with("branches.") || name.starts_with("backbone.norm.") {
                map.insert(name.clone(), t.clone());
            }
        }
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let branches = Branches::new(
            cfg,
            VarBuilder::from_tensors(map, DType::F32, &Device::Cpu),
            Precision::F32,
        )?;
        Ok(Trainee { branches, vars })
    }
}

/// Whether the two branches' LN_a are the same, so one cached stream serves both.
fn same_norm_a(cfg: &Config, t: &HashMap<String, Tensor>) -> candle_core::Result<bool> {
    for i in 0..cfg.depth {
        for p in ["weight", "bias"] {
            let a = &t[&format!("branches.he.blocks.{i}.norm_a.{p}")];
            let b = &t[&format!("branches.vpr.blocks.{i}.norm_a.{p}")];
            if a.sub(b)?.abs()?.max_all()?.to_scalar::<f32>()? != 0.0 {
                return Ok(false);
            }
        }
    }
    Ok(true)
}

/// A set of places and their cached views.
struct ViewSet {
    places: Vec<Place>,
    /// Views per place; view v of place p is record p * per_place + v (v = 0 is the tile).
    per_place: usize,
    cache: Cache,
}

impl ViewSet {
    fn view(&self, place: usize, v: usize) -> usize {
        place * self.per_place + v
    }
}

/// Renders and encodes the views of `places` into the cache `path`, resuming after its complete records.
#[allow(clippy::too_many_arguments)]
fn fill_cache(
    path: &Path,
    what: &str,
    encoder: &Encoder,
    mosaic: &Mosaic,
    recipe: &Recipe,
    levels: &[Level],
    places: Vec<Place>,
    per_place: usize,
    style: &PhotoStyle,
    seed: u64,
    shape: RecordShape,
    fingerprint: serde_json::Value,
    opts: &TrainOptions,
) -> Result<ViewSet, TrainError> {
    let mut w = CacheWriter::open(path, shape, &fingerprint)?;
    let total = places.len() * per_place;
    let bar = progress(opts.progress, total as u64, &format!("caching {what} views"));
    bar.set_position(w.len.min(total) as u64);
    let camera = recipe.camera();
    let size = encoder.config.image_size as u32;
    let mut reader = mosaic.reader()?;
    let model = encoder.model().branches();
    let mut first = w.len / per_place;
    while first < places.len() {
        let mut images = Vec::new();
        let mut p = first;
        while p < places.len() && images.len() < opts.batch_size.max(per_place) {
            let place = &places[p];
            let seed = seed ^ (p as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            let v = views::render_place(
                &mut reader,
                mosaic,
                &camera,
                &levels[place.level],
                place,
                per_place,
                size,
                style,
                seed,
            )?;
            images.extend(v);
            p += 1;
        }
        let skip = w.len - first * per_place;
        let x = crate::encoder::preprocess::batch(&images[skip..], size as usize, &Device::Cpu)?;
        let blocks = encoder.model().blocks(&x.to_device(encoder.device())?)?;
        // Stream 0 feeds the height branch when it is trained (else the place branch); stream 1, when
        // there is one, the place branch.
        let mut streams = vec![if opts.branch.he() {
            model.he_inputs(&blocks)?
        } else {
            model.vpr_inputs(&blocks)?
        }];
        if shape.streams == 2 {
            streams.push(model.vpr_inputs(&blocks)?);
        }
        for i in 0..images.len() - skip {
            let record: Vec<Vec<Tensor>> = streams
                .iter()
                .map(|s| s.iter().map(|t| t.get(i)?.to_device(&Device::Cpu)).collect())
                .collect::<candle_core::Result<_>>()?;
            w.append(&record)?;
            bar.inc(1);
        }
        first = p;
    }
    bar.finish_and_clear();
    let cache = Cache::open(path, shape, total)?;
    Ok(ViewSet {
        places,
        per_place,
        cache,
    })
}

fn progress(on: bool, len: u64, what: &str) -> ProgressBar {
    if !on {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(len);
    b.set_style(
        ProgressStyle::with_template(&format!(
            "{what} {{bar:40}} {{pos}}/{{len}} {{per_sec}} eta {{eta}} {{msg}}"
        ))
        .expect("template"),
    );
    b
}

/// Up to `p` places in random order, no two closer than max(200 m, the larger of their tile sides).
fn spaced_places(places: &[Place], levels: &[Level], p: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    let mut order: Vec<usize> = (0..places.len()).collect();
    order.shuffle(rng);
    let mut picked: Vec<usize> = Vec::new();
    for i in order {
        if picked.len() == p {
            break;
        }
        let a = &places[i];
        let ok = picked.iter().all(|&j| {
            let b = &places[j];
            let min = 200f64
                .max(levels[a.level].footprint_m.0)
                .max(levels[b.level].footprint_m.0);
            (a.x.0 - b.x.0).hypot(a.y.0 - b.y.0) >= min
        });
        if ok {
            picked.push(i);
        }
    }
    picked
}

/// The place batch of a step: its views and their labels (the place).
fn place_batch(set: &ViewSet, levels: &[Level], opts: &TrainOptions, rng: &mut ChaCha8Rng) -> (Vec<usize>, Vec<u64>) {
    let picked = spaced_places(&set.places, levels, opts.places_per_batch, rng);
    let mut views = Vec::new();
    let mut labels = Vec::new();
    for &p in &picked {
        let mut photos: Vec<usize> = (1..set.per_place).collect();
        photos.shuffle(rng);
        views.push(set.view(p, 0));
        for &v in photos.iter().take(opts.views - 1) {
            views.push(set.view(p, v));
        }
        labels.resize(views.len(), p as u64);
    }
    (views, labels)
}

/// The height batch of a step: about P x K views, an equal share per level, each from another place,
/// labelled with their level.
fn height_batch(set: &ViewSet, opts: &TrainOptions, rng: &mut ChaCha8Rng) -> (Vec<usize>, Vec<u64>) {
    let mut by_level: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (i, p) in set.places.iter().enumerate() {
        by_level.entry(p.level).or_default().push(i);
    }
    let mut levels: Vec<usize> = by_level.keys().copied().filter(|l| by_level[l].len() >= 2).collect();
    levels.shuffle(rng);
    levels.truncate(opts.places_per_batch);
    let per = (opts.places_per_batch * opts.views / levels.len().max(1)).max(2);
    let mut views = Vec::new();
    let mut labels = Vec::new();
    for l in levels {
        let mut places = by_level[&l].clone();
        places.shuffle(rng);
        for &p in places.iter().take(per) {
            views.push(set.view(p, rng.random_range(0..set.per_place)));
            labels.push(l as u64);
        }
    }
    (views, labels)
}

/// The step's generator: the same seed and step give the same batches and dropout masks.
fn step_rng(seed: u64, step: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(step as u64 + 1);
    rng
}

/// One descriptor per view.
type Rows = Vec<Vec<f32>>;

/// Descriptors of every view of a set, without gradients.
fn describe(
    t: &Trainee,
    set: &ViewSet,
    streams: (usize, usize),
    he: bool,
    vpr: bool,
) -> candle_core::Result<(Rows, Rows)> {
    let n = set.cache.len();
    let (mut h, mut p) = (Vec::new(), Vec::new());
    for start in (0..n).step_by(32) {
        let idx: Vec<usize> = (start..(start + 32).min(n)).collect();
        if he {
            let x = set.cache.inputs(&idx, streams.0, &Device::Cpu)?;
            h.extend(t.branches.height(&x, None)?.detach().to_vec2::<f32>()?);
        }
        if vpr {
            let x = set.cache.inputs(&idx, streams.1, &Device::Cpu)?;
            p.extend(t.branches.place(&x, None)?.detach().to_vec2::<f32>()?);
        }
    }
    Ok((h, p))
}

/// Validation on the holdout's cached views: each photo against every tile.
fn validate(
    t: &Trainee,
    set: &ViewSet,
    streams: (usize, usize),
    choice: BranchChoice,
    step: usize,
) -> candle_core::Result<ValLog> {
    let (h, p) = describe(t, set, streams, choice.he(), choice.vpr())?;
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    let tiles: Vec<usize> = (0..set.places.len()).map(|i| set.view(i, 0)).collect();
    let (mut place_ok, mut height_ok, mut n) = (0usize, 0usize, 0usize);
    for (pi, place) in set.places.iter().enumerate() {
        for v in 1..set.per_place {
            let q = set.view(pi, v);
            n += 1;
            let best = |d: &[Vec<f32>]| {
                (0..tiles.len())
                    .max_by(|&a, &b| dot(&d[q], &d[tiles[a]]).total_cmp(&dot(&d[q], &d[tiles[b]])))
                    .unwrap_or(0)
            };
            if !p.is_empty() {
                let b = &set.places[best(&p)];
                if (b.x.0 - place.x.0).hypot(b.y.0 - place.y.0) <= 100.0 {
                    place_ok += 1;
                }
            }
            if !h.is_empty() && set.places[best(&h)].level == place.level {
                height_ok += 1;
            }
        }
    }
    let frac = |k: usize| k as f64 / n.max(1) as f64;
    Ok(ValLog {
        step,
        place_r1_100m: (!p.is_empty()).then(|| frac(place_ok)),
        height_r1_level: (!h.is_empty()).then(|| frac(height_ok)),
    })
}

const CHECKPOINT: &str = "checkpoint.safetensors";

/// The checkpoint's own record: where the run stands.
#[derive(Debug, Serialize, Deserialize)]
struct CheckpointMeta {
    step: usize,
    fingerprint: serde_json::Value,
    history: Vec<StepLog>,
    validation: Vec<ValLog>,
    batch_places: Vec<usize>,
}

fn save_checkpoint(path: &Path, t: &Trainee, opt: &AdamW, meta: &CheckpointMeta) -> Result<(), TrainError> {
    let mut tensors: Vec<(String, Tensor)> = t
        .vars
        .iter()
        .map(|(n, v)| (format!("var.{n}"), v.as_tensor().clone()))
        .collect();
    tensors.extend(opt.state(&t.vars));
    let json = serde_json::to_string(meta).expect("json");
    let bytes = optim::serialize(&tensors, &json).at(path)?;
    crate::staging::write_atomic(path, &bytes)?;
    Ok(())
}

fn load_checkpoint(path: &Path, t: &Trainee, opt: &mut AdamW) -> Result<CheckpointMeta, TrainError> {
    let (tensors, json) = optim::deserialize(path)?;
    let meta: CheckpointMeta =
        serde_json::from_str(&json).map_err(|e| TrainError::file(path, format!("not a training checkpoint: {e}")))?;
    for (name, v) in &t.vars {
        let saved = tensors
            .get(&format!("var.{name}"))
            .ok_or_else(|| TrainError::file(path, format!("lacks {name}: a checkpoint of another architecture")))?;
        if saved.dims() != v.dims() {
            return Err(TrainError::file(
                path,
                format!(
                    "{name} is {:?}, not {:?}: a checkpoint of another architecture",
                    saved.dims(),
                    v.dims()
                ),
            ));
        }
        v.set(saved).at(path)?;
    }
    opt.restore(&t.vars, &tensors, meta.step).at(path)?;
    Ok(meta)
}

/// Trains and writes the weights file, its report and (unless turned off) the evaluation.
pub fn train(recipe: &Recipe, opts: &TrainOptions) -> Result<TrainSummary, TrainError> {
    let o = opts;
    if o.places_per_batch < 2 || o.views < 2 || o.steps == 0 {
        return Err(TrainError::Options(
            "--places-per-batch and --views must be 2 or more, --steps 1 or more".into(),
        ));
    }
    if !(o.lr.is_finite() && o.lr > 0.0) {
        return Err(TrainError::Options(format!(
            "--lr {} is not a positive learning rate",
            o.lr
        )));
    }
    if o.photos_per_place + 1 < o.views {
        return Err(TrainError::Options(format!(
            "{} cached photos per place cannot give {} views (the tile and K - 1 photos)",
            o.photos_per_place, o.views
        )));
    }
    let out_dir = o
        .out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !out_dir.is_dir() {
        return Err(TrainError::file(
            &o.out,
            format!("cannot write: {} is not a directory", out_dir.display()),
        ));
    }
    let work = work_dir(&o.out);
    let created = !work.exists();
    std::fs::create_dir_all(&work).map_err(|e| {
        TrainError::file(
            &o.out,
            format!("cannot create the run's work folder {}: {e}", work.display()),
        )
    })?;
    let result = run(recipe, o);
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

/// [`train`] after its options and output folder are checked.
fn run(recipe: &Recipe, opts: &TrainOptions) -> Result<TrainSummary, TrainError> {
    let o = opts;
    let start_path = match &o.init {
        Some(p) => p.clone(),
        None => weights::resolve(&recipe.encoder.weights)
            .map_err(|e| TrainError::file(&recipe.path, format!("encoder.weights: {e}")))?,
    };
    let start = weights::load(&start_path, &Device::Cpu)?;
    let cfg = start.config.clone();
    let tensors = start.tensors.clone();
    // The backbone pass for the cache reads the same tensors; the file is read once.
    let encoder = Encoder::from_weights(
        Weights {
            config: cfg.clone(),
            identity: start.identity.clone(),
            tensors: tensors.clone(),
        },
        crate::encoder::default_device(),
        o.precision,
    )?;

    let mut mosaic = Mosaic::open(recipe)?;
    mosaic.resolve_stretches()?;
    let area = crate::tiles::mission_area(recipe, &mosaic)?.rect;
    crate::tiles::check_scale(recipe, &mosaic, &area)?;
    let holdout = o.holdout.rect(&area).ok_or_else(|| {
        TrainError::file(
            &recipe.path,
            format!("--holdout {} lies outside the mission area", o.holdout),
        )
    })?;
    let camera = recipe.camera();
    let levels = recipe.levels();
    let train_style = PhotoStyle::training(o.heading_known);
    let val_style = PhotoStyle::validation(o.heading_known);
    let guard = views::guard_band(&levels);
    let ground = Ground { area, holdout, guard };
    let min_valid = recipe.tiles.min_valid_fraction;

    let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
    let mut reader = mosaic.reader()?;
    let train_places = views::sample_places(
        &mut reader,
        &mosaic,
        &camera,
        &levels,
        &area,
        &train_style,
        o.places_per_level,
        min_valid,
        |x, y, h| ground.trains(x, y, h),
        &mut rng,
    )?;
    if train_places.is_empty() {
        return Err(TrainError::file(
            &recipe.path,
            format!(
                "--holdout {} with its {:.0} m guard band leaves no training ground at any level",
                o.holdout, guard.0
            ),
        ));
    }
    let mut val_rng = ChaCha8Rng::seed_from_u64(o.seed ^ 0x005E_ED0F_0A11);
    let val_places = views::sample_places(
        &mut reader,
        &mosaic,
        &camera,
        &levels,
        &area,
        &val_style,
        o.val_places_per_level,
        min_valid,
        |x, y, h| ground.validates(x, y, h),
        &mut val_rng,
    )?;
    drop(reader);
    if train_places.len() < o.places_per_batch {
        return Err(TrainError::file(
            &recipe.path,
            format!(
                "the training ground outside --holdout {} holds {} places, fewer than --places-per-batch {}",
                o.holdout,
                train_places.len(),
                o.places_per_batch
            ),
        ));
    }
    if val_places.is_empty() {
        return Err(TrainError::file(
            &recipe.path,
            format!("--holdout {} is too small to hold one validation place", o.holdout),
        ));
    }

    // The cache.
    let shared = same_norm_a(&cfg, &tensors)?;
    let streams = if o.branch == BranchChoice::Both && !shared {
        2
    } else {
        1
    };
    let stream_of = (0, if streams == 2 { 1 } else { 0 });
    let shape = RecordShape {
        streams,
        depth: cfg.depth,
        tokens: cfg.grid() * cfg.grid() + 1,
        dim: cfg.hidden,
    };
    let recipe_sha = crate::checksum::sha256_hex(recipe.text.as_bytes());
    let fp = |what: &str, places: &[Place], style: &PhotoStyle, per_place: usize| {
        serde_json::json!({
            "what": what,
            "hevpr_version": env!("CARGO_PKG_VERSION"),
            "weights_sha256": start.identity.weights_sha256,
            "recipe_sha256": recipe_sha,
            "branch": o.branch,
            "streams": streams,
            "places": crate::checksum::sha256_hex(serde_json::to_string(places).expect("json").as_bytes()),
            "style": style,
            "per_place": per_place,
            "seed": o.seed,
            "precision": o.precision,
        })
    };
    let t_cache = Instant::now();
    let cache_dir = o.work.join("cache");
    let train_set = fill_cache(
        &cache_dir.join("train.f16"),
        "training",
        &encoder,
        &mosaic,
        recipe,
        &levels,
        train_places.clone(),
        o.photos_per_place + 1,
        &train_style,
        o.seed,
        shape,
        fp("train", &train_places, &train_style, o.photos_per_place + 1),
        o,
    )?;
    let val_set = fill_cache(
        &cache_dir.join("val.f16"),
        "validation",
        &encoder,
        &mosaic,
        recipe,
        &levels,
        val_places.clone(),
        2,
        &val_style,
        o.seed ^ 0x0A11_DA7E,
        shape,
        fp("val", &val_places, &val_style, 2),
        o,
    )?;
    let cache_s = t_cache.elapsed().as_secs_f64();
    drop(encoder);

    // The run.
    let trainee = Trainee::new(&cfg, &tensors, o.branch)?;
    let mut opt = AdamW::new(&trainee.vars, o.lr, o.weight_decay)?;
    let run_fp = serde_json::json!({
        "weights_sha256": start.identity.weights_sha256,
        "recipe_sha256": recipe_sha,
        "config": cfg,
        "branch": o.branch,
        "holdout": o.holdout.to_string(),
        "seed": o.seed,
        "places_per_batch": o.places_per_batch,
        "views": o.views,
        "lr": o.lr,
        "weight_decay": o.weight_decay,
        "heading_known": o.heading_known,
        "dropout": o.dropout,
        "train_cache": fp("train", &train_places, &train_style, o.photos_per_place + 1),
    });
    let ckpt = o.work.join(CHECKPOINT);
    let mut meta = CheckpointMeta {
        step: 0,
        fingerprint: run_fp.clone(),
        history: Vec::new(),
        validation: Vec::new(),
        batch_places: Vec::new(),
    };
    if o.resume && ckpt.exists() {
        meta = load_checkpoint(&ckpt, &trainee, &mut opt)?;
        if meta.fingerprint != run_fp {
            return Err(TrainError::file(
                &ckpt,
                "was written by a run with other weights, recipe or options: resume with the same ones, or drop --resume",
            ));
        }
    } else if ckpt.exists() {
        std::fs::remove_file(&ckpt).at(&ckpt)?;
    }
    let ms = MultiSimilarity::default();
    let bar = progress(o.progress, o.steps as u64, "training");
    bar.set_position(meta.step as u64);
    let t_train = Instant::now();
    let first_step = meta.step;
    let mut views_done = 0usize;
    if meta.validation.is_empty() {
        meta.validation
            .push(validate(&trainee, &val_set, stream_of, o.branch, 0)?);
    }
    while meta.step < o.steps {
        let step = meta.step + 1;
        let mut rng = step_rng(o.seed, step);
        let dropout = o
            .dropout
            .then(|| Dropout::new(ChaCha8Rng::seed_from_u64(rng.random()), 0.1, 0.3));
        let mut total: Option<Tensor> = None;
        let mut log = StepLog {
            step,
            place_loss: None,
            height_loss: None,
            place_pairs: (0, 0),
            height_pairs: (0, 0),
        };
        if o.branch.vpr() {
            let (idx, labels) = place_batch(&train_set, &levels, o, &mut rng);
            meta.batch_places.push(idx.len() / o.views);
            let x = train_set.cache.inputs(&idx, stream_of.1, &Device::Cpu)?;
            let e = trainee.branches.place(&x, dropout.as_ref())?;
            let (l, mined) = loss::loss(&e, &labels, &ms)?;
            log.place_loss = Some(l.to_scalar::<f32>()?);
            log.place_pairs = (mined.positives(), mined.negatives());
            views_done += idx.len();
            total = Some(l);
        }
        if o.branch.he() {
            let (idx, labels) = height_batch(&train_set, o, &mut rng);
            let x = train_set.cache.inputs(&idx, stream_of.0, &Device::Cpu)?;
            let e = trainee.branches.height(&x, dropout.as_ref())?;
            let (l, mined) = loss::loss(&e, &labels, &ms)?;
            log.height_loss = Some(l.to_scalar::<f32>()?);
            log.height_pairs = (mined.positives(), mined.negatives());
            views_done += idx.len();
            total = Some(match total {
                Some(t) => (t + l)?,
                None => l,
            });
        }
        let total = total.expect("a branch is trained");
        let value = total.to_scalar::<f32>()?;
        let diverged = |loss: f32| TrainError::Diverged {
            step,
            loss,
            checkpoint: if ckpt.exists() {
                ckpt.display().to_string()
            } else {
                "none yet".into()
            },
        };
        if !value.is_finite() {
            bar.abandon();
            return Err(diverged(value));
        }
        let grads = total.backward()?;
        opt.step(&trainee.vars, &grads)?;
        // A finite loss can still leave weights at infinity; the next forward pass would then be NaN.
        let weights_blew_up = trainee.vars.iter().any(|(_, v)| {
            v.as_tensor()
                .sum_all()
                .and_then(|s| s.to_scalar::<f32>())
                .is_ok_and(|s| !s.is_finite())
        });
        if weights_blew_up {
            bar.abandon();
            return Err(diverged(f32::NAN));
        }
        meta.step = step;
        meta.history.push(log);
        if step.is_multiple_of(o.val_every.max(1)) || step == o.steps {
            meta.validation
                .push(validate(&trainee, &val_set, stream_of, o.branch, step)?);
        }
        if step.is_multiple_of(o.checkpoint_every.max(1)) || step == o.steps {
            save_checkpoint(&ckpt, &trainee, &opt, &meta)?;
        }
        let last = meta.history.last().expect("logged");
        let rate = (step - first_step) as f64 / t_train.elapsed().as_secs_f64().max(1e-9);
        bar.set_message(format!(
            "loss place {} height {} | {rate:.2} steps/s",
            last.place_loss.map_or("-".into(), |l| format!("{l:.4}")),
            last.height_loss.map_or("-".into(), |l| format!("{l:.4}")),
        ));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let train_s = t_train.elapsed().as_secs_f64();

    // The weights file.
    let mut out_tensors = tensors.clone();
    for (name, v) in &trainee.vars {
        out_tensors.insert(name.clone(), v.as_tensor().detach());
    }
    let tail = |f: fn(&StepLog) -> Option<f32>| {
        let v: Vec<f32> = meta.history.iter().rev().take(20).filter_map(f).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f32>() / v.len() as f32)
    };
    let (final_place, final_height) = (tail(|l| l.place_loss), tail(|l| l.height_loss));
    let training = Training {
        recipe_sha256: recipe_sha.clone(),
        holdout: o.holdout.to_string(),
        guard_m: guard.0,
        branch: format!("{:?}", o.branch).to_lowercase(),
        heading: if o.heading_known { "known" } else { "unknown" }.into(),
        seed: o.seed,
        steps: o.steps,
        places_per_batch: o.places_per_batch,
        views: o.views,
        lr: o.lr,
        final_place_loss: final_place,
        final_height_loss: final_height,
        hevpr_version: env!("CARGO_PKG_VERSION").into(),
        start_weights_sha256: start.identity.weights_sha256.clone(),
        backbone_source: start.identity.source.clone(),
    };
    let identity = weights::Identity {
        architecture: cfg.architecture.clone(),
        source: format!(
            "{}; branches trained by hevpr train ({} steps, holdout {}, seed {})",
            start.identity.source, o.steps, o.holdout, o.seed
        ),
        seed: start.identity.seed,
        weights_sha256: String::new(),
        training: Some(training),
    };
    weights::save(
        &o.out,
        &Weights {
            config: cfg.clone(),
            identity,
            tensors: out_tensors,
        },
    )?;

    let batches = &meta.batch_places;
    let mut summary = TrainSummary {
        steps: o.steps,
        train_places: train_set.places.len(),
        val_places: val_set.places.len(),
        train_views: train_set.cache.len(),
        val_views: val_set.cache.len(),
        cache_bytes: (train_set.cache.len() + val_set.cache.len()) as u64 * shape.bytes(),
        cache_s,
        train_s,
        steps_per_s: (o.steps - first_step) as f64 / train_s.max(1e-9),
        views_per_s: views_done as f64 / train_s.max(1e-9),
        mean_places_per_batch: batches.iter().sum::<usize>() as f64 / batches.len().max(1) as f64,
        guard_m: guard.0,
        final_place_loss: final_place,
        final_height_loss: final_height,
        history: meta.history,
        validation: meta.validation,
        evaluation: None,
    };
    let report = report_dir(&o.out);
    std::fs::create_dir_all(&report).at(&report)?;
    curves::draw(&report.join("curves.png"), &summary)?;
    if o.eval_queries > 0 {
        summary.evaluation = Some(evaluate(recipe, &mosaic, &holdout, &start_path, o, &report)?);
    }
    let json = report.join("training.json");
    crate::staging::write_atomic(&json, serde_json::to_string_pretty(&summary).expect("json").as_bytes())?;
    Ok(summary)
}

/// A recipe for the holdout alone, encoded with `weights`: the mission recipe with its area cut to the
/// holdout rectangle (in the planning CRS) and its paths made absolute.
fn holdout_recipe(
    recipe: &Recipe,
    mosaic: &Mosaic,
    holdout: &geo::Rect,
    weights: &Path,
    path: &Path,
) -> Result<Recipe, TrainError> {
    let mut t: toml::Table = recipe.text.parse().map_err(|e| TrainError::file(&recipe.path, e))?;
    let area = t.entry("area").or_insert(toml::Value::Table(Default::default()));
    if let Some(a) = area.as_table_mut() {
        a.remove("polygon");
        a.insert("crs".into(), mosaic.epsg.to_string().into());
        let b = [holdout.min().x, holdout.min().y, holdout.max().x, holdout.max().y];
        a.insert("bbox".into(), toml::Value::Array(b.iter().map(|&v| v.into()).collect()));
    }
    if let Some(list) = t.get_mut("imagery").and_then(|v| v.as_array_mut()) {
        for (entry, spec) in list.iter_mut().zip(&recipe.imagery) {
            if let Some(e) = entry.as_table_mut() {
                let abs = std::path::absolute(&spec.path).at(&spec.path)?;
                e.insert("path".into(), abs.display().to_string().into());
            }
        }
    }
    let enc = t.entry("encoder").or_insert(toml::Value::Table(Default::default()));
    if let Some(e) = enc.as_table_mut() {
        let abs = std::path::absolute(weights).at(weights)?;
        e.insert("weights".into(), abs.display().to_string().into());
    }
    t.remove("output");
    let text = toml::to_string(&t).map_err(|e| TrainError::file(path, e))?;
    crate::staging::write_atomic(path, text.as_bytes())?;
    Ok(Recipe::load(path)?)
}

/// Validation queries inside the holdout (a new seed, another jitter), and the untrained and trained
/// weights each evaluated on a database of the holdout built with them. Returns the summary table.
fn evaluate(
    recipe: &Recipe,
    mosaic: &Mosaic,
    holdout: &geo::Rect,
    start: &Path,
    o: &TrainOptions,
    report: &Path,
) -> Result<String, TrainError> {
    use crate::eval::synth::{synth_queries, SynthOptions};
    let levels = recipe.levels();
    let queries = report.join("val-queries");
    let heights: Vec<crate::units::Metres> = levels.iter().map(|l| l.centre_m).collect();
    synth_queries(
        recipe,
        None,
        &queries,
        &SynthOptions {
            heights,
            count: o.eval_queries,
            width_px: 400,
            max_yaw: crate::units::Degrees(180.0),
            jitter: 0.12,
            min_valid_fraction: 0.98,
            within: Some(Region::Bbox([
                holdout.min().x,
                holdout.min().y,
                holdout.max().x,
                holdout.max().y,
            ])),
            seed: o.seed.wrapping_add(1_000_003),
        },
    )?;
    let set = crate::eval::queries::read(
        &queries.join(crate::eval::synth::QUERIES_CSV),
        crate::eval::QueryFormat::Auto,
        None,
    )
    .map_err(crate::eval::EvalError::from)?;
    let mut rows = Vec::new();
    for (name, weights) in [("untrained", start.to_path_buf()), ("trained", o.out.clone())] {
        let r = holdout_recipe(
            recipe,
            mosaic,
            holdout,
            &weights,
            &o.work.join(format!("holdout-{name}.toml")),
        )?;
        let db = o.work.join(format!("holdout-db-{name}"));
        let encoder = Encoder::load_with(&weights, o.precision)?;
        let mut b = crate::build::BuildOptions::new(&db);
        b.force = true;
        b.progress = o.progress;
        b.weights_path = Some(weights.clone());
        crate::build::build(&r, &encoder, &b)?;
        let locator = crate::search::Locator::open(&db, Some(&weights), 1 << 30, o.precision)?;
        let eval_opts = crate::eval::EvalOptions {
            thresholds_m: vec![100.0, 200.0],
            ks: vec![1, 5, 10],
            batch_size: o.batch_size,
            progress: o.progress,
            examples: 8,
            recipe: Some(r.path.clone()),
            command: std::env::args().collect(),
            fail_fast: true,
            headings: vec![crate::eval::HeadingMode::Known, crate::eval::HeadingMode::Unknown],
            rotations: 4,
        };
        let rep = crate::eval::evaluate(&locator, &set, &report.join(name), &eval_opts)?;
        rows.push((name, rep));
    }
    Ok(curves::comparison(&rows))
}
