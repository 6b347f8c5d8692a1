//! The database on disk: `manifest.json` (the current snapshot, replaced atomically), the height shard
//! under `height/` and one sub-database per level under `place/level=<centre m>/`. Building it from a
//! recipe is [`build`]; `verify` checks every shard against the manifest.

mod build;
pub mod snapshots;

pub use build::{build, update, BuildOptions, BuildSummary, LevelChange, UpdateSummary};

use crate::camera::Camera;
use crate::recipe::DescriptorDtype;
use crate::shards::{self, col};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Component, Path, PathBuf};

/// Version of the database layout.
pub const FORMAT_VERSION: u32 = 1;
/// The snapshot manifest's file name.
pub const MANIFEST: &str = "manifest.json";

/// A database problem, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum DatabaseError {
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    #[error(transparent)]
    Tiles(#[from] crate::tiles::TilesError),
    #[error(transparent)]
    Imagery(#[from] crate::imagery::ImageryError),
    #[error(transparent)]
    Shard(#[from] shards::ShardError),
    #[error(transparent)]
    Encoder(#[from] crate::encoder::EncoderError),
}

pub(crate) fn db_err(path: &Path, message: impl std::fmt::Display) -> DatabaseError {
    DatabaseError::File {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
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
    pub camera: Camera,
    pub levels: Vec<LevelEntry>,
    pub encoder: EncoderEntry,
    pub shards: Vec<ShardEntry>,
}

/// sha256 of bytes, hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    format!("{:x}", Sha256::digest(bytes))
}

impl Manifest {
    /// Reads and checks `DB/manifest.json`.
    pub fn load(db: &Path) -> Result<Manifest, DatabaseError> {
        let path = db.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(|e| db_err(&path, e))?;
        let m: Manifest =
            serde_json::from_str(&text).map_err(|e| db_err(&path, format!("not a valid manifest: {e}")))?;
        if m.format_version != FORMAT_VERSION {
            return Err(db_err(
                &path,
                format!("format_version {} is not {FORMAT_VERSION}", m.format_version),
            ));
        }
        for s in &m.shards {
            let p = Path::new(&s.path);
            if p.is_absolute() || p.components().any(|c| matches!(c, Component::ParentDir)) {
                return Err(db_err(
                    &path,
                    format!("shard path {:?} leaves the database directory", s.path),
                ));
            }
            if s.kind == ShardKind::Place && s.level.is_none_or(|l| l >= m.levels.len()) {
                return Err(db_err(
                    &path,
                    format!("shard {} names no level of the manifest", s.path),
                ));
            }
            if s.sha256.len() != 64 || !s.sha256.bytes().all(|b| b.is_ascii_hexdigit()) {
                return Err(db_err(
                    &path,
                    format!("shard {}: sha256 {:?} is not 64 hex digits", s.path, s.sha256),
                ));
            }
        }
        for l in &m.levels {
            let rows: usize = m
                .shards
                .iter()
                .filter(|s| s.kind == ShardKind::Place && s.level == Some(l.index))
                .map(|s| s.rows)
                .sum();
            if rows != l.tiles {
                return Err(db_err(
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

    /// Writes the manifest aside and renames it over `DB/manifest.json`.
    pub fn store(&self, db: &Path) -> Result<(), DatabaseError> {
        let path = db.join(MANIFEST);
        let tmp = db.join(format!(".{MANIFEST}.tmp-{}", std::process::id()));
        let text = serde_json::to_string_pretty(self).expect("manifest serialises");
        std::fs::write(&tmp, text.as_bytes()).map_err(|e| db_err(&tmp, e))?;
        std::fs::File::open(&tmp)
            .and_then(|f| f.sync_all())
            .map_err(|e| db_err(&tmp, e))?;
        std::fs::rename(&tmp, &path).map_err(|e| db_err(&path, e))?;
        if let Ok(d) = std::fs::File::open(db) {
            let _ = d.sync_all();
        }
        Ok(())
    }

    /// Bytes of all shards.
    pub fn total_bytes(&self) -> u64 {
        self.shards.iter().map(|s| s.bytes).sum()
    }

    /// Checks that every shard exists, has its checksum and row count, and the schema of its kind.
    pub fn verify(&self, db: &Path) -> Result<(), DatabaseError> {
        for s in &self.shards {
            let path = db.join(&s.path);
            let bytes = std::fs::read(&path).map_err(|e| db_err(&path, e))?;
            let sha = sha256_hex(&bytes);
            if sha != s.sha256 {
                return Err(db_err(
                    &path,
                    format!("sha256 is {sha}, the manifest says {}", s.sha256),
                ));
            }
            let reader = parquet::file::serialized_reader::SerializedFileReader::new(bytes::Bytes::from(bytes))
                .map_err(|e| db_err(&path, format!("not a Parquet file: {e}")))?;
            use parquet::file::reader::FileReader;
            let meta = reader.metadata().file_metadata();
            if meta.num_rows() as usize != s.rows {
                return Err(db_err(
                    &path,
                    format!("holds {} rows, the manifest says {}", meta.num_rows(), s.rows),
                ));
            }
            let arrow_schema = parquet::arrow::parquet_to_arrow_schema(meta.schema_descr(), meta.key_value_metadata())
                .map_err(|e| db_err(&path, e))?;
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
                return Err(db_err(
                    &path,
                    format!(
                        "schema differs from the {:?} shard schema with {dims}-D {} descriptors",
                        s.kind,
                        col::DESCRIPTOR
                    ),
                ));
            }
        }
        Ok(())
    }
}
