//! Snapshot history: every published manifest is kept as `DB/snapshots/<n>.json`; `rollback` makes an
//! earlier one live again while its files exist, and `gc` removes shard files no kept snapshot lists.

use super::layout::SNAPSHOTS_DIR;
use super::{DatabaseError, Manifest};
use crate::error::{AtPath, FileProblem};
use crate::staging::write_atomic;
use serde::Serialize;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

fn snapshot_path(db: &Path, n: u64) -> PathBuf {
    db.join(SNAPSHOTS_DIR).join(format!("{n:06}.json"))
}

/// Records `m` in the history, then makes it the live manifest.
pub fn publish(db: &Path, m: &Manifest) -> Result<(), DatabaseError> {
    let text = serde_json::to_string_pretty(m).expect("manifest serialises");
    let path = snapshot_path(db, m.snapshot);
    let dir = db.join(SNAPSHOTS_DIR);
    std::fs::create_dir_all(&dir).at(&dir)?;
    write_atomic(&path, text.as_bytes())?;
    m.store(db)
}

/// One entry of the history.
#[derive(Debug, Clone, Serialize)]
pub struct SnapshotInfo {
    pub snapshot: u64,
    pub tiles: usize,
    pub shards: usize,
    pub bytes: u64,
    /// The recipe's sha256.
    pub recipe_sha256: String,
    /// Every shard file it lists is present.
    pub complete: bool,
    pub live: bool,
}

fn load_snapshot(db: &Path, n: u64) -> Result<Manifest, DatabaseError> {
    Manifest::read(&snapshot_path(db, n))
}

/// Snapshot numbers in the history, ascending.
pub fn numbers(db: &Path) -> Vec<u64> {
    let Ok(entries) = std::fs::read_dir(db.join(SNAPSHOTS_DIR)) else {
        return Vec::new();
    };
    let mut v: Vec<u64> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| e.file_name().to_str()?.strip_suffix(".json")?.parse().ok())
        .collect();
    v.sort_unstable();
    v
}

/// The number a new snapshot gets: one past every number in the history and the live manifest.
pub fn next_number(db: &Path) -> u64 {
    let live = Manifest::load(db).map(|m| m.snapshot).unwrap_or(0);
    numbers(db).into_iter().chain([live]).max().unwrap_or(0) + 1
}

/// The number for a snapshot about to be published: the live number when nothing changed (a rerun), the
/// newest recorded number when an interrupted publish already recorded this content, else the next one.
fn number_for(db: &Path, m: &Manifest) -> u64 {
    let same = |other: &Manifest| {
        *other
            == Manifest {
                snapshot: other.snapshot,
                self_check: other.self_check.clone(),
                ..m.clone()
            }
    };
    let live = Manifest::load(db).ok();
    if let Some(live) = &live {
        if same(live) {
            return live.snapshot;
        }
    }
    let live_n = live.map_or(0, |l| l.snapshot);
    if let Some(&newest) = numbers(db).last() {
        if newest > live_n && load_snapshot(db, newest).is_ok_and(|h| same(&h)) {
            return newest;
        }
    }
    next_number(db)
}

/// Numbers `m` (the live number for a rerun that changed nothing, else a new one) and keeps the live snapshot's self-check when `m` republishes that
/// snapshot (a rerun that changed nothing).
pub fn number_and_keep_check(db: &Path, m: &mut Manifest) {
    m.snapshot = number_for(db, m);
    m.self_check = Manifest::load(db)
        .ok()
        .filter(|live| live.snapshot == m.snapshot)
        .and_then(|live| live.self_check);
}

/// Adds `check` to the snapshot it measured (`checked`, its manifest as the check read it) and makes it
/// live again; refused, naming the manifest, when another snapshot went live while the check ran.
pub fn record_check(db: &Path, checked: &Manifest, check: super::SelfCheckEntry) -> Result<Manifest, DatabaseError> {
    let live = Manifest::load(db)?;
    if live != *checked {
        return Err(DatabaseError::file(
            &db.join(super::MANIFEST),
            format!(
                "snapshot {} went live while the self-check of snapshot {} ran; run hevpr check again",
                live.snapshot, checked.snapshot
            ),
        ));
    }
    let m = Manifest {
        self_check: Some(check),
        ..live
    };
    publish(db, &m)?;
    Ok(m)
}

/// The history, oldest first.
pub fn history(db: &Path) -> Result<Vec<SnapshotInfo>, DatabaseError> {
    let live = Manifest::load(db)?;
    let mut out = Vec::new();
    for n in numbers(db) {
        let m = load_snapshot(db, n)?;
        out.push(SnapshotInfo {
            snapshot: n,
            tiles: m.tiles(),
            shards: m.shards.len(),
            bytes: m.total_bytes(),
            recipe_sha256: m.recipe_sha256.clone(),
            complete: m.shards.iter().all(|s| db.join(&s.path).exists())
                && m.index.iter().all(|ix| {
                    db.join(&ix.codebook.path).exists() && ix.codes.iter().all(|c| db.join(&c.path).exists())
                }),
            live: m == live,
        });
    }
    Ok(out)
}

/// Makes snapshot `n` live again, after checking every file it lists.
pub fn rollback(db: &Path, n: u64) -> Result<Manifest, DatabaseError> {
    if !numbers(db).contains(&n) {
        return Err(DatabaseError::file(
            &db.join(SNAPSHOTS_DIR),
            format!("holds no snapshot {n} (have {:?})", numbers(db)),
        ));
    }
    let m = load_snapshot(db, n)?;
    m.verify(db)
        .map_err(|e| DatabaseError::file(&snapshot_path(db, n), format!("cannot be restored: {e}")))?;
    m.store(db)?;
    Ok(m)
}

/// What `gc` removed.
#[derive(Debug, Clone, Default, Serialize)]
pub struct GcSummary {
    pub snapshots_removed: Vec<u64>,
    pub files_removed: usize,
    pub bytes_removed: u64,
}

/// Drops all but the newest `keep` snapshots of the history (never the live one), then removes the shard
/// and map files that no remaining snapshot lists.
pub fn gc(db: &Path, keep: Option<usize>) -> Result<GcSummary, DatabaseError> {
    let live = Manifest::load(db)?;
    let mut summary = GcSummary::default();
    let mut kept = numbers(db);
    if let Some(keep) = keep {
        while kept.len() > keep {
            let Some(pos) = kept.iter().position(|&n| n != live.snapshot) else {
                break;
            };
            let n = kept.remove(pos);
            let path = snapshot_path(db, n);
            std::fs::remove_file(&path).at(&path)?;
            summary.snapshots_removed.push(n);
        }
    }
    let files = |m: &Manifest| -> Vec<PathBuf> {
        let shards = m.shards.iter().map(|s| db.join(&s.path));
        let index = m.index.iter().flat_map(|ix| {
            std::iter::once(db.join(&ix.codebook.path)).chain(ix.codes.iter().map(|c| db.join(&c.path)))
        });
        shards
            .chain(m.map.iter().map(|map| db.join(&map.path)))
            .chain(index)
            .collect()
    };
    let mut referenced: BTreeSet<PathBuf> = files(&live).into_iter().collect();
    for n in kept {
        referenced.extend(files(&load_snapshot(db, n)?));
    }
    let mut dirs = super::layout::shard_dirs(db);
    dirs.push(db.join(super::layout::MAP_DIR));
    for dir in dirs {
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        for e in entries.filter_map(|e| e.ok()) {
            let p = e.path();
            let stored = p.extension().is_some_and(|x| x == "parquet" || x == "tif");
            if stored && !referenced.contains(&p) {
                summary.bytes_removed += e.metadata().map(|m| m.len()).unwrap_or(0);
                std::fs::remove_file(&p).at(&p)?;
                summary.files_removed += 1;
            }
        }
        if dir.starts_with(db.join(super::layout::PLACE_DIR)) || dir.starts_with(db.join(super::layout::INDEX_DIR)) {
            // A level folder left empty (a level dropped, or the legacy layout moved): only when empty.
            let _ = std::fs::remove_dir(&dir);
        }
    }
    Ok(summary)
}
