//! `hevpr update`, `hevpr rollback` and `hevpr gc`: snapshots after imagery changes.

use super::common::choice;
use super::common::{human_bytes, with_flag_hint};
use super::CliResult;
use clap::Args;
use hevpr::database::{self, layout, snapshots, Manifest};
use hevpr::encoder::{Encoder, PrecisionChoice};
use hevpr::indexer::{self, BuildOptions, ChangePolicy};
use hevpr::recipe::{ImageryEdit, Recipe, RecipeEdit, RecipeError};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Re-encode only what changed after new imagery: from an edited recipe, or a new raster added on top
/// (or replacing a source); publishes a new snapshot.
///
/// Example: hevpr update build/sample-db --imagery new-2024.tif --replace haiti_rgbn_5m
#[derive(Args, Debug)]
pub struct UpdateArgs {
    /// The database directory.
    pub db: PathBuf,
    /// The edited recipe (imagery added, replaced or removed, new dates).
    #[arg(long, conflicts_with = "imagery")]
    pub recipe: Option<PathBuf>,
    /// A new raster: added on top of the recipe's imagery, or replacing `--replace NAME`.
    #[arg(long, required_unless_present = "recipe")]
    pub imagery: Option<PathBuf>,
    /// The source (its name, or its file's stem) that `--imagery` replaces.
    #[arg(long, requires = "imagery")]
    pub replace: Option<String>,
    /// Acquisition date of `--imagery`, YYYY-MM-DD.
    #[arg(long, requires = "imagery")]
    pub date: Option<String>,
    /// Accept an update that changes the CRS or the area, removes more than --max-drop of a level's
    /// tiles or leaves a level empty (refused otherwise, naming the change).
    #[arg(long)]
    pub allow_changes: bool,
    /// The share of a level's tiles (0-1) an update may remove without --allow-changes.
    #[arg(long, default_value_t = ChangePolicy::default().max_drop_share, value_parser = share)]
    pub max_drop: f64,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// No progress bars.
    #[arg(long, short)]
    pub quiet: bool,
    /// The encoder's arithmetic: auto keeps the database's (`hevpr info` shows it); another is refused.
    #[arg(long, value_parser = choice::<PrecisionChoice>(), default_value_t = PrecisionChoice::Auto)]
    pub precision: PrecisionChoice,
    /// Skip the self-check (the recipe's [self_check]) that ends an update.
    #[arg(long)]
    pub no_self_check: bool,
}

fn share(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Ok(v),
        _ => Err(format!("{s:?} is not a share between 0 and 1")),
    }
}

/// Make an earlier snapshot live again (its files must still exist).
///
/// Example: hevpr rollback build/sample-db --to 1
#[derive(Args, Debug)]
pub struct RollbackArgs {
    pub db: PathBuf,
    /// The snapshot number (see hevpr info).
    #[arg(long)]
    pub to: u64,
}

/// Remove shard files that no kept snapshot lists; with --keep, first forget all but the newest N
/// snapshots (never the live one).
///
/// Example: hevpr gc build/sample-db --keep 2
#[derive(Args, Debug)]
pub struct GcArgs {
    pub db: PathBuf,
    #[arg(long)]
    pub keep: Option<usize>,
}

/// The live recipe with `--imagery` added on top or replacing a source, every path made absolute;
/// written into `DB/recipes/` so the manifest can point at it. Also the stored file when this run made
/// it, to remove if the update fails.
fn edited_recipe(a: &UpdateArgs, m: &Manifest) -> Result<(Recipe, Option<PathBuf>), Box<dyn std::error::Error>> {
    let imagery = a.imagery.as_ref().expect("clap requires it");
    let manifest = a.db.join(database::MANIFEST);
    let base = m.recipe_path.as_ref().ok_or_else(|| {
        format!(
            "{}: recipe_path: absent (built by an older hevpr); give the edited recipe with --recipe",
            manifest.display()
        )
    })?;
    let base_dir = Path::new(base).parent().unwrap_or(Path::new("/"));
    let edit = ImageryEdit {
        path: std::fs::canonicalize(imagery).map_err(|e| format!("{}: {e}", imagery.display()))?,
        replace: a.replace.clone(),
        date: a.date.clone(),
    };
    let mut recipe = RecipeEdit::parse(&m.recipe, &manifest, base_dir)?;
    recipe.imagery(&edit).map_err(|e| match e {
        RecipeError::Invalid { .. } => format!("--replace: {e}"),
        other => other.to_string(),
    })?;
    let text = recipe.to_toml()?;
    let existed = layout::stored_recipe_path(&a.db, &text).exists();
    let path = layout::store_recipe(&a.db, &text)?;
    let created = (!existed).then(|| path.clone());
    match Recipe::parse(&path, &text) {
        Ok(r) => Ok((r, created)),
        Err(e) => {
            remove_stored(created.as_deref());
            Err(name_the_update(Box::new(e), &path, a))
        }
    }
}

/// An error that names the stored recipe, hevpr's own file, naming what the user gave instead.
fn name_the_update(e: Box<dyn std::error::Error>, stored: &Path, a: &UpdateArgs) -> Box<dyn std::error::Error> {
    let given = match &a.imagery {
        Some(i) => format!("{} updated with --imagery {}", a.db.display(), i.display()),
        None => return e,
    };
    with_flag_hint(e)
        .to_string()
        .replace(&stored.display().to_string(), &given)
        .into()
}

fn remove_stored(recipe: Option<&Path>) {
    if let Some(p) = recipe {
        let _ = std::fs::remove_file(p);
        if let Some(dir) = p.parent() {
            // Only when empty: other updates' recipes stay.
            let _ = std::fs::remove_dir(dir);
        }
    }
}

pub fn run_update(a: UpdateArgs) -> CliResult {
    let live = Manifest::load(&a.db)?;
    let (recipe, stored) = match &a.recipe {
        Some(r) => (Recipe::load(r)?, None),
        None => edited_recipe(&a, &live)?,
    };
    let result = update_with(&a, &live, &recipe);
    if result.is_err() {
        remove_stored(stored.as_deref());
    }
    result.map_err(|e| name_the_update(e, &recipe.path, &a))
}

fn update_with(a: &UpdateArgs, live: &Manifest, recipe: &Recipe) -> CliResult {
    let precision = a.precision.resolve_for_update(live.encoder.precision).map_err(|e| {
        let e = with_flag_hint(Box::new(e));
        format!("{}: {e}", a.db.join(hevpr::database::MANIFEST).display())
    })?;
    let (encoder, weights) = Encoder::for_recipe(recipe, live.weights_path.as_deref().map(Path::new), precision)?;
    let opts = BuildOptions {
        progress: !a.quiet && std::io::stderr().is_terminal(),
        weights_path: Some(weights.clone()),
        ..BuildOptions::new(&a.db)
    };
    let policy = ChangePolicy {
        allow: a.allow_changes,
        max_drop_share: a.max_drop,
    };
    let (m, s) = indexer::update(recipe, &encoder, &opts, policy)?;
    let check = super::check::after_publish(&a.db, recipe, Some((encoder, weights)), a.no_self_check);
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({"db": a.db, "summary": s, "self_check": check}))?
        );
        return Ok(ExitCode::SUCCESS);
    }
    if s.from_snapshot == s.to_snapshot {
        println!(
            "{}: nothing changed; snapshot {} stays live",
            a.db.display(),
            m.snapshot
        );
    } else {
        println!("{}: snapshot {} -> {}", a.db.display(), s.from_snapshot, s.to_snapshot);
    }
    println!(
        "{:>8} {:>7} {:>8} {:>6} {:>8}",
        "height_m", "kept", "changed", "added", "removed"
    );
    for l in &s.levels {
        println!(
            "{:>8} {:>7} {:>8} {:>6} {:>8}",
            l.centre_m, l.kept, l.changed, l.added, l.removed
        );
    }
    println!(
        "encoded {} images (kept {}), {} height samples changed; {} shards written ({}), {} kept; {:.1} s",
        s.encoded,
        s.reused,
        s.height_samples_changed,
        s.shards_written,
        human_bytes(s.bytes_written),
        s.shards_kept,
        s.total_s
    );
    if let Some(c) = &check {
        super::check::print_check(c);
    }
    Ok(ExitCode::SUCCESS)
}

pub fn run_rollback(a: RollbackArgs) -> CliResult {
    let m = snapshots::rollback(&a.db, a.to)?;
    println!("{}: snapshot {} is live", a.db.display(), m.snapshot);
    Ok(ExitCode::SUCCESS)
}

pub fn run_gc(a: GcArgs) -> CliResult {
    let s = snapshots::gc(&a.db, a.keep)?;
    println!(
        "{}: removed {} files ({}) and snapshots {:?}",
        a.db.display(),
        s.files_removed,
        human_bytes(s.bytes_removed),
        s.snapshots_removed
    );
    Ok(ExitCode::SUCCESS)
}
