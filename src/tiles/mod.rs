//! Tiles: the mission area, the metric grid of square tiles in every level, and cutting them from the
//! imagery into a tile set on disk (PNG images plus a Parquet tile index).

mod cut;
mod index;

pub use cut::{cut_tiles, CutSummary, LevelCut, TileRecord};
pub use index::{read_tile_index, tile_index_schema, TILE_INDEX_FILE};

use crate::error::FileProblem;
use crate::imagery::{GroundWindow, ImageryError, MapGrid, Mosaic, MAX_MAP_PIXELS};
use crate::levels::Level;
use crate::recipe::Recipe;
use crate::units::{Degrees, Epsg, Metres};
use geo::{BoundingRect, Coord, Intersects, MultiPolygon, Polygon, Rect, Validation};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// A tiling problem, naming the file concerned.
#[derive(Debug, thiserror::Error)]
pub enum TilesError {
    #[error(transparent)]
    Imagery(#[from] ImageryError),
    #[error(transparent)]
    File(#[from] crate::error::FileError),
    #[error("{}: area: the mission area ({area}) lies outside the imagery ({imagery}), in {epsg}", recipe.display())]
    OutsideImagery {
        recipe: PathBuf,
        area: String,
        imagery: String,
        epsg: Epsg,
    },
    #[error("{0}")]
    UnknownLevel(String),
    /// A level's grid would be larger than the limit: planned before anything is allocated.
    #[error("{}: tiles: level {centre_m} m would have {count} grid tiles ({cols} x {rows}), over the limit of {max} per level; coarsen tiles.stride_m or shrink the area, or raise the limit", recipe.display())]
    TooManyTiles {
        recipe: PathBuf,
        centre_m: u32,
        count: u128,
        cols: u64,
        rows: u64,
        max: usize,
    },
    /// The map the database would keep has more pixels than the limit.
    #[error("{}: refine.gsd_m: the map at {gsd_m} m per pixel would have {pixels} pixels ({width_px} x {height_px}), over the limit of {max}; set refine.gsd_m coarser, or refine.map = false", recipe.display())]
    MapTooLarge {
        recipe: PathBuf,
        gsd_m: f64,
        pixels: u64,
        width_px: usize,
        height_px: usize,
        max: u64,
    },
}

impl TilesError {
    /// What the user can change to get past this error.
    pub fn remedy(&self) -> Option<crate::error::Remedy> {
        match self {
            TilesError::TooManyTiles { .. } => Some(crate::error::Remedy::Set(crate::error::Setting::MaxTiles)),
            _ => None,
        }
    }
}

/// One planned tile: a square ground window in one level, with a stable id.
#[derive(Debug, Clone, Serialize)]
pub struct TileSpec {
    /// `h<centre height m>-r<row>-c<col>`: the same recipe and imagery give the same ids.
    pub id: String,
    /// Index of the level in the recipe's levels.
    pub level: usize,
    pub row: u32,
    pub col: u32,
    pub window: GroundWindow,
    /// Share of the window inside the imagery footprints (an upper bound on its valid fraction).
    pub footprint_fraction: f64,
}

/// The mission area in the planning CRS: the rectangle the grid covers and, for a polygon area, the
/// polygon that tiles must touch.
#[derive(Debug, Clone)]
pub struct MissionArea {
    pub rect: Rect,
    pub polygon: Option<MultiPolygon>,
}

/// A part of the mission area: one of its halves, or a rectangle in the planning CRS.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Region {
    East,
    West,
    North,
    South,
    /// `[min_x, min_y, max_x, max_y]`, metres in the planning CRS.
    Bbox([f64; 4]),
}

impl std::str::FromStr for Region {
    type Err = String;

    /// `east`, `west`, `north`, `south`, or `MIN_X,MIN_Y,MAX_X,MAX_Y` in metres.
    fn from_str(s: &str) -> Result<Region, String> {
        Ok(match s.to_ascii_lowercase().as_str() {
            "east" => Region::East,
            "west" => Region::West,
            "north" => Region::North,
            "south" => Region::South,
            other => {
                let v: Vec<f64> = other
                    .trim_start_matches("bbox:")
                    .split(',')
                    .map(|p| p.trim().parse::<f64>())
                    .collect::<Result<_, _>>()
                    .map_err(|_| format!("{s:?} is not east, west, north, south or MIN_X,MIN_Y,MAX_X,MAX_Y"))?;
                match v[..] {
                    [x0, y0, x1, y1] if v.iter().all(|c| c.is_finite()) && x0 < x1 && y0 < y1 => {
                        Region::Bbox([x0, y0, x1, y1])
                    }
                    _ => return Err(format!("{s:?}: a bbox is MIN_X,MIN_Y,MAX_X,MAX_Y with min < max")),
                }
            }
        })
    }
}

impl std::fmt::Display for Region {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        match self {
            Region::East => f.write_str("east"),
            Region::West => f.write_str("west"),
            Region::North => f.write_str("north"),
            Region::South => f.write_str("south"),
            Region::Bbox([a, b, c, d]) => write!(f, "{a},{b},{c},{d}"),
        }
    }
}

impl Region {
    /// The region's rectangle inside `area` (a bbox is clipped to it; `None` when they do not meet).
    pub fn rect(&self, area: &Rect) -> Option<Rect> {
        let (x0, y0, x1, y1) = (area.min().x, area.min().y, area.max().x, area.max().y);
        let (xm, ym) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        let [a, b, c, d] = match *self {
            Region::East => [xm, y0, x1, y1],
            Region::West => [x0, y0, xm, y1],
            Region::North => [x0, ym, x1, y1],
            Region::South => [x0, y0, x1, ym],
            Region::Bbox([a, b, c, d]) => [a.max(x0), b.max(y0), c.min(x1), d.min(y1)],
        };
        (a < c && b < d).then(|| Rect::new(Coord { x: a, y: b }, Coord { x: c, y: d }))
    }
}

fn rect_text(r: &Rect) -> String {
    format!(
        "x {:.1}..{:.1} m, y {:.1}..{:.1} m",
        r.min().x,
        r.max().x,
        r.min().y,
        r.max().y
    )
}

/// The mission area of a recipe: its bbox, its polygon, or else the imagery's extent; clipped to the
/// imagery extent, and an error when the two do not meet.
pub fn mission_area(recipe: &Recipe, mosaic: &Mosaic) -> Result<MissionArea, TilesError> {
    let extent = mosaic.extent();
    let (rect, polygon) = if let Some([x0, y0, x1, y1]) = recipe.area.bbox {
        (Rect::new(Coord { x: x0, y: y0 }, Coord { x: x1, y: y1 }), None)
    } else if let Some(path) = &recipe.area.polygon {
        let lonlat = read_polygons(path)?;
        let polys = lonlat
            .0
            .iter()
            .map(|p| mosaic.from_lonlat(p, path))
            .collect::<Result<Vec<Polygon>, _>>()?;
        let mp = MultiPolygon::new(polys);
        let r = mp
            .bounding_rect()
            .ok_or_else(|| TilesError::file(path, "the polygon is empty"))?;
        (r, Some(mp))
    } else {
        (extent, None)
    };
    // Rect::new orders its corners, so the overlap is tested on the raw bounds first.
    let (x0, y0) = (rect.min().x.max(extent.min().x), rect.min().y.max(extent.min().y));
    let (x1, y1) = (rect.max().x.min(extent.max().x), rect.max().y.min(extent.max().y));
    let meets = x0 < x1 && y0 < y1 && polygon.as_ref().is_none_or(|p| p.intersects(&mosaic.coverage));
    if !meets {
        return Err(TilesError::OutsideImagery {
            recipe: recipe.path.clone(),
            area: rect_text(&rect),
            imagery: rect_text(&extent),
            epsg: mosaic.epsg,
        });
    }
    Ok(MissionArea {
        rect: Rect::new(Coord { x: x0, y: y0 }, Coord { x: x1, y: y1 }),
        polygon,
    })
}

/// Refuses a planning CRS that distorts distances by more than [`MAX_SCALE_ERROR`] over `rect`: tile
/// footprints in metres of that CRS would not be metres on the ground.
pub fn check_scale(recipe: &Recipe, mosaic: &Mosaic, rect: &Rect) -> Result<(), TilesError> {
    let (error, at) = scale_error(mosaic, rect)?;
    if error > MAX_SCALE_ERROR {
        return Err(TilesError::file(
            &recipe.path,
            format!(
                "area.crs: {} stretches distances by {:.1}% at lon {:.4}, lat {:.4} inside the area (at most {:.0}% is accepted): tiles would not cover the ground the camera sees; use crs = \"auto\" (the area's UTM zone) or a CRS made for the area",
                mosaic.epsg,
                100.0 * error,
                at.0 .0,
                at.1 .0,
                100.0 * MAX_SCALE_ERROR
            ),
        ));
    }
    Ok(())
}

/// The largest distortion of distances a planning CRS may have over the mission area: UTM's is 0.1%
/// inside its zone, a CRS made for another part of the world is off by tens of percent.
pub const MAX_SCALE_ERROR: f64 = 0.01;

/// The planning CRS's largest distance distortion |k - 1| over `rect` (its corners and centre, east and
/// north), against the WGS 84 ellipsoid, and where it is largest (lon, lat).
pub fn scale_error(mosaic: &Mosaic, rect: &Rect) -> Result<(f64, (Degrees, Degrees)), TilesError> {
    const STEP_M: f64 = 100.0;
    let (a, f) = (6_378_137.0, 1.0 / 298.257_223_563);
    let e2 = f * (2.0 - f);
    let c = rect.center();
    let probes = [
        (rect.min().x, rect.min().y),
        (rect.min().x, rect.max().y),
        (rect.max().x, rect.min().y),
        (rect.max().x, rect.max().y),
        (c.x, c.y),
    ];
    let mut points = Vec::new();
    for (x, y) in probes {
        for (dx, dy) in [(0.0, 0.0), (STEP_M, 0.0), (0.0, STEP_M)] {
            points.push((Metres(x + dx), Metres(y + dy)));
        }
    }
    let ll = mosaic.to_lonlat(&points)?;
    let mut worst = (0.0, ll[0]);
    for p in ll.chunks(3) {
        let (lon, lat) = (p[0].0 .0.to_radians(), p[0].1 .0.to_radians());
        let w = (1.0 - e2 * lat.sin().powi(2)).sqrt();
        let (meridian, normal) = (a * (1.0 - e2) / w.powi(3), a / w);
        for q in &p[1..] {
            let dlat = q.1 .0.to_radians() - lat;
            let dlon = q.0 .0.to_radians() - lon;
            let ground = (meridian * dlat).hypot(normal * lat.cos() * dlon);
            // A CRS that cannot place the point at all counts as infinitely wrong.
            let error = Some((STEP_M / ground - 1.0).abs())
                .filter(|e| e.is_finite())
                .unwrap_or(f64::INFINITY);
            if error > worst.0 {
                worst = (error, p[0]);
            }
        }
    }
    Ok(worst)
}

/// Polygons of a GeoJSON file (geometry, feature or feature collection), in longitude/latitude.
pub fn read_polygons(path: &Path) -> Result<MultiPolygon, TilesError> {
    let err = |message: String| TilesError::file(path, message);
    let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
    let gj: geojson::GeoJson = text
        .parse()
        .map_err(|e: geojson::Error| err(format!("not valid GeoJSON: {e}")))?;
    let geometries: Vec<geojson::Geometry> = match gj {
        geojson::GeoJson::Geometry(g) => vec![g],
        geojson::GeoJson::Feature(f) => f.geometry.into_iter().collect(),
        geojson::GeoJson::FeatureCollection(fc) => fc.features.into_iter().filter_map(|f| f.geometry).collect(),
    };
    let mut polys: Vec<Polygon> = Vec::new();
    for g in geometries {
        let geom: geo::Geometry = g.try_into().map_err(|e: geojson::Error| err(e.to_string()))?;
        match geom {
            geo::Geometry::Polygon(p) => polys.push(p),
            geo::Geometry::MultiPolygon(mp) => polys.extend(mp.0),
            other => {
                return Err(err(format!(
                    "holds a {} where a Polygon or MultiPolygon is needed",
                    geometry_name(&other)
                )))
            }
        }
    }
    if polys.is_empty() {
        return Err(err("holds no Polygon or MultiPolygon".into()));
    }
    for (i, p) in polys.iter().enumerate() {
        if let Err(e) = p.check_validation() {
            return Err(err(format!(
                "polygon {i} (counting from 0 in file order) is not valid: {e}; fix its rings (a ring must not cross itself)"
            )));
        }
    }
    Ok(MultiPolygon::new(polys))
}

fn geometry_name(g: &geo::Geometry) -> &'static str {
    match g {
        geo::Geometry::Point(_) => "Point",
        geo::Geometry::Line(_) | geo::Geometry::LineString(_) => "LineString",
        geo::Geometry::MultiPoint(_) => "MultiPoint",
        geo::Geometry::MultiLineString(_) => "MultiLineString",
        geo::Geometry::GeometryCollection(_) => "GeometryCollection",
        _ => "non-polygon geometry",
    }
}

/// Grid tiles a level may have unless the caller raises the limit: a million tiles of 8448-D f16
/// descriptors is 17 GB.
pub const DEFAULT_MAX_TILES: usize = 1_000_000;

/// How many starts [`grid_starts`] gives, without making them.
pub fn grid_count(min: Metres, max: Metres, side: Metres, stride: Metres) -> u64 {
    let span = max.0 - min.0;
    if span <= side.0 {
        return 1;
    }
    let steps = ((span - side.0) / stride.0 - 1e-9).ceil();
    if steps.is_finite() && steps < u64::MAX as f64 {
        steps as u64 + 1
    } else {
        u64::MAX
    }
}

/// The farthest a point inside a grid of `stride` lies from its nearest tile centre: half the grid
/// cell's diagonal (the last tile of a row, flush with the area's edge, only shortens a step).
pub fn grid_reach(stride: Metres) -> Metres {
    Metres(stride.0 * std::f64::consts::FRAC_1_SQRT_2)
}

/// The longest stride whose [`grid_reach`] stays within `reach`.
pub fn stride_for_reach(reach: Metres) -> Metres {
    Metres(reach.0 * std::f64::consts::SQRT_2)
}

/// Start coordinates of tiles of `side` along [min, max] at `stride`, the last flush with `max`; a span
/// shorter than one tile gets one tile centred on it.
///
/// # Units
/// Metres.
pub fn grid_starts(min: Metres, max: Metres, side: Metres, stride: Metres) -> Vec<Metres> {
    let span = max.0 - min.0;
    if span <= side.0 {
        return vec![Metres(min.0 + (span - side.0) / 2.0)];
    }
    let steps = ((span - side.0) / stride.0 - 1e-9).ceil() as usize;
    let mut starts: Vec<Metres> = (0..steps).map(|i| Metres(min.0 + i as f64 * stride.0)).collect();
    starts.push(Metres(max.0 - side.0));
    starts
}

/// The tiles of one level that touch the mission area; rows run north to south, columns west to east.
pub fn plan_level(level: &Level, area: &MissionArea, stride: Metres, mosaic: &Mosaic) -> Vec<TileSpec> {
    let side = level.footprint_m;
    let xs = grid_starts(Metres(area.rect.min().x), Metres(area.rect.max().x), side, stride);
    // Rows are placed from the north edge down, so flip the start positions.
    let ys: Vec<Metres> = grid_starts(Metres(-area.rect.max().y), Metres(-area.rect.min().y), side, stride)
        .into_iter()
        .map(|y| Metres(-y.0))
        .collect();
    let mut tiles = Vec::new();
    for (row, max_y) in ys.iter().enumerate() {
        for (col, min_x) in xs.iter().enumerate() {
            let window = GroundWindow {
                min_x: *min_x,
                max_y: *max_y,
                side,
                epsg: mosaic.epsg,
            };
            if let Some(poly) = &area.polygon {
                if !poly.intersects(&window.rect()) {
                    continue;
                }
            }
            tiles.push(TileSpec {
                id: format!("h{:04}-r{:04}-c{:04}", level.label(), row, col),
                level: level.index,
                row: row as u32,
                col: col as u32,
                window,
                footprint_fraction: mosaic.footprint_fraction(&window),
            });
        }
    }
    tiles
}

/// The plan of one level, from metadata only.
#[derive(Debug, Clone, Serialize)]
pub struct LevelPlan {
    pub level: Level,
    /// Side of a tile in pixels of the finest source.
    pub footprint_source_px: f64,
    /// Grid positions that touch the mission area.
    pub tiles: Vec<TileSpec>,
    /// Tiles whose footprint share is below `min_valid_fraction`: dropped without reading pixels.
    pub dropped_by_footprint: usize,
}

impl LevelPlan {
    /// Tiles that may be kept (nodata inside the imagery can still drop some when pixels are read).
    pub fn candidates(&self, min_valid: f64) -> impl Iterator<Item = &TileSpec> {
        self.tiles.iter().filter(move |t| t.footprint_fraction >= min_valid)
    }
}

/// Levels, tiles and the mission area of a recipe.
#[derive(Debug, Clone)]
pub struct TilePlan {
    pub area: MissionArea,
    pub levels: Vec<LevelPlan>,
    /// The map the database keeps, unless the recipe turns it off.
    pub map: Option<MapGrid>,
}

/// Plans every level of a recipe from imagery metadata; a level whose grid would exceed `max_tiles`
/// is refused before any tile is made.
pub fn plan(recipe: &Recipe, mosaic: &Mosaic, max_tiles: usize) -> Result<TilePlan, TilesError> {
    let area = mission_area(recipe, mosaic)?;
    let min_valid = recipe.tiles.min_valid_fraction;
    let finest = mosaic.finest_pixel();
    let r = area.rect;
    for level in recipe.levels() {
        let (side, stride) = (level.footprint_m, recipe.stride(level.footprint_m));
        let cols = grid_count(Metres(r.min().x), Metres(r.max().x), side, stride);
        let rows = grid_count(Metres(r.min().y), Metres(r.max().y), side, stride);
        let count = cols as u128 * rows as u128;
        if count > max_tiles as u128 {
            return Err(TilesError::TooManyTiles {
                recipe: recipe.path.clone(),
                centre_m: level.label(),
                count,
                cols,
                rows,
                max: max_tiles,
            });
        }
    }
    check_scale(recipe, mosaic, &r)?;
    let map = map_grid(recipe, mosaic, &r)?;
    let levels = recipe
        .levels()
        .iter()
        .map(|level| {
            let tiles = plan_level(level, &area, recipe.stride(level.footprint_m), mosaic);
            let dropped_by_footprint = tiles.iter().filter(|t| t.footprint_fraction < min_valid).count();
            LevelPlan {
                level: *level,
                footprint_source_px: level.footprint_m.0 / finest.0,
                tiles,
                dropped_by_footprint,
            }
        })
        .collect();
    Ok(TilePlan { area, levels, map })
}

/// The map's grid: every tile's footprint (the area and half the largest footprint around it) where the
/// imagery is, at the finest source's pixel or the recipe's coarser `refine.gsd_m`; refused over
/// [`MAX_MAP_PIXELS`].
fn map_grid(recipe: &Recipe, mosaic: &Mosaic, area: &Rect) -> Result<Option<MapGrid>, TilesError> {
    if !recipe.refine.map {
        return Ok(None);
    }
    let reach = recipe.levels().iter().map(|l| l.footprint_m.0).fold(0.0, f64::max) / 2.0;
    let extent = mosaic.extent();
    let rect = Rect::new(
        Coord {
            x: (area.min().x - reach).max(extent.min().x),
            y: (area.min().y - reach).max(extent.min().y),
        },
        Coord {
            x: (area.max().x + reach).min(extent.max().x),
            y: (area.max().y + reach).min(extent.max().y),
        },
    );
    let gsd = Metres(mosaic.finest_pixel().0.max(recipe.refine.gsd_m.unwrap_or(0.0)));
    let grid = MapGrid::over(rect, gsd, mosaic.epsg);
    if grid.pixels() > MAX_MAP_PIXELS {
        return Err(TilesError::MapTooLarge {
            recipe: recipe.path.clone(),
            gsd_m: gsd.0,
            pixels: grid.pixels(),
            width_px: grid.width_px,
            height_px: grid.height_px,
            max: MAX_MAP_PIXELS,
        });
    }
    Ok(Some(grid))
}

impl TilePlan {
    /// Keeps only the levels whose centre heights (whole metres) are listed.
    pub fn select_levels(&mut self, centres_m: &[u32]) -> Result<(), TilesError> {
        for c in centres_m {
            if !self.levels.iter().any(|l| l.level.label() == *c) {
                let known: Vec<String> = self.levels.iter().map(|l| l.level.label().to_string()).collect();
                return Err(TilesError::UnknownLevel(format!(
                    "{c} is not a level centre height; the levels are {} (metres)",
                    known.join(", ")
                )));
            }
        }
        self.levels.retain(|l| centres_m.contains(&l.level.label()));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(v: &[Metres]) -> Vec<f64> {
        v.iter().map(|x| x.0).collect()
    }

    #[test]
    fn grid_count_matches_starts() {
        for (a, b, side, stride) in [
            (0.0, 1000.0, 300.0, 150.0),
            (0.0, 900.0, 300.0, 150.0),
            (10.0, 110.0, 300.0, 150.0),
            (0.0, 301.0, 300.0, 400.0),
        ] {
            let (a, b, side, stride) = (Metres(a), Metres(b), Metres(side), Metres(stride));
            assert_eq!(
                grid_count(a, b, side, stride),
                grid_starts(a, b, side, stride).len() as u64
            );
        }
        assert_eq!(
            grid_count(Metres(0.0), Metres(1e6), Metres(10.0), Metres(0.001)),
            999_990_001
        );
    }

    #[test]
    fn grid_reaches_both_edges() {
        assert_eq!(
            m(&grid_starts(Metres(0.0), Metres(1000.0), Metres(300.0), Metres(150.0))),
            vec![0.0, 150.0, 300.0, 450.0, 600.0, 700.0]
        );
        assert_eq!(
            m(&grid_starts(Metres(0.0), Metres(900.0), Metres(300.0), Metres(150.0))),
            vec![0.0, 150.0, 300.0, 450.0, 600.0]
        );
        assert_eq!(
            m(&grid_starts(Metres(10.0), Metres(110.0), Metres(300.0), Metres(150.0))),
            vec![-90.0]
        );
        assert_eq!(
            m(&grid_starts(Metres(0.0), Metres(301.0), Metres(300.0), Metres(400.0))),
            vec![0.0, 1.0]
        );
    }
}
