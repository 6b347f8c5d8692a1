//! `hevpr tiles`: cut every level's tiles to PNG plus a Parquet tile index.

use super::CliResult;
use clap::Args;
use hevpr::imagery::Mosaic;
use hevpr::recipe::Recipe;
use hevpr::tiles;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

/// Cut the tiles of a recipe into a directory: centre_m=<height>/<tile_id>.png and tiles.parquet.
///
/// Example: hevpr tiles recipes/sample.toml --out build/sample-tiles --levels 125,175
#[derive(Args, Debug)]
pub struct TilesArgs {
    /// The recipe (TOML).
    pub recipe: PathBuf,
    /// Output directory; replaced whole when the new tile set is complete.
    #[arg(long)]
    pub out: PathBuf,
    /// Only these levels, by centre height in metres (comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub levels: Vec<u32>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
    /// Grid tiles a level may have.
    #[arg(long, default_value_t = tiles::DEFAULT_MAX_TILES)]
    pub max_tiles: usize,
}

pub fn run(args: TilesArgs) -> CliResult {
    let recipe = Recipe::load(&args.recipe)?;
    let mut mosaic = Mosaic::open(&recipe)?;
    let mut plan = tiles::plan(&recipe, &mosaic, args.max_tiles)?;
    if !args.levels.is_empty() {
        plan.select_levels(&args.levels).map_err(|e| format!("--levels: {e}"))?;
    }
    let progress = !args.quiet && std::io::stderr().is_terminal();
    let summary = tiles::cut_tiles(&recipe, &mut mosaic, &plan, &args.out, progress)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!("{:>9} {:>11} {:>6} {:>7}", "height_m", "footprint_m", "kept", "dropped");
    for l in &summary.levels {
        println!(
            "{:>9.0} {:>11.1} {:>6} {:>7}",
            l.height_m.0, l.footprint_m.0, l.kept, l.dropped
        );
    }
    let kept: usize = summary.levels.iter().map(|l| l.kept).sum();
    let dropped: usize = summary.levels.iter().map(|l| l.dropped).sum();
    let secs = summary.elapsed.as_secs_f64();
    println!(
        "{} tiles written to {} ({} dropped, {} read) in {:.2} s, {:.1} tiles/s",
        kept,
        summary.out.display(),
        dropped,
        summary.tiles_read,
        secs,
        summary.tiles_read as f64 / secs.max(1e-9)
    );
    Ok(ExitCode::SUCCESS)
}
