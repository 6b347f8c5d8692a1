//! The build journal, `DB/.build/journal.json`: every finished shard of a build in progress, so a rerun
//! after an interruption reuses the shards whose checksums still hold. Removed once the manifest is
//! published.

use super::layout::{chunk_of, JOURNAL, JOURNAL_DIR};
use super::{DatabaseError, Manifest, ShardEntry, ShardKind};
use crate::checksum::sha256_file;
use crate::error::AtPath;
use crate::staging::write_atomic;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Finished shards of one recipe and encoder.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Journal {
    recipe_sha256: String,
    weights_sha256: String,
    /// Finished shards by key ([`Journal::place_key`], [`Journal::HEIGHT_KEY`]).
    done: BTreeMap<String, ShardEntry>,
}

impl Journal {
    /// The key of the height shard.
    pub const HEIGHT_KEY: &'static str = "height";

    /// The key of a level's place shard `chunk`.
    pub fn place_key(level: usize, chunk: usize) -> String {
        format!("place/{level}/{chunk}")
    }

    /// The journal in `db` when it belongs to this recipe and encoder, else an empty one.
    pub fn load(db: &Path, recipe_sha: &str, weights_sha: &str) -> Journal {
        let fresh = Journal {
            recipe_sha256: recipe_sha.into(),
            weights_sha256: weights_sha.into(),
            done: BTreeMap::new(),
        };
        let Ok(text) = std::fs::read_to_string(db.join(JOURNAL_DIR).join(JOURNAL)) else {
            return fresh;
        };
        match serde_json::from_str::<Journal>(&text) {
            Ok(j) if j.recipe_sha256 == recipe_sha && j.weights_sha256 == weights_sha => j,
            _ => fresh,
        }
    }

    /// Writes the journal aside and renames it into place.
    pub fn store(&self, db: &Path) -> Result<(), DatabaseError> {
        let dir = db.join(JOURNAL_DIR);
        std::fs::create_dir_all(&dir).at(&dir)?;
        write_atomic(
            &dir.join(JOURNAL),
            &serde_json::to_vec(self).expect("journal serialises"),
        )?;
        Ok(())
    }

    /// Records a finished shard and stores the journal.
    pub fn record(&mut self, db: &Path, key: String, entry: ShardEntry) -> Result<(), DatabaseError> {
        self.done.insert(key, entry);
        self.store(db)
    }

    /// A recorded shard whose file still has its checksum.
    pub fn reusable(&self, db: &Path, key: &str) -> Option<ShardEntry> {
        let entry = self.done.get(key)?;
        let sha = sha256_file(&db.join(&entry.path)).ok()?;
        (sha == entry.sha256).then(|| entry.clone())
    }

    /// Adds the shards of a finished snapshot of the same recipe and encoder, so a rerun reuses them.
    pub fn adopt(&mut self, m: &Manifest) {
        for e in &m.shards {
            let key = match (e.kind, e.level) {
                (ShardKind::Height, _) => Self::HEIGHT_KEY.to_string(),
                (ShardKind::Place, Some(level)) => match chunk_of(&e.path) {
                    Some(chunk) => Self::place_key(level, chunk),
                    None => continue,
                },
                (ShardKind::Place, None) => continue,
            };
            self.done.entry(key).or_insert_with(|| e.clone());
        }
    }

    /// Whether the journal records a shard that `m` does not list: work a rerun would reuse.
    pub fn holds_new_shards(&self, m: &Manifest) -> bool {
        self.done.values().any(|e| !m.shards.contains(e))
    }

    /// Removes the journal of a build whose manifest is published.
    pub fn remove(db: &Path) {
        let _ = std::fs::remove_dir_all(db.join(JOURNAL_DIR));
    }
}
