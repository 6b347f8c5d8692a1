//! The one shape of a library error: the file concerned and what is wrong with it. Each layer has its
//! own error enum (thiserror) that wraps this shape next to its typed cases, and builds it with
//! [`FileProblem::file`] instead of a helper of its own.

use std::fmt::Display;
use std::path::{Path, PathBuf};

/// A problem with one file (or folder): its path and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{}: {what}", path.display())]
pub struct FileError {
    pub path: PathBuf,
    pub what: String,
}

impl FileError {
    pub fn new(path: &Path, what: impl Display) -> FileError {
        FileError {
            path: path.to_path_buf(),
            what: what.to_string(),
        }
    }
}

/// Builds any layer's error from a file and a message.
pub trait FileProblem: From<FileError> {
    /// The error that `path` has the problem `what`.
    fn file(path: &Path, what: impl Display) -> Self {
        Self::from(FileError::new(path, what))
    }
}

impl<E: From<FileError>> FileProblem for E {}

/// Names the file of a failed operation.
pub trait AtPath<T> {
    /// The error of this result, said of `path`; `?` turns it into the caller's layer error.
    fn at(self, path: &Path) -> Result<T, FileError>;
}

impl<T, D: Display> AtPath<T> for Result<T, D> {
    fn at(self, path: &Path) -> Result<T, FileError> {
        self.map_err(|e| FileError::new(path, e))
    }
}
