//! `hevpr update`, `hevpr rollback` and `hevpr gc`: snapshots after imagery changes.

use super::build::weights_path;
use super::plan::human_bytes;
use super::CliResult;
use clap::Args;
use hevpr::database::{self, snapshots, BuildOptions, Manifest};
use hevpr::encoder::Encoder;
use hevpr::recipe::Recipe;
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
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// No progress bars.
    #[arg(long, short)]
    pub quiet: bool,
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

fn absolute(base: &Path, p: &str) -> String {
    let path = Path::new(p);
    if path.is_absolute() {
        p.to_string()
    } else {
        base.join(path).display().to_string()
    }
}

/// The live recipe with `imagery` added on top or replacing a source, every path made absolute; written
/// into `DB/recipes/` so the manifest can point at it.
fn edited_recipe(a: &UpdateArgs, m: &Manifest) -> Result<Recipe, Box<dyn std::error::Error>> {
    let imagery = a.imagery.as_ref().expect("clap requires it");
    let manifest = a.db.join(database::MANIFEST);
    let base = m.recipe_path.as_ref().ok_or_else(|| {
        format!(
            "{}: recipe_path: absent (built by an older hevpr); give the edited recipe with --recipe",
            manifest.display()
        )
    })?;
    let base_dir = Path::new(base).parent().unwrap_or(Path::new("/")).to_path_buf();
    let new_path = std::fs::canonicalize(imagery).map_err(|e| format!("{}: {e}", imagery.display()))?;
    let mut t: toml::Table = m
        .recipe
        .parse()
        .map_err(|e| format!("{}: recipe: {e}", manifest.display()))?;
    let fix = |v: &mut toml::Value| {
        if let Some(s) = v.as_str() {
            *v = toml::Value::String(absolute(&base_dir, s));
        }
    };
    if let Some(p) = t.get_mut("area").and_then(|a| a.get_mut("polygon")) {
        fix(p);
    }
    if let Some(w) = t.get_mut("encoder").and_then(|e| e.get_mut("weights")) {
        if w.as_str() != Some("default") {
            fix(w);
        }
    }
    t.remove("output");
    let list = t
        .get_mut("imagery")
        .and_then(|v| v.as_array_mut())
        .ok_or_else(|| format!("{}: recipe: no [[imagery]]", manifest.display()))?;
    for e in list.iter_mut() {
        if let Some(p) = e.get_mut("path") {
            fix(p);
        }
    }
    let stem = |p: &str| {
        Path::new(p)
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let mut entry = toml::Table::new();
    entry.insert("path".into(), toml::Value::String(new_path.display().to_string()));
    if let Some(d) = &a.date {
        entry.insert("date".into(), toml::Value::String(d.clone()));
    }
    match &a.replace {
        Some(name) => {
            let names: Vec<String> = list
                .iter()
                .map(|e| {
                    e.get("name")
                        .and_then(|n| n.as_str())
                        .map(String::from)
                        .unwrap_or_else(|| stem(e.get("path").and_then(|p| p.as_str()).unwrap_or("")))
                })
                .collect();
            let i = names.iter().position(|n| n == name).ok_or_else(|| {
                format!(
                    "--replace: the recipe has no imagery named {name:?} (it has {})",
                    names.join(", ")
                )
            })?;
            let old = list[i].as_table_mut().expect("imagery entries are tables");
            old.insert("path".into(), entry["path"].clone());
            old.remove("date");
            if let Some(d) = entry.get("date") {
                old.insert("date".into(), d.clone());
            }
        }
        None => {
            entry.insert(
                "name".into(),
                toml::Value::String(stem(&new_path.display().to_string())),
            );
            list.push(toml::Value::Table(entry));
        }
    }
    let text = toml::to_string(&t)?;
    let dir = a.db.join("recipes");
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let path = dir.join(format!("{}.toml", &database::sha256_hex(text.as_bytes())[..16]));
    std::fs::write(&path, &text).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(Recipe::parse(&path, &text)?)
}

pub fn run_update(a: UpdateArgs) -> CliResult {
    let live = Manifest::load(&a.db)?;
    let recipe = match &a.recipe {
        Some(r) => Recipe::load(r)?,
        None => edited_recipe(&a, &live)?,
    };
    let encoder = Encoder::load(&weights_path(&recipe)?)?;
    let opts = BuildOptions {
        out: a.db.clone(),
        force: false,
        progress: !a.quiet && std::io::stderr().is_terminal(),
    };
    let (m, s) = database::update(&recipe, &encoder, &opts)?;
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({"db": a.db, "summary": s}))?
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
