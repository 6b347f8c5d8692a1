//! `hevpr plan`: levels, footprints, tile counts and storage estimates, from imagery metadata only.

use super::CliResult;
use clap::Args;
use hevpr::imagery::{Mosaic, Source};
use hevpr::recipe::Recipe;
use hevpr::tiles::{self, TilePlan};
use hevpr::units::Metres;
use serde::Serialize;
use std::path::PathBuf;
use std::process::ExitCode;

/// Dimensions of the place descriptor (SALAD: 64 clusters x 128 + 256 token).
pub const PLACE_DIMS: u64 = 8448;
/// Dimensions of the height descriptor (GeM head).
pub const HEIGHT_DIMS: u64 = 128;

/// Plan the height levels and tile grids of a recipe without reading pixels.
///
/// Example: hevpr plan recipes/sample.toml --json
#[derive(Args, Debug)]
pub struct PlanArgs {
    /// The recipe (TOML).
    pub recipe: PathBuf,
    /// Print the plan as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct LevelReport {
    index: usize,
    centre_m: Metres,
    min_m: Metres,
    max_m: Metres,
    footprint_m: Metres,
    footprint_source_px: f64,
    grid_tiles: usize,
    kept_estimate: usize,
    dropped_estimate: usize,
    place_bytes_f16: u64,
    place_bytes_f32: u64,
    height_bytes_f16: u64,
    height_bytes_f32: u64,
}

#[derive(Serialize)]
struct PlanReport<'a> {
    recipe: PathBuf,
    area: &'a str,
    epsg: u32,
    area_bbox_m: [f64; 4],
    camera: hevpr::camera::Camera,
    hfov_deg: f64,
    sources: &'a [Source],
    place_dims: u64,
    height_dims: u64,
    levels: Vec<LevelReport>,
    total_kept_estimate: usize,
    total_bytes_f16: u64,
    total_bytes_f32: u64,
}

fn report<'a>(recipe: &'a Recipe, mosaic: &'a Mosaic, plan: &TilePlan) -> PlanReport<'a> {
    let samples = recipe.height_database.samples_per_level as u64;
    let min_valid = recipe.tiles.min_valid_fraction;
    let levels: Vec<LevelReport> = plan
        .levels
        .iter()
        .map(|lp| {
            let kept = lp.candidates(min_valid).count();
            LevelReport {
                index: lp.level.index,
                centre_m: lp.level.centre_m,
                min_m: lp.level.min_m,
                max_m: lp.level.max_m,
                footprint_m: lp.level.footprint_m,
                footprint_source_px: lp.footprint_source_px,
                grid_tiles: lp.tiles.len(),
                kept_estimate: kept,
                dropped_estimate: lp.dropped_by_footprint,
                place_bytes_f16: kept as u64 * PLACE_DIMS * 2,
                place_bytes_f32: kept as u64 * PLACE_DIMS * 4,
                height_bytes_f16: samples * HEIGHT_DIMS * 2,
                height_bytes_f32: samples * HEIGHT_DIMS * 4,
            }
        })
        .collect();
    let r = plan.area.rect;
    PlanReport {
        recipe: recipe.path.clone(),
        area: &recipe.area.name,
        epsg: mosaic.epsg.0,
        area_bbox_m: [r.min().x, r.min().y, r.max().x, r.max().y],
        camera: recipe.camera(),
        hfov_deg: recipe.camera().hfov().0,
        sources: &mosaic.sources,
        place_dims: PLACE_DIMS,
        height_dims: HEIGHT_DIMS,
        total_kept_estimate: levels.iter().map(|l| l.kept_estimate).sum(),
        total_bytes_f16: levels.iter().map(|l| l.place_bytes_f16 + l.height_bytes_f16).sum(),
        total_bytes_f32: levels.iter().map(|l| l.place_bytes_f32 + l.height_bytes_f32).sum(),
        levels,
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

pub fn run(args: PlanArgs) -> CliResult {
    let recipe = Recipe::load(&args.recipe)?;
    let mosaic = Mosaic::open(&recipe)?;
    let plan = tiles::plan(&recipe, &mosaic)?;
    let rep = report(&recipe, &mosaic, &plan);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
        return Ok(ExitCode::SUCCESS);
    }
    let [x0, y0, x1, y1] = rep.area_bbox_m;
    println!("recipe   {}", recipe.path.display());
    println!(
        "area     {} in EPSG:{}, {:.0} x {:.0} m",
        rep.area,
        rep.epsg,
        x1 - x0,
        y1 - y0
    );
    let cam = rep.camera;
    println!(
        "camera   {} x {} px, focal {:.1} px (hfov {:.1} deg)",
        cam.width_px.0, cam.height_px.0, cam.focal_px.0, rep.hfov_deg
    );
    for s in rep.sources {
        println!(
            "imagery  {}: {} ({}, {} x {} px, {} band(s) {:?}, {:.3} m/px, {})",
            s.name,
            s.path.display(),
            s.crs,
            s.width_px,
            s.height_px,
            s.data_type,
            s.bands,
            s.pixel_size_m.0,
            match &s.stretch {
                hevpr::imagery::Stretch::None => "no scaling".to_string(),
                hevpr::imagery::Stretch::Linear { from, .. } => format!("scaling {from}"),
                hevpr::imagery::Stretch::Pending { low_pct, high_pct } =>
                    format!("percentile {low_pct}-{high_pct} stretch, computed when pixels are read"),
            }
        );
    }
    println!();
    println!(
        "{:>5} {:>9} {:>11} {:>11} {:>9} {:>6} {:>6} {:>7} {:>10} {:>10}",
        "level", "height_m", "range_m", "footprint_m", "source_px", "grid", "kept", "dropped", "f16", "f32"
    );
    for l in &rep.levels {
        println!(
            "{:>5} {:>9.0} {:>11} {:>11.1} {:>9.1} {:>6} {:>6} {:>7} {:>10} {:>10}",
            l.index,
            l.centre_m.0,
            format!("{:.0}-{:.0}", l.min_m.0, l.max_m.0),
            l.footprint_m.0,
            l.footprint_source_px,
            l.grid_tiles,
            l.kept_estimate,
            l.dropped_estimate,
            human_bytes(l.place_bytes_f16 + l.height_bytes_f16),
            human_bytes(l.place_bytes_f32 + l.height_bytes_f32),
        );
    }
    println!(
        "total: {} tiles kept (estimated from imagery footprints; nodata inside the imagery can drop more), {} as f16, {} as f32",
        rep.total_kept_estimate,
        human_bytes(rep.total_bytes_f16),
        human_bytes(rep.total_bytes_f32)
    );
    println!(
        "storage counts {} place dims per tile and {} height dims x {} height samples per level",
        PLACE_DIMS, HEIGHT_DIMS, recipe.height_database.samples_per_level
    );
    Ok(ExitCode::SUCCESS)
}
