//! The compact place index of a snapshot: codebooks trained on the database's own place descriptors
//! (a seeded sample of at most [`MAX_TRAINING_ROWS`]), then one codes shard per place shard. Every file
//! is named by what made it (the codebook by its spec and the place shards it was trained on, a codes
//! shard by its place shard and codebook), so an interrupted run resumes: a finished codebook or codes
//! shard found again is checked and reused. `hevpr index build` gives a live database a new index in a
//! new snapshot; `build` and `update` keep one as the recipe or the previous snapshot has it, an update
//! encoding only its new place shards with the existing codebooks.

use super::BuildError;
use crate::checksum::{sha256_file, sha256_hex};
use crate::database::{layout, snapshots, CodesEntry, DatabaseError, IndexEntry, IndexFile, Manifest, ShardKind};
use crate::error::{AtPath, FileProblem};
use crate::names::meta;
use crate::quantise::{training_rows, Codebooks, IndexKind, IndexSpec, QuantiseError, MAX_TRAINING_ROWS};
use crate::shards::{self, CodebookTables};
use serde::Serialize;
use std::path::Path;
use std::time::Instant;

/// What making an index did.
#[derive(Debug, Clone, Serialize)]
pub struct IndexSummary {
    pub kind: IndexKind,
    pub bytes_per_tile: usize,
    pub lists: usize,
    pub seed: u64,
    pub tiles: usize,
    pub trained_rows: usize,
    /// The share of the training descriptors' energy their codes lose.
    pub trained_error: f64,
    pub codes_written: usize,
    pub codes_reused: usize,
    /// In memory for lookups: the index's, and the exact index's full descriptors.
    pub memory_bytes: u64,
    pub exact_bytes: u64,
    /// Why the index is exact although another kind was asked for (too few tiles to train).
    pub note: Option<String>,
    pub snapshot: u64,
    pub seconds: f64,
}

/// What [`index_for`] made: the entry (`None` for exact), why a compact kind fell back to exact, and the
/// codes files written and reused.
#[derive(Debug)]
pub struct IndexMade {
    pub entry: Option<IndexEntry>,
    pub note: Option<String>,
    pub written: usize,
    pub reused: usize,
}

impl IndexMade {
    fn exact(note: Option<String>) -> IndexMade {
        IndexMade {
            entry: None,
            note,
            written: 0,
            reused: 0,
        }
    }
}

/// The index entry `m` (a manifest about to be published, its shards written) should carry: codes of
/// its place shards by `reuse`'s codebooks where given and still fitting (an update), else codebooks of
/// `spec` trained on its descriptors; `None` for an exact spec. The note says why a non-exact spec fell
/// back to exact.
pub fn index_for(
    db: &Path,
    m: &Manifest,
    spec: IndexSpec,
    reuse: Option<&IndexEntry>,
) -> Result<IndexMade, BuildError> {
    if spec.kind == IndexKind::Exact {
        return Ok(IndexMade::exact(None));
    }
    let spec = spec.normalised();
    let place: Vec<_> = m.shards.iter().filter(|s| s.kind == ShardKind::Place).collect();
    let reuse = reuse.filter(|ix| {
        ix.kind == spec.kind
            && ix.bytes_per_tile == spec.bytes_per_tile
            && ix.lists == spec.lists
            && ix.seed == spec.seed
    });
    let (books, mut entry) = match reuse {
        Some(ix) => (load_codebook(db, ix)?, ix.clone()),
        None => match train(db, m, spec)? {
            Ok(trained) => trained,
            Err(QuantiseError::TooFewRows { rows, need }) => {
                let note = format!(
                    "{rows} tiles are too few to train {} codebooks (they need at least {need}): the index stays exact",
                    spec.kind
                );
                return Ok(IndexMade::exact(Some(note)));
            }
            Err(e) => {
                return Err(DatabaseError::file(&db.join(crate::database::MANIFEST), format!("index: {e}")).into())
            }
        },
    };
    let old: std::collections::HashMap<&str, &CodesEntry> = reuse
        .map(|ix| ix.codes.iter().map(|c| (c.place.as_str(), c)).collect())
        .unwrap_or_default();
    let (mut written, mut reused) = (0, 0);
    let (mut new_tiles, mut new_error) = (0usize, 0f64);
    let mut codes = Vec::with_capacity(place.len());
    for s in &place {
        let level = s.level.expect("place shards name their level");
        if let Some(c) = old.get(s.path.as_str()).filter(|c| c.rows == s.rows) {
            codes.push((*c).clone());
            reused += 1;
            continue;
        }
        let (c, error) = encode_shard(db, m, &books, &entry.codebook, s, level)?;
        if reuse.is_some() {
            new_error += error * s.rows as f64;
            new_tiles += s.rows;
        }
        if c.1 {
            reused += 1;
        } else {
            written += 1;
        }
        codes.push(c.0);
    }
    if new_tiles > 0 {
        let total = entry.since_tiles + new_tiles;
        entry.since_error = (entry.since_error * entry.since_tiles as f64 + new_error) / total as f64;
        entry.since_tiles = total;
    }
    entry.codes = codes;
    Ok(IndexMade {
        entry: Some(entry),
        note: None,
        written,
        reused,
    })
}

/// Trains codebooks of `spec` on `m`'s place descriptors, or finds the ones a run before trained: the
/// codebook entry (without codes) and the codebooks, or why they cannot be trained.
fn train(
    db: &Path,
    m: &Manifest,
    spec: IndexSpec,
) -> Result<Result<(Codebooks, IndexEntry), QuantiseError>, BuildError> {
    let dims = m.encoder.place_dims;
    let place: Vec<_> = m.shards.iter().filter(|s| s.kind == ShardKind::Place).collect();
    let tiles: usize = place.iter().map(|s| s.rows).sum();
    crate::quantise::ProductQuantiser::check_split(dims, spec.bytes_per_tile)
        .map_err(|e| DatabaseError::file(&db.join(crate::database::MANIFEST), format!("index: {e}")))?;
    let mut key = format!("{}:{}:{}:{}", spec.kind, spec.bytes_per_tile, spec.lists, spec.seed);
    for s in &place {
        key.push(':');
        key.push_str(&s.sha256);
    }
    let stem = format!("codebook-{}", &sha256_hex(key.as_bytes())[..16]);
    let dir = db.join(layout::INDEX_DIR);
    let picks = training_rows(tiles, spec.seed);
    let trained_rows = picks.len();
    if let Some(path) = finished(&dir, &stem) {
        if let Ok(t) = shards::read_codebook(&path) {
            let books = t.into_codebooks(spec.kind);
            if let Ok(value) = shards::footer_value(&path, meta::INDEX) {
                if let Some(error) = value
                    .and_then(|v| serde_json::from_str::<serde_json::Value>(&v).ok())
                    .and_then(|v| v["trained_error"].as_f64())
                {
                    let entry = entry_of(db, &path, spec, trained_rows, tiles, error)?;
                    return Ok(Ok((books, entry)));
                }
            }
        }
    }
    // The sample, read shard by shard: at most MAX_TRAINING_ROWS descriptors in memory.
    let mut rows = Vec::with_capacity(trained_rows.min(MAX_TRAINING_ROWS) * dims);
    let mut next = picks.iter().peekable();
    let mut first = 0;
    for s in &place {
        let path = db.join(&s.path);
        let wanted: Vec<usize> =
            std::iter::from_fn(|| next.next_if(|&&r| r < first + s.rows).map(|&r| r - first)).collect();
        first += s.rows;
        if wanted.is_empty() {
            continue;
        }
        let d = shards::read_descriptors(&path)?;
        for r in wanted {
            rows.extend(d.row_f32(r));
        }
    }
    let books = match Codebooks::train(&rows, dims, spec) {
        Ok(b) => b,
        Err(e) => return Ok(Err(e)),
    };
    let (lists, codes) = books.encode(&rows);
    let error = books.relative_error(&rows, &lists, &codes);
    let provenance = serde_json::json!({
        "kind": spec.kind.to_string(),
        "dims": dims,
        "bytes_per_tile": spec.bytes_per_tile,
        "lists": books.lists(),
        "seed": spec.seed,
        "trained_rows": trained_rows,
        "trained_tiles": tiles,
        "trained_error": error,
    });
    let kv = vec![
        (meta::KIND.into(), "codebook".into()),
        (meta::INDEX.into(), provenance.to_string()),
        (meta::VERSION.into(), env!("CARGO_PKG_VERSION").into()),
    ];
    let info = shards::write_codebook(&dir, &stem, &CodebookTables::of(&books), kv)?;
    let entry = entry_of(db, &dir.join(&info.path), spec, trained_rows, tiles, error)?;
    Ok(Ok((books, entry)))
}

/// A file `<stem>-<sha>.parquet` in `dir`, finished (renamed into place) by an earlier run.
fn finished(dir: &Path, stem: &str) -> Option<std::path::PathBuf> {
    let prefix = format!("{stem}-");
    std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .find(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(&prefix) && n.ends_with(".parquet") && !crate::staging::is_partial(n))
        })
}

/// The entry of a codebook file (no codes yet).
fn entry_of(
    db: &Path,
    path: &Path,
    spec: IndexSpec,
    trained_rows: usize,
    tiles: usize,
    error: f64,
) -> Result<IndexEntry, BuildError> {
    let rel = path
        .strip_prefix(db)
        .map(|p| p.to_string_lossy().into_owned())
        .unwrap_or_else(|_| path.to_string_lossy().into_owned());
    Ok(IndexEntry {
        kind: spec.kind,
        bytes_per_tile: spec.bytes_per_tile,
        lists: spec.lists,
        seed: spec.seed,
        created_by: format!("hevpr {}", env!("CARGO_PKG_VERSION")),
        trained_rows,
        trained_tiles: tiles,
        trained_error: error,
        since_tiles: 0,
        since_error: 0.0,
        codebook: IndexFile {
            path: rel,
            bytes: std::fs::metadata(path).at(path)?.len(),
            sha256: sha256_file(path).at(path)?,
        },
        codes: Vec::new(),
    })
}

/// The codebooks an index lists, refused unless the file has the manifest's checksum.
pub fn load_codebook(db: &Path, ix: &IndexEntry) -> Result<Codebooks, DatabaseError> {
    let path = db.join(&ix.codebook.path);
    let sha = sha256_file(&path).at(&path)?;
    if sha != ix.codebook.sha256 {
        return Err(DatabaseError::file(
            &path,
            format!(
                "sha256 is {sha}, the manifest says {}: the codebook is corrupt; rebuild it with hevpr index rebuild",
                ix.codebook.sha256
            ),
        ));
    }
    let books = shards::read_codebook(&path)?.into_codebooks(ix.kind);
    if books.bytes_per_tile() != ix.bytes_per_tile || (ix.kind == IndexKind::IvfPq) != books.coarse.is_some() {
        return Err(DatabaseError::file(
            &path,
            format!(
                "holds {} subspaces{}, the manifest says {} bytes per tile of a {} index",
                books.bytes_per_tile(),
                if books.coarse.is_some() {
                    " and inverted lists"
                } else {
                    ""
                },
                ix.bytes_per_tile,
                ix.kind
            ),
        ));
    }
    Ok(books)
}

/// Encodes one place shard's descriptors, or finds its codes from an earlier run: the entry, whether it
/// was reused, and the share of its descriptors' energy the codes lose.
fn encode_shard(
    db: &Path,
    m: &Manifest,
    books: &Codebooks,
    codebook: &IndexFile,
    s: &crate::database::ShardEntry,
    level: usize,
) -> Result<((CodesEntry, bool), f64), BuildError> {
    let label = m.levels[level].centre_m.round() as u32;
    let dir_rel = layout::codes_dir(label);
    let dir = db.join(&dir_rel);
    let place_stem = Path::new(&s.path)
        .file_stem()
        .and_then(|n| n.to_str())
        .unwrap_or("part")
        .to_string();
    let stem = format!("codes-{place_stem}-{}", &codebook.sha256[..16]);
    let entry_for = |path: &Path, rows: usize| -> Result<CodesEntry, BuildError> {
        Ok(CodesEntry {
            level,
            place: s.path.clone(),
            path: format!(
                "{dir_rel}/{}",
                path.file_name().and_then(|n| n.to_str()).unwrap_or_default()
            ),
            rows,
            bytes: std::fs::metadata(path).at(path)?.len(),
            sha256: sha256_file(path).at(path)?,
        })
    };
    if let Some(path) = finished(&dir, &stem) {
        let facts_ok = shards::read_facts(&path).is_ok_and(|f| f.rows == s.rows)
            && shards::footer_value(&path, meta::CODEBOOK).ok().flatten().as_deref() == Some(codebook.sha256.as_str());
        if facts_ok {
            return Ok(((entry_for(&path, s.rows)?, true), 0.0));
        }
    }
    let path = db.join(&s.path);
    let d = shards::read_descriptors(&path)?;
    let rows: Vec<f32> = (0..d.rows()).flat_map(|r| d.row_f32(r)).collect();
    let records = shards::read_place_rows(&path)?;
    let (lists, codes) = books.encode(&rows);
    let error = books.relative_error(&rows, &lists, &codes);
    let ids: Vec<&str> = records.iter().map(|r| r.tile_id.as_str()).collect();
    let info = shards::write_codes_shard(
        &dir,
        &stem,
        &ids,
        &lists,
        &codes,
        books.bytes_per_tile(),
        shards::codes_metadata(&codebook.sha256, &s.path),
    )?;
    Ok(((entry_for(&dir.join(&info.path), s.rows)?, false), error))
}

/// Gives the live database an index of `spec` (a new snapshot; the same one when it already has it):
/// `rebuild` retrains codebooks that exist. An exact spec removes the index.
pub fn build_index(db: &Path, spec: IndexSpec, rebuild: bool) -> Result<IndexSummary, BuildError> {
    let start = Instant::now();
    let live = Manifest::load(db)?;
    let mut m = live.clone();
    let reuse = if rebuild { None } else { live.index.as_ref() };
    let spec = spec.normalised();
    let IndexMade {
        entry,
        note,
        written,
        reused,
    } = index_for(db, &m, spec, reuse)?;
    m.index = entry;
    if m != live {
        m.self_check = None;
        m.snapshot = snapshots::next_number(db);
        snapshots::publish(db, &m)?;
    }
    let dims = m.encoder.place_dims;
    let tiles = m.tiles();
    let exact_bytes = tiles as u64 * dims as u64 * m.encoder.dtype.bytes();
    let ix = m.index.as_ref();
    Ok(IndexSummary {
        kind: ix.map_or(IndexKind::Exact, |i| i.kind),
        bytes_per_tile: ix.map_or(dims * m.encoder.dtype.bytes() as usize, |i| i.bytes_per_tile),
        lists: ix.map_or(0, |i| i.lists),
        seed: spec.seed,
        tiles,
        trained_rows: ix.map_or(0, |i| i.trained_rows),
        trained_error: ix.map_or(0.0, |i| i.trained_error),
        codes_written: written,
        codes_reused: reused,
        memory_bytes: ix.map_or(exact_bytes, |i| i.memory_bytes(tiles, dims)),
        exact_bytes,
        note,
        snapshot: m.snapshot,
        seconds: start.elapsed().as_secs_f64(),
    })
}
