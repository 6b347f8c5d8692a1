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

/// What a user can change to get past an error. Library errors name no flags: each layer's error has a
/// `remedy()` that says which of these applies (delegating into the errors it wraps), and a front end
/// says it in its own terms (the command line names the flag).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Remedy {
    /// Write over what the output folder holds.
    Overwrite,
    /// Rebuild the database from scratch.
    Rebuild,
    /// Accept the changes that were refused.
    AcceptChanges,
    /// Start a run afresh instead of resuming it.
    StartAfresh,
    /// Give or change this setting.
    Set(Setting),
}

/// A setting that an error points at, by what it is; the command line maps each to its flag.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Setting {
    /// The most tiles a level may have.
    MaxTiles,
    /// The weights file's format.
    WeightsFormat,
    /// The weights file.
    Weights,
    /// A query set's UTM zone.
    Zone,
    /// The encoder's arithmetic.
    Precision,
    /// The input side of an imported encoder.
    ImageSize,
    /// The attention heads of an imported encoder.
    Heads,
    /// Training's held-out ground.
    Holdout,
    /// Training's places per batch.
    PlacesPerBatch,
    /// Training's views per place.
    Views,
    /// Training's optimiser steps.
    Steps,
    /// Training's learning rate.
    LearningRate,
    /// Training's cached photos per place.
    PhotosPerPlace,
    /// Training's work folder.
    WorkFolder,
}

#[cfg(test)]
mod tests {
    /// The string literals of Rust source `text`: normal, byte and raw strings, comments skipped.
    fn string_literals(text: &str) -> Vec<String> {
        let b = text.as_bytes();
        let (mut i, mut out) = (0, Vec::new());
        while i < b.len() {
            match b[i] {
                b'/' if b.get(i + 1) == Some(&b'/') => {
                    while i < b.len() && b[i] != b'\n' {
                        i += 1;
                    }
                }
                b'\'' if b.get(i + 2) == Some(&b'\'') || (b.get(i + 1) == Some(&b'\\')) => {
                    // A char literal ('"' or '\"'): skip to its closing quote.
                    i += 2;
                    while i < b.len() && b[i] != b'\'' {
                        i += 1;
                    }
                    i += 1;
                }
                b'r' if matches!(b.get(i + 1), Some(b'"') | Some(b'#'))
                    && (i == 0 || !b[i - 1].is_ascii_alphanumeric()) =>
                {
                    let hashes = b[i + 1..].iter().take_while(|&&c| c == b'#').count();
                    let start = i + 2 + hashes;
                    let close = format!("\"{}", "#".repeat(hashes));
                    let end = text[start..].find(&close).map_or(b.len(), |e| start + e);
                    out.push(text[start..end].to_string());
                    i = end + close.len();
                }
                b'"' => {
                    let start = i + 1;
                    i += 1;
                    while i < b.len() && b[i] != b'"' {
                        i += if b[i] == b'\\' { 2 } else { 1 };
                    }
                    out.push(text[start..i.min(b.len())].to_string());
                    i += 1;
                }
                _ => i += 1,
            }
        }
        out
    }

    /// Whether `s` holds `--word` at its start or after a space, backtick or parenthesis.
    fn names_a_flag(s: &str) -> bool {
        s.match_indices("--").any(|(i, _)| {
            let before = s[..i].chars().next_back();
            let after = s[i + 2..].chars().next();
            matches!(before, None | Some(' ' | '`' | '(')) && after.is_some_and(|c| c.is_ascii_lowercase())
        })
    }

    fn rust_files(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                rust_files(&p, out);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }

    #[test]
    fn library_strings_name_no_flags() {
        let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
        let mut files = Vec::new();
        rust_files(&src, &mut files);
        let mut found = Vec::new();
        for f in files
            .iter()
            .filter(|f| !f.starts_with(src.join("cli")) && !f.ends_with("main.rs"))
        {
            let text = std::fs::read_to_string(f).unwrap();
            // Unit tests may check what the command line says; the library's own code may not say it.
            let code = text.split("#[cfg(test)]").next().unwrap_or_default();
            for s in string_literals(code) {
                if names_a_flag(&s) {
                    found.push(format!("{}: {s:?}", f.display()));
                }
            }
        }
        assert!(
            found.is_empty(),
            "library strings naming flags (say a Remedy instead):\n{}",
            found.join("\n")
        );
    }

    #[test]
    fn the_scanner_finds_literals_and_skips_comments() {
        let text = "// \"no\"\nlet a = \"one --x\"; let c = '\"'; let b = r#\"two \"q\"\"#; let d = \"a\\\"b\";";
        assert_eq!(string_literals(text), ["one --x", "two \"q\"", "a\\\"b"]);
        assert!(names_a_flag("pass --force") && names_a_flag("--lr 3") && names_a_flag("(`--x`)"));
        assert!(!names_a_flag("---|") && !names_a_flag("a--b") && !names_a_flag("-- 3"));
    }
}
