//! `hevpr plan`: levels, footprints, tile counts and storage estimates, from imagery metadata only.

use super::common::human_bytes;
use super::CliResult;
use clap::Args;
use hevpr::encoder::{weights, Config};
use hevpr::imagery::{MapGrid, Mosaic, Source};
use hevpr::recipe::Recipe;
use hevpr::tiles::{self, TilePlan};
use hevpr::units::Metres;
use serde::Serialize;
use std::path::PathBuf;
use std::process::ExitCode;

/// The place threshold the plan's reach note speaks of: the usual first threshold of aerial VPR.
const REACH_NOTE_M: f64 = 100.0;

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
    /// Grid tiles a level may have.
    #[arg(long, default_value_t = tiles::DEFAULT_MAX_TILES)]
    pub max_tiles: usize,
}

#[derive(Serialize)]
struct LevelReport {
    index: usize,
    centre_m: Metres,
    min_m: Metres,
    max_m: Metres,
    footprint_m: Metres,
    footprint_source_px: f64,
    stride_m: Metres,
    /// The farthest a photo centre inside the grid lies from its nearest tile centre.
    reach_m: Metres,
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
    /// Where the descriptor sizes come from: the recipe's weights file, or the preset it would have.
    dims_from: String,
    levels: Vec<LevelReport>,
    total_kept_estimate: usize,
    total_bytes_f16: u64,
    total_bytes_f32: u64,
    /// The map the database would keep (none when the recipe turns it off).
    map: Option<MapReport>,
}

#[derive(Serialize)]
struct MapReport {
    #[serde(flatten)]
    grid: MapGrid,
    bytes_estimate: u64,
}

/// Descriptor sizes (height, place) of the recipe's encoder, from its weights file's header; the
/// presets' sizes when the file is not there yet.
fn descriptor_dims(recipe: &Recipe) -> (u64, u64, String) {
    match weights::resolve(&recipe.encoder.weights).and_then(|p| weights::read_config(&p).map(|c| (c, p))) {
        Ok((c, p)) => (c.height_dim as u64, c.place_dim() as u64, p.display().to_string()),
        Err(e) => {
            let c = Config::vits14();
            (
                c.height_dim as u64,
                c.place_dim() as u64,
                format!("the {} preset ({e})", c.architecture),
            )
        }
    }
}

fn report<'a>(recipe: &'a Recipe, mosaic: &'a Mosaic, plan: &TilePlan) -> PlanReport<'a> {
    let (height_dims, place_dims, dims_from) = descriptor_dims(recipe);
    let samples = recipe.height_database.samples_per_level as u64;
    let min_valid = recipe.tiles.min_valid_fraction;
    let levels: Vec<LevelReport> = plan
        .levels
        .iter()
        .map(|lp| {
            let kept = lp.candidates(min_valid).count();
            let stride = recipe.stride(lp.level.footprint_m);
            LevelReport {
                index: lp.level.index,
                centre_m: lp.level.centre_m,
                min_m: lp.level.min_m,
                max_m: lp.level.max_m,
                footprint_m: lp.level.footprint_m,
                footprint_source_px: lp.footprint_source_px,
                stride_m: stride,
                reach_m: tiles::grid_reach(stride),
                grid_tiles: lp.tiles.len(),
                kept_estimate: kept,
                dropped_estimate: lp.dropped_by_footprint,
                place_bytes_f16: kept as u64 * place_dims * 2,
                place_bytes_f32: kept as u64 * place_dims * 4,
                height_bytes_f16: samples * height_dims * 2,
                height_bytes_f32: samples * height_dims * 4,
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
        place_dims,
        height_dims,
        dims_from,
        total_kept_estimate: levels.iter().map(|l| l.kept_estimate).sum(),
        total_bytes_f16: levels.iter().map(|l| l.place_bytes_f16 + l.height_bytes_f16).sum(),
        total_bytes_f32: levels.iter().map(|l| l.place_bytes_f32 + l.height_bytes_f32).sum(),
        levels,
        map: plan.map.map(|grid| MapReport {
            grid,
            bytes_estimate: grid.estimated_bytes(),
        }),
    }
}

/// The recipe, area, camera and imagery lines of the plan.
fn print_sources(recipe: &Recipe, rep: &PlanReport<'_>) {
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
}

pub fn run(args: PlanArgs) -> CliResult {
    let recipe = Recipe::load(&args.recipe)?;
    let mosaic = Mosaic::open(&recipe)?;
    let plan = tiles::plan(&recipe, &mosaic, args.max_tiles)?;
    let rep = report(&recipe, &mosaic, &plan);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
        return Ok(ExitCode::SUCCESS);
    }
    print_sources(&recipe, &rep);
    println!();
    println!(
        "{:>5} {:>9} {:>11} {:>11} {:>9} {:>8} {:>7} {:>6} {:>6} {:>7} {:>10} {:>10}",
        "level",
        "height_m",
        "range_m",
        "footprint_m",
        "source_px",
        "stride_m",
        "reach_m",
        "grid",
        "kept",
        "dropped",
        "f16",
        "f32"
    );
    for l in &rep.levels {
        println!(
            "{:>5} {:>9.0} {:>11} {:>11.1} {:>9.1} {:>8.1} {:>7.1} {:>6} {:>6} {:>7} {:>10} {:>10}",
            l.index,
            l.centre_m.0,
            format!("{:.0}-{:.0}", l.min_m.0, l.max_m.0),
            l.footprint_m.0,
            l.footprint_source_px,
            l.stride_m.0,
            l.reach_m.0,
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
        "storage counts {} place dims per tile and {} height dims x {} height samples per level (sizes from {})",
        rep.place_dims, rep.height_dims, recipe.height_database.samples_per_level, rep.dims_from
    );
    match &rep.map {
        Some(m) => println!(
            "map: {} x {} px at {} m, about {} as a COG (JPEG, overviews)",
            m.grid.width_px,
            m.grid.height_px,
            m.grid.gsd_m,
            human_bytes(m.bytes_estimate)
        ),
        None => println!("map: none (refine.map = false): lookups will answer with tiles only"),
    }
    let far: Vec<String> = rep
        .levels
        .iter()
        .filter(|l| l.reach_m.0 > REACH_NOTE_M)
        .map(|l| format!("{:.0} m", l.centre_m.0))
        .collect();
    if !far.is_empty() {
        println!(
            "note: at the {} level(s) a photo can lie more than {REACH_NOTE_M:.0} m from every tile centre (reach_m), so a \
             {REACH_NOTE_M:.0} m place threshold cannot always be met there, nor by a two-stage search that picks them; \
             tiles.stride_m = {:.0} or less keeps every photo within {REACH_NOTE_M:.0} m",
            far.join(", "),
            tiles::stride_for_reach(Metres(REACH_NOTE_M)).0.floor()
        );
    }
    Ok(ExitCode::SUCCESS)
}
