//! Search: exact inner-product retrieval over a database's descriptor matrices. The height stage picks
//! the distinct levels among the top-K height hits; the place stage searches only those levels (or all of
//! them when none of the picked levels exists, or when asked), as the HE-VPR paper's two-stage lookup. Level
//! matrices load on first use into an LRU cache under a byte budget; every shard opened is checked
//! against the manifest first. [`lookup`] is the one path from images to answers.

mod cache;
pub mod compact;
pub mod lookup;
mod view;

pub use crate::kernel::{dot, dot_f16, products_into, scores, scores_batch, top_n};
pub use cache::{CacheStats, LevelCache};
pub use compact::{CompactCost, CompactIndex, IndexParams, LevelCodes, ShardCodes, DEFAULT_RERANK};
pub use lookup::{
    Locator, LookupError, Orientation, PhotoOptions, PreparedPhoto, QueryBatch, QueryPhoto, DEFAULT_ROTATIONS,
    MAX_ROTATIONS,
};
pub use view::{AnswerView, FootprintView, HeadingView, HitView, TimesView};

use crate::database::{DatabaseError, Manifest, MANIFEST};
use crate::encoder::Descriptors;
use crate::error::FileProblem;
use crate::heading::Heading;
use crate::shards::{self, DescriptorDtype, DescriptorMatrix, PlaceRecord};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// The memory budget for level matrices when none is given: 4 GiB.
pub const DEFAULT_BUDGET_BYTES: u64 = 4 << 30;

/// A level's matrix and the place shards its rows came from, with their row counts, in order.
pub type LevelWithShards = (Arc<LevelMatrix>, Vec<(String, usize)>);

/// One level's sub-database in memory.
pub struct LevelMatrix {
    pub rows: Vec<PlaceRecord>,
    pub descriptors: DescriptorMatrix,
}

impl LevelMatrix {
    /// Bytes of descriptors held.
    pub fn bytes(&self) -> u64 {
        (self.descriptors.rows() * self.descriptors.dims()) as u64 * self.descriptors.dtype().bytes()
    }
}

/// A place hit.
#[derive(Debug, Clone, PartialEq)]
pub struct PlaceHit {
    pub record: PlaceRecord,
    pub score: f32,
}

/// A hit in the height database: the sample's row and its level.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeightHit {
    pub row: usize,
    pub level: usize,
    pub score: f32,
}

/// Milliseconds per stage of one lookup. In a batch each query carries the batch's time divided by its
/// size, so sums over queries stay true.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    pub encode_ms: f64,
    pub height_ms: f64,
    pub place_ms: f64,
}

impl StageTimes {
    pub fn total_ms(&self) -> f64 {
        self.encode_ms + self.height_ms + self.place_ms
    }
}

/// How a lookup searches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LookupOptions {
    /// Height hits whose distinct levels are searched (K).
    pub heights_top: usize,
    /// Place hits returned (N).
    pub top: usize,
    /// Search every level, skipping the height stage.
    pub full: bool,
    /// Restrict the height stage to each photo's height prior, where it has one.
    pub use_prior: bool,
}

impl LookupOptions {
    /// The defaults of every front end: the levels of the top 5 height hits, 5 place hits.
    pub const DEFAULT: LookupOptions = LookupOptions {
        heights_top: 5,
        top: 5,
        full: false,
        use_prior: true,
    };
}

impl LookupOptions {
    /// The lookup a database's front ends use unless told otherwise: what its self-check chose (the
    /// manifest's `self_check.lookup`), else [`LookupOptions::DEFAULT`].
    pub fn for_database(m: &Manifest) -> LookupOptions {
        m.self_check
            .as_ref()
            .map_or(LookupOptions::DEFAULT, |c| LookupOptions::of(c.lookup))
    }

    /// Recorded lookup defaults, with the default number of place hits.
    pub fn of(d: crate::database::LookupDefaults) -> LookupOptions {
        LookupOptions {
            heights_top: d.heights_top,
            full: d.full,
            ..LookupOptions::DEFAULT
        }
    }
}

impl Default for LookupOptions {
    fn default() -> Self {
        LookupOptions::DEFAULT
    }
}

/// The answer of one lookup.
#[derive(Debug, Clone)]
pub struct Answer {
    pub hits: Vec<PlaceHit>,
    /// Level indices whose sub-databases were searched, in ascending order.
    pub levels_searched: Vec<usize>,
    /// True when the height stage's levels were absent and every level was searched instead.
    pub fallback: bool,
    /// Descriptor bytes scored in the place stage.
    pub bytes_searched: u64,
    /// Descriptor bytes this lookup read from shards into the cache.
    pub bytes_loaded: u64,
    pub times: StageTimes,
    /// The heading the photo was searched with, and where it came from.
    pub heading: Heading,
    /// Why a heading the photo carried was not used.
    pub heading_note: Option<String>,
    /// The height prior the height stage was restricted by, and its own pick beside.
    pub prior: Option<PriorUse>,
    /// What was done to the photo before it was encoded.
    pub framing: Option<std::sync::Arc<crate::photo::Framing>>,
}

/// A height known before the lookup (given, or from the photo's height above take-off): the height
/// stage then picks only among the levels within `tolerance_m` of it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HeightPrior {
    pub height_m: f64,
    pub tolerance_m: f64,
    /// Where it came from (`given`, `XMP drone-dji:RelativeAltitude`, the query set's `height_m`).
    pub source: String,
}

impl HeightPrior {
    /// The tolerance a prior gets unless told: half the sample's 50 m level interval.
    pub const DEFAULT_TOLERANCE_M: f64 = 25.0;

    /// The levels whose height band meets [height - tolerance, height + tolerance].
    pub fn levels(&self, m: &Manifest) -> Vec<usize> {
        let (lo, hi) = (self.height_m - self.tolerance_m, self.height_m + self.tolerance_m);
        m.levels
            .iter()
            .filter(|l| l.max_m > lo && l.min_m < hi)
            .map(|l| l.index)
            .collect()
    }
}

/// How a lookup used its height prior.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PriorUse {
    #[serde(flatten)]
    pub prior: HeightPrior,
    /// The levels within the prior's tolerance that hold tiles.
    pub levels: Vec<usize>,
    /// The levels the height stage picks on its own, with the same K (empty for a full search).
    pub height_stage_levels: Vec<usize>,
    /// Why the prior was not used (no level holds tiles within its tolerance).
    pub note: Option<String>,
}

/// An opened database snapshot: its manifest and height matrix, with level matrices loaded on first use.
pub struct Searcher {
    pub db: PathBuf,
    pub manifest: Manifest,
    height_levels: Vec<usize>,
    height: DescriptorMatrix,
    cache: LevelCache<LevelMatrix>,
    /// The compact place index lookups scan instead of the full descriptors, when there is one;
    /// swappable while shared, so that an evaluation compares index kinds on one opened database.
    index: std::sync::RwLock<Option<Arc<CompactIndex>>>,
    pub index_params: IndexParams,
}

impl Searcher {
    /// Opens `db` with the default memory budget.
    pub fn open(db: &Path) -> Result<Searcher, DatabaseError> {
        Searcher::open_with_budget(db, DEFAULT_BUDGET_BYTES)
    }

    /// Opens `db`: reads the manifest and the height database, checked against each other; level
    /// matrices are held under `budget_bytes` of descriptors.
    pub fn open_with_budget(db: &Path, budget_bytes: u64) -> Result<Searcher, DatabaseError> {
        let manifest = Manifest::load(db)?;
        let h = manifest
            .height_shard()
            .ok_or_else(|| DatabaseError::file(&db.join(MANIFEST), "lists no height shard"))?;
        manifest.check_shard(db, h)?;
        let path = db.join(&h.path);
        let height = shards::read_descriptors(&path)?;
        let height_levels = shards::read_height_levels(&path)?;
        check_matrix(&path, &height, h.rows, manifest.encoder.height_dims)?;
        if let Some(&bad) = height_levels.iter().find(|&&l| l >= manifest.levels.len()) {
            return Err(DatabaseError::file(
                &path,
                format!(
                    "level: {bad} is not one of the manifest's {} levels",
                    manifest.levels.len()
                ),
            ));
        }
        let index = std::sync::RwLock::new(CompactIndex::open(db, &manifest, budget_bytes)?.map(Arc::new));
        Ok(Searcher {
            db: db.to_path_buf(),
            manifest,
            height_levels,
            height,
            cache: LevelCache::new(budget_bytes),
            index,
            index_params: IndexParams::default(),
        })
    }

    /// The compact index lookups scan, if any.
    pub fn index(&self) -> Option<Arc<CompactIndex>> {
        self.index.read().expect("index lock").clone()
    }

    /// Searches by `index` from now on (`None`: every full descriptor, exactly).
    pub fn set_index(&self, index: Option<Arc<CompactIndex>>) {
        *self.index.write().expect("index lock") = index;
    }

    /// Each level's matrix with the place shards its rows came from and their row counts, in order: what
    /// [`CompactIndex::in_memory`] trains on.
    pub fn levels_with_shards(&self) -> Result<Vec<LevelWithShards>, DatabaseError> {
        (0..self.manifest.levels.len())
            .map(|l| {
                let shards = self
                    .manifest
                    .place_shards(l)
                    .map(|s| (s.path.clone(), s.rows))
                    .collect();
                Ok((self.level(l)?.0, shards))
            })
            .collect()
    }

    /// Levels that hold tiles.
    pub fn existing_levels(&self) -> Vec<usize> {
        self.manifest
            .levels
            .iter()
            .filter(|l| l.tiles > 0)
            .map(|l| l.index)
            .collect()
    }

    /// Descriptor bytes of every level together: the cost of a full search.
    pub fn full_bytes(&self) -> u64 {
        let per_row = self.manifest.encoder.place_dims as u64 * self.manifest.encoder.dtype.bytes();
        self.manifest.levels.iter().map(|l| l.tiles as u64 * per_row).sum()
    }

    pub fn cache_stats(&self) -> CacheStats {
        self.cache.stats()
    }

    /// A level's matrix, loading its shards on first use; the flag says whether this call loaded it.
    pub fn level(&self, index: usize) -> Result<(Arc<LevelMatrix>, bool), DatabaseError> {
        self.cache.get_or_load(index, || {
            let mut rows = Vec::new();
            let mut parts = Vec::new();
            for s in self.manifest.place_shards(index) {
                self.manifest.check_shard(&self.db, s)?;
                let path = self.db.join(&s.path);
                let shard_rows = shards::read_place_rows(&path)?;
                if let Some(r) = shard_rows.iter().find(|r| r.level as usize != index) {
                    return Err(DatabaseError::file(
                        &path,
                        format!(
                            "tile {} is of level {}, but the manifest lists this shard under level {index}: the database is damaged",
                            r.tile_id, r.level
                        ),
                    ));
                }
                let m = shards::read_descriptors(&path)?;
                check_matrix(&path, &m, s.rows, self.manifest.encoder.place_dims)?;
                rows.extend(shard_rows);
                parts.push(m);
            }
            let descriptors = concat(parts, self.manifest.encoder.place_dims, self.manifest.encoder.dtype);
            let m = LevelMatrix { rows, descriptors };
            let bytes = m.bytes();
            Ok((m, bytes))
        })
    }

    /// The top `n` height hits of each of `count` queries (row-major descriptors), best first.
    pub fn height_hits(&self, height: &[f32], count: usize, n: usize) -> Vec<Vec<HeightHit>> {
        let rows = self.height.rows();
        if rows == 0 {
            return vec![Vec::new(); count];
        }
        let all = scores_batch(&self.height, height, count);
        (0..count)
            .map(|i| {
                top_n(&all[i * rows..(i + 1) * rows], n)
                    .into_iter()
                    .map(|(row, score)| HeightHit {
                        row,
                        level: self.height_levels[row],
                        score,
                    })
                    .collect()
            })
            .collect()
    }

    /// How each query's prior applies: its levels, or why it cannot be used; `None` without one or when
    /// `opts` does not use priors.
    fn prior_uses(&self, priors: &[Option<HeightPrior>], opts: LookupOptions, count: usize) -> Vec<Option<PriorUse>> {
        let existing = self.existing_levels();
        (0..count)
            .map(|i| {
                let p = priors.get(i)?.as_ref().filter(|_| opts.use_prior)?;
                let levels: Vec<usize> = p
                    .levels(&self.manifest)
                    .into_iter()
                    .filter(|l| existing.contains(l))
                    .collect();
                let note = levels.is_empty().then(|| {
                    format!(
                        "no level holds tiles within {:.0} m of {:.0} m: the height stage searched without the prior",
                        p.tolerance_m, p.height_m
                    )
                });
                Some(PriorUse {
                    prior: p.clone(),
                    levels,
                    height_stage_levels: Vec::new(),
                    note,
                })
            })
            .collect()
    }

    /// Each query's levels to search, as an empty answer: every level for a full search (those
    /// `within` its prior when it has one), else the distinct levels among its top-K height hits (hits
    /// of the levels `within` its prior when it has one; every level when none of them exists). Beside
    /// them, the levels the height stage picks on its own for each query with a prior.
    fn pick_levels(
        &self,
        height: &[f32],
        opts: LookupOptions,
        within: &[Option<Vec<usize>>],
    ) -> (Vec<Answer>, Vec<Vec<usize>>) {
        let count = within.len();
        let existing = self.existing_levels();
        if opts.full {
            let answers = within
                .iter()
                .map(|w| empty_answer(w.clone().unwrap_or_else(|| existing.clone()), false))
                .collect();
            return (answers, vec![Vec::new(); count]);
        }
        let rows = self.height.rows();
        let all = if rows == 0 {
            Vec::new()
        } else {
            scores_batch(&self.height, height, count)
        };
        let distinct = |hits: Vec<(usize, f32)>| {
            let mut out: Vec<usize> = Vec::new();
            for (row, score) in hits {
                let l = self.height_levels[row];
                if score.is_finite() && !out.contains(&l) {
                    out.push(l);
                }
            }
            out
        };
        let mut answers = Vec::with_capacity(count);
        let mut own_picks = Vec::with_capacity(count);
        for (i, w) in within.iter().enumerate() {
            let scores = if rows == 0 {
                &[][..]
            } else {
                &all[i * rows..(i + 1) * rows]
            };
            let own = distinct(top_n(scores, opts.heights_top));
            let picked = match w {
                Some(allowed) => {
                    let masked: Vec<f32> = scores
                        .iter()
                        .zip(&self.height_levels)
                        .map(|(&s, l)| if allowed.contains(l) { s } else { f32::NEG_INFINITY })
                        .collect();
                    distinct(top_n(&masked, opts.heights_top))
                }
                None => own.clone(),
            };
            let mut levels: Vec<usize> = picked.into_iter().filter(|l| existing.contains(l)).collect();
            let fallback = levels.is_empty() && !existing.is_empty();
            if fallback {
                levels = existing.clone();
            }
            levels.sort_unstable();
            answers.push(empty_answer(levels, fallback));
            own_picks.push(if w.is_some() { own } else { Vec::new() });
        }
        (answers, own_picks)
    }

    /// Two-stage lookup (or a full search) of one query.
    pub fn locate(&self, height: &[f32], place: &[f32], opts: LookupOptions) -> Result<Answer, DatabaseError> {
        let mut q = Descriptors::empty(height.len(), place.len());
        q.push(height, place);
        Ok(self.locate_batch(&q, opts)?.pop().expect("one answer"))
    }

    /// Two-stage lookups of a batch: the height stage is one matrix product for the batch, and each level
    /// is scored once against every query that picked it.
    pub fn locate_batch(&self, q: &Descriptors, opts: LookupOptions) -> Result<Vec<Answer>, DatabaseError> {
        self.locate_batch_with(q, opts, &vec![None; q.count()])
    }

    /// [`Searcher::locate_batch`] with each query's height prior (`priors[i]`, used when `opts` says).
    pub fn locate_batch_with(
        &self,
        q: &Descriptors,
        opts: LookupOptions,
        priors: &[Option<HeightPrior>],
    ) -> Result<Vec<Answer>, DatabaseError> {
        let (hd, pd) = (self.manifest.encoder.height_dims, self.manifest.encoder.place_dims);
        if q.height_dim != hd || q.place_dim != pd {
            return Err(DatabaseError::file(
                &self.db.join(MANIFEST),
                format!(
                    "holds {hd}-D height and {pd}-D place descriptors; the queries are {}-D and {}-D",
                    q.height_dim, q.place_dim
                ),
            ));
        }
        let count = q.count();
        let t = Instant::now();
        let uses = self.prior_uses(priors, opts, count);
        let within: Vec<Option<Vec<usize>>> = uses
            .iter()
            .map(|u| u.as_ref().filter(|u| u.note.is_none()).map(|u| u.levels.clone()))
            .collect();
        let (mut answers, own) = self.pick_levels(&q.height, opts, &within);
        for ((a, mut u), own) in answers.iter_mut().zip(uses).zip(own) {
            if let Some(u) = u.as_mut() {
                u.height_stage_levels = own;
            }
            a.prior = u;
        }
        let height_ms = if opts.full { 0.0 } else { per_query_ms(t, count) };

        let t = Instant::now();
        if let Some(index) = self.index() {
            use rayon::prelude::*;
            let pd = q.place_dim;
            let found: Vec<Result<(Vec<PlaceHit>, CompactCost), DatabaseError>> = answers
                .par_iter()
                .enumerate()
                .map(|(i, a)| {
                    index.search(
                        &self.db,
                        Some(&self.manifest),
                        &q.place[i * pd..(i + 1) * pd],
                        &a.levels_searched,
                        self.index_params,
                        opts.top,
                    )
                })
                .collect();
            let place_ms = per_query_ms(t, count);
            for (a, f) in answers.iter_mut().zip(found) {
                let (hits, cost) = f?;
                a.hits = hits;
                a.bytes_searched = cost.scanned + cost.reranked;
                a.bytes_loaded = cost.read;
                a.times.height_ms = height_ms;
                a.times.place_ms = place_ms;
            }
            return Ok(answers);
        }
        let mut wanted: Vec<usize> = answers.iter().flat_map(|a| a.levels_searched.clone()).collect();
        wanted.sort_unstable();
        wanted.dedup();
        for l in wanted {
            let who: Vec<usize> = (0..count)
                .filter(|&i| answers[i].levels_searched.contains(&l))
                .collect();
            let (m, loaded) = self.level(l)?;
            let place = q.select(who.iter().copied()).place;
            let rows = m.descriptors.rows();
            let all = scores_batch(&m.descriptors, &place, who.len());
            for (j, &i) in who.iter().enumerate() {
                let a = &mut answers[i];
                a.bytes_searched += m.bytes();
                if loaded {
                    a.bytes_loaded += m.bytes();
                }
                for (row, score) in top_n(&all[j * rows..(j + 1) * rows], opts.top) {
                    a.hits.push(PlaceHit {
                        record: m.rows[row].clone(),
                        score,
                    });
                }
            }
        }
        let place_ms = per_query_ms(t, count);
        for a in &mut answers {
            a.hits.sort_by(|x, y| {
                y.score
                    .total_cmp(&x.score)
                    .then(x.record.tile_id.cmp(&y.record.tile_id))
            });
            a.hits.truncate(opts.top);
            a.times.height_ms = height_ms;
            a.times.place_ms = place_ms;
        }
        Ok(answers)
    }
}

/// Checks a shard's descriptor matrix against what the manifest says of it.
fn check_matrix(path: &Path, m: &DescriptorMatrix, rows: usize, dims: usize) -> Result<(), DatabaseError> {
    if m.rows() != rows || (rows > 0 && m.dims() != dims) {
        return Err(DatabaseError::file(
            path,
            format!(
                "descriptor: {} rows of {} values where the manifest says {rows} of {dims}: the database is damaged",
                m.rows(),
                m.dims()
            ),
        ));
    }
    Ok(())
}

fn empty_answer(levels_searched: Vec<usize>, fallback: bool) -> Answer {
    Answer {
        hits: Vec::new(),
        levels_searched,
        fallback,
        bytes_searched: 0,
        bytes_loaded: 0,
        times: StageTimes::default(),
        heading: Heading::NONE,
        heading_note: None,
        prior: None,
        framing: None,
    }
}

fn per_query_ms(since: Instant, count: usize) -> f64 {
    since.elapsed().as_secs_f64() * 1e3 / count.max(1) as f64
}

fn concat(mut parts: Vec<DescriptorMatrix>, dims: usize, dtype: DescriptorDtype) -> DescriptorMatrix {
    if parts.len() == 1 && parts[0].dtype() == dtype {
        return parts.pop().expect("one part");
    }
    let rows = parts.iter().map(|p| p.rows()).sum();
    match dtype {
        DescriptorDtype::F16 => DescriptorMatrix::F16 {
            rows,
            dims,
            values: parts
                .into_iter()
                .flat_map(|p| match p {
                    DescriptorMatrix::F16 { values, .. } => values,
                    DescriptorMatrix::F32 { values, .. } => values.into_iter().map(half::f16::from_f32).collect(),
                })
                .collect(),
        },
        DescriptorDtype::F32 => DescriptorMatrix::F32 {
            rows,
            dims,
            values: parts
                .into_iter()
                .flat_map(|p| match p {
                    DescriptorMatrix::F32 { values, .. } => values,
                    DescriptorMatrix::F16 { values, .. } => values.into_iter().map(|v| v.to_f32()).collect(),
                })
                .collect(),
        },
    }
}
