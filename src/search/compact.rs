//! The place stage over a compact index: each searched level's codes (grouped by inverted list) are
//! scanned by asymmetric distance against the unquantised query, the best `rerank` candidates of every
//! level searched form the short list, and only those rows' full descriptors are read from the place
//! shards on disk and scored exactly. The codes, their lists and the tiles' records are what a level
//! holds in memory.

use super::{CacheStats, LevelCache, LevelWithShards, PlaceHit};
use crate::database::{DatabaseError, IndexEntry, Manifest};
use crate::error::FileProblem;
use crate::kernel::{dot_f16, top_n};
use crate::quantise::{scan, Codebooks, IndexKind, IndexSpec, QueryTables};
use crate::shards::{self, DescriptorMatrix, DescriptorRows, PlaceRecord};
use std::path::Path;
use std::sync::{Arc, OnceLock};

/// Candidates re-ranked exactly unless told.
pub const DEFAULT_RERANK: usize = 100;

/// How a lookup searches a compact index.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct IndexParams {
    /// Candidates of the code scan whose full descriptors are scored exactly.
    pub rerank: usize,
    /// Inverted lists scanned (ivf-pq); 0 takes [`IndexParams::default_probes`].
    pub probes: usize,
}

impl Default for IndexParams {
    fn default() -> Self {
        IndexParams {
            rerank: DEFAULT_RERANK,
            probes: 0,
        }
    }
}

impl IndexParams {
    /// Lists probed unless told: an eighth of them, at least 8 (all of a small index).
    pub fn default_probes(lists: usize) -> usize {
        (lists / 8).max(8).min(lists)
    }

    fn probes_of(&self, lists: usize) -> usize {
        if self.probes == 0 {
            IndexParams::default_probes(lists)
        } else {
            self.probes.min(lists)
        }
    }
}

/// One place shard's share of a level's codes.
#[derive(Debug, Clone)]
pub struct ShardCodes {
    /// The place shard, relative to the database.
    pub place: String,
    /// Its rows' records, in its order.
    pub records: Vec<PlaceRecord>,
    /// Each row's inverted list.
    pub lists: Vec<u32>,
    /// Each row's code, `bytes_per_tile` each.
    pub codes: Vec<u8>,
}

/// One level's codes in memory, grouped by inverted list.
pub struct LevelCodes {
    pub rows: Vec<PlaceRecord>,
    /// Of each row (in list order): its place shard (an index into `shards`) and its row there.
    origin: Vec<(u32, u32)>,
    shards: Vec<String>,
    /// Rows of list `l` are `starts[l]..starts[l + 1]`.
    starts: Vec<usize>,
    /// Row-major, `bytes_per_tile` each, in list order.
    codes: Vec<u8>,
    /// Each place shard's row positions, read from its footer on the first re-ranking that needs it.
    readers: Vec<OnceLock<DescriptorRows>>,
}

impl LevelCodes {
    /// Bytes held: codes, their origins and the records' fixed part.
    pub fn bytes(&self) -> u64 {
        (self.codes.len() + self.origin.len() * 8 + self.rows.len() * std::mem::size_of::<PlaceRecord>()) as u64
    }

    /// A level's codes filed by list, from its place shards' codes in shard order.
    pub fn from_shards(parts: Vec<ShardCodes>, lists: usize, m: usize) -> LevelCodes {
        let mut keys: Vec<(u32, u32, u32)> = Vec::new();
        let mut records: Vec<Option<PlaceRecord>> = Vec::new();
        let mut shards = Vec::new();
        let mut codes_in = Vec::new();
        for (si, part) in parts.into_iter().enumerate() {
            shards.push(part.place);
            for (r, (rec, l)) in part.records.into_iter().zip(part.lists).enumerate() {
                keys.push((l, si as u32, r as u32));
                records.push(Some(rec));
            }
            codes_in.push(part.codes);
        }
        let mut order: Vec<usize> = (0..keys.len()).collect();
        order.sort_by_key(|&i| keys[i]);
        let mut starts = vec![0usize; lists + 1];
        for &(l, ..) in &keys {
            starts[l as usize + 1] += 1;
        }
        for l in 0..lists {
            starts[l + 1] += starts[l];
        }
        let mut codes = Vec::with_capacity(keys.len() * m);
        let mut origin = Vec::with_capacity(keys.len());
        let mut rows = Vec::with_capacity(keys.len());
        for i in order {
            let (_, si, r) = keys[i];
            origin.push((si, r));
            let c = &codes_in[si as usize];
            codes.extend_from_slice(&c[r as usize * m..(r as usize + 1) * m]);
            rows.push(records[i].take().expect("each row once"));
        }
        LevelCodes {
            rows,
            origin,
            readers: shards.iter().map(|_| OnceLock::new()).collect(),
            shards,
            starts,
            codes,
        }
    }

    /// Opens every place shard's row reader now (one footer read each), so that no lookup pays for it.
    pub fn open_readers(&self, db: &Path) -> Result<(), DatabaseError> {
        (0..self.shards.len()).try_for_each(|si| self.reader(db, si).map(|_| ()))
    }

    /// Place shard `si`'s row reader, opened (its footer parsed) on first use.
    fn reader(&self, db: &Path, si: usize) -> Result<&DescriptorRows, DatabaseError> {
        let cell = &self.readers[si];
        if let Some(r) = cell.get() {
            return Ok(r);
        }
        let opened = DescriptorRows::open(&db.join(&self.shards[si]))?;
        // A racing lookup may have opened it too; either copy serves.
        let _ = cell.set(opened);
        Ok(cell.get().expect("set above"))
    }
}

/// A compact index opened for lookups: its codebooks, and level codes loaded on first use under a budget.
pub struct CompactIndex {
    pub entry: IndexEntry,
    pub books: Codebooks,
    /// Codes of levels a caller gave (an index trained in memory), else loaded from the codes shards.
    given: Option<Vec<Arc<LevelCodes>>>,
    cache: LevelCache<LevelCodes>,
}

/// A candidate of the code scan: its level, its row there and its code score.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    level: usize,
    row: usize,
    score: f32,
}

/// What searching one query's levels cost: code bytes scanned, full-descriptor bytes re-ranked, and
/// bytes read from files (codes loaded and the short list's descriptors).
#[derive(Debug, Clone, Copy, Default)]
pub struct CompactCost {
    pub scanned: u64,
    pub reranked: u64,
    pub read: u64,
    /// Milliseconds of the tables and code scan, and of the exact re-ranking (reads included).
    pub scan_ms: f64,
    pub rerank_ms: f64,
}

impl CompactIndex {
    /// Opens the index `m` lists, refusing a codebook whose checksum is not the manifest's.
    pub fn open(db: &Path, m: &Manifest, budget_bytes: u64) -> Result<Option<CompactIndex>, DatabaseError> {
        let Some(entry) = m.index.clone() else {
            return Ok(None);
        };
        let books = crate::indexer::index::load_codebook(db, &entry)?;
        if books.dims() != m.encoder.place_dims {
            return Err(DatabaseError::file(
                &db.join(&entry.codebook.path),
                format!(
                    "codes {}-D descriptors, the database's are {}-D",
                    books.dims(),
                    m.encoder.place_dims
                ),
            ));
        }
        Ok(Some(CompactIndex {
            entry,
            books,
            given: None,
            cache: LevelCache::new(budget_bytes),
        }))
    }

    /// An index of `spec` trained and encoded in memory from every level's full descriptors (`levels`:
    /// each level's matrix, and the place shards its rows came from with their row counts, in order):
    /// what `hevpr eval` compares kinds with before one is built.
    pub fn in_memory(
        spec: IndexSpec,
        levels: Vec<LevelWithShards>,
        dims: usize,
    ) -> Result<CompactIndex, crate::quantise::QuantiseError> {
        let spec = spec.normalised();
        let total: usize = levels.iter().map(|l| l.0.rows.len()).sum();
        let picks = crate::quantise::training_rows(total, spec.seed);
        let mut train = Vec::with_capacity(picks.len() * dims);
        let mut first = 0;
        let mut next = picks.iter().peekable();
        for (lm, _) in &levels {
            while let Some(&r) = next.next_if(|&&r| r < first + lm.rows.len()) {
                train.extend(lm.descriptors.row_f32(r - first));
            }
            first += lm.rows.len();
        }
        let books = Codebooks::train(&train, dims, spec)?;
        let (tl, tc) = books.encode(&train);
        let error = books.relative_error(&train, &tl, &tc);
        let m = books.bytes_per_tile();
        let given = levels
            .into_iter()
            .map(|(lm, shards)| {
                let d = &lm.descriptors;
                let rows: Vec<f32> = (0..d.rows()).flat_map(|r| d.row_f32(r)).collect();
                let (lists, codes) = books.encode(&rows);
                let mut parts = Vec::new();
                let mut at = 0;
                for (shard, n) in shards {
                    parts.push(ShardCodes {
                        place: shard,
                        records: lm.rows[at..at + n].to_vec(),
                        lists: lists[at..at + n].to_vec(),
                        codes: codes[at * m..(at + n) * m].to_vec(),
                    });
                    at += n;
                }
                Arc::new(LevelCodes::from_shards(parts, books.lists(), m))
            })
            .collect();
        let entry = IndexEntry {
            kind: spec.kind,
            bytes_per_tile: m,
            lists: books.lists(),
            seed: spec.seed,
            created_by: format!("hevpr {} (in memory)", env!("CARGO_PKG_VERSION")),
            trained_rows: picks.len(),
            trained_tiles: total,
            trained_error: error,
            since_tiles: 0,
            since_error: 0.0,
            codebook: crate::database::IndexFile {
                path: String::new(),
                bytes: books.bytes(),
                sha256: String::new(),
            },
            codes: Vec::new(),
        };
        Ok(CompactIndex {
            entry,
            books,
            given: Some(given),
            cache: LevelCache::new(u64::MAX),
        })
    }

    /// An index of codebooks and every level's codes made by the caller (level `l` at `levels[l]`).
    pub fn from_levels(entry: IndexEntry, books: Codebooks, levels: Vec<Arc<LevelCodes>>) -> CompactIndex {
        CompactIndex {
            entry,
            books,
            given: Some(levels),
            cache: LevelCache::new(u64::MAX),
        }
    }

    pub fn kind(&self) -> IndexKind {
        self.entry.kind
    }

    pub fn cache_stats(&self) -> CacheStats {
        self.cache.stats()
    }

    /// Level `index`'s codes, loaded from its codes shards on first use (each checked against the
    /// manifest: its rows, codebook and place shard); the flag says whether this call loaded them.
    pub fn level(
        &self,
        db: &Path,
        m: Option<&Manifest>,
        index: usize,
    ) -> Result<(Arc<LevelCodes>, bool), DatabaseError> {
        if let Some(given) = &self.given {
            return given
                .get(index)
                .map(|l| (l.clone(), false))
                .ok_or_else(|| DatabaseError::file(db, format!("the index holds no level {index}")));
        }
        let m = m.ok_or_else(|| DatabaseError::file(db, "codes are loaded from a manifest, and none was given"))?;
        self.cache.get_or_load(index, || {
            let mut parts = Vec::new();
            for c in self.entry.codes.iter().filter(|c| c.level == index) {
                m.check_codes(db, c)?;
                let path = db.join(&c.path);
                let codes = shards::read_codes_shard(&path)?;
                let place = db.join(&c.place);
                let records = shards::read_place_rows(&place)?;
                if codes.bytes_per_tile != self.entry.bytes_per_tile {
                    return Err(DatabaseError::file(
                        &path,
                        format!(
                            "holds codes of {} bytes, the index's are {}",
                            codes.bytes_per_tile, self.entry.bytes_per_tile
                        ),
                    ));
                }
                if let Some((i, _)) = records
                    .iter()
                    .zip(&codes.tile_ids)
                    .enumerate()
                    .find(|(_, (r, id))| &r.tile_id != *id)
                {
                    return Err(DatabaseError::file(
                        &path,
                        format!(
                            "row {i} codes tile {}, its place shard's row is {}: the index is damaged",
                            codes.tile_ids[i], records[i].tile_id
                        ),
                    ));
                }
                if let Some(&bad) = codes.lists.iter().find(|&&l| l as usize >= self.books.lists()) {
                    return Err(DatabaseError::file(
                        &path,
                        format!("names list {bad} of {}: the index is damaged", self.books.lists()),
                    ));
                }
                parts.push(ShardCodes {
                    place: c.place.clone(),
                    records,
                    lists: codes.lists,
                    codes: codes.codes,
                });
            }
            let level = LevelCodes::from_shards(parts, self.books.lists(), self.entry.bytes_per_tile);
            level.open_readers(db)?;
            let bytes = level.bytes();
            Ok((level, bytes))
        })
    }

    /// The place stage of one query over `levels`: the code scan's best `params.rerank` over all of them,
    /// re-ranked exactly from the place shards, best `top` first; and what it cost.
    pub fn search(
        &self,
        db: &Path,
        m: Option<&Manifest>,
        query: &[f32],
        levels: &[usize],
        params: IndexParams,
        top: usize,
    ) -> Result<(Vec<PlaceHit>, CompactCost), DatabaseError> {
        let t = std::time::Instant::now();
        let tables = self.books.query(query);
        let lists = self.books.lists();
        let probed: Vec<u32> = if self.books.coarse.is_some() {
            top_n(&tables.list_scores, params.probes_of(lists))
                .into_iter()
                .map(|(l, _)| l as u32)
                .collect()
        } else {
            vec![0]
        };
        let mut cost = CompactCost::default();
        let mut held = Vec::new();
        let mut candidates: Vec<Candidate> = Vec::new();
        for &l in levels {
            let (codes, loaded) = self.level(db, m, l)?;
            if loaded {
                cost.read += codes.codes.len() as u64;
            }
            let found = scan_level(&codes, &tables, &probed, self.entry.bytes_per_tile, params.rerank);
            cost.scanned += found.1;
            candidates.extend(
                found
                    .0
                    .into_iter()
                    .map(|(row, score)| Candidate { level: l, row, score }),
            );
            held.push((l, codes));
        }
        candidates.sort_by(|a, b| {
            b.score
                .total_cmp(&a.score)
                .then(a.level.cmp(&b.level))
                .then(a.row.cmp(&b.row))
        });
        candidates.truncate(params.rerank.max(top));
        cost.scan_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = std::time::Instant::now();
        let exact = rerank(db, &held, &candidates, query, &mut cost)?;
        let mut hits: Vec<PlaceHit> = candidates
            .iter()
            .zip(exact)
            .map(|(c, score)| {
                let codes = &held.iter().find(|(l, _)| *l == c.level).expect("searched").1;
                PlaceHit {
                    record: codes.rows[c.row].clone(),
                    score,
                }
            })
            .collect();
        hits.sort_by(|x, y| {
            y.score
                .total_cmp(&x.score)
                .then(x.record.tile_id.cmp(&y.record.tile_id))
        });
        hits.truncate(top);
        cost.rerank_ms = t.elapsed().as_secs_f64() * 1e3;
        Ok((hits, cost))
    }
}

/// Exact scores of the short list `candidates` (of the levels `held`), their rows read from the place
/// shards shard by shard; the bytes it re-ranked and read are added to `cost`.
fn rerank(
    db: &Path,
    held: &[(usize, Arc<LevelCodes>)],
    candidates: &[Candidate],
    query: &[f32],
    cost: &mut CompactCost,
) -> Result<Vec<f32>, DatabaseError> {
    let mut by_shard: std::collections::BTreeMap<(usize, u32), Vec<(u32, usize)>> = Default::default();
    for (k, c) in candidates.iter().enumerate() {
        let codes = &held.iter().find(|(l, _)| *l == c.level).expect("searched").1;
        let (si, r) = codes.origin[c.row];
        by_shard.entry((c.level, si)).or_default().push((r, k));
    }
    let mut exact = vec![f32::NEG_INFINITY; candidates.len()];
    for ((level, si), mut wanted) in by_shard {
        let codes = &held.iter().find(|(l, _)| *l == level).expect("searched").1;
        let path = db.join(&codes.shards[si as usize]);
        wanted.sort_unstable();
        let rows: Vec<usize> = wanted.iter().map(|&(r, _)| r as usize).collect();
        let d = codes.reader(db, si as usize)?.read(&rows)?;
        if d.rows() != rows.len() || d.dims() != query.len() {
            return Err(DatabaseError::file(
                &path,
                format!(
                    "gave {} of {} rows of {}-D descriptors for re-ranking",
                    d.rows(),
                    rows.len(),
                    d.dims()
                ),
            ));
        }
        let width = d.dims() as u64 * d.dtype().bytes();
        cost.reranked += width * rows.len() as u64;
        cost.read += width * rows.len() as u64;
        for (i, &(_, k)) in wanted.iter().enumerate() {
            exact[k] = match &d {
                DescriptorMatrix::F16 { values, dims, .. } => dot_f16(&values[i * dims..(i + 1) * dims], query),
                DescriptorMatrix::F32 { values, dims, .. } => {
                    crate::kernel::dot(&values[i * dims..(i + 1) * dims], query)
                }
            };
        }
    }
    Ok(exact)
}

/// The best `n` rows of one level among the probed lists, and the code bytes scanned; lists are
/// scanned in parallel, each keeping its own best `n`.
fn scan_level(
    codes: &LevelCodes,
    tables: &QueryTables,
    probed: &[u32],
    m: usize,
    n: usize,
) -> (Vec<(usize, f32)>, u64) {
    use rayon::prelude::*;
    let span = |l: u32| (codes.starts[l as usize], codes.starts[l as usize + 1]);
    let scanned = probed.iter().map(|&l| (span(l).1 - span(l).0) * m).sum::<usize>() as u64;
    let mut best: Vec<(usize, f32)> = probed
        .par_iter()
        .flat_map_iter(|&l| {
            let (a, b) = span(l);
            let mut scores = vec![0f32; b - a];
            if a < b {
                scan(
                    &tables.table,
                    &codes.codes[a * m..b * m],
                    m,
                    tables.bias(l),
                    &mut scores,
                );
            }
            top_n(&scores, n).into_iter().map(move |(i, s)| (a + i, s))
        })
        .collect();
    best.sort_by(|x, y| y.1.total_cmp(&x.1).then(x.0.cmp(&y.0)));
    best.truncate(n);
    (best, scanned)
}
