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

/// Whether a directory entry is a temporary of [`partial_path`].
pub fn is_partial(name: &str) -> bool {
    name.starts_with('.') && name.ends_with(PARTIAL_SUFFIX)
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
    let tmp = partial_path(path)?;
    let dir = parent_of(path);
    if !dir.is_dir() {
        return Err(FileError::new(
            path,
            format!("cannot write: {} is not a directory", dir.display()),
        ));
    }
    let written = std::fs::File::create(&tmp).and_then(|mut f| {
        f.write_all(bytes)?;
        f.sync_all()
    });
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(FileError::new(path, format!("cannot write: {e}")));
    }
    if let Err(e) = std::fs::rename(&tmp, path) {
        let _ = std::fs::remove_file(&tmp);
        return Err(FileError::new(path, format!("cannot write: {e}")));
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

/// A folder being written aside for `out`.
#[derive(Debug)]
pub struct Staged {
    /// Where to write now.
    pub dir: PathBuf,
    out: PathBuf,
    old: PathBuf,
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
        std::fs::create_dir_all(&dir).map_err(|e| FileError::new(out, format!("cannot create: {e}")))?;
        Ok(Staged {
            dir,
            out: out.to_path_buf(),
            old,
        })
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

    /// Removes the staging folder of a run that failed, leaving `out` as it was.
    pub fn abandon(self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
    fn partials_are_recognised_and_removed() {
        let d = tempfile::tempdir().unwrap();
        let p = partial_path(&d.path().join("x.parquet")).unwrap();
        std::fs::write(&p, b"half").unwrap();
        std::fs::write(d.path().join("x.parquet"), b"whole").unwrap();
        assert_eq!(remove_partials(d.path()).unwrap(), 1);
        assert!(!p.exists() && d.path().join("x.parquet").exists());
    }
}
