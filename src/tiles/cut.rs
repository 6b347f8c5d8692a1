//! Cutting a tile plan into a tile set: parallel GDAL reads (one reader per worker), PNG images and the
//! Parquet tile index, staged in a hidden sibling directory and swapped in whole when complete.

use super::index::{write_tile_index, TILE_INDEX_FILE};
use super::{LevelPlan, TilePlan, TileSpec, TilesError};
use crate::error::{AtPath, FileProblem};
use crate::imagery::{GroundWindow, Mosaic, TilePixels};
use crate::names::meta;
use crate::recipe::Recipe;
use crate::staging::Staged;
use crate::units::{Degrees, Epsg, Metres};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// One written tile, as listed in the tile index.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TileRecord {
    pub tile_id: String,
    pub level: u32,
    pub height_m: Metres,
    pub footprint_m: Metres,
    /// Centre easting in the planning CRS.
    pub x: Metres,
    /// Centre northing in the planning CRS.
    pub y: Metres,
    pub epsg: Epsg,
    pub lon: Degrees,
    pub lat: Degrees,
    pub source: String,
    pub valid_fraction: f64,
    /// The PNG's path relative to the tile set.
    pub path: String,
}

/// Counts of one level after cutting.
#[derive(Debug, Clone, Serialize)]
pub struct LevelCut {
    pub height_m: Metres,
    pub footprint_m: Metres,
    pub kept: usize,
    /// Tiles under `min_valid_fraction`: by footprint without reading, or after reading.
    pub dropped: usize,
}

/// What a cut wrote.
#[derive(Debug, Clone, Serialize)]
pub struct CutSummary {
    pub out: PathBuf,
    pub levels: Vec<LevelCut>,
    pub tiles_read: usize,
    pub elapsed: Duration,
}

fn write_png(path: &Path, rgb: &[u8], px: usize) -> Result<(), TilesError> {
    image::save_buffer_with_format(
        path,
        rgb,
        px as u32,
        px as u32,
        image::ColorType::Rgb8,
        image::ImageFormat::Png,
    )
    .at(path)?;
    Ok(())
}

/// Writes one tile's PNG under `staging` and returns its index record.
fn write_tile(
    staging: &Path,
    mosaic: &Mosaic,
    lp: &LevelPlan,
    tile: &TileSpec,
    (lon, lat): (Degrees, Degrees),
    pixels: TilePixels,
) -> Result<TileRecord, TilesError> {
    let rel = format!(
        "{}={}/{}.png",
        crate::names::col::LEVEL_DIR_KEY,
        lp.level.label(),
        tile.id
    );
    write_png(&staging.join(&rel), &pixels.rgb, pixels.px)?;
    let (x, y) = tile.window.centre();
    let source = pixels
        .sources
        .iter()
        .map(|&i| mosaic.sources[i].name.as_str())
        .collect::<Vec<_>>()
        .join(";");
    Ok(TileRecord {
        tile_id: tile.id.clone(),
        level: lp.level.index as u32,
        height_m: lp.level.centre_m,
        footprint_m: lp.level.footprint_m,
        x,
        y,
        epsg: mosaic.epsg,
        lon,
        lat,
        source,
        valid_fraction: pixels.valid_fraction,
        path: rel,
    })
}

/// Reads every candidate tile of `plan` and writes the tile set to `out`: `centre_m=<centre m>/<id>.png`
/// and `tiles.parquet`. Nothing appears at `out` until the whole set is written.
pub fn cut_tiles(
    recipe: &Recipe,
    mosaic: &mut Mosaic,
    plan: &TilePlan,
    out: &Path,
    progress: bool,
) -> Result<CutSummary, TilesError> {
    let start = Instant::now();
    let staged = Staged::begin(out, TILE_INDEX_FILE, "a tile set")?;
    let staging = staged.dir.clone();
    mosaic.resolve_stretches()?;
    let mosaic: &Mosaic = mosaic;
    let min_valid = recipe.tiles.min_valid_fraction;
    let px = recipe.tiles.input_px as usize;

    let jobs: Vec<_> = plan
        .levels
        .iter()
        .flat_map(|lp| lp.candidates(min_valid).map(move |t| (lp, t)))
        .collect();
    for lp in &plan.levels {
        let dir = staging.join(format!("{}={}", crate::names::col::LEVEL_DIR_KEY, lp.level.label()));
        std::fs::create_dir_all(&dir).at(&dir)?;
    }
    let centres = mosaic.to_lonlat(&jobs.iter().map(|(_, t)| t.window.centre()).collect::<Vec<_>>())?;

    let bar = crate::progress::bar(progress, jobs.len() as u64, "tiles");
    let windows: Vec<GroundWindow> = jobs.iter().map(|(_, t)| t.window).collect();
    let results = mosaic.read_each(&windows, px, |i, pixels| {
        bar.inc(1);
        if pixels.valid_fraction < min_valid {
            return Ok(None);
        }
        let ((lp, tile), lonlat) = (jobs[i], centres[i]);
        write_tile(&staging, mosaic, lp, tile, lonlat, pixels).map(Some)
    })?;
    bar.finish_and_clear();

    let records: Vec<TileRecord> = results.into_iter().flatten().collect();
    if records.is_empty() {
        return Err(TilesError::file(
            &recipe.path,
            format!(
                "no tile of any level has at least {min_valid} valid pixels ({} tiles read): the imagery is nodata over the area, or its bands or area are wrong; nothing was written",
                jobs.len()
            ),
        ));
    }
    let levels = plan
        .levels
        .iter()
        .map(|lp| {
            let kept = records.iter().filter(|r| r.level as usize == lp.level.index).count();
            LevelCut {
                height_m: lp.level.centre_m,
                footprint_m: lp.level.footprint_m,
                kept,
                dropped: lp.tiles.len() - kept,
            }
        })
        .collect();
    let sources = serde_json::to_string(&mosaic.sources).expect("sources serialise");
    let metadata = vec![
        (meta::VERSION.to_string(), env!("CARGO_PKG_VERSION").to_string()),
        (meta::RECIPE.to_string(), recipe.text.clone()),
        (meta::EPSG.to_string(), mosaic.epsg.0.to_string()),
        (meta::SOURCES.to_string(), sources),
    ];
    write_tile_index(&staging.join(TILE_INDEX_FILE), &records, metadata)?;
    staged.publish()?;
    Ok(CutSummary {
        out: out.to_path_buf(),
        levels,
        tiles_read: jobs.len(),
        elapsed: start.elapsed(),
    })
}
