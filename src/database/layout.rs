//! Where things are inside a database directory: the manifest, the snapshot history, the height and
//! place shard folders, edited recipes and the build journal. Paths in a manifest are relative to it.

use crate::error::FileError;
use std::path::{Path, PathBuf};

/// The live snapshot's manifest.
pub const MANIFEST: &str = "manifest.json";
/// The history of published manifests.
pub const SNAPSHOTS_DIR: &str = "snapshots";
/// The height database's shards.
pub const HEIGHT_DIR: &str = "height";
/// One folder per level below it.
pub const PLACE_DIR: &str = "place";
/// Recipes that `hevpr update --imagery` wrote.
pub const RECIPES_DIR: &str = "recipes";
/// The journal of a build in progress.
pub const JOURNAL_DIR: &str = ".build";
/// The journal's file inside [`JOURNAL_DIR`].
pub const JOURNAL: &str = "journal.json";

/// A level's shard folder, relative to the database: `place/level=<centre m>`.
pub fn place_dir(label: u32) -> String {
    format!("{PLACE_DIR}/level={label}")
}

/// File stem of a level's place shard `chunk` (the content hash follows it).
pub fn place_stem(chunk: usize) -> String {
    format!("part-{chunk:05}")
}

/// File stem of the height shard.
pub const HEIGHT_STEM: &str = "part";

/// The chunk number in a place shard's path (`.../part-<chunk>-<sha>.parquet`).
pub fn chunk_of(path: &str) -> Option<usize> {
    path.rsplit('/')
        .next()?
        .strip_prefix("part-")?
        .split('-')
        .next()?
        .parse()
        .ok()
}

/// Every folder that holds shards: `height/` and each `place/level=*`.
pub fn shard_dirs(db: &Path) -> Vec<PathBuf> {
    let mut dirs = vec![db.join(HEIGHT_DIR)];
    if let Ok(levels) = std::fs::read_dir(db.join(PLACE_DIR)) {
        let mut l: Vec<PathBuf> = levels
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| p.is_dir())
            .collect();
        l.sort();
        dirs.extend(l);
    }
    dirs
}

/// Where [`store_recipe`] puts a recipe text: the recipes folder, named by its content.
pub fn stored_recipe_path(db: &Path, text: &str) -> PathBuf {
    db.join(RECIPES_DIR)
        .join(format!("{}.toml", &crate::checksum::sha256_hex(text.as_bytes())[..16]))
}

/// Stores a recipe text in the database's recipes folder, named by its content; returns its path.
pub fn store_recipe(db: &Path, text: &str) -> Result<PathBuf, FileError> {
    let dir = db.join(RECIPES_DIR);
    std::fs::create_dir_all(&dir).map_err(|e| FileError::new(&dir, e))?;
    let path = stored_recipe_path(db, text);
    crate::staging::write_atomic(&path, text.as_bytes())?;
    Ok(path)
}

/// Removes the temporaries an interrupted run left anywhere in the database.
pub fn remove_partials(db: &Path) -> Result<(), FileError> {
    for dir in [
        db.to_path_buf(),
        db.join(SNAPSHOTS_DIR),
        db.join(RECIPES_DIR),
        db.join(JOURNAL_DIR),
    ]
    .into_iter()
    .chain(shard_dirs(db))
    {
        crate::staging::remove_partials(&dir)?;
    }
    Ok(())
}

/// Whether `db` holds only what an interrupted first build of hevpr leaves (its journal, temporaries
/// and shard folders, no manifest), so a rerun may resume into it.
pub fn is_resumable(db: &Path) -> bool {
    let Ok(entries) = std::fs::read_dir(db) else {
        return false;
    };
    entries.filter_map(|e| e.ok()).all(|e| {
        let name = e.file_name().to_string_lossy().into_owned();
        crate::staging::is_partial(&name)
            || [JOURNAL_DIR, HEIGHT_DIR, PLACE_DIR, SNAPSHOTS_DIR].contains(&name.as_str())
    }) && db.join(JOURNAL_DIR).exists()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunk_numbers() {
        assert_eq!(chunk_of("place/level=125/part-00003-0123456789abcdef.parquet"), Some(3));
        assert_eq!(
            chunk_of(&format!("{}/{}-ab.parquet", place_dir(575), place_stem(12))),
            Some(12)
        );
        assert_eq!(chunk_of("height/part-0123.parquet"), None);
    }
}
