//! Imagery: georeferenced rasters opened with GDAL, the metric planning CRS, the mosaic of sources with
//! their ground footprints, the 8-bit scaling of each source, and reads of square ground windows through
//! GDAL's warper, whatever CRS a source has; and the map a database keeps of them (a COG).

mod map;
mod read;
mod stretch;
mod tms;

pub use map::{write_map, MapGrid, MapRaster, MAP_JPEG_QUALITY, MAX_MAP_PIXELS};
pub use read::{resampling_for, TilePixels, TileReader};
pub use tms::{encode_tile, EncodedTile, TileFormat, TileMatrixSet, TmsId, TILE_JPEG_QUALITY, TILE_PX};

use crate::recipe::{CrsChoice, ImagerySpec, Recipe};
use crate::units::{Degrees, Epsg, Metres};
use gdal::raster::GdalDataType;
use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
use gdal::{Dataset, GeoTransform};
use geo::{Area, BooleanOps, BoundingRect, Coord, LineString, MultiPolygon, Polygon, Rect, Validation};
use serde::Serialize;
use std::path::{Path, PathBuf};
use stretch::{initial_stretch, percentile_stretch};

/// Points per raster edge when a footprint is transformed, so curved edges (lat/lon to UTM) stay curved.
const EDGE_POINTS: usize = 32;
/// Longest side of the decimated read that percentile stretches are computed from.
const STATS_MAX_PX: usize = 1024;

/// An imagery problem, naming the file it concerns.
#[derive(Debug, Clone, thiserror::Error)]
pub enum ImageryError {
    #[error("{}: cannot open as a raster: {message}", path.display())]
    Open { path: PathBuf, message: String },
    #[error("{}: has no georeferencing (no geotransform); hevpr needs georeferenced imagery", path.display())]
    NoGeoTransform { path: PathBuf },
    #[error("{}: has no coordinate reference system", path.display())]
    NoCrs { path: PathBuf },
    #[error("{}: {key}: band {band} is out of range: {} has {count} band(s)", recipe.display(), image.display())]
    BandOutOfRange {
        recipe: PathBuf,
        key: String,
        image: PathBuf,
        band: usize,
        count: usize,
    },
    #[error("{}: area.crs: {epsg} is not a projected CRS in metres ({why})", recipe.display())]
    NotMetric { recipe: PathBuf, epsg: Epsg, why: String },
    #[error("{}: cannot transform coordinates from {from} to {to}: {message}", path.display())]
    Transform {
        path: PathBuf,
        from: String,
        to: String,
        message: String,
    },
    #[error("{}: georeferencing: {problem}", path.display())]
    Georeference { path: PathBuf, problem: String },
    #[error("{}: reading pixels: {message}", path.display())]
    Read { path: PathBuf, message: String },
    #[error("{}: writing the map: {message}", path.display())]
    Write { path: PathBuf, message: String },
    #[error("{}: no valid pixels to compute the percentile stretch of band {band} from", path.display())]
    NoValidPixels { path: PathBuf, band: usize },
}

fn gdal_message(e: gdal::errors::GdalError) -> String {
    e.to_string()
}

/// A square window on the ground in the planning CRS.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GroundWindow {
    /// West edge (metres, planning CRS).
    pub min_x: Metres,
    /// North edge (metres, planning CRS).
    pub max_y: Metres,
    /// Side length in metres.
    pub side: Metres,
    /// The planning CRS.
    pub epsg: Epsg,
}

impl GroundWindow {
    /// The window's centre (x, y) in metres.
    pub fn centre(&self) -> (Metres, Metres) {
        (
            Metres(self.min_x.0 + self.side.0 / 2.0),
            Metres(self.max_y.0 - self.side.0 / 2.0),
        )
    }

    /// The window as a rectangle in planning-CRS metres.
    pub fn rect(&self) -> Rect {
        Rect::new(
            Coord {
                x: self.min_x.0,
                y: self.max_y.0 - self.side.0,
            },
            Coord {
                x: self.min_x.0 + self.side.0,
                y: self.max_y.0,
            },
        )
    }

    /// The GDAL geotransform of this window rendered at `px` x `px` pixels.
    fn geo_transform(&self, px: usize) -> GeoTransform {
        let res = self.side.0 / px as f64;
        [self.min_x.0, res, 0.0, self.max_y.0, 0.0, -res]
    }
}

/// How one source's values become 8-bit, resolved for its bands.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "method", rename_all = "lowercase")]
pub enum Stretch {
    /// Values used as they are, clamped to 0..=255.
    None,
    /// `(v - low) / (high - low) * 255`, clamped, per band; from percentiles or a fixed range.
    Linear {
        low: Vec<f64>,
        high: Vec<f64>,
        from: String,
    },
    /// A percentile stretch that is computed when pixels are first read.
    Pending { low_pct: f64, high_pct: f64 },
}

impl Stretch {
    fn apply(&self, band: usize, v: f32) -> f32 {
        match self {
            Stretch::None | Stretch::Pending { .. } => v.clamp(0.0, 255.0),
            Stretch::Linear { low, high, .. } => {
                let (lo, hi) = (low[band] as f32, high[band] as f32);
                ((v - lo) / (hi - lo) * 255.0).clamp(0.0, 255.0)
            }
        }
    }
}

/// One raster of the mosaic, with what was read of its metadata.
#[derive(Debug, Clone, Serialize)]
pub struct Source {
    /// Name recorded as the tiles' source.
    pub name: String,
    /// Acquisition date, if the recipe gives it.
    pub date: Option<String>,
    pub path: PathBuf,
    /// 1-based bands read: 3 (R, G, B) or 1 (grey).
    pub bands: Vec<usize>,
    /// GDAL's name of the data type of the first selected band.
    pub data_type: String,
    /// Raster width in pixels.
    pub width_px: usize,
    /// Raster height in pixels.
    pub height_px: usize,
    /// The source's own CRS as an authority code where it has one, else its name.
    pub crs: String,
    /// Ground size of one source pixel in the planning CRS at the raster centre.
    pub pixel_size_m: Metres,
    /// Where the raster lies, in the planning CRS.
    #[serde(skip)]
    pub footprint: Polygon,
    pub stretch: Stretch,
}

/// The sources of a recipe in mosaic order (later on top) and the metric CRS they are planned in.
#[derive(Debug, Clone)]
pub struct Mosaic {
    pub epsg: Epsg,
    pub sources: Vec<Source>,
    /// Union of the source footprints in the planning CRS.
    pub coverage: MultiPolygon,
    srs_wkt: String,
}

fn srs_traditional(srs: &mut SpatialRef) {
    srs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
}

/// A spatial reference for an EPSG code, x = easting/longitude first.
pub fn srs_from_epsg(epsg: Epsg) -> Result<SpatialRef, gdal::errors::GdalError> {
    let mut srs = SpatialRef::from_epsg(epsg.0)?;
    srs_traditional(&mut srs);
    Ok(srs)
}

/// Points transformed from one CRS to another (x = easting or longitude first); `path` names what the
/// points came from in errors.
pub fn transform_points(
    from: Epsg,
    to: Epsg,
    points: &[(f64, f64)],
    path: &Path,
) -> Result<Vec<(f64, f64)>, ImageryError> {
    let err = |message: String| ImageryError::Transform {
        path: path.into(),
        from: from.to_string(),
        to: to.to_string(),
        message,
    };
    if from == to || points.is_empty() {
        return Ok(points.to_vec());
    }
    let a = srs_from_epsg(from).map_err(|e| err(gdal_message(e)))?;
    let b = srs_from_epsg(to).map_err(|e| err(gdal_message(e)))?;
    let ct = CoordTransform::new(&a, &b).map_err(|e| err(gdal_message(e)))?;
    let (mut xs, mut ys): (Vec<f64>, Vec<f64>) = points.iter().copied().unzip();
    ct.transform_coords(&mut xs, &mut ys, &mut [])
        .map_err(|e| err(gdal_message(e)))?;
    Ok(xs.into_iter().zip(ys).collect())
}

fn open_dataset(path: &Path) -> Result<Dataset, ImageryError> {
    if !path.exists() {
        return Err(ImageryError::Open {
            path: path.into(),
            message: "no such file".into(),
        });
    }
    Dataset::open(path).map_err(|e| ImageryError::Open {
        path: path.into(),
        message: gdal_message(e),
    })
}

fn dataset_srs(ds: &Dataset, path: &Path) -> Result<SpatialRef, ImageryError> {
    if ds.projection().trim().is_empty() {
        return Err(ImageryError::NoCrs { path: path.into() });
    }
    let mut srs = ds
        .spatial_ref()
        .map_err(|_| ImageryError::NoCrs { path: path.into() })?;
    srs_traditional(&mut srs);
    Ok(srs)
}

fn dataset_geo_transform(ds: &Dataset, path: &Path) -> Result<GeoTransform, ImageryError> {
    ds.geo_transform()
        .map_err(|_| ImageryError::NoGeoTransform { path: path.into() })
}

fn srs_label(srs: &SpatialRef) -> String {
    match (srs.auth_name(), srs.auth_code()) {
        (Some(name), Ok(code)) => format!("{name}:{code}"),
        _ => srs.name().unwrap_or_else(|| "unnamed CRS".into()),
    }
}

/// Transforms points in place, naming `path` in the error.
fn transform(
    ct: &CoordTransform,
    xs: &mut [f64],
    ys: &mut [f64],
    path: &Path,
    from: &str,
    to: &str,
) -> Result<(), ImageryError> {
    ct.transform_coords(xs, ys, &mut [])
        .map_err(|e| ImageryError::Transform {
            path: path.into(),
            from: from.into(),
            to: to.into(),
            message: gdal_message(e),
        })
}

/// The position in the raster's CRS of pixel coordinates (column, row; 0, 0 is the top-left corner of
/// the top-left pixel), through its geotransform.
pub fn pixel_to_world(gt: &GeoTransform, col: f64, row: f64) -> (f64, f64) {
    (gt[0] + col * gt[1] + row * gt[2], gt[3] + col * gt[4] + row * gt[5])
}

/// The farthest a footprint may lie from its planning CRS's origin: 100 000 km, over twice the largest
/// false easting in use (China's 3-degree Gauss-Krüger zones put the zone number in front: up to
/// 45 500 km). Only broken georeferencing goes beyond it, and polygon operations on such coordinates
/// panic.
pub const MAX_COORDINATE_M: Metres = Metres(1e8);

/// What is wrong with a source whose `footprint` (planning CRS `epsg`) and pixel size came from its
/// georeferencing, if anything.
fn georeference_problem(footprint: &Polygon, pixel_size_m: Metres, epsg: Epsg) -> Option<String> {
    // total_cmp ranks NaN above infinity, so a NaN coordinate is the farthest.
    let far = footprint
        .exterior()
        .coords()
        .flat_map(|c| [c.x.abs(), c.y.abs()])
        .max_by(f64::total_cmp)
        .unwrap_or(0.0);
    if far.is_nan() || far > MAX_COORDINATE_M.0 {
        return Some(format!(
            "its footprint reaches {far:e} m in {epsg}, beyond the {:e} m of any projected CRS",
            MAX_COORDINATE_M.0
        ));
    }
    if !(pixel_size_m.0.is_finite() && pixel_size_m.0 > 0.0) {
        return Some(format!("its pixels are {} m across in {epsg}", pixel_size_m.0));
    }
    if let Err(e) = footprint.check_validation() {
        return Some(format!(
            "its footprint in {epsg} is not a valid polygon ({e}): it spans more of the Earth than that CRS \
             projects in one piece"
        ));
    }
    None
}

/// The raster's outline in its own CRS, densified.
fn outline(gt: &GeoTransform, width: usize, height: usize) -> (Vec<f64>, Vec<f64>) {
    let (w, h) = (width as f64, height as f64);
    let mut pts = Vec::with_capacity(EDGE_POINTS * 4 + 1);
    for i in 0..EDGE_POINTS {
        pts.push((w * i as f64 / EDGE_POINTS as f64, 0.0));
    }
    for i in 0..EDGE_POINTS {
        pts.push((w, h * i as f64 / EDGE_POINTS as f64));
    }
    for i in 0..EDGE_POINTS {
        pts.push((w - w * i as f64 / EDGE_POINTS as f64, h));
    }
    for i in 0..EDGE_POINTS {
        pts.push((0.0, h - h * i as f64 / EDGE_POINTS as f64));
    }
    pts.push((0.0, 0.0));
    pts.iter().map(|&(c, r)| pixel_to_world(gt, c, r)).unzip()
}

struct Opened {
    spec: ImagerySpec,
    srs: SpatialRef,
    gt: GeoTransform,
    width: usize,
    height: usize,
    bands: Vec<usize>,
    data_type: GdalDataType,
}

impl Opened {
    /// Entry `i` of `recipe`'s imagery, metadata only.
    fn read(recipe: &Recipe, i: usize, spec: &ImagerySpec) -> Result<Opened, ImageryError> {
        let ds = open_dataset(&spec.path)?;
        let gt = dataset_geo_transform(&ds, &spec.path)?;
        let srs = dataset_srs(&ds, &spec.path)?;
        let (width, height) = ds.raster_size();
        let count = ds.raster_count();
        let bands = spec
            .bands
            .clone()
            .unwrap_or_else(|| if count >= 3 { vec![1, 2, 3] } else { vec![1] });
        if let Some(&band) = bands.iter().find(|&&b| b > count) {
            return Err(ImageryError::BandOutOfRange {
                recipe: recipe.path.clone(),
                key: format!("imagery[{i}].bands"),
                image: spec.path.clone(),
                band,
                count,
            });
        }
        let data_type = ds
            .rasterband(bands[0])
            .map_err(|e| ImageryError::Read {
                path: spec.path.clone(),
                message: gdal_message(e),
            })?
            .band_type();
        Ok(Opened {
            spec: spec.clone(),
            srs,
            gt,
            width,
            height,
            bands,
            data_type,
        })
    }

    /// This source planned in `target` (`epsg`): its footprint and pixel size there, checked.
    fn plan(self, target: &SpatialRef, epsg: Epsg) -> Result<Source, ImageryError> {
        let o = self;
        let path = o.spec.path.clone();
        let from = srs_label(&o.srs);
        let ct = CoordTransform::new(&o.srs, target).map_err(|e| ImageryError::Transform {
            path: path.clone(),
            from: from.clone(),
            to: epsg.to_string(),
            message: gdal_message(e),
        })?;
        let (mut xs, mut ys) = outline(&o.gt, o.width, o.height);
        transform(&ct, &mut xs, &mut ys, &path, &from, &epsg.to_string())?;
        let footprint = Polygon::new(
            LineString::from(xs.iter().zip(&ys).map(|(&x, &y)| (x, y)).collect::<Vec<_>>()),
            vec![],
        );

        let (cc, cr) = (o.width as f64 / 2.0, o.height as f64 / 2.0);
        let at = |c: f64, r: f64| pixel_to_world(&o.gt, c, r);
        let pts = [at(cc, cr), at(cc + 1.0, cr), at(cc, cr + 1.0)];
        let (mut xs, mut ys): (Vec<f64>, Vec<f64>) = pts.iter().copied().unzip();
        transform(&ct, &mut xs, &mut ys, &path, &from, &epsg.to_string())?;
        let dx = ((xs[1] - xs[0]).powi(2) + (ys[1] - ys[0]).powi(2)).sqrt();
        let dy = ((xs[2] - xs[0]).powi(2) + (ys[2] - ys[0]).powi(2)).sqrt();
        let pixel_size_m = Metres((dx * dy).sqrt());
        if let Some(problem) = georeference_problem(&footprint, pixel_size_m, epsg) {
            return Err(ImageryError::Georeference { path, problem });
        }
        let stretch = initial_stretch(o.spec.scaling.as_ref(), o.data_type, o.bands.len());
        Ok(Source {
            name: o.spec.display_name(),
            date: o.spec.date.clone(),
            path,
            bands: o.bands,
            data_type: o.data_type.name(),
            width_px: o.width,
            height_px: o.height,
            crs: from,
            pixel_size_m,
            footprint,
            stretch,
        })
    }
}

/// The planning CRS: the recipe's, or the UTM zone of the imagery's centre.
fn planning_epsg(recipe: &Recipe, opened: &[Opened]) -> Result<Epsg, ImageryError> {
    if let CrsChoice::Epsg(e) = recipe.area.crs {
        return Ok(e);
    }
    let wgs84 = srs_from_epsg(Epsg::WGS84).map_err(|e| ImageryError::NotMetric {
        recipe: recipe.path.clone(),
        epsg: Epsg::WGS84,
        why: gdal_message(e),
    })?;
    let mut bounds: Option<Rect> = None;
    for o in opened {
        let ct = CoordTransform::new(&o.srs, &wgs84).map_err(|e| ImageryError::Transform {
            path: o.spec.path.clone(),
            from: srs_label(&o.srs),
            to: Epsg::WGS84.to_string(),
            message: gdal_message(e),
        })?;
        let (mut xs, mut ys) = outline(&o.gt, o.width, o.height);
        transform(&ct, &mut xs, &mut ys, &o.spec.path, &srs_label(&o.srs), "EPSG:4326")?;
        let r = bbox_of(&xs, &ys);
        bounds = Some(match bounds {
            None => r,
            Some(b) => union_rect(b, r),
        });
    }
    let c = bounds
        .expect("recipe validation ensures at least one imagery entry")
        .center();
    Ok(Epsg::utm_zone_of(Degrees(c.x), Degrees(c.y)))
}

impl Mosaic {
    /// Opens every imagery entry of the recipe (metadata only) and plans them in the recipe's CRS.
    pub fn open(recipe: &Recipe) -> Result<Mosaic, ImageryError> {
        let opened = (recipe.imagery.iter().enumerate())
            .map(|(i, spec)| Opened::read(recipe, i, spec))
            .collect::<Result<Vec<_>, _>>()?;
        let epsg = planning_epsg(recipe, &opened)?;
        let not_metric = |why: String| ImageryError::NotMetric {
            recipe: recipe.path.clone(),
            epsg,
            why,
        };
        let target = srs_from_epsg(epsg).map_err(|e| not_metric(gdal_message(e)))?;
        if !target.is_projected() {
            return Err(not_metric("it is not projected".into()));
        }
        if (target.linear_units() - 1.0).abs() > 1e-9 {
            return Err(not_metric(format!(
                "its unit is {}",
                target.linear_units_name().unwrap_or_else(|| "not the metre".into())
            )));
        }
        let srs_wkt = target.to_wkt().map_err(|e| not_metric(gdal_message(e)))?;
        let sources = (opened.into_iter())
            .map(|o| o.plan(&target, epsg))
            .collect::<Result<Vec<_>, _>>()?;
        let coverage = sources.iter().fold(MultiPolygon::new(vec![]), |acc, s| {
            acc.union(&MultiPolygon::new(vec![s.footprint.clone()]))
        });
        Ok(Mosaic {
            epsg,
            sources,
            coverage,
            srs_wkt,
        })
    }

    /// The bounding box of all sources in the planning CRS.
    pub fn extent(&self) -> Rect {
        self.coverage.bounding_rect().expect("a mosaic has at least one source")
    }

    /// The finest source pixel size on the ground.
    pub fn finest_pixel(&self) -> Metres {
        Metres(
            self.sources
                .iter()
                .map(|s| s.pixel_size_m.0)
                .fold(f64::INFINITY, f64::min),
        )
    }

    /// The fraction of `window` that lies inside some source's footprint: an upper bound on its valid
    /// fraction, known from metadata alone.
    pub fn footprint_fraction(&self, window: &GroundWindow) -> f64 {
        let tile = MultiPolygon::new(vec![window.rect().to_polygon()]);
        let inside = tile.intersection(&self.coverage).unsigned_area();
        (inside / (window.side.0 * window.side.0)).clamp(0.0, 1.0)
    }

    /// Computes pending percentile stretches from a decimated read of each such source.
    pub fn resolve_stretches(&mut self) -> Result<(), ImageryError> {
        for s in &mut self.sources {
            if let Stretch::Pending { low_pct, high_pct } = s.stretch {
                s.stretch = percentile_stretch(s, low_pct, high_pct)?;
            }
        }
        Ok(())
    }

    /// Longitude and latitude (WGS 84) of points given in the planning CRS.
    ///
    /// # Units
    /// Input in metres (planning CRS), output in degrees.
    pub fn to_lonlat(&self, points: &[(Metres, Metres)]) -> Result<Vec<(Degrees, Degrees)>, ImageryError> {
        let err = |message: String| ImageryError::Transform {
            path: PathBuf::from("(tile centres)"),
            from: self.epsg.to_string(),
            to: Epsg::WGS84.to_string(),
            message,
        };
        let from = srs_from_epsg(self.epsg).map_err(|e| err(gdal_message(e)))?;
        let to = srs_from_epsg(Epsg::WGS84).map_err(|e| err(gdal_message(e)))?;
        let ct = CoordTransform::new(&from, &to).map_err(|e| err(gdal_message(e)))?;
        let (mut xs, mut ys): (Vec<f64>, Vec<f64>) = points.iter().map(|(x, y)| (x.0, y.0)).unzip();
        if !xs.is_empty() {
            ct.transform_coords(&mut xs, &mut ys, &mut [])
                .map_err(|e| err(gdal_message(e)))?;
        }
        Ok(xs.into_iter().zip(ys).map(|(x, y)| (Degrees(x), Degrees(y))).collect())
    }

    /// Points of a polygon given in WGS 84 longitude/latitude, in the planning CRS.
    pub fn from_lonlat(&self, polygon: &Polygon, path: &Path) -> Result<Polygon, ImageryError> {
        let err = |message: String| ImageryError::Transform {
            path: path.into(),
            from: Epsg::WGS84.to_string(),
            to: self.epsg.to_string(),
            message,
        };
        let from = srs_from_epsg(Epsg::WGS84).map_err(|e| err(gdal_message(e)))?;
        let to = srs_from_epsg(self.epsg).map_err(|e| err(gdal_message(e)))?;
        let ct = CoordTransform::new(&from, &to).map_err(|e| err(gdal_message(e)))?;
        let ring = |ls: &LineString| -> Result<LineString, ImageryError> {
            let (mut xs, mut ys): (Vec<f64>, Vec<f64>) = ls.coords().map(|c| (c.x, c.y)).unzip();
            ct.transform_coords(&mut xs, &mut ys, &mut [])
                .map_err(|e| err(gdal_message(e)))?;
            Ok(LineString::from(xs.into_iter().zip(ys).collect::<Vec<_>>()))
        };
        let exterior = ring(polygon.exterior())?;
        let interiors = polygon.interiors().iter().map(ring).collect::<Result<Vec<_>, _>>()?;
        Ok(Polygon::new(exterior, interiors))
    }
}

fn bbox_of(xs: &[f64], ys: &[f64]) -> Rect {
    let min_x = xs.iter().copied().fold(f64::INFINITY, f64::min);
    let max_x = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let min_y = ys.iter().copied().fold(f64::INFINITY, f64::min);
    let max_y = ys.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    Rect::new(Coord { x: min_x, y: min_y }, Coord { x: max_x, y: max_y })
}

fn union_rect(a: Rect, b: Rect) -> Rect {
    Rect::new(
        Coord {
            x: a.min().x.min(b.min().x),
            y: a.min().y.min(b.min().y),
        },
        Coord {
            x: a.max().x.max(b.max().x),
            y: a.max().y.max(b.max().y),
        },
    )
}
