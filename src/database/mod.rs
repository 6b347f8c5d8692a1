//! The database on disk: `manifest.json` (the live snapshot, replaced atomically), its history, the
//! height shard under `height/`, one sub-database per level under `place/centre_m=<centre m>/` and the
//! map under `map/` ([`layout`]); the build [`journal`]. This module is the format only: building is `crate::indexer`.
//! Opening checks the manifest against itself ([`Manifest::load`]), and each shard's footer against the
//! manifest ([`Manifest::check_shard`]); `verify` checks every byte.

pub mod index;
pub mod journal;
pub mod layout;
pub mod snapshots;

pub use index::{CodesEntry, IndexEntry, IndexFile};
pub use layout::MANIFEST;

use crate::camera::Camera;
use crate::checksum::{sha256_file, sha256_hex};
use crate::encoder::Precision;
use crate::error::{AtPath, FileError, FileProblem};
use crate::imagery::{MapGrid, MapRaster, MAX_COORDINATE_M};
use crate::levels::{MAX_FOOTPRINT_M, MAX_HEIGHT_M};
use crate::shards::{self, col, DescriptorDtype};
use serde::{Deserialize, Serialize};
use std::path::{Component, Path};

/// Version of the database layout.
pub const FORMAT_VERSION: u32 = 1;

/// A database problem, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum DatabaseError {
    #[error(transparent)]
    File(#[from] FileError),
    #[error(transparent)]
    Shard(#[from] shards::ShardError),
}

/// One level as built.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LevelEntry {
    pub index: usize,
    pub centre_m: f64,
    pub min_m: f64,
    pub max_m: f64,
    pub footprint_m: f64,
    /// Tiles in the level's sub-database.
    pub tiles: usize,
    /// Grid tiles dropped for too few valid pixels.
    pub dropped: usize,
}

/// The encoder a database was built with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderEntry {
    pub architecture: String,
    pub weights_sha256: String,
    pub source: String,
    pub height_dims: usize,
    pub place_dims: usize,
    pub dtype: DescriptorDtype,
    /// The arithmetic the descriptors were computed in (f32 in databases of older hevpr).
    #[serde(default)]
    pub precision: Precision,
}

impl EncoderEntry {
    /// What a rerun or an update must match: [`crate::encoder::Encoder::key`] of the encoder that built it.
    pub fn key(&self) -> String {
        crate::encoder::encoder_key(&self.weights_sha256, self.precision)
    }
}

/// What a shard holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ShardKind {
    Place,
    Height,
}

/// One shard of the snapshot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardEntry {
    pub kind: ShardKind,
    /// Level index for place shards.
    pub level: Option<usize>,
    /// Relative to the database directory.
    pub path: String,
    pub rows: usize,
    pub bytes: u64,
    pub sha256: String,
}

impl ShardEntry {
    /// The entry of a shard just written into `dir` (relative to the database): a place shard of
    /// `level`, or the height shard when `level` is None.
    pub fn written(level: Option<usize>, dir: &str, info: shards::ShardInfo) -> ShardEntry {
        ShardEntry {
            kind: if level.is_some() {
                ShardKind::Place
            } else {
                ShardKind::Height
            },
            level,
            path: format!("{dir}/{}", info.path),
            rows: info.rows,
            bytes: info.bytes,
            sha256: info.sha256,
        }
    }
}

/// The database's map: a COG of the composited imagery ([`crate::imagery::write_map`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapEntry {
    /// Relative to the database directory: `map/<first 16 hex digits of its sha256>.tif`.
    pub path: String,
    pub bytes: u64,
    pub sha256: String,
    /// Where and how finely it covers the ground.
    pub grid: MapGrid,
    /// How its pixels are stored, for example `COG, JPEG quality 85`.
    pub format: String,
}

/// A confidence calibration and where it came from: the probability that a localisation lies within
/// 25 m, logistic in what its fit says. `crate::localise::calibration` fits and applies it; a database
/// stores the one its self-check fitted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// Logistic coefficients on (1, ln(1 + inliers), inlier RMS in map pixels, 1 for a similarity fit).
    pub refined: [f64; 4],
    /// The rate at which an unrefined answer's tile centre lies within 25 m (Laplace's rule: one more
    /// each way, so that none of few is not a certainty).
    pub unrefined: f64,
    /// What it was fitted on.
    pub provenance: String,
}

/// The lookup a database's front ends use unless told otherwise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LookupDefaults {
    /// Height hits whose levels the place stage searches.
    pub heights_top: usize,
    /// Search every level instead.
    pub full: bool,
}

/// One two-stage lookup as a self-check measured it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TwoStageCheck {
    pub heights_top: usize,
    /// R@1 within `threshold_m`, a fraction of the photos with a tile that near.
    pub recall_at_1: f64,
    /// The one-sided 95% upper bound of full search's R@1 minus this one's on the same photos,
    /// percentage points: what the choice compares with the tolerance.
    pub gap_bound_points: f64,
    /// Descriptor bytes searched over full search's, the mean over photos.
    pub memory_usage: f64,
}

/// What a database measured on photos simulated from its own imagery at the end of `build` or `update`
/// (or `hevpr check`), and what it chose from that.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SelfCheckEntry {
    /// Who measured it: `hevpr <version>`.
    pub created_by: String,
    /// Photos simulated and measured, their seed and how far they differ from the map; each photo's
    /// heading is known to the lookup.
    pub photos: usize,
    pub seed: u64,
    pub realism: crate::choice::RealismLevel,
    /// The place threshold: the larger of 100 m and the farthest a photo centre can lie from every tile
    /// of its level.
    pub threshold_m: f64,
    /// Photos whose top height hit names their own level or the next.
    pub height_level_near_at_1: f64,
    /// Full search's R@1 within `threshold_m`.
    pub full_recall_at_1: f64,
    /// Each number of height hits measured.
    pub two_stage: Vec<TwoStageCheck>,
    /// How far below full search's R@1 (percentage points, at the gap's 95% upper bound) the chosen
    /// lookup may be.
    pub tolerance_points: f64,
    /// The chosen lookup: the fewest height hits within the tolerance, or full search.
    pub lookup: LookupDefaults,
    /// Of the chosen lookup's answers refined against the map: the share refined and the share within
    /// 25 m.
    pub refined: f64,
    pub within_25_m: f64,
    /// The confidence calibration fitted on these photos, when enough were refined.
    pub calibration: Option<Calibration>,
    /// What the user should do, when the height stage is what fails.
    pub advice: Option<String>,
    /// Seconds the check took.
    pub seconds: f64,
}

/// The snapshot manifest (JSON Schema: schemas/manifest.schema.json).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format_version: u32,
    pub snapshot: u64,
    pub created_by: String,
    pub area: String,
    pub epsg: u32,
    pub recipe_sha256: String,
    /// The recipe's TOML text.
    pub recipe: String,
    /// Where the recipe file was (absolute), so `hevpr update --imagery` can resolve its relative paths.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recipe_path: Option<String>,
    /// Where the encoder's weights file was (absolute), so lookups find it from any directory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights_path: Option<String>,
    /// The mission area's bounding rectangle in `epsg`, metres: [min x, min y, max x, max y]. An update
    /// that would move it is refused unless accepted (absent in databases of older hevpr).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub area_bounds_m: Option<[f64; 4]>,
    pub camera: Camera,
    pub levels: Vec<LevelEntry>,
    pub encoder: EncoderEntry,
    pub shards: Vec<ShardEntry>,
    /// The map lookups refine on; absent when the recipe turns it off, and in databases of older hevpr.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<MapEntry>,
    /// The self-check of this snapshot; absent until it ran, and in databases of older hevpr.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub self_check: Option<SelfCheckEntry>,
    /// The compact place index; absent for the exact index.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub index: Option<IndexEntry>,
}

impl Manifest {
    /// Whether (`x`, `y`), metres in the database's CRS, lies within its area's bounds (true where the
    /// manifest records none).
    pub fn area_contains(&self, x: f64, y: f64) -> bool {
        self.area_bounds_m
            .is_none_or(|[x0, y0, x1, y1]| (x0..=x1).contains(&x) && (y0..=y1).contains(&y))
    }

    /// Reads and checks `DB/manifest.json`.
    pub fn load(db: &Path) -> Result<Manifest, DatabaseError> {
        Manifest::read(&db.join(MANIFEST))
    }

    /// Reads and checks a manifest file: the live one or a snapshot's.
    fn read(path: &Path) -> Result<Manifest, DatabaseError> {
        let path = path.to_path_buf();
        let text = std::fs::read_to_string(&path).at(&path)?;
        let m: Manifest = serde_json::from_str(&text)
            .map_err(|e| DatabaseError::file(&path, format!("not a valid manifest: {e}")))?;
        if m.format_version != FORMAT_VERSION {
            return Err(DatabaseError::file(
                &path,
                format!("format_version {} is not {FORMAT_VERSION}", m.format_version),
            ));
        }
        if m.encoder.place_dims == 0 || m.encoder.height_dims == 0 {
            return Err(DatabaseError::file(
                &path,
                format!(
                    "encoder: place_dims {} and height_dims {} must both be at least 1",
                    m.encoder.place_dims, m.encoder.height_dims
                ),
            ));
        }
        if let Some((i, l)) = m.levels.iter().enumerate().find(|(i, l)| l.index != *i) {
            return Err(DatabaseError::file(
                &path,
                format!("levels[{i}]: index is {}, not {i}", l.index),
            ));
        }
        if let Some(problem) = m.geometry_problem() {
            return Err(DatabaseError::file(&path, problem));
        }
        if m.shards.iter().filter(|s| s.kind == ShardKind::Height).count() != 1 {
            return Err(DatabaseError::file(&path, "shards: must list exactly one height shard"));
        }
        for s in &m.shards {
            let p = Path::new(&s.path);
            if p.is_absolute() || p.components().any(|c| matches!(c, Component::ParentDir)) {
                return Err(DatabaseError::file(
                    &path,
                    format!("shard path {:?} leaves the database directory", s.path),
                ));
            }
            if s.kind == ShardKind::Place && s.level.is_none_or(|l| l >= m.levels.len()) {
                return Err(DatabaseError::file(
                    &path,
                    format!("shard {} names no level of the manifest", s.path),
                ));
            }
            if s.sha256.len() != 64 || !s.sha256.bytes().all(|b| b.is_ascii_hexdigit()) {
                return Err(DatabaseError::file(
                    &path,
                    format!("shard {}: sha256 {:?} is not 64 hex digits", s.path, s.sha256),
                ));
            }
        }
        if let Some(problem) = m.index_problem() {
            return Err(DatabaseError::file(&path, problem));
        }
        for l in &m.levels {
            let rows: usize = m
                .shards
                .iter()
                .filter(|s| s.kind == ShardKind::Place && s.level == Some(l.index))
                .map(|s| s.rows)
                .sum();
            if rows != l.tiles {
                return Err(DatabaseError::file(
                    &path,
                    format!(
                        "level {} lists {} tiles but its shards hold {rows} rows",
                        l.index, l.tiles
                    ),
                ));
            }
        }
        Ok(m)
    }

    /// What is wrong with the compact index's entry: a file outside the database, a place shard without
    /// exactly one codes shard of its rows, a budget that does not split the descriptors.
    fn index_problem(&self) -> Option<String> {
        let ix = self.index.as_ref()?;
        let inside = |p: &str| {
            let p = Path::new(p);
            !p.is_absolute() && !p.components().any(|c| matches!(c, Component::ParentDir))
        };
        if ix.bytes_per_tile == 0 || !self.encoder.place_dims.is_multiple_of(ix.bytes_per_tile) || ix.lists == 0 {
            return Some(format!(
                "index: bytes_per_tile {} and lists {} do not fit {}-D place descriptors",
                ix.bytes_per_tile, ix.lists, self.encoder.place_dims
            ));
        }
        for f in std::iter::once(ix.codebook.path.as_str()).chain(ix.codes.iter().map(|c| c.path.as_str())) {
            if !inside(f) {
                return Some(format!("index: path {f:?} leaves the database directory"));
            }
        }
        for s in self.shards.iter().filter(|s| s.kind == ShardKind::Place) {
            let of: Vec<&CodesEntry> = ix.codes.iter().filter(|c| c.place == s.path).collect();
            match of.as_slice() {
                [c] if c.rows == s.rows && Some(c.level) == s.level => {}
                [c] => {
                    return Some(format!(
                        "index: codes {} hold {} rows of level {}, place shard {} {} of level {:?}",
                        c.path, c.rows, c.level, s.path, s.rows, s.level
                    ))
                }
                _ => {
                    return Some(format!(
                        "index: place shard {} has {} codes shards, not one",
                        s.path,
                        of.len()
                    ))
                }
            }
        }
        if ix.codes.len() != self.shards.iter().filter(|s| s.kind == ShardKind::Place).count() {
            return Some("index: lists codes of a place shard the snapshot does not hold".into());
        }
        None
    }

    /// What is wrong with the camera, the levels' heights and footprints or the area's bounds, naming
    /// the field: lookups and evaluations report these numbers, so a damaged one is refused, not echoed.
    fn geometry_problem(&self) -> Option<String> {
        let c = &self.camera;
        for (field, v) in [
            ("width_px", c.width_px.0),
            ("height_px", c.height_px.0),
            ("focal_px", c.focal_px.0),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Some(format!("camera.{field} is {v}; it must be a positive number"));
            }
        }
        for (i, l) in self.levels.iter().enumerate() {
            let heights = [l.min_m, l.centre_m, l.max_m];
            if !(heights.iter().all(|h| h.is_finite()) && 0.0 <= l.min_m && l.min_m < l.max_m) {
                return Some(format!(
                    "levels[{i}]: min_m {} and max_m {} must be finite with 0 <= min_m < max_m",
                    l.min_m, l.max_m
                ));
            }
            if l.max_m > MAX_HEIGHT_M.0 {
                return Some(format!(
                    "levels[{i}]: max_m {} is above the {} m hevpr plans for",
                    l.max_m, MAX_HEIGHT_M.0
                ));
            }
            if !(l.min_m..=l.max_m).contains(&l.centre_m) {
                return Some(format!(
                    "levels[{i}]: centre_m {} lies outside min_m {} .. max_m {}",
                    l.centre_m, l.min_m, l.max_m
                ));
            }
            if !(l.footprint_m > 0.0 && l.footprint_m <= MAX_FOOTPRINT_M.0) {
                return Some(format!(
                    "levels[{i}]: footprint_m is {}; it must be a positive number up to {} m",
                    l.footprint_m, MAX_FOOTPRINT_M.0
                ));
            }
        }
        if let Some([x0, y0, x1, y1]) = self.area_bounds_m {
            if ![x0, y0, x1, y1].iter().all(|v| v.abs() <= MAX_COORDINATE_M.0) || x0 > x1 || y0 > y1 {
                return Some(format!(
                    "area_bounds_m {:?} is not [min x, min y, max x, max y] in metres within {:e} m",
                    [x0, y0, x1, y1],
                    MAX_COORDINATE_M.0
                ));
            }
        }
        None
    }

    /// Writes the manifest aside and renames it over `DB/manifest.json`.
    pub fn store(&self, db: &Path) -> Result<(), DatabaseError> {
        let text = serde_json::to_string_pretty(self).expect("manifest serialises");
        crate::staging::write_atomic(&db.join(MANIFEST), text.as_bytes())?;
        Ok(())
    }

    /// The place shards of level `index`.
    pub fn place_shards(&self, index: usize) -> impl Iterator<Item = &ShardEntry> {
        self.shards
            .iter()
            .filter(move |s| s.kind == ShardKind::Place && s.level == Some(index))
    }

    /// The height database's shard.
    pub fn height_shard(&self) -> Option<&ShardEntry> {
        self.shards.iter().find(|s| s.kind == ShardKind::Height)
    }

    /// Tiles in every level.
    pub fn tiles(&self) -> usize {
        self.levels.iter().map(|l| l.tiles).sum()
    }

    /// Checks the cheap facts of a shard against this manifest, from its footer alone: row count, kind,
    /// descriptor width and the encoder that wrote it. Run each time a shard is opened; the checksum
    /// of every byte is [`Manifest::verify`]'s.
    pub fn check_shard(&self, db: &Path, s: &ShardEntry) -> Result<(), DatabaseError> {
        let path = db.join(&s.path);
        let facts = shards::read_facts(&path)?;
        let (kind, dims) = match s.kind {
            ShardKind::Place => ("place", self.encoder.place_dims),
            ShardKind::Height => ("height", self.encoder.height_dims),
        };
        let problem = if facts.rows != s.rows {
            Some(format!("holds {} rows, the manifest says {}", facts.rows, s.rows))
        } else if facts.kind.as_deref() != Some(kind) {
            Some(format!(
                "is a {:?} shard where the manifest lists a {kind} shard",
                facts.kind.unwrap_or_default()
            ))
        } else if facts.dims != Some(dims) {
            Some(format!(
                "holds {:?}-D descriptors, the manifest says {dims}",
                facts.dims
            ))
        } else if facts.weights_sha256.as_deref() != Some(self.encoder.weights_sha256.as_str()) {
            Some(format!(
                "was written by encoder {}, the manifest's is {}",
                facts.weights_sha256.unwrap_or_else(|| "(none)".into()),
                self.encoder.weights_sha256
            ))
        } else {
            None
        };
        match problem {
            Some(p) => Err(DatabaseError::file(&path, format!("{p}: the database is damaged"))),
            None => Ok(()),
        }
    }

    /// Bytes of all shards.
    pub fn total_bytes(&self) -> u64 {
        self.shards.iter().map(|s| s.bytes).sum()
    }

    /// Checks that every shard exists, has its checksum and row count, and the schema of its kind, and
    /// that the map has its checksum and the grid the manifest lists.
    pub fn verify(&self, db: &Path) -> Result<(), DatabaseError> {
        if let Some(map) = &self.map {
            verify_map(db, map)?;
        }
        for s in &self.shards {
            let path = db.join(&s.path);
            let bytes = std::fs::read(&path).at(&path)?;
            same_sha256(&path, &sha256_hex(&bytes), &s.sha256)?;
            let reader = parquet::file::serialized_reader::SerializedFileReader::new(bytes::Bytes::from(bytes))
                .map_err(|e| DatabaseError::file(&path, format!("not a Parquet file: {e}")))?;
            use parquet::file::reader::FileReader;
            let meta = reader.metadata().file_metadata();
            if meta.num_rows() as usize != s.rows {
                return Err(DatabaseError::file(
                    &path,
                    format!("holds {} rows, the manifest says {}", meta.num_rows(), s.rows),
                ));
            }
            let arrow_schema = parquet::arrow::parquet_to_arrow_schema(meta.schema_descr(), meta.key_value_metadata())
                .map_err(|e| DatabaseError::file(&path, e))?;
            let (dims, want) = match s.kind {
                ShardKind::Place => (
                    self.encoder.place_dims,
                    shards::place_schema(self.encoder.dtype, self.encoder.place_dims),
                ),
                ShardKind::Height => (
                    self.encoder.height_dims,
                    shards::height_schema(self.encoder.dtype, self.encoder.height_dims),
                ),
            };
            let names = |sc: &arrow::datatypes::Schema| {
                sc.fields()
                    .iter()
                    .map(|f| (f.name().clone(), f.data_type().clone()))
                    .collect::<Vec<_>>()
            };
            if names(&arrow_schema) != names(&want) {
                return Err(DatabaseError::file(
                    &path,
                    format!(
                        "schema differs from the {:?} shard schema with {dims}-D {} descriptors",
                        s.kind,
                        col::DESCRIPTOR
                    ),
                ));
            }
            self.check_shard(db, s)?;
        }
        if let Some(ix) = &self.index {
            let path = db.join(&ix.codebook.path);
            same_sha256(&path, &sha256_file(&path).at(&path)?, &ix.codebook.sha256)?;
            for c in &ix.codes {
                let path = db.join(&c.path);
                same_sha256(&path, &sha256_file(&path).at(&path)?, &c.sha256)?;
                self.check_codes(db, c)?;
            }
        }
        Ok(())
    }

    /// Checks a codes shard's footer against this manifest: its rows, the codebook it was encoded with and
    /// the place shard it encodes. Run each time one is opened.
    pub fn check_codes(&self, db: &Path, c: &CodesEntry) -> Result<(), DatabaseError> {
        let path = db.join(&c.path);
        let ix = self
            .index
            .as_ref()
            .ok_or_else(|| DatabaseError::file(&path, "the manifest has no index"))?;
        let facts = shards::read_facts(&path)?;
        let value = |key| shards::footer_value(&path, key);
        let problem = if facts.kind.as_deref() != Some("codes") {
            Some(format!(
                "is a {:?} file, not a codes shard",
                facts.kind.unwrap_or_default()
            ))
        } else if facts.rows != c.rows {
            Some(format!("holds {} rows, the manifest says {}", facts.rows, c.rows))
        } else if value(crate::names::meta::CODEBOOK)?.as_deref() != Some(ix.codebook.sha256.as_str()) {
            Some(format!(
                "holds codes of another codebook ({}), not the manifest's {}",
                value(crate::names::meta::CODEBOOK)?.unwrap_or_else(|| "(none)".into()),
                ix.codebook.sha256
            ))
        } else if value(crate::names::meta::PLACE_SHARD)?.as_deref() != Some(c.place.as_str()) {
            Some(format!("encodes another place shard than {}", c.place))
        } else {
            None
        };
        match problem {
            Some(p) => Err(DatabaseError::file(
                &path,
                format!("{p}: the index is damaged; rebuild it with hevpr index rebuild"),
            )),
            None => Ok(()),
        }
    }
}

/// The map file's checksum, and its grid read back by GDAL.
fn verify_map(db: &Path, map: &MapEntry) -> Result<(), DatabaseError> {
    let path = db.join(&map.path);
    same_sha256(&path, &sha256_file(&path).at(&path)?, &map.sha256)?;
    let raster = MapRaster::open(&path).map_err(|e| DatabaseError::file(&path, e))?;
    if raster.grid() != &map.grid {
        return Err(DatabaseError::file(
            &path,
            format!("holds the grid {:?}, the manifest says {:?}", raster.grid(), map.grid),
        ));
    }
    Ok(())
}

/// A file's sha256 against the manifest's.
fn same_sha256(path: &Path, sha: &str, listed: &str) -> Result<(), DatabaseError> {
    if sha == listed {
        return Ok(());
    }
    Err(DatabaseError::file(
        path,
        format!("sha256 is {sha}, the manifest says {listed}"),
    ))
}
