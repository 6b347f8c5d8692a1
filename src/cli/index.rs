//! `hevpr index build` and `hevpr index rebuild`: a database's compact place index, in a new snapshot.

use super::check;
use super::common::{choice, human_bytes};
use super::CliResult;
use clap::builder::TypedValueParser;
use clap::{Args, Subcommand};
use hevpr::database::Manifest;
use hevpr::eval::selfcheck;
use hevpr::indexer::index::{build_index, IndexSummary};
use hevpr::quantise::{IndexKind, IndexSpec};
use std::path::PathBuf;
use std::process::ExitCode;

/// A database's place index: compact codes learned from its own descriptors.
#[derive(Args, Debug)]
pub struct IndexArgs {
    #[command(subcommand)]
    pub command: IndexCommand,
}

#[derive(Subcommand, Debug)]
pub enum IndexCommand {
    Build(BuildArgs),
    Rebuild(RebuildArgs),
}

/// Give a database a new place index in a new snapshot, without re-encoding a tile: codebooks trained
/// on its own descriptors (seeded), codes for every tile, then its self-check.
///
/// Example: hevpr index build build/sample-db --kind ivf-pq --bytes-per-tile 256
#[derive(Args, Debug)]
pub struct BuildArgs {
    /// The database directory.
    pub db: PathBuf,
    #[arg(long, value_parser = choice::<IndexKind>())]
    pub kind: IndexKind,
    /// Code bytes per tile, one per subspace; must divide the place descriptor's dimensions.
    #[arg(long, default_value_t = IndexSpec::DEFAULT_BYTES_PER_TILE, value_name = "B")]
    pub bytes_per_tile: usize,
    /// Inverted lists of ivf-pq [default: the tile count over 39, at most 1024].
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..).map(|v| v as usize))]
    pub lists: Option<usize>,
    /// Seed of the training sample and of every k-means.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub common: CommonArgs,
}

/// Retrain a database's codebooks (its index's kind, budget, lists and seed) on its descriptors as
/// they are now, and encode every tile again: when `hevpr info` says they are stale, or when asked.
///
/// Example: hevpr index rebuild build/sample-db
#[derive(Args, Debug)]
pub struct RebuildArgs {
    /// The database directory.
    pub db: PathBuf,
    #[command(flatten)]
    pub common: CommonArgs,
}

#[derive(Args, Debug)]
pub struct CommonArgs {
    /// Skip the self-check (the recipe's [self_check]) that ends it.
    #[arg(long)]
    pub no_self_check: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: IndexArgs) -> CliResult {
    let (db, spec, rebuild, common) = match a.command {
        IndexCommand::Build(b) => {
            if b.lists.is_some() && b.kind != IndexKind::IvfPq {
                return Err(format!("--lists: applies to --kind ivf-pq only, not {}", b.kind).into());
            }
            let tiles = Manifest::load(&b.db)?.tiles();
            let spec = IndexSpec {
                kind: b.kind,
                bytes_per_tile: b.bytes_per_tile,
                lists: b.lists.unwrap_or_else(|| IndexSpec::lists_for(tiles)),
                seed: b.seed,
            };
            (b.db, spec, false, b.common)
        }
        IndexCommand::Rebuild(r) => {
            let m = Manifest::load(&r.db)?;
            let Some(ix) = &m.index else {
                return Err(format!(
                    "{}: has no compact index to rebuild; give it one with hevpr index build",
                    r.db.join(hevpr::database::MANIFEST).display()
                )
                .into());
            };
            let spec = IndexSpec {
                kind: ix.kind,
                bytes_per_tile: ix.bytes_per_tile,
                lists: ix.lists,
                seed: ix.seed,
            };
            (r.db, spec, true, r.common)
        }
    };
    if spec.bytes_per_tile == 0 {
        return Err("--bytes-per-tile: must be at least 1".into());
    }
    let s = build_index(&db, spec, rebuild)?;
    let m = Manifest::load(&db)?;
    let recipe = selfcheck::stored_recipe(&db, &m)?;
    let checked = check::after_publish(&db, &recipe, None, common.no_self_check);
    if common.json {
        let j = serde_json::json!({"db": db, "index": s, "self_check": checked});
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        print_summary(&db, &s);
        if let Some(c) = &checked {
            check::print_check(c);
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn print_summary(db: &std::path::Path, s: &IndexSummary) {
    if let Some(note) = &s.note {
        println!("note: {note}");
    }
    match s.kind {
        IndexKind::Exact => println!(
            "{}: exact index (every full descriptor), snapshot {}",
            db.display(),
            s.snapshot
        ),
        kind => {
            println!(
                "{}: {kind} index, {} bytes per tile{}, {} tiles; codebooks trained on {} descriptors (seed {}), codes lose {:.1}% of their energy",
                db.display(),
                s.bytes_per_tile,
                if kind == IndexKind::IvfPq { format!(", {} lists", s.lists) } else { String::new() },
                s.tiles,
                s.trained_rows,
                s.seed,
                100.0 * s.trained_error
            );
            println!(
                "in memory: {} against {} for the exact index ({:.0} times smaller); codes shards written {}, reused {}; {:.1} s; snapshot {}",
                human_bytes(s.memory_bytes),
                human_bytes(s.exact_bytes),
                s.exact_bytes as f64 / s.memory_bytes.max(1) as f64,
                s.codes_written,
                s.codes_reused,
                s.seconds,
                s.snapshot
            );
        }
    }
}
