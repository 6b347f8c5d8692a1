//! The backbone cache: every view's adapter inputs LN_a(x_l) for all blocks, as f16 in one flat file per
//! view set, memory-mapped when read. The backbone runs once per view; every step and every resumed run
//! reads the branches' inputs from here. Records are appended in view order, so a killed run resumes at
//! the first incomplete record; a fingerprint file says what the records were made from.

use crate::error::{AtPath, FileError};
use candle_core::{DType, Device, Tensor};
use half::f16;
use std::io::Write;
use std::path::{Path, PathBuf};

/// One record's shape: `streams` x `depth` x `tokens` x `dim` f16 values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordShape {
    /// Separate adapter inputs per trained branch whose LN_a differs; 1 when they are equal.
    pub streams: usize,
    pub depth: usize,
    pub tokens: usize,
    pub dim: usize,
}

impl RecordShape {
    fn values(&self) -> usize {
        self.streams * self.depth * self.tokens * self.dim
    }

    /// Bytes per view.
    pub fn bytes(&self) -> u64 {
        2 * self.values() as u64
    }
}

/// Appends records to a cache file.
pub struct CacheWriter {
    path: PathBuf,
    file: std::fs::File,
    shape: RecordShape,
    /// Complete records in the file.
    pub len: usize,
}

/// The fingerprint file beside a cache.
fn fingerprint_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".json");
    PathBuf::from(s)
}

impl CacheWriter {
    /// Opens `path` for appending: records already there are kept when the fingerprint matches, else the
    /// file starts empty; a trailing partial record (a killed write) is cut off.
    pub fn open(path: &Path, shape: RecordShape, fingerprint: &serde_json::Value) -> Result<CacheWriter, FileError> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).at(dir)?;
        }
        let fp = fingerprint_path(path);
        let same = std::fs::read(&fp)
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .is_some_and(|v| &v == fingerprint);
        if !same {
            std::fs::OpenOptions::new()
                .create(true)
                .write(true)
                .truncate(true)
                .open(path)
                .at(path)?;
            crate::staging::write_atomic(&fp, serde_json::to_string_pretty(fingerprint).expect("json").as_bytes())?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .read(true)
            .append(true)
            .open(path)
            .at(path)?;
        let len_bytes = file.metadata().at(path)?.len();
        let len = (len_bytes / shape.bytes()) as usize;
        if len_bytes != len as u64 * shape.bytes() {
            file.set_len(len as u64 * shape.bytes()).at(path)?;
        }
        Ok(CacheWriter {
            path: path.to_path_buf(),
            file,
            shape,
            len,
        })
    }

    /// Appends one view: `streams[s][l]` is a `[tokens, dim]` tensor of stream s, block l.
    pub fn append(&mut self, streams: &[Vec<Tensor>]) -> Result<(), super::TrainError> {
        let mut bytes = Vec::with_capacity(self.shape.bytes() as usize);
        for blocks in streams {
            for t in blocks {
                let v: Vec<f16> = t
                    .to_dtype(DType::F16)
                    .and_then(|t| t.flatten_all())
                    .and_then(|t| t.to_vec1())
                    .map_err(|e| FileError::new(&self.path, e))?;
                bytes.extend(v.iter().flat_map(|x| x.to_le_bytes()));
            }
        }
        if bytes.len() as u64 != self.shape.bytes() {
            return Err(FileError::new(&self.path, "a cache record of the wrong size").into());
        }
        self.file.write_all(&bytes).map_err(|e| super::TrainError::CacheWrite {
            path: self.path.clone(),
            views: self.len,
            view_mb: self.shape.bytes() as f64 / 1e6,
            error: e.to_string(),
        })?;
        self.len += 1;
        Ok(())
    }
}

/// A complete cache, memory-mapped.
pub struct Cache {
    map: memmap2::Mmap,
    shape: RecordShape,
    len: usize,
}

impl Cache {
    /// Maps `path`, which must hold `len` records.
    pub fn open(path: &Path, shape: RecordShape, len: usize) -> Result<Cache, FileError> {
        let file = std::fs::File::open(path).at(path)?;
        // Safety: the file is this run's own cache; nothing else writes to it while it is mapped.
        let map = unsafe { memmap2::Mmap::map(&file) }.at(path)?;
        if (map.len() as u64) < len as u64 * shape.bytes() {
            return Err(FileError::new(path, format!("holds fewer than {len} views")));
        }
        Ok(Cache { map, shape, len })
    }

    /// Views in the cache.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether it holds no view.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The adapter inputs of stream `stream` for `views`: one `[B, tokens, dim]` f32 tensor per block.
    pub fn inputs(&self, views: &[usize], stream: usize, device: &Device) -> candle_core::Result<Vec<Tensor>> {
        let s = self.shape;
        let per_block = s.tokens * s.dim;
        (0..s.depth)
            .map(|l| {
                let mut data = Vec::with_capacity(views.len() * per_block);
                for &v in views {
                    let start = 2 * (v * s.values() + (stream * s.depth + l) * per_block);
                    let bytes = &self.map[start..start + 2 * per_block];
                    data.extend(bytes.chunks_exact(2).map(|b| f16::from_le_bytes([b[0], b[1]])));
                }
                Tensor::from_vec(data, (views.len(), s.tokens, s.dim), device)?.to_dtype(DType::F32)
            })
            .collect()
    }
}
