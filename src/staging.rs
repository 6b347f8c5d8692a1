//! Output folders that appear whole: written into a hidden sibling, then swapped in by renames, so an
//! interrupted run leaves the previous folder (or none) and never a half-written one.

use std::path::{Path, PathBuf};

/// A staging problem, naming the path.
#[derive(Debug, thiserror::Error)]
#[error("{}: {message}", path.display())]
pub struct StagingError {
    pub path: PathBuf,
    pub message: String,
}

fn err(path: &Path) -> impl Fn(std::io::Error) -> StagingError + '_ {
    move |e| StagingError {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// A folder being written aside for `out`.
#[derive(Debug)]
pub struct Staged {
    /// Where to write now.
    pub dir: PathBuf,
    out: PathBuf,
    old: PathBuf,
}

/// Hidden siblings of `out`: the staging folder and the previous folder during the swap.
fn siblings(out: &Path) -> Result<(PathBuf, PathBuf), StagingError> {
    let name = out.file_name().ok_or_else(|| StagingError {
        path: out.to_path_buf(),
        message: "needs a directory name".into(),
    })?;
    let name = name.to_string_lossy();
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    Ok((
        parent.join(format!(".{name}.partial")),
        parent.join(format!(".{name}.old")),
    ))
}

impl Staged {
    /// Starts a staging folder for `out`. An existing non-empty `out` must hold `marker` (a file earlier
    /// runs write), so a folder of something else is never replaced; a swap an earlier run left half done
    /// is finished first. `what` names the kind of folder in errors.
    pub fn begin(out: &Path, marker: &str, what: &str) -> Result<Staged, StagingError> {
        let (dir, old) = siblings(out)?;
        if !out.exists() && old.exists() {
            std::fs::rename(&old, out).map_err(err(out))?;
        }
        if out.exists() {
            if !out.is_dir() {
                return Err(StagingError {
                    path: out.into(),
                    message: "exists and is not a directory".into(),
                });
            }
            let empty = std::fs::read_dir(out).map_err(err(out))?.next().is_none();
            if !empty && !out.join(marker).exists() {
                return Err(StagingError {
                    path: out.into(),
                    message: format!("exists and is not {what} (no {marker}); choose an empty or new directory"),
                });
            }
        }
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(err(&dir))?;
        }
        std::fs::create_dir_all(&dir).map_err(err(&dir))?;
        Ok(Staged {
            dir,
            out: out.to_path_buf(),
            old,
        })
    }

    /// Swaps the staged folder in place of `out`.
    pub fn publish(self) -> Result<(), StagingError> {
        if self.old.exists() {
            std::fs::remove_dir_all(&self.old).map_err(err(&self.old))?;
        }
        if self.out.exists() {
            std::fs::rename(&self.out, &self.old).map_err(err(&self.out))?;
        }
        std::fs::rename(&self.dir, &self.out).map_err(err(&self.out))?;
        if self.old.exists() {
            std::fs::remove_dir_all(&self.old).map_err(err(&self.old))?;
        }
        Ok(())
    }
}
