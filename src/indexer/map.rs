//! The map stage: the mosaic composited over the plan's map grid into the database's COG, written aside
//! and renamed to a name of its content, so that a rebuild or an update whose pixels did not change lists
//! the same file, and a changed map is a new file that the old snapshots' file stays beside until `gc`.

use super::BuildError;
use crate::checksum::sha256_file;
use crate::database::{layout, MapEntry};
use crate::error::AtPath;
use crate::imagery::{write_map, MapGrid, Mosaic, MAP_JPEG_QUALITY};
use crate::staging::partial_path;
use std::path::Path;

/// Writes the map of `grid` into `db`'s map folder and returns its manifest entry.
pub(super) fn write(db: &Path, mosaic: &Mosaic, grid: &MapGrid) -> Result<MapEntry, BuildError> {
    let dir = db.join(layout::MAP_DIR);
    std::fs::create_dir_all(&dir).at(&dir)?;
    let aside = partial_path(&dir.join("map.tif"))?;
    let result = write_map(mosaic, grid, &aside)
        .map_err(BuildError::from)
        .and_then(|()| sha256_file(&aside).at(&aside).map_err(BuildError::from));
    let sha256 = match result {
        Ok(sha) => sha,
        Err(e) => {
            let _ = std::fs::remove_file(&aside);
            return Err(e);
        }
    };
    let path = layout::map_path(&sha256);
    let out = db.join(&path);
    if out.exists() {
        std::fs::remove_file(&aside).at(&aside)?;
    } else {
        std::fs::File::open(&aside).and_then(|f| f.sync_all()).at(&aside)?;
        std::fs::rename(&aside, &out).at(&out)?;
        std::fs::File::open(&dir).and_then(|d| d.sync_all()).at(&dir)?;
    }
    let bytes = std::fs::metadata(&out).at(&out)?.len();
    Ok(MapEntry {
        path,
        bytes,
        sha256,
        grid: *grid,
        format: format!("COG, JPEG quality {MAP_JPEG_QUALITY}"),
    })
}
