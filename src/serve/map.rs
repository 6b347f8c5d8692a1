//! The map imagery endpoints, named after TiTiler's: `/v1/map/info`, `/v1/map/bounds`,
//! `/v1/map/tiles/{tms}/{z}/{x}/{y}[.jpg|.png]`, `/v1/map/{tms}/tilejson.json`,
//! `/v1/map/tileMatrixSets/{tms}`, and `/v1/map/coverage` (the mission area and each level's tiles). Tiles
//! are rendered from the database's map COG, else from the recipe's imagery when it can still be read,
//! and kept encoded in an LRU keyed by snapshot, with an ETag.

use super::error::ApiError;
use super::Shared;
use crate::checksum::sha256_hex;
use crate::database::{Manifest, ShardKind};
use crate::imagery::{self, EncodedTile, MapRaster, Mosaic, TileFormat, TileMatrixSet, TmsId, TILE_PX};
use crate::recipe::Recipe;
use crate::search::LevelCache;
use crate::units::Epsg;
use axum::extract::{Path as UrlPath, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};

/// Encoded tiles held at most, bytes.
pub const TILE_CACHE_BYTES: u64 = 64 << 20;
/// How long a browser may reuse a tile before it asks again (with its ETag), seconds.
const TILE_MAX_AGE_S: u32 = 60;

/// A tile as cached: its bytes, content type and ETag.
pub struct CachedTile {
    pub body: axum::body::Bytes,
    pub content_type: &'static str,
    pub etag: String,
}

/// The key of a cached tile: the snapshot it was rendered from and the tile asked for.
pub type TileKey = (u64, TmsId, u8, u32, u32, TileFormat);

/// The served cache of encoded tiles.
pub type TileCache = LevelCache<CachedTile, TileKey>;

/// A snapshot's map as tiles: what they are rendered from, where it lies and its tile matrix sets.
pub struct MapTiles {
    pub epsg: Epsg,
    /// The map's extent in the database's CRS, `[west, south, east, north]`, metres.
    pub extent_m: [f64; 4],
    /// The extent in WGS 84, `[west, south, east, north]`, degrees.
    pub bounds_deg: [f64; 4],
    /// That extent in Web Mercator (EPSG:3857), metres: which WebMercatorQuad tiles reach the map.
    web_extent_m: [f64; 4],
    pub gsd_m: f64,
    pub native: TileMatrixSet,
    pub web: TileMatrixSet,
    /// What the tiles are rendered from, in words.
    pub from: String,
    pixels: Pixels,
}

enum Pixels {
    /// The database's COG; readers are pooled, one per concurrent render.
    Cog { path: PathBuf, idle: Mutex<Vec<MapRaster>> },
    /// The recipe's imagery, for a database without a map; a reader is opened per render.
    Imagery(Box<Mosaic>),
}

impl MapTiles {
    /// The map of the snapshot at `db`, or why it has none to serve.
    pub fn open(db: &Path, m: &Manifest) -> Result<MapTiles, String> {
        let epsg = Epsg(m.epsg);
        let (pixels, extent_m, gsd_m, from) = match &m.map {
            Some(entry) => {
                let path = db.join(&entry.path);
                let raster = MapRaster::open(&path).map_err(|e| format!("the database's map cannot be read: {e}"))?;
                let g = *raster.grid();
                let r = g.rect();
                let from = format!("the database's map ({}, {})", entry.path, entry.format);
                let pixels = Pixels::Cog {
                    path,
                    idle: Mutex::new(vec![raster]),
                };
                (pixels, [r.min().x, r.min().y, r.max().x, r.max().y], g.gsd_m, from)
            }
            None => {
                let no_map = |why: String| {
                    format!("the database has no map (its recipe turned it off, or an older hevpr built it), and {why}")
                };
                let base = m
                    .recipe_path
                    .as_ref()
                    .ok_or_else(|| no_map("its manifest does not say where its recipe was".into()))?;
                let recipe = Recipe::parse(Path::new(base), &m.recipe).map_err(|e| no_map(e.to_string()))?;
                let mosaic = Mosaic::open(&recipe)
                    .and_then(|mut mo| mo.resolve_stretches().map(|()| mo))
                    .map_err(|e| no_map(format!("the recipe's imagery cannot be read: {e}")))?;
                if mosaic.epsg != epsg {
                    return Err(no_map(format!(
                        "the recipe's imagery now plans in {}, not the database's {epsg}",
                        mosaic.epsg
                    )));
                }
                let r = mosaic.extent();
                let gsd = mosaic.finest_pixel().0;
                let from = format!(
                    "the recipe's imagery ({} sources; the database has no map)",
                    mosaic.sources.len()
                );
                (
                    Pixels::Imagery(Box::new(mosaic)),
                    [r.min().x, r.min().y, r.max().x, r.max().y],
                    gsd,
                    from,
                )
            }
        };
        let [w, s, e, n] = extent_m;
        let corners = [(w, s), (e, s), (e, n), (w, n)];
        let ll = imagery::transform_points(epsg, Epsg::WGS84, &corners, db).map_err(|e| e.to_string())?;
        let lon = |f: fn(f64, f64) -> f64| ll.iter().map(|p| p.0).reduce(f).unwrap_or(0.0);
        let lat = |f: fn(f64, f64) -> f64| ll.iter().map(|p| p.1).reduce(f).unwrap_or(0.0);
        let bounds_deg = [lon(f64::min), lat(f64::min), lon(f64::max), lat(f64::max)];
        let corners_deg = [(bounds_deg[0], bounds_deg[1]), (bounds_deg[2], bounds_deg[3])];
        let web = imagery::transform_points(Epsg::WGS84, Epsg(3857), &corners_deg, db).map_err(|e| e.to_string())?;
        let web_extent_m = [web[0].0, web[0].1, web[1].0, web[1].1];
        Ok(MapTiles {
            epsg,
            extent_m,
            bounds_deg,
            web_extent_m,
            gsd_m,
            native: TileMatrixSet::native(epsg, (w, n), (e - w, n - s), gsd_m),
            web: TileMatrixSet::web_mercator(gsd_m, (bounds_deg[1] + bounds_deg[3]) / 2.0),
            from,
            pixels,
        })
    }

    pub fn tms(&self, id: TmsId) -> &TileMatrixSet {
        match id {
            TmsId::Native => &self.native,
            TmsId::WebMercatorQuad => &self.web,
        }
    }

    /// Whether tile (`z`, `x`, `y`) of `id` reaches the map: its window and the map's extent overlap.
    fn reaches(&self, id: TmsId, window: &imagery::GroundWindow) -> bool {
        let r = window.rect();
        let [w, s, e, n] = match id {
            TmsId::Native => self.extent_m,
            TmsId::WebMercatorQuad => self.web_extent_m,
        };
        r.min().x < e && r.max().x > w && r.min().y < n && r.max().y > s
    }

    /// Renders tile (`z`, `x`, `y`) of `id` as RGBA, or `None` when it lies outside the set or the map.
    pub fn render(&self, id: TmsId, z: u8, x: u32, y: u32) -> Result<Option<Vec<u8>>, String> {
        let Some(window) = self.tms(id).window(z, x, y) else {
            return Ok(None);
        };
        if !self.reaches(id, &window) {
            return Ok(None);
        }
        let rgba = match &self.pixels {
            Pixels::Cog { path, idle } => {
                let raster = idle.lock().expect("map pool").pop();
                let raster = match raster {
                    Some(r) => r,
                    None => MapRaster::open(path).map_err(|e| e.to_string())?,
                };
                let read = raster.read_rgba(&window, TILE_PX);
                idle.lock().expect("map pool").push(raster);
                read.map_err(|e| e.to_string())?
            }
            Pixels::Imagery(mosaic) => {
                let mut reader = mosaic.reader().map_err(|e| e.to_string())?;
                let t = reader.read(&window, TILE_PX).map_err(|e| e.to_string())?;
                t.rgb
                    .chunks_exact(3)
                    .zip(&t.cover)
                    .flat_map(|(c, &a)| [c[0], c[1], c[2], a])
                    .collect()
            }
        };
        Ok(Some(rgba))
    }

    /// The map's description for `/v1/map/info`.
    fn info(&self, snapshot: u64) -> serde_json::Value {
        let sets: serde_json::Map<String, serde_json::Value> = TmsId::ALL
            .iter()
            .map(|&id| {
                let t = self.tms(id);
                let v = serde_json::json!({
                    "crs": format!("EPSG:{}", t.epsg.0), "origin_m": [t.origin_x_m, t.origin_y_m],
                    "zoom0_side_m": t.zoom0_side_m, "minzoom": 0, "native_zoom": t.native_zoom,
                    "maxzoom": t.max_zoom, "tile_px": TILE_PX,
                });
                (id.name().to_string(), v)
            })
            .collect();
        serde_json::json!({
            "snapshot": snapshot, "epsg": self.epsg.0, "from": self.from, "bounds": self.bounds_deg,
            "extent_m": self.extent_m, "gsd_m": self.gsd_m, "band_descriptions": ["red", "green", "blue"],
            "tileMatrixSets": sets,
        })
    }
}

/// A snapshot's map, opened on first use; and its coverage, read from its shards on first use.
#[derive(Default)]
pub struct ServedMap {
    tiles: OnceLock<Result<Arc<MapTiles>, String>>,
    coverage: OnceLock<Result<Arc<serde_json::Value>, String>>,
}

impl ServedMap {
    fn tiles(&self, db: &Path, m: &Manifest) -> Result<Arc<MapTiles>, ApiError> {
        self.tiles
            .get_or_init(|| MapTiles::open(db, m).map(Arc::new))
            .clone()
            .map_err(|why| ApiError::new(StatusCode::NOT_FOUND, format!("no map to serve: {why}")))
    }

    /// The mission area and, per level, its tiles' centres, in the database's CRS.
    fn coverage(&self, db: &Path, m: &Manifest) -> Result<Arc<serde_json::Value>, ApiError> {
        self.coverage
            .get_or_init(|| coverage(db, m).map(Arc::new))
            .clone()
            .map_err(ApiError::internal)
    }
}

fn coverage(db: &Path, m: &Manifest) -> Result<serde_json::Value, String> {
    let mut levels = Vec::new();
    for l in &m.levels {
        let mut centres = Vec::new();
        for s in m
            .shards
            .iter()
            .filter(|s| s.kind == ShardKind::Place && s.level == Some(l.index))
        {
            let rows = crate::shards::read_place_rows(&db.join(&s.path)).map_err(|e| e.to_string())?;
            // To the centimetre: the page's first load reads every centre.
            centres.extend(
                rows.iter()
                    .map(|r| [(r.x * 100.0).round() / 100.0, (r.y * 100.0).round() / 100.0]),
            );
        }
        levels.push(serde_json::json!({
            "level": l.index, "height_m": l.centre_m, "footprint_m": l.footprint_m, "tiles": centres.len(),
            "centres": centres,
        }));
    }
    Ok(serde_json::json!({
        "snapshot": m.snapshot, "epsg": m.epsg, "area": m.area, "area_bounds_m": m.area_bounds_m,
        "levels": levels,
    }))
}

fn tms_of(name: &str) -> Result<TmsId, ApiError> {
    TmsId::parse(name).ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            format!("tile matrix set {name:?}: unknown; this server has native and WebMercatorQuad"),
        )
    })
}

fn current_map(state: &Shared) -> Result<(Arc<MapTiles>, u64), ApiError> {
    let served = state.snapshots.served();
    let m = &served.searcher.manifest;
    Ok((served.map.tiles(&served.searcher.db, m)?, m.snapshot))
}

pub async fn info(State(state): State<Shared>) -> Result<Json<serde_json::Value>, ApiError> {
    let (map, snapshot) = blocking(move || current_map(&state)).await?;
    Ok(Json(map.info(snapshot)))
}

pub async fn bounds(State(state): State<Shared>) -> Result<Json<serde_json::Value>, ApiError> {
    let (map, _) = blocking(move || current_map(&state)).await?;
    Ok(Json(serde_json::json!({"bounds": map.bounds_deg})))
}

pub async fn tile_matrix_set(
    State(state): State<Shared>,
    UrlPath(tms): UrlPath<String>,
) -> Result<Json<serde_json::Value>, ApiError> {
    let id = tms_of(&tms)?;
    let (map, _) = blocking(move || current_map(&state)).await?;
    Ok(Json(map.tms(id).ogc_json()))
}

pub async fn coverage_json(State(state): State<Shared>) -> Result<Json<serde_json::Value>, ApiError> {
    let c = blocking(move || {
        let served = state.snapshots.served();
        served.map.coverage(&served.searcher.db, &served.searcher.manifest)
    })
    .await?;
    Ok(Json((*c).clone()))
}

pub async fn tilejson(
    State(state): State<Shared>,
    UrlPath(tms): UrlPath<String>,
    headers: HeaderMap,
) -> Result<Json<serde_json::Value>, ApiError> {
    let id = tms_of(&tms)?;
    let (map, snapshot) = blocking(move || current_map(&state)).await?;
    let host = headers
        .get(header::HOST)
        .and_then(|h| h.to_str().ok())
        .unwrap_or("localhost");
    let t = map.tms(id);
    let [w, s, e, n] = map.bounds_deg;
    Ok(Json(serde_json::json!({
        "tilejson": "3.0.0", "name": format!("hevpr map, snapshot {snapshot}"), "version": "1.0.0",
        "scheme": "xyz", "tiles": [format!("http://{host}/v1/map/tiles/{}/{{z}}/{{x}}/{{y}}", id.name())],
        "minzoom": 0, "maxzoom": t.max_zoom, "bounds": map.bounds_deg,
        "center": [(w + e) / 2.0, (s + n) / 2.0, t.native_zoom.saturating_sub(2)],
        "crs": format!("EPSG:{}", t.epsg.0),
    })))
}

pub async fn tile(
    State(state): State<Shared>,
    UrlPath((tms, z, x, y)): UrlPath<(String, String, String, String)>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let id = tms_of(&tms)?;
    let (y, ext) = match y.split_once('.') {
        Some((y, ext)) => (y, Some(ext)),
        None => (y.as_str(), None),
    };
    let number = |what: &str, v: &str| {
        v.parse::<u32>()
            .map_err(|_| ApiError::bad_request(format!("tile {what} {v:?}: not a whole number")))
    };
    let (x, y) = (number("column", &x)?, number("row", y)?);
    // Zooms past the deepest served are outside the set, as tiles past its edge are.
    let z = u8::try_from(number("zoom", &z)?).unwrap_or(u8::MAX);
    let format = TileFormat::from_extension(ext).ok_or_else(|| {
        ApiError::bad_request(format!(
            "tile format {:?}: use jpg or png, or none for either",
            ext.unwrap_or("")
        ))
    })?;
    // A hit answers on the async thread; a miss renders on the blocking pool.
    let snapshot = state.snapshots.served().searcher.manifest.snapshot;
    let cache = state.tiles.clone();
    let cached = match cache.get(&(snapshot, id, z, x, y, format)) {
        Some(hit) => hit,
        None => render_tile(state, (id, z, x, y, format)).await?,
    };
    respond(&cached, &headers)
}

async fn render_tile(
    state: Shared,
    (id, z, x, y, format): (TmsId, u8, u32, u32, TileFormat),
) -> Result<Arc<CachedTile>, ApiError> {
    let cache = state.tiles.clone();
    blocking(move || {
        let (map, snapshot) = current_map(&state)?;
        let key = (snapshot, id, z, x, y, format);
        cache
            .get_or_load(key, || {
                let rgba = map.render(id, z, x, y).map_err(ApiError::internal)?.ok_or_else(|| {
                    ApiError::new(
                        StatusCode::NOT_FOUND,
                        format!("tile {}/{z}/{x}/{y}: outside the map", id.name()),
                    )
                })?;
                let EncodedTile { bytes, content_type } =
                    imagery::encode_tile(&rgba, format).map_err(ApiError::internal)?;
                let etag = format!("\"{snapshot}-{}\"", &sha256_hex(&bytes)[..16]);
                let size = bytes.len() as u64;
                Ok((
                    CachedTile {
                        body: bytes.into(),
                        content_type,
                        etag,
                    },
                    size,
                ))
            })
            .map(|(t, _)| t)
    })
    .await
}

fn respond(cached: &CachedTile, headers: &HeaderMap) -> Result<Response, ApiError> {
    let etag = HeaderValue::from_str(&cached.etag).map_err(ApiError::internal)?;
    let cache_control =
        HeaderValue::from_str(&format!("public, max-age={TILE_MAX_AGE_S}")).map_err(ApiError::internal)?;
    if super::ui::etag_matches(headers, &cached.etag) {
        return Ok((
            StatusCode::NOT_MODIFIED,
            [(header::ETAG, etag), (header::CACHE_CONTROL, cache_control)],
        )
            .into_response());
    }
    Ok((
        [
            (header::CONTENT_TYPE, HeaderValue::from_static(cached.content_type)),
            (header::ETAG, etag),
            (header::CACHE_CONTROL, cache_control),
        ],
        cached.body.clone(),
    )
        .into_response())
}

/// Runs `f` on the blocking pool: opening a map, reading shards and rendering touch files.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> Result<T, ApiError> + Send + 'static) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f).await.map_err(ApiError::internal)?
}
