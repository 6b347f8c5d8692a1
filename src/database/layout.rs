//! Where things are inside a database directory: the manifest, the snapshot history, the height and
//! place shard folders, edited recipes and the build journal. Paths in a manifest are relative to it.

use super::ShardEntry;
use crate::error::{AtPath, FileError};
use crate::names::col::LEVEL_DIR_KEY as LEVEL_KEY;
use std::path::{Path, PathBuf};

/// The live snapshot's manifest.
pub const MANIFEST: &str = "manifest.json";
/// The history of published manifests.
pub const SNAPSHOTS_DIR: &str = "snapshots";
/// The height database's shards.
pub const HEIGHT_DIR: &str = "height";
/// One folder per level below it.
pub const PLACE_DIR: &str = "place";
/// The compact index: its codebooks, and one folder of codes shards per level below it.
pub const INDEX_DIR: &str = "index";
/// The map's COG files.
pub const MAP_DIR: &str = "map";
/// Recipes that `hevpr update --imagery` wrote.
pub const RECIPES_DIR: &str = "recipes";
/// The journal of a build in progress.
pub const JOURNAL_DIR: &str = ".build";
/// The journal's file inside [`JOURNAL_DIR`].
pub const JOURNAL: &str = "journal.json";

/// The key databases of hevpr 0.1 before this layout used; still read, and moved by the next publish.
const LEGACY_LEVEL_KEY: &str = "level";

/// A level's shard folder, relative to the database: `place/centre_m=<centre m>`.
pub fn place_dir(label: u32) -> String {
    format!("{PLACE_DIR}/{LEVEL_KEY}={label}")
}

/// A manifest path in the legacy `place/level=<centre m>/` folders, in the current layout.
pub fn current_place_path(path: &str) -> Option<String> {
    let rest = path.strip_prefix(&format!("{PLACE_DIR}/{LEGACY_LEVEL_KEY}="))?;
    Some(format!("{PLACE_DIR}/{LEVEL_KEY}={rest}"))
}

/// File stem of a level's place shard `chunk` (the content hash follows it).
pub fn place_stem(chunk: usize) -> String {
    format!("part-{chunk:05}")
}

/// Where a map with this sha256 lies, relative to the database: named by its content, so an update whose
/// pixels did not change lists the same file.
pub fn map_path(sha256: &str) -> String {
    format!("{MAP_DIR}/{}.tif", &sha256[..16])
}

/// File stem of the height shard.
pub const HEIGHT_STEM: &str = "part";

/// A level's codes folder, relative to the database: `index/centre_m=<centre m>`.
pub fn codes_dir(label: u32) -> String {
    format!("{INDEX_DIR}/{LEVEL_KEY}={label}")
}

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

/// A shard of a legacy `place/level=*` folder, linked (or copied) into its current folder and listed
/// there; the old file stays for the snapshots that list it until `gc`. Other shards are left as they are.
pub fn to_current_layout(db: &Path, entry: ShardEntry) -> Result<ShardEntry, FileError> {
    let Some(path) = current_place_path(&entry.path) else {
        return Ok(entry);
    };
    let to = db.join(&path);
    if !to.exists() {
        link_or_copy(&db.join(&entry.path), &to)?;
    }
    Ok(ShardEntry { path, ..entry })
}

/// Puts the finished file `from` at `to` (its folder made as needed): a hard link where the file system
/// allows one, else a copy written aside and renamed, so `to` never holds half a file.
pub fn link_or_copy(from: &Path, to: &Path) -> Result<(), FileError> {
    let dir = to.parent().expect("a file path has a folder");
    std::fs::create_dir_all(dir).at(dir)?;
    if std::fs::hard_link(from, to).is_err() {
        crate::staging::write_atomic(to, &std::fs::read(from).at(from)?)?;
    }
    Ok(())
}

/// Every folder that holds shards: `height/`, each level's folder under `place/`, and the compact
/// index's `index/` and its level folders.
pub fn shard_dirs(db: &Path) -> Vec<PathBuf> {
    let mut dirs = vec![db.join(HEIGHT_DIR)];
    for parent in [PLACE_DIR, INDEX_DIR] {
        if parent == INDEX_DIR && db.join(INDEX_DIR).is_dir() {
            dirs.push(db.join(INDEX_DIR));
        }
        if let Ok(levels) = std::fs::read_dir(db.join(parent)) {
            let mut l: Vec<PathBuf> = levels
                .filter_map(|e| e.ok())
                .map(|e| e.path())
                .filter(|p| p.is_dir())
                .collect();
            l.sort();
            dirs.extend(l);
        }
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
        db.join(MAP_DIR),
    ]
    .into_iter()
    .chain(shard_dirs(db))
    {
        crate::staging::remove_partials(&dir)?;
    }
    Ok(())
}

/// Whether `db` holds only what an interrupted first build of hevpr leaves, at whatever moment it was
/// killed: its journal, temporaries, shard folders with shards or temporaries in them, the map, the
/// snapshot history, and no manifest. A rerun may resume into it; anything else there is not hevpr's.
pub fn is_resumable(db: &Path) -> bool {
    let is_temp = |name: &str| crate::staging::is_partial(name);
    let only = |dir: &Path, ok: &dyn Fn(&str, bool) -> bool| {
        std::fs::read_dir(dir).is_ok_and(|entries| {
            entries.filter_map(|e| e.ok()).all(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                is_temp(&name) || ok(&name, e.path().is_dir())
            })
        })
    };
    let shard = |name: &str, is_dir: bool| !is_dir && name.starts_with("part") && name.ends_with(".parquet");
    only(db, &|name, is_dir| {
        is_dir
            && match name {
                JOURNAL_DIR => only(&db.join(JOURNAL_DIR), &|n, d| !d && n == JOURNAL),
                HEIGHT_DIR => only(&db.join(HEIGHT_DIR), &shard),
                PLACE_DIR => only(&db.join(PLACE_DIR), &|n, d| {
                    d && n.starts_with(&format!("{LEVEL_KEY}=")) && only(&db.join(PLACE_DIR).join(n), &shard)
                }),
                SNAPSHOTS_DIR => only(&db.join(SNAPSHOTS_DIR), &|n, d| !d && n.ends_with(".json")),
                MAP_DIR => only(&db.join(MAP_DIR), &|n, d| !d && n.ends_with(".tif")),
                INDEX_DIR => only(&db.join(INDEX_DIR), &|n, d| {
                    let file = |n: &str, d: bool| {
                        !d && n.ends_with(".parquet") && (n.starts_with("codebook-") || n.starts_with("codes-"))
                    };
                    file(n, d)
                        || (d && n.starts_with(&format!("{LEVEL_KEY}=")) && only(&db.join(INDEX_DIR).join(n), &file))
                }),
                _ => false,
            }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunk_numbers() {
        assert_eq!(
            chunk_of("place/centre_m=125/part-00003-0123456789abcdef.parquet"),
            Some(3)
        );
        assert_eq!(
            current_place_path("place/level=125/part-00003-ab.parquet").as_deref(),
            Some("place/centre_m=125/part-00003-ab.parquet")
        );
        assert_eq!(current_place_path("place/centre_m=125/part-00003-ab.parquet"), None);
        assert_eq!(
            chunk_of(&format!("{}/{}-ab.parquet", place_dir(575), place_stem(12))),
            Some(12)
        );
        assert_eq!(chunk_of("height/part-0123.parquet"), None);
    }

    #[test]
    fn what_a_killed_first_build_leaves_is_resumable() {
        let d = tempfile::tempdir().unwrap();
        let at = |rel: &str| {
            let p = d.path().join(rel);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(&p, b"x").unwrap();
        };
        assert!(is_resumable(d.path()), "an empty folder");
        at(".build/.journal.json.partial");
        assert!(is_resumable(d.path()), "killed at the journal's first rename");
        std::fs::remove_dir_all(d.path().join(".build")).unwrap();
        at("place/centre_m=525/.part-00000-ab.parquet.partial");
        assert!(is_resumable(d.path()), "temporaries only, no journal");
        at("place/centre_m=525/part-00000-ab.parquet");
        at("height/part-cd.parquet");
        at("snapshots/000001.json");
        at(".manifest.json.partial");
        at(".build/journal.json");
        assert!(is_resumable(d.path()), "killed before the manifest's rename");
        at("map/.raw.map.tif.partial");
        at("map/.map.tif.partial.ovr.tmp");
        assert!(is_resumable(d.path()), "killed while GDAL built the map's overviews");
        remove_partials(d.path()).unwrap();
        assert!(
            std::fs::read_dir(d.path().join("map")).unwrap().next().is_none(),
            "removed on resume"
        );
        at("place/notes.txt");
        assert!(!is_resumable(d.path()), "a file that is not hevpr's");
        std::fs::remove_file(d.path().join("place/notes.txt")).unwrap();
        at("manifest.json");
        assert!(
            !is_resumable(d.path()),
            "a published database is not an interrupted build"
        );
    }
}
