//! The manifest's compact place index: its codebook and codes files, and the drift that makes it stale.

use serde::{Deserialize, Serialize};

/// A file of the compact index: where, how large, its checksum.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IndexFile {
    /// Relative to the database directory.
    pub path: String,
    pub bytes: u64,
    pub sha256: String,
}

/// A codes shard: the codes of one place shard's rows, in its order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CodesEntry {
    pub level: usize,
    /// The place shard it encodes (its `path` in `shards`).
    pub place: String,
    pub path: String,
    pub rows: usize,
    pub bytes: u64,
    pub sha256: String,
}

/// A snapshot's compact place index ([`crate::quantise`]): its codebooks, their provenance and drift,
/// and one codes shard per place shard. Absent: every full descriptor is scanned (the exact index).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IndexEntry {
    pub kind: crate::choice::IndexKind,
    /// Code bytes per tile: one per product-quantisation subspace.
    pub bytes_per_tile: usize,
    /// Inverted lists (1 for `pq`).
    pub lists: usize,
    /// Seed of the training sample and of every k-means.
    pub seed: u64,
    /// Who trained the codebooks: `hevpr <version>`.
    pub created_by: String,
    /// Descriptors the codebooks were trained on, and the tiles the database held then.
    pub trained_rows: usize,
    pub trained_tiles: usize,
    /// The share of the training descriptors' energy their codes lose (mean squared error over mean
    /// squared norm).
    pub trained_error: f64,
    /// Tiles encoded since with these codebooks (by `hevpr update`), and the same share over them.
    pub since_tiles: usize,
    pub since_error: f64,
    pub codebook: IndexFile,
    pub codes: Vec<CodesEntry>,
}

impl IndexEntry {
    /// New tiles' codes may lose this much more of their energy than the training set's before the
    /// codebooks are stale.
    pub const MAX_ERROR_RISE: f64 = 1.2;

    /// Why the codebooks are stale, if they are: the tiles encoded since training lose more than
    /// [`IndexEntry::MAX_ERROR_RISE`] times the training error, or outnumber the tiles they were
    /// trained with.
    pub fn stale(&self) -> Option<String> {
        if self.since_tiles > 0 && self.since_error > self.trained_error * IndexEntry::MAX_ERROR_RISE {
            return Some(format!(
                "the {} tiles encoded since training lose {:.1}% of their energy to their codes, {:.1}% for the training set (over {:.1} times): run hevpr index rebuild",
                self.since_tiles,
                100.0 * self.since_error,
                100.0 * self.trained_error,
                IndexEntry::MAX_ERROR_RISE
            ));
        }
        if self.since_tiles > self.trained_tiles {
            return Some(format!(
                "{} tiles were encoded since the codebooks were trained with {}: run hevpr index rebuild",
                self.since_tiles, self.trained_tiles
            ));
        }
        None
    }

    /// Bytes the index holds in memory for `tiles`: the codes, each code's list and the codebooks.
    pub fn memory_bytes(&self, tiles: usize, dims: usize) -> u64 {
        let books = 4
            * (self.bytes_per_tile * crate::quantise::CENTROIDS * (dims / self.bytes_per_tile.max(1))
                + if self.lists > 1 { self.lists * dims } else { 0 });
        (tiles * (self.bytes_per_tile + 4)) as u64 + books as u64
    }
}
