//! `hevpr build` and `hevpr info`.

use super::check;
use super::common::choice;
use super::common::human_bytes;
use super::CliResult;
use clap::Args;
use hevpr::database::{self, Manifest};
use hevpr::encoder::{Encoder, PrecisionChoice};
use hevpr::eval::selfcheck;
use hevpr::indexer::{self, BuildOptions, Part};
use hevpr::recipe::Recipe;
use hevpr::tiles;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

/// Build the whole map database of a recipe: tiles, both descriptors, shards, manifest. Rerun after an
/// interruption to resume.
///
/// Example: hevpr build recipes/sample.toml
#[derive(Args, Debug)]
pub struct BuildArgs {
    /// The recipe (TOML).
    pub recipe: PathBuf,
    /// Database directory (default: the recipe's [output] path).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Build over a database of another recipe or encoder.
    #[arg(long)]
    pub force: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// No progress bars.
    #[arg(long, short)]
    pub quiet: bool,
    /// Grid tiles a level may have.
    #[arg(long, default_value_t = tiles::DEFAULT_MAX_TILES)]
    pub max_tiles: usize,
    /// Build only part I of N (for example 2/3) into --out, a part folder for `hevpr assemble`.
    #[arg(long, requires = "out")]
    pub part: Option<Part>,
    /// The encoder's arithmetic (default: the recipe's encoder.precision, else auto: bf16 on CPUs with
    /// AMX or AVX512-BF16). The database records it.
    #[arg(long, value_parser = choice::<PrecisionChoice>())]
    pub precision: Option<PrecisionChoice>,
    /// Skip the self-check (the recipe's [self_check]) that ends the build.
    #[arg(long)]
    pub no_self_check: bool,
}

/// Check a complete set of part folders (`hevpr build --part I/N`) and write the database a single
/// build of their recipe makes.
///
/// Example: hevpr assemble parts/1 parts/2 parts/3 --out build/sample-db
#[derive(Args, Debug)]
pub struct AssembleArgs {
    /// The part folders, each once.
    #[arg(required = true)]
    pub parts: Vec<PathBuf>,
    /// The database directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// Skip the self-check (the recipe's [self_check]) that ends the assembly.
    #[arg(long)]
    pub no_self_check: bool,
}

pub fn run_assemble(a: AssembleArgs) -> CliResult {
    let (m, s) = indexer::assemble(&a.parts, &a.out)?;
    let recipe = selfcheck::stored_recipe(&a.out, &m)?;
    let check = check::after_publish(&a.out, &recipe, None, a.no_self_check);
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({"db": a.out, "summary": s, "snapshot": m.snapshot, "self_check": check})
            )?
        );
    } else {
        println!(
            "assembled {} (snapshot {}) from {} parts: {} tiles, {} height samples, {} shards ({} copied, {} merged), {}, {:.1} s",
            a.out.display(),
            m.snapshot,
            s.parts,
            s.tiles,
            s.height_samples,
            m.shards.len(),
            s.shards_copied,
            s.shards_merged,
            human_bytes(s.bytes),
            s.total_s
        );
        if let Some(c) = &check {
            check::print_check(c);
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Show a database's snapshot, levels, counts, bytes, encoder and recipe.
///
/// Example: hevpr info build/sample-db --verify
#[derive(Args, Debug)]
pub struct InfoArgs {
    /// The database directory.
    pub db: PathBuf,
    /// Print as JSON.
    #[arg(long)]
    pub json: bool,
    /// Check every shard's checksum, row count and schema.
    #[arg(long)]
    pub verify: bool,
}

pub fn run_build(a: BuildArgs) -> CliResult {
    let recipe = Recipe::load(&a.recipe)?;
    let out = match (&a.out, &recipe.output) {
        (Some(o), _) => o.clone(),
        (None, Some(o)) => o.path.clone(),
        (None, None) => {
            return Err(format!(
                "{}: output.path: missing; give [output] path or --out",
                recipe.path.display()
            )
            .into())
        }
    };
    let precision = a.precision.unwrap_or(recipe.encoder.precision).resolve()?;
    let (encoder, weights) = Encoder::for_recipe(&recipe, None, precision)?;
    let opts = BuildOptions {
        force: a.force,
        progress: !a.quiet && std::io::stderr().is_terminal(),
        max_tiles: a.max_tiles,
        weights_path: Some(weights.clone()),
        part: a.part,
        ..BuildOptions::new(&out)
    };
    let (manifest, s) = indexer::build(&recipe, &encoder, &opts)?;
    let check = match a.part {
        Some(_) => None,
        None => check::after_publish(&out, &recipe, Some((encoder, weights)), a.no_self_check),
    };
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({"db": out, "summary": s, "snapshot": manifest.snapshot, "self_check": check})
            )?
        );
        return Ok(ExitCode::SUCCESS);
    }
    if let Some(part) = a.part {
        println!(
            "built part {part} into {}: {} tiles, {} height samples, {} shards ({} written, {} reused), {}; assemble every part with hevpr assemble",
            out.display(),
            s.tiles_kept,
            s.height_samples,
            manifest.shards.len(),
            s.shards_written,
            s.shards_reused,
            human_bytes(s.bytes)
        );
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "built {} (snapshot {}): {} tiles in {} levels ({} dropped), {} height samples, {} shards ({} written, {} reused), {}",
        out.display(),
        manifest.snapshot,
        s.tiles_kept,
        manifest.levels.len(),
        s.tiles_dropped,
        s.height_samples,
        manifest.shards.len(),
        s.shards_written,
        s.shards_reused,
        human_bytes(s.bytes)
    );
    let images = (s.tiles_kept + s.height_samples) as f64;
    match &manifest.map {
        Some(map) => println!(
            "map {}: {} x {} px at {} m, {}",
            map.path,
            map.grid.width_px,
            map.grid.height_px,
            map.grid.gsd_m,
            human_bytes(map.bytes)
        ),
        None => println!("map: none (refine.map = false): lookups answer with tiles only"),
    }
    println!(
        "time {:.1} s ({:.2} images/s): read {:.1} s, encode {:.1} s, write {:.1} s, map {:.1} s",
        s.total_s,
        images / s.total_s.max(1e-9),
        s.read_s,
        s.encode_s,
        s.write_s,
        s.map_s
    );
    match &check {
        Some(c) => check::print_check(c),
        None if recipe.self_check.photos == 0 || a.no_self_check => {
            println!("self-check: off; lookups use hevpr's defaults")
        }
        None => {}
    }
    Ok(ExitCode::SUCCESS)
}

/// The place index: its kind, bytes per tile and memory against the exact index's, and whether its
/// codebooks are stale.
fn print_index(m: &Manifest) {
    let (dims, tiles) = (m.encoder.place_dims, m.tiles());
    let (exact_tile, exact) = exact_bytes(m);
    match &m.index {
        None => println!(
            "index    exact: {exact_tile} bytes per tile, {} of descriptors scanned in memory (hevpr index build DB --kind ivf-pq for codes)",
            human_bytes(exact)
        ),
        Some(ix) => {
            let mem = ix.memory_bytes(tiles, dims);
            println!(
                "index    {}: {} bytes per tile{} ({:.0} times smaller than {exact_tile}), {} in memory against {} exact; codebooks of {} trained on {} descriptors, seed {}, codes lose {:.1}% of their energy",
                ix.kind,
                ix.bytes_per_tile,
                if ix.lists > 1 { format!(", {} lists", ix.lists) } else { String::new() },
                exact_tile as f64 / ix.bytes_per_tile as f64,
                human_bytes(mem),
                human_bytes(exact),
                ix.created_by,
                ix.trained_rows,
                ix.seed,
                100.0 * ix.trained_error
            );
            if let Some(why) = ix.stale() {
                println!("         stale: {why}");
            }
        }
    }
}

/// Bytes per tile and in memory of the exact index of `m`'s tiles.
fn exact_bytes(m: &Manifest) -> (u64, u64) {
    let tile = m.encoder.place_dims as u64 * m.encoder.dtype.bytes();
    (tile, m.tiles() as u64 * tile)
}

/// `info --json`'s `place_index`.
fn index_json(m: &Manifest) -> serde_json::Value {
    let (dims, tiles) = (m.encoder.place_dims, m.tiles());
    let exact = exact_bytes(m);
    let (kind, bytes_per_tile, memory, stale) = match &m.index {
        Some(ix) => (
            ix.kind.to_string(),
            ix.bytes_per_tile as u64,
            ix.memory_bytes(tiles, dims),
            ix.stale(),
        ),
        None => ("exact".to_string(), exact.0, exact.1, None),
    };
    serde_json::json!({
        "kind": kind,
        "bytes_per_tile": bytes_per_tile,
        "memory_bytes": memory,
        "exact_bytes_per_tile": exact.0,
        "exact_memory_bytes": exact.1,
        "stale": stale,
    })
}

pub fn run_info(a: InfoArgs) -> CliResult {
    let m = Manifest::load(&a.db)?;
    if a.verify {
        m.verify(&a.db)?;
    }
    let history = database::snapshots::history(&a.db)?;
    if a.json {
        let mut v = serde_json::to_value(&m)?;
        v["total_bytes"] = m.total_bytes().into();
        v["verified"] = a.verify.into();
        v["place_index"] = index_json(&m);
        v["history"] = serde_json::to_value(&history)?;
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!("database {} snapshot {} ({})", a.db.display(), m.snapshot, m.created_by);
    println!("area     {} in EPSG:{}", m.area, m.epsg);
    println!("recipe   sha256 {} (its text: hevpr info --json)", m.recipe_sha256);
    println!(
        "encoder  {} {}-D place, {}-D height, {:?}, computed in {}, weights sha256 {}",
        m.encoder.architecture,
        m.encoder.place_dims,
        m.encoder.height_dims,
        m.encoder.dtype,
        m.encoder.precision,
        m.encoder.weights_sha256
    );
    println!("         {}", m.encoder.source);
    if let Some(w) = &m.weights_path {
        println!("         weights file {w}");
    }
    println!(
        "{:>5} {:>9} {:>11} {:>6} {:>7} {:>10}",
        "level", "height_m", "footprint_m", "tiles", "dropped", "bytes"
    );
    for l in &m.levels {
        let bytes: u64 = m.place_shards(l.index).map(|s| s.bytes).sum();
        println!(
            "{:>5} {:>9.0} {:>11.1} {:>6} {:>7} {:>10}",
            l.index,
            l.centre_m,
            l.footprint_m,
            l.tiles,
            l.dropped,
            human_bytes(bytes)
        );
    }
    let h = m.height_shard();
    if let Some(h) = h {
        println!("height database: {} samples, {}", h.rows, human_bytes(h.bytes));
    }
    match &m.map {
        Some(map) => println!(
            "map      {}: {} x {} px at {} m, EPSG:{}, {}, {}",
            map.path,
            map.grid.width_px,
            map.grid.height_px,
            map.grid.gsd_m,
            map.grid.epsg.0,
            map.format,
            human_bytes(map.bytes)
        ),
        None => println!("map      none: lookups answer with tiles only (refine.map = false, or built by older hevpr)"),
    }
    print_index(&m);
    match &m.self_check {
        Some(c) => check::print_check(c),
        None => println!(
            "self-check: none (lookups use hevpr's defaults: HE-VPR(5) and the shipped calibration); run hevpr check {}",
            a.db.display()
        ),
    }
    println!(
        "{} shards, {}{}",
        m.shards.len(),
        human_bytes(m.total_bytes()),
        if a.verify { ", all verified (and the map)" } else { "" }
    );
    println!("snapshots (hevpr rollback DB --to N):");
    for h in &history {
        println!(
            "  {:>4} {:>6} tiles {:>4} shards {:>10}{}{}",
            h.snapshot,
            h.tiles,
            h.shards,
            human_bytes(h.bytes),
            if h.live { "  live" } else { "" },
            if h.complete { "" } else { "  (files removed by gc)" }
        );
    }
    Ok(ExitCode::SUCCESS)
}
