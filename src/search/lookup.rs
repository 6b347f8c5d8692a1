//! Lookups, images in and answers out: the one path `hevpr query`, `hevpr serve` and `hevpr eval` take.
//! A [`Locator`] opens a database with the encoder it was built with, checked once, here; images are
//! encoded in batches ([`QueryBatch`]) and each query is searched with its own options, queries that
//! share options as one batch.

use super::{Answer, LookupOptions, Searcher};
use crate::database::{DatabaseError, Manifest};
use crate::encoder::weights;
use crate::encoder::{Descriptors, Encoder, EncoderError};
use image::Rgb32FImage;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A lookup problem.
#[derive(Debug, thiserror::Error)]
pub enum LookupError {
    /// The weights are not the ones the database was built with.
    #[error("{}: sha256 {found} is not the encoder {} was built with ({want})", weights.display(), db.display())]
    WrongEncoder {
        weights: PathBuf,
        db: PathBuf,
        found: String,
        want: String,
    },
    /// The encoder's descriptor sizes differ from the database's.
    #[error("{}: the encoder makes {found:?}-D (height, place) descriptors, the database {} holds {want:?}-D", weights.display(), db.display())]
    WrongDims {
        weights: PathBuf,
        db: PathBuf,
        found: (usize, usize),
        want: (usize, usize),
    },
    /// No weights file was given and none was found.
    #[error("{}: no weights file for its encoder (sha256 {want}): looked at {}; point at the file it was built with", db.display(), looked.join(", "))]
    NoWeights {
        db: PathBuf,
        want: String,
        looked: Vec<String>,
    },
    #[error(transparent)]
    Database(#[from] DatabaseError),
    #[error(transparent)]
    Encoder(#[from] EncoderError),
}

/// The weights file of a database: `explicit` when given; else the first of the file its manifest
/// recorded and the places the default model may be ([`weights::default_candidates`]) that holds the
/// encoder it was built with (by sha256).
pub fn weights_for(db: &Path, manifest: &Manifest, explicit: Option<&Path>) -> Result<PathBuf, LookupError> {
    if let Some(p) = explicit {
        return Ok(p.to_path_buf());
    }
    let want = &manifest.encoder.weights_sha256;
    let recorded = manifest.weights_path.as_ref().map(PathBuf::from);
    let mut looked = Vec::new();
    for (p, what) in recorded
        .into_iter()
        .map(|p| (p, "recorded in its manifest"))
        .chain(weights::default_candidates().into_iter().map(|p| (p, "default")))
    {
        match crate::checksum::sha256_file(&p) {
            Ok(sha) if sha == *want => return Ok(p),
            Ok(_) => looked.push(format!("{} ({what}, another encoder)", p.display())),
            Err(_) => looked.push(format!("{} ({what}, absent)", p.display())),
        }
    }
    Err(LookupError::NoWeights {
        db: db.to_path_buf(),
        want: want.clone(),
        looked,
    })
}

/// Checks that `encoder`, loaded from `weights`, is the one the database was built with.
pub fn check_encoder(db: &Path, manifest: &Manifest, encoder: &Encoder, weights: &Path) -> Result<(), LookupError> {
    if encoder.identity.weights_sha256 != manifest.encoder.weights_sha256 {
        return Err(LookupError::WrongEncoder {
            weights: weights.to_path_buf(),
            db: db.to_path_buf(),
            found: encoder.identity.weights_sha256.clone(),
            want: manifest.encoder.weights_sha256.clone(),
        });
    }
    let found = (encoder.config.height_dim, encoder.config.place_dim());
    let want = (manifest.encoder.height_dims, manifest.encoder.place_dims);
    if found != want {
        return Err(LookupError::WrongDims {
            weights: weights.to_path_buf(),
            db: db.to_path_buf(),
            found,
            want,
        });
    }
    Ok(())
}

/// A database opened for lookups with the encoder it was built with: only made by checking the two
/// against each other.
pub struct Locator {
    searcher: Searcher,
    encoder: Encoder,
    weights: PathBuf,
}

impl Locator {
    /// Opens `db` under a memory budget for level matrices, with the weights [`weights_for`] finds.
    pub fn open(db: &Path, weights: Option<&Path>, budget_bytes: u64) -> Result<Locator, LookupError> {
        let searcher = Searcher::open_with_budget(db, budget_bytes)?;
        let weights = weights_for(db, &searcher.manifest, weights)?;
        let encoder = Encoder::load(&weights)?;
        Locator::new(searcher, encoder, weights)
    }

    /// Pairs an opened database with an encoder loaded from `weights`, refusing one it was not built with.
    pub fn new(searcher: Searcher, encoder: Encoder, weights: PathBuf) -> Result<Locator, LookupError> {
        check_encoder(&searcher.db, &searcher.manifest, &encoder, &weights)?;
        Ok(Locator {
            searcher,
            encoder,
            weights,
        })
    }

    pub fn searcher(&self) -> &Searcher {
        &self.searcher
    }

    pub fn encoder(&self) -> &Encoder {
        &self.encoder
    }

    /// The weights file the encoder came from.
    pub fn weights(&self) -> &Path {
        &self.weights
    }

    /// The database and the encoder, apart.
    pub fn into_parts(self) -> (Searcher, Encoder) {
        (self.searcher, self.encoder)
    }

    /// Encodes `images` and answers each with `opts`.
    pub fn locate(
        &self,
        images: &[Rgb32FImage],
        opts: LookupOptions,
        batch: usize,
    ) -> Result<Vec<Answer>, LookupError> {
        let q = QueryBatch::encode(&self.encoder, images, batch)?;
        Ok(q.answer(&self.searcher, &vec![opts; q.len()])?)
    }
}

/// Encoded query images: their descriptors and each one's share of its encoder batch's time.
#[derive(Debug, Clone)]
pub struct QueryBatch {
    pub descriptors: Descriptors,
    pub encode_ms: Vec<f64>,
}

impl QueryBatch {
    /// Encodes `images` in batches of `batch`.
    pub fn encode(encoder: &Encoder, images: &[Rgb32FImage], batch: usize) -> Result<QueryBatch, EncoderError> {
        let mut out = QueryBatch {
            descriptors: Descriptors::empty(encoder.config.height_dim, encoder.config.place_dim()),
            encode_ms: Vec::with_capacity(images.len()),
        };
        for chunk in images.chunks(batch.max(1)) {
            let t = Instant::now();
            out.descriptors.append(encoder.encode_images(chunk, chunk.len())?);
            let ms = t.elapsed().as_secs_f64() * 1e3 / chunk.len() as f64;
            out.encode_ms.extend(std::iter::repeat_n(ms, chunk.len()));
        }
        Ok(out)
    }

    /// How many queries.
    pub fn len(&self) -> usize {
        self.encode_ms.len()
    }

    pub fn is_empty(&self) -> bool {
        self.encode_ms.is_empty()
    }

    /// Appends another batch's queries.
    pub fn append(&mut self, other: QueryBatch) {
        self.descriptors.append(other.descriptors);
        self.encode_ms.extend(other.encode_ms);
    }

    /// Answers query `i` with `opts[i]`: queries with the same options are searched as one batch, and
    /// each answer carries its query's encode time.
    pub fn answer(&self, searcher: &Searcher, opts: &[LookupOptions]) -> Result<Vec<Answer>, DatabaseError> {
        assert_eq!(opts.len(), self.len(), "one set of options per query");
        let mut out: Vec<Option<Answer>> = vec![None; self.len()];
        let mut groups: Vec<LookupOptions> = Vec::new();
        for o in opts {
            if !groups.contains(o) {
                groups.push(*o);
            }
        }
        for g in groups {
            let who: Vec<usize> = (0..self.len()).filter(|&i| opts[i] == g).collect();
            let answers = searcher.locate_batch(&self.descriptors.select(who.iter().copied()), g)?;
            for (&i, mut a) in who.iter().zip(answers) {
                a.times.encode_ms = self.encode_ms[i];
                out[i] = Some(a);
            }
        }
        Ok(out.into_iter().map(|a| a.expect("every query answered")).collect())
    }

    /// Answers every query with `opts`, searching `batch` queries at a time (so per-query stage times
    /// are those of batches of that size).
    pub fn answer_in_batches(
        &self,
        searcher: &Searcher,
        opts: LookupOptions,
        batch: usize,
    ) -> Result<Vec<Answer>, DatabaseError> {
        let mut out = Vec::with_capacity(self.len());
        let idx: Vec<usize> = (0..self.len()).collect();
        for chunk in idx.chunks(batch.max(1)) {
            let part = QueryBatch {
                descriptors: self.descriptors.select(chunk.iter().copied()),
                encode_ms: chunk.iter().map(|&i| self.encode_ms[i]).collect(),
            };
            out.extend(part.answer(searcher, &vec![opts; chunk.len()])?);
        }
        Ok(out)
    }
}
