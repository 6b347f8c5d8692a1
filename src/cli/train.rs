//! `hevpr train`: the branches trained for a mission area from its own imagery.

use super::common::choice;
use super::CliResult;
use clap::Args;
use hevpr::recipe::Recipe;
use hevpr::tiles::Region;
use hevpr::train::{self, BranchChoice, Sampling, Schedule, TrainOptions};
use std::path::PathBuf;
use std::process::ExitCode;

/// Train the adapters and heads of both branches on RECIPE's imagery (backbone frozen), starting from the
/// recipe's encoder weights, with the --holdout ground never rendered for training; then evaluate the
/// untrained and trained weights there.
///
/// Example: hevpr train recipes/sample.toml --out models/sample-trained.safetensors --holdout east
#[derive(Args, Debug)]
#[command(next_help_heading = "Run")]
pub struct TrainArgs {
    /// The recipe whose imagery, camera and levels give the views.
    pub recipe: PathBuf,
    /// The trained weights file; its report goes to <stem>.report/ beside it.
    #[arg(long)]
    pub out: PathBuf,
    /// Start from these weights instead of the recipe's encoder weights.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Branches to train.
    #[arg(long, value_parser = choice::<BranchChoice>(), default_value_t = BranchChoice::Both)]
    pub branch: BranchChoice,
    /// Ground held out: east, west, north, south (halves of the mission area) or MIN_X,MIN_Y,MAX_X,MAX_Y in
    /// metres in the planning CRS.
    #[arg(long, default_value = "east", value_parser = clap::value_parser!(Region))]
    pub holdout: Region,
    /// Optimiser steps.
    #[arg(long, default_value_t = Schedule::DEFAULT.steps, help_heading = "Schedule")]
    pub steps: usize,
    /// P: places per batch.
    #[arg(long, default_value_t = Schedule::DEFAULT.places_per_batch, help_heading = "Schedule")]
    pub places_per_batch: usize,
    /// K: views per place (its tile and K - 1 photos).
    #[arg(long, default_value_t = Schedule::DEFAULT.views, help_heading = "Schedule")]
    pub views: usize,
    /// AdamW learning rate.
    #[arg(long, default_value_t = Schedule::DEFAULT.lr, help_heading = "Schedule")]
    pub lr: f64,
    /// AdamW weight decay.
    #[arg(long, default_value_t = Schedule::DEFAULT.weight_decay, help_heading = "Schedule")]
    pub weight_decay: f64,
    /// Seed of the places, views, batches and dropout masks.
    #[arg(long, default_value_t = Schedule::DEFAULT.seed, help_heading = "Schedule")]
    pub seed: u64,
    /// Continue from the work folder's last checkpoint (same recipe, weights and options).
    #[arg(long)]
    pub resume: bool,
    /// Photos as of a known heading (turned north-up, 10 degrees of error) or of an unknown one (any).
    #[arg(long, value_parser = choice::<hevpr::eval::HeadingMode>(), default_value_t = hevpr::eval::HeadingMode::Known, help_heading = "Sampling")]
    pub heading: hevpr::eval::HeadingMode,
    /// Training places drawn per level.
    #[arg(long, default_value_t = Sampling::DEFAULT.places_per_level, help_heading = "Sampling")]
    pub places_per_level: usize,
    /// Photos cached per training place.
    #[arg(long, default_value_t = Sampling::DEFAULT.photos_per_place, help_heading = "Sampling")]
    pub photos_per_place: usize,
    /// Validation places per level, inside the holdout.
    #[arg(long, default_value_t = Sampling::DEFAULT.val_places_per_level, help_heading = "Sampling")]
    pub val_places_per_level: usize,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = Schedule::DEFAULT.checkpoint_every, help_heading = "Schedule")]
    pub checkpoint_every: usize,
    /// Steps between validations on the holdout's cached views.
    #[arg(long, default_value_t = Schedule::DEFAULT.val_every, help_heading = "Schedule")]
    pub val_every: usize,
    /// Simulated queries of the final evaluation inside the holdout (0: none).
    #[arg(long, default_value_t = Sampling::DEFAULT.eval_queries, help_heading = "Sampling")]
    pub eval_queries: usize,
    /// How far the training and validation photos and the evaluation's queries differ from the map
    /// (synth-queries' presets).
    #[arg(long, value_parser = choice::<hevpr::render::RealismLevel>(), default_value_t = Sampling::DEFAULT.realism, help_heading = "Sampling")]
    pub realism: hevpr::render::RealismLevel,
    /// Train without dropout.
    #[arg(long, help_heading = "Schedule")]
    pub no_dropout: bool,
    /// Cache and checkpoints [default: <stem>.work beside --out].
    #[arg(long)]
    pub work: Option<PathBuf>,
    /// No progress bars.
    #[arg(short, long)]
    pub quiet: bool,
    /// The arithmetic of the frozen backbone's pass for the cache and of the final evaluation (default:
    /// the recipe's encoder.precision, else auto). The branches train in f32.
    #[arg(long, value_parser = choice::<hevpr::encoder::PrecisionChoice>())]
    pub precision: Option<hevpr::encoder::PrecisionChoice>,
}

pub fn run(a: TrainArgs) -> CliResult {
    let recipe = Recipe::load(&a.recipe)?;
    let mut o = TrainOptions::new(&a.out);
    o.work = a.work.clone().unwrap_or_else(|| train::work_dir(&a.out));
    o.init = a.init.clone();
    o.branch = a.branch;
    o.holdout = a.holdout;
    o.schedule = Schedule {
        steps: a.steps,
        places_per_batch: a.places_per_batch,
        views: a.views,
        lr: a.lr,
        weight_decay: a.weight_decay,
        seed: a.seed,
        checkpoint_every: a.checkpoint_every,
        val_every: a.val_every,
        dropout: !a.no_dropout,
    };
    o.sampling = Sampling {
        places_per_level: a.places_per_level,
        photos_per_place: a.photos_per_place,
        val_places_per_level: a.val_places_per_level,
        eval_queries: a.eval_queries,
        heading_known: a.heading == hevpr::eval::HeadingMode::Known,
        realism: a.realism,
    };
    o.resume = a.resume;
    o.command = std::env::args().collect();
    o.batch_size = recipe.encoder.batch_size;
    o.precision = a.precision.unwrap_or(recipe.encoder.precision).resolve()?;
    o.progress = !a.quiet;
    let s = train::train(&recipe, &o)?;
    let loss = |l: Option<f32>| l.map_or("-".into(), |v| format!("{v:.4}"));
    println!(
        "trained  {} steps on {} places ({} views, {:.1} MB cached in {:.0} s), holdout {} with a {:.0} m guard band",
        s.steps,
        s.train_places,
        s.train_views,
        s.cache_bytes as f64 / 1e6,
        s.cache_s,
        a.holdout,
        s.guard_m
    );
    println!(
        "speed    {:.2} steps/s, {:.1} views/s, {:.1} places per batch",
        s.steps_per_s, s.views_per_s, s.mean_places_per_batch
    );
    println!(
        "loss     place {} height {} (mean of the last 20 steps)",
        loss(s.final_place_loss),
        loss(s.final_height_loss)
    );
    if let (Some(f), Some(l)) = (s.validation.first(), s.validation.last()) {
        let change = |a: Option<f64>, b: Option<f64>| match (a, b) {
            (Some(a), Some(b)) => format!("{:.1}% -> {:.1}%", 100.0 * a, 100.0 * b),
            _ => "not trained".to_string(),
        };
        println!(
            "holdout  cached views: place R@1 within 100 m {}, height R@1 {}",
            change(f.place_r1_100m, l.place_r1_100m),
            change(f.height_r1_level, l.height_r1_level)
        );
    }
    println!("weights  {}", a.out.display());
    println!("report   {}", train::report_dir(&a.out).display());
    if let Some(t) = &s.evaluation {
        println!("\n{t}");
    }
    Ok(ExitCode::SUCCESS)
}
