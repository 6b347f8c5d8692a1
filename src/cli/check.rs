//! `hevpr check`, and the self-check that ends `build`, `assemble` and `update`.

use super::common::{choice, SearchArgs};
use super::CliResult;
use clap::Args;
use hevpr::database::{snapshots, Manifest, SelfCheckEntry};
use hevpr::encoder::Encoder;
use hevpr::eval::selfcheck::{self, CheckOptions};
use hevpr::recipe::{Recipe, SelfCheckSpec, DEFAULT_CHECK_PHOTOS, MAX_CHECK_PHOTOS};
use hevpr::render::RealismLevel;
use hevpr::search::{Locator, Searcher, DEFAULT_BUDGET_BYTES};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Measure a database on photos simulated from its own imagery, and record the lookup defaults and
/// confidence calibration chosen from that in its live snapshot (as build and update do at their end).
///
/// Example: hevpr check build/sample-db --photos 300 --realism hard
#[derive(Args, Debug)]
pub struct CheckArgs {
    /// The database directory.
    pub db: PathBuf,
    /// Photos to simulate [default: the recipe's self_check.photos, else 200].
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=MAX_CHECK_PHOTOS as i64))]
    pub photos: Option<u32>,
    /// Their seed [default: the recipe's self_check.seed].
    #[arg(long)]
    pub seed: Option<u64>,
    /// How far they differ from the map [default: the recipe's self_check.realism].
    #[arg(long, value_parser = choice::<RealismLevel>())]
    pub realism: Option<RealismLevel>,
    /// Print the check as JSON.
    #[arg(long)]
    pub json: bool,
    /// No progress bars.
    #[arg(long, short)]
    pub quiet: bool,
    #[command(flatten)]
    pub search: SearchArgs,
}

pub fn run(a: CheckArgs) -> CliResult {
    let locator = a.search.open(&a.db)?;
    let recipe = selfcheck::stored_recipe(&a.db, &locator.searcher().manifest)?;
    let spec = SelfCheckSpec {
        photos: match (a.photos, recipe.self_check.photos) {
            (Some(p), _) => p as usize,
            (None, 0) => DEFAULT_CHECK_PHOTOS,
            (None, p) => p,
        },
        seed: a.seed.unwrap_or(recipe.self_check.seed),
        realism: a.realism.unwrap_or(recipe.self_check.realism),
    };
    let opts = CheckOptions {
        spec,
        ..CheckOptions::of(&recipe, !a.quiet && std::io::stderr().is_terminal())
    };
    let check = selfcheck::run(&recipe, &locator, &opts)?;
    let m = snapshots::record_check(&a.db, &locator.searcher().manifest, check)?;
    let check = m.self_check.as_ref().expect("just recorded");
    if a.json {
        println!("{}", serde_json::to_string_pretty(check)?);
    } else {
        print_check(check);
        println!("recorded in snapshot {} of {}", m.snapshot, a.db.display());
    }
    Ok(ExitCode::SUCCESS)
}

/// The summary line of a check, and its advice.
pub fn print_check(c: &SelfCheckEntry) {
    println!("{}", selfcheck::summary(c));
    match &c.advice {
        Some(advice) => println!("advice: {advice}"),
        None if c.lookup.full => println!(
            "note: no number of height hits is sure, on {} photos, to stay within {} points of full search; \
             more photos narrow the bound (hevpr check DB --photos N)",
            c.photos, c.tolerance_points
        ),
        None => {}
    }
}

/// The self-check at the end of a build or an update of `db` (published with `encoder` from its weights
/// file, or with the weights its manifest names when None): run unless `skip`, the recipe sets none, or
/// the live snapshot holds one of the same photos. A check that cannot run is reported and leaves the
/// database as published.
pub fn after_publish(
    db: &Path,
    recipe: &Recipe,
    encoder: Option<(Encoder, PathBuf)>,
    skip: bool,
) -> Option<SelfCheckEntry> {
    let spec = recipe.self_check;
    if skip || spec.photos == 0 {
        return None;
    }
    let live = Manifest::load(db).ok()?;
    if let Some(c) = &live.self_check {
        if (c.photos, c.seed, c.realism) == (spec.photos, spec.seed, spec.realism) {
            return Some(c.clone());
        }
    }
    let checked = || -> Result<SelfCheckEntry, Box<dyn std::error::Error>> {
        let locator = match encoder {
            Some((encoder, weights)) => Locator::new(Searcher::open(db)?, encoder, weights)?,
            None => Locator::open(db, None, DEFAULT_BUDGET_BYTES, live.encoder.precision)?,
        };
        let progress = std::io::stderr().is_terminal();
        let check = selfcheck::run(recipe, &locator, &CheckOptions::of(recipe, progress))?;
        let m = snapshots::record_check(db, &locator.searcher().manifest, check)?;
        Ok(m.self_check.expect("just recorded"))
    };
    match checked() {
        Ok(c) => Some(c),
        Err(e) => {
            eprintln!(
                "hevpr: self-check not run ({e}); lookups use hevpr's defaults; rerun it with hevpr check {}",
                db.display()
            );
            None
        }
    }
}
