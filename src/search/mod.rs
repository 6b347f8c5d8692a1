//! Search: exact inner-product retrieval over a database's descriptor matrices. The height stage picks
//! the distinct levels among the top-K height hits; the place stage searches only those levels (or all of
//! them when none of the picked levels exists, or when asked), as DESIGN.md's two-stage lookup.

use crate::database::{DatabaseError, Manifest, ShardKind};
use crate::shards::{self, DescriptorMatrix, PlaceRecord};
use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;
use std::collections::{BinaryHeap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// Rows scored per parallel task: large enough to amortise the task, small enough to spread over cores.
const ROWS_PER_TASK: usize = 256;

/// Inner products of `query` with every row of `m`. f16 rows are widened a block at a time (F16C where
/// the CPU has it, through `half`), then dotted in f32; the loops are plain slices the compiler
/// vectorises, which no kernel crate in the tree offers for mixed f16 x f32.
pub fn scores(m: &DescriptorMatrix, query: &[f32]) -> Vec<f32> {
    let dims = m.dims();
    assert_eq!(query.len(), dims, "query has {} dims, the matrix {dims}", query.len());
    let dot = |row: &[f32]| row.iter().zip(query).map(|(a, b)| a * b).sum::<f32>();
    let mut out = vec![0f32; m.rows()];
    match m {
        DescriptorMatrix::F32 { values, .. } => {
            out.par_chunks_mut(ROWS_PER_TASK).enumerate().for_each(|(c, chunk)| {
                for (k, s) in chunk.iter_mut().enumerate() {
                    let r = c * ROWS_PER_TASK + k;
                    *s = dot(&values[r * dims..(r + 1) * dims]);
                }
            });
        }
        DescriptorMatrix::F16 { values, .. } => {
            out.par_chunks_mut(ROWS_PER_TASK).enumerate().for_each_init(
                || vec![0f32; dims],
                |buf, (c, chunk)| {
                    for (k, s) in chunk.iter_mut().enumerate() {
                        let r = c * ROWS_PER_TASK + k;
                        values[r * dims..(r + 1) * dims].convert_to_f32_slice(buf);
                        *s = dot(buf);
                    }
                },
            );
        }
    }
    out
}

#[derive(PartialEq)]
struct Hit(f32, usize);

impl Eq for Hit {}

impl PartialOrd for Hit {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Hit {
    // Reversed, so the heap's top is the worst kept hit; ties keep the lower row.
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        other.0.total_cmp(&self.0).then(self.1.cmp(&other.1))
    }
}

/// The `n` best (row, score) pairs, best first, by a heap bounded at `n`.
pub fn top_n(scores: &[f32], n: usize) -> Vec<(usize, f32)> {
    let mut heap = BinaryHeap::with_capacity(n + 1);
    for (i, &s) in scores.iter().enumerate() {
        heap.push(Hit(s, i));
        if heap.len() > n {
            heap.pop();
        }
    }
    let mut v: Vec<(usize, f32)> = heap.into_iter().map(|Hit(s, i)| (i, s)).collect();
    v.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    v
}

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

/// The answer of one lookup.
#[derive(Debug, Clone)]
pub struct Answer {
    pub hits: Vec<PlaceHit>,
    /// Level indices whose sub-databases were searched.
    pub levels_searched: Vec<usize>,
    /// True when the height stage's levels were absent and every level was searched instead.
    pub fallback: bool,
    /// Descriptor bytes scored in the place stage.
    pub bytes_searched: u64,
}

/// An opened database: its manifest and height matrix, with level matrices loaded on first use.
pub struct Searcher {
    pub db: PathBuf,
    pub manifest: Manifest,
    height_levels: Vec<usize>,
    height: DescriptorMatrix,
    levels: Mutex<HashMap<usize, Arc<LevelMatrix>>>,
}

impl Searcher {
    /// Opens `db`: reads the manifest and the height database.
    pub fn open(db: &Path) -> Result<Searcher, DatabaseError> {
        let manifest = Manifest::load(db)?;
        let h = manifest
            .shards
            .iter()
            .find(|s| s.kind == ShardKind::Height)
            .ok_or_else(|| crate::database::db_err(&db.join("manifest.json"), "lists no height shard"))?;
        let path = db.join(&h.path);
        let height = shards::read_descriptors(&path)?;
        let height_levels = shards::read_height_levels(&path)?;
        Ok(Searcher {
            db: db.to_path_buf(),
            manifest,
            height_levels,
            height,
            levels: Mutex::new(HashMap::new()),
        })
    }

    /// A level's matrix, loading its shards on first use.
    pub fn level(&self, index: usize) -> Result<Arc<LevelMatrix>, DatabaseError> {
        if let Some(m) = self.levels.lock().expect("cache lock").get(&index) {
            return Ok(m.clone());
        }
        let mut rows = Vec::new();
        let mut parts = Vec::new();
        for s in self
            .manifest
            .shards
            .iter()
            .filter(|s| s.kind == ShardKind::Place && s.level == Some(index))
        {
            let path = self.db.join(&s.path);
            rows.extend(shards::read_place_rows(&path)?);
            parts.push(shards::read_descriptors(&path)?);
        }
        let descriptors = concat(parts, self.manifest.encoder.place_dims, self.manifest.encoder.dtype);
        let m = Arc::new(LevelMatrix { rows, descriptors });
        self.levels.lock().expect("cache lock").insert(index, m.clone());
        Ok(m)
    }

    /// The distinct levels among the top `k` height hits, best first.
    pub fn height_levels(&self, height_query: &[f32], k: usize) -> Vec<usize> {
        let mut out = Vec::new();
        for (row, _) in top_n(&scores(&self.height, height_query), k) {
            let l = self.height_levels[row];
            if !out.contains(&l) {
                out.push(l);
            }
        }
        out
    }

    /// Two-stage lookup (or a full search with `full`): the `top` best tiles.
    pub fn locate(
        &self,
        height_query: &[f32],
        place_query: &[f32],
        k: usize,
        top: usize,
        full: bool,
    ) -> Result<Answer, DatabaseError> {
        let existing: Vec<usize> = self
            .manifest
            .levels
            .iter()
            .filter(|l| l.tiles > 0)
            .map(|l| l.index)
            .collect();
        let (mut levels, mut fallback) = (Vec::new(), false);
        if !full {
            levels = self
                .height_levels(height_query, k)
                .into_iter()
                .filter(|l| existing.contains(l))
                .collect();
            fallback = levels.is_empty();
        }
        if full || fallback {
            levels = existing;
        }
        let mut hits: Vec<PlaceHit> = Vec::new();
        let mut bytes = 0;
        for &l in &levels {
            let m = self.level(l)?;
            bytes += m.bytes();
            for (row, score) in top_n(&scores(&m.descriptors, place_query), top) {
                hits.push(PlaceHit {
                    record: m.rows[row].clone(),
                    score,
                });
            }
        }
        hits.sort_by(|a, b| {
            b.score
                .total_cmp(&a.score)
                .then(a.record.tile_id.cmp(&b.record.tile_id))
        });
        hits.truncate(top);
        Ok(Answer {
            hits,
            levels_searched: levels,
            fallback,
            bytes_searched: bytes,
        })
    }
}

fn concat(parts: Vec<DescriptorMatrix>, dims: usize, dtype: crate::recipe::DescriptorDtype) -> DescriptorMatrix {
    use crate::recipe::DescriptorDtype;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn top_n_is_exact_and_ordered() {
        let s = [0.1, 0.9, -0.3, 0.9, 0.5, 0.7];
        assert_eq!(top_n(&s, 3), vec![(1, 0.9), (3, 0.9), (5, 0.7)]);
        assert_eq!(top_n(&s, 10).len(), 6);
        assert!(top_n(&s, 0).is_empty());
    }

    #[test]
    fn f16_and_f32_scores_agree_with_a_plain_dot() {
        let (rows, dims) = (700, 40);
        let v: Vec<f32> = (0..rows * dims)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) / 100.0)
            .collect();
        let q: Vec<f32> = (0..dims).map(|i| (i as f32 - 20.0) / 40.0).collect();
        let want: Vec<f32> = (0..rows)
            .map(|r| (0..dims).map(|d| v[r * dims + d] * q[d]).sum())
            .collect();
        let f32m = DescriptorMatrix::F32 {
            rows,
            dims,
            values: v.clone(),
        };
        let f16m = DescriptorMatrix::F16 {
            rows,
            dims,
            values: v.iter().map(|&x| half::f16::from_f32(x)).collect(),
        };
        for (a, b) in scores(&f32m, &q).iter().zip(&want) {
            assert!((a - b).abs() < 1e-5);
        }
        for (a, b) in scores(&f16m, &q).iter().zip(&want) {
            assert!((a - b).abs() < 1e-2);
        }
    }
}
