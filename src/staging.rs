//! Outputs that appear whole: every file and folder hevpr writes goes first to a hidden sibling
//! (`.<name>.partial`, the one temporary name), then is renamed over its final name, so an interrupted
//! run leaves the previous output (or none) and never a half-written one. Errors name the final path.

use crate::error::{AtPath, FileError};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The suffix of every temporary name.
pub const PARTIAL_SUFFIX: &str = ".partial";

/// The hidden sibling `out` is written to before it is renamed into place.
pub fn partial_path(out: &Path) -> Result<PathBuf, FileError> {
    Ok(parent_of(out).join(format!(".{}{PARTIAL_SUFFIX}", file_name(out)?)))
}

/// Whether a directory entry is a temporary of [`partial_path`], or one a library derived from such a
/// name (GDAL's COG driver builds overviews in `<output>.ovr.tmp` beside its output).
pub fn is_partial(name: &str) -> bool {
    name.starts_with('.') && (name.ends_with(PARTIAL_SUFFIX) || name.contains(".partial."))
}

fn file_name(out: &Path) -> Result<String, FileError> {
    out.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .ok_or_else(|| FileError::new(out, "needs a file or directory name"))
}

fn parent_of(out: &Path) -> &Path {
    out.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

/// Writes `bytes` to `path` through its partial sibling: fsynced, renamed, the directory fsynced. The
/// parent directory must exist; errors name `path`.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), FileError> {
    write_atomic_with(path, |f| {
        f.write_all(bytes)
            .map_err(|e| FileError::new(path, format!("cannot write: {e}")))
    })
}

/// [`write_atomic`] for a file written piece by piece: `write` fills the partial sibling, which is then
/// fsynced and renamed over `path`; if `write` fails the sibling is removed and its error returned.
pub fn write_atomic_with<E: From<FileError>>(
    path: &Path,
    write: impl FnOnce(&mut std::fs::File) -> Result<(), E>,
) -> Result<(), E> {
    let tmp = partial_path(path)?;
    let dir = parent_of(path);
    if !dir.is_dir() {
        return Err(FileError::new(path, format!("cannot write: {} is not a directory", dir.display())).into());
    }
    let cannot = |e: std::io::Error| FileError::new(path, format!("cannot write: {e}"));
    let written = std::fs::File::create(&tmp)
        .map_err(|e| E::from(cannot(e)))
        .and_then(|mut f| {
            write(&mut f)?;
            f.sync_all().map_err(|e| E::from(cannot(e)))
        });
    let renamed = written.and_then(|()| std::fs::rename(&tmp, path).map_err(|e| E::from(cannot(e))));
    if renamed.is_err() {
        let _ = std::fs::remove_file(&tmp);
        return renamed;
    }
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Removes the temporaries an interrupted run left in `dir` (never listed anywhere); returns how many.
pub fn remove_partials(dir: &Path) -> Result<usize, FileError> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(0);
    };
    let mut n = 0;
    for e in entries.filter_map(|e| e.ok()) {
        if is_partial(&e.file_name().to_string_lossy()) {
            let p = e.path();
            if p.is_dir() {
                std::fs::remove_dir_all(&p).at(&p)?;
            } else {
                std::fs::remove_file(&p).at(&p)?;
            }
            n += 1;
        }
    }
    Ok(n)
}

/// The outermost ancestor of `path` (or `path` itself) that does not exist yet: what creating `path`
/// with its parents makes, and what a failed run removes again.
pub fn first_missing(path: &Path) -> Option<PathBuf> {
    let abs = std::path::absolute(path).ok()?;
    let mut missing = None;
    for a in abs.ancestors() {
        if a.exists() {
            break;
        }
        missing = Some(a.to_path_buf());
    }
    missing
}

/// A folder being written aside for `out`; dropped unpublished (a failed run), it is removed, with the
/// parent folders it created.
#[derive(Debug)]
pub struct Staged {
    /// Where to write now.
    pub dir: PathBuf,
    out: PathBuf,
    old: PathBuf,
    /// The outermost parent folder this run created, if any.
    created: Option<PathBuf>,
}

impl Staged {
    /// Starts a staging folder for `out`. An existing non-empty `out` must hold `marker` (a file earlier
    /// runs write), so a folder of something else is never replaced; a swap an earlier run left half done
    /// is finished first. `what` names the kind of folder in errors.
    pub fn begin(out: &Path, marker: &str, what: &str) -> Result<Staged, FileError> {
        let dir = partial_path(out)?;
        let old = parent_of(out).join(format!(".{}.old", file_name(out)?));
        if !out.exists() && old.exists() {
            std::fs::rename(&old, out).at(out)?;
        }
        if out.exists() {
            if !out.is_dir() {
                return Err(FileError::new(out, "exists and is not a directory"));
            }
            let empty = std::fs::read_dir(out).at(out)?.next().is_none();
            if !empty && !out.join(marker).exists() {
                return Err(FileError::new(
                    out,
                    format!("exists and is not {what} (no {marker}); choose an empty or new directory"),
                ));
            }
        }
        if dir.exists() {
            std::fs::remove_dir_all(&dir).at(out)?;
        }
        let created = first_missing(parent_of(out));
        let staged = Staged {
            dir,
            out: out.to_path_buf(),
            old,
            created,
        };
        std::fs::create_dir_all(&staged.dir).map_err(|e| FileError::new(out, format!("cannot create: {e}")))?;
        Ok(staged)
    }

    /// Swaps the staged folder in place of `out`.
    pub fn publish(self) -> Result<(), FileError> {
        if self.old.exists() {
            std::fs::remove_dir_all(&self.old).at(&self.out)?;
        }
        if self.out.exists() {
            std::fs::rename(&self.out, &self.old).at(&self.out)?;
        }
        std::fs::rename(&self.dir, &self.out).at(&self.out)?;
        if self.old.exists() {
            std::fs::remove_dir_all(&self.old).at(&self.out)?;
        }
        Ok(())
    }
}

impl Drop for Staged {
    fn drop(&mut self) {
        if self.dir.exists() {
            let _ = std::fs::remove_dir_all(&self.dir);
            if let Some(c) = &self.created {
                let _ = std::fs::remove_dir_all(c);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temporaries_are_the_staged_names_and_what_gdal_derives_from_them() {
        assert!(is_partial(".map.tif.partial") && is_partial(".map.tif.partial.ovr.tmp"));
        assert!(is_partial(".raw.map.tif.partial") && is_partial(".map.tif.partial.msk.ovr.tmp"));
        assert!(!is_partial("map.tif.partial") && !is_partial(".map.tif") && !is_partial(".partialmap.tif"));
    }

    #[test]
    fn atomic_write_names_the_final_path() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.json");
        write_atomic(&p, b"1").unwrap();
        write_atomic(&p, b"2").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"2");
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
        let missing = d.path().join("nodir/b.json");
        let e = write_atomic(&missing, b"x").unwrap_err().to_string();
        assert!(e.starts_with(&missing.display().to_string()), "{e}");
        assert!(!e.contains(PARTIAL_SUFFIX), "{e}");
    }

    #[test]
    fn a_dropped_stage_leaves_nothing() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("new/deeper/report");
        let staged = Staged::begin(&out, "report.json", "a report").unwrap();
        std::fs::write(staged.dir.join("half.json"), b"{").unwrap();
        drop(staged);
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 0);
        let staged = Staged::begin(&out, "report.json", "a report").unwrap();
        std::fs::write(staged.dir.join("report.json"), b"{}").unwrap();
        staged.publish().unwrap();
        assert!(out.join("report.json").exists());
        let names: Vec<_> = std::fs::read_dir(out.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("report")]);
    }

    #[test]
    fn partials_are_recognised_and_removed() {
        let d = tempfile::tempdir().unwrap();
        let p = partial_path(&d.path().join("x.parquet")).unwrap();
        std::fs::write(&p, b"half").unwrap();
        std::fs::write(d.path().join("x.parquet"), b"whole").unwrap();
        assert_eq!(remove_partials(d.path()).unwrap(), 1);
        assert!(!p.exists() && d.path().join("x.parquet").exists());
    }
}
