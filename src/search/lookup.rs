//! Lookups, images in and answers out: the one path `hevpr query`, `hevpr serve` and `hevpr eval` take.
//! A [`Locator`] opens a database with the encoder it was built with, checked once, here; images are
//! encoded in batches ([`QueryBatch`]) and each query is searched with its own options, queries that
//! share options as one batch.

use super::{Answer, HeightPrior, LookupOptions, PlaceHit, Searcher};
use crate::database::{DatabaseError, Manifest};
use crate::encoder::{preprocess, weights};
use crate::encoder::{Descriptors, Encoder, EncoderError, Precision};
use crate::heading::{Heading, HeadingSource};
use crate::photo::{frame_photo, FrameError, FrameOptions, Framed, Framing, Photo, Sourced};
use crate::units::Degrees;
use image::Rgb32FImage;
use std::path::{Path, PathBuf};
use std::sync::Arc;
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

impl LookupError {
    /// What the user can change to get past this error.
    pub fn remedy(&self) -> Option<crate::error::Remedy> {
        match self {
            LookupError::WrongEncoder { .. } | LookupError::WrongDims { .. } | LookupError::NoWeights { .. } => {
                Some(crate::error::Remedy::Set(crate::error::Setting::Weights))
            }
            LookupError::Encoder(e) => e.remedy(),
            _ => None,
        }
    }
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
    /// Opens `db` under a memory budget for level matrices, with the weights [`weights_for`] finds run in
    /// `precision` (which may differ from the database's: benches/README.md measures the mix).
    pub fn open(
        db: &Path,
        weights: Option<&Path>,
        budget_bytes: u64,
        precision: Precision,
    ) -> Result<Locator, LookupError> {
        let searcher = Searcher::open_with_budget(db, budget_bytes)?;
        let weights = weights_for(db, &searcher.manifest, weights)?;
        let encoder = Encoder::load_with(&weights, precision)?;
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

    /// The database, to change how it searches (its index and the index's parameters).
    pub fn searcher_mut(&mut self) -> &mut Searcher {
        &mut self.searcher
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
}

/// Rotations searched for a photo of unknown heading unless the caller says: 0, 90, 180 and 270 degrees.
pub const DEFAULT_ROTATIONS: usize = 4;
/// The most rotations a lookup may search (every 10 degrees); each costs an encode and a place search.
pub const MAX_ROTATIONS: usize = 36;

/// How a query photo's heading is used.
#[derive(Debug, Clone, PartialEq)]
pub enum Orientation {
    /// Turned north-up with this heading (its `deg` is set) before it is encoded.
    Known(Heading),
    /// Encoded at `rotations` evenly spaced headings (0, 360 / R, ...), each tile scored by the best of
    /// them, whose heading is reported as the estimate; one rotation searches the photo as it is.
    Unknown { rotations: usize },
}

/// A query photo and how to orient it.
#[derive(Debug, Clone)]
pub struct QueryPhoto {
    pub image: Rgb32FImage,
    pub orientation: Orientation,
    /// Why a heading the photo carries was not used (an unreadable yaw field), said in its answer.
    pub note: Option<String>,
    /// What was done to the photo before it was encoded; `None` for an image used as it is.
    pub framing: Option<Arc<Framing>>,
    /// A height the height stage is restricted to, when one is known.
    pub prior: Option<HeightPrior>,
    /// What refinement matches when it differs from `image`: a tilted photo framed but not warped.
    pub refine: Option<Rgb32FImage>,
}

/// How query photos are read: how they are framed, their heading and their height prior.
#[derive(Debug, Clone)]
pub struct PhotoOptions {
    pub frame: FrameOptions,
    /// A heading given with the lookup, before the photo's own.
    pub heading: Option<Heading>,
    /// Search rotations whatever heading the photo's metadata gives.
    pub heading_unknown: bool,
    /// Rotations searched when no heading is known.
    pub rotations: usize,
    /// A height given with the lookup.
    pub height_m: Option<f64>,
    /// Take the height from the photo's height above take-off (DJI RelativeAltitude).
    pub relative_altitude: bool,
    /// How far the take-off point lies above the ground the photos see, metres (negative: below).
    pub takeoff_above_ground_m: f64,
    /// How far the prior's levels may lie from its height.
    pub prior_tolerance_m: f64,
}

impl PhotoOptions {
    /// Metadata read, no heading or height given, `rotations` rotations when the heading is unknown.
    pub fn new(frame: FrameOptions, rotations: usize) -> PhotoOptions {
        PhotoOptions {
            frame,
            heading: None,
            heading_unknown: false,
            rotations,
            height_m: None,
            relative_altitude: false,
            takeoff_above_ground_m: 0.0,
            prior_tolerance_m: HeightPrior::DEFAULT_TOLERANCE_M,
        }
    }
}

impl QueryPhoto {
    /// The photo framed for the database's camera, with a heading from `opts`, else its metadata,
    /// else a search of rotations, and the height prior `opts` asks for.
    pub fn from_photo(photo: Photo, opts: &PhotoOptions) -> Result<QueryPhoto, FrameError> {
        let meta = photo.meta;
        let Framed {
            image,
            refine_image,
            heading,
            mut framing,
        } = frame_photo(photo.image, &meta, &opts.frame)?;
        let heading = heading.filter(|_| !opts.heading_unknown);
        let orientation = Orientation::of(opts.heading, heading, opts.rotations);
        let note = meta
            .heading_problem()
            .filter(|_| matches!(orientation, Orientation::Unknown { .. }))
            .map(|p| format!("{p}; searched without it"));
        let tolerance_m = opts.prior_tolerance_m;
        let prior = if let Some(h) = opts.height_m {
            Some(HeightPrior {
                height_m: h,
                tolerance_m,
                source: "given".into(),
            })
        } else if opts.relative_altitude {
            match meta.relative_altitude.as_ref().filter(|_| opts.frame.reading.metadata) {
                Some(r) => Some(HeightPrior {
                    height_m: r.value.0 + opts.takeoff_above_ground_m,
                    tolerance_m,
                    source: if opts.takeoff_above_ground_m == 0.0 {
                        r.source.clone()
                    } else {
                        format!(
                            "{} + {} m of take-off above the ground",
                            r.source, opts.takeoff_above_ground_m
                        )
                    },
                }),
                None => {
                    framing
                        .notes
                        .push("no height above take-off (RelativeAltitude) in the metadata: no height prior".into());
                    None
                }
            }
        } else {
            None
        };
        Ok(QueryPhoto {
            image,
            orientation,
            note,
            framing: Some(Arc::new(framing)),
            prior,
            refine: refine_image,
        })
    }

    /// The image refinement matches with the map.
    pub fn refine_view(&self) -> &Rgb32FImage {
        self.refine.as_ref().unwrap_or(&self.image)
    }

    /// The photo turned and squared for the encoder, `size` pixels a side.
    pub fn prepare(&self, size: u32) -> PreparedPhoto {
        let turn = |deg: f64| preprocess::square(&preprocess::north_up(&self.image, Degrees(deg), size), size);
        let (images, headings, heading) = match &self.orientation {
            Orientation::Known(h) => {
                let deg = h.deg.expect("a known heading has degrees");
                (vec![turn(deg)], vec![Some(deg)], *h)
            }
            Orientation::Unknown { rotations } if *rotations > 1 => {
                let r = *rotations;
                let hs: Vec<f64> = (0..r).map(|k| k as f64 * 360.0 / r as f64).collect();
                (
                    hs.iter().map(|&d| turn(d)).collect(),
                    hs.into_iter().map(Some).collect(),
                    Heading::NONE,
                )
            }
            Orientation::Unknown { .. } => (vec![preprocess::square(&self.image, size)], vec![None], Heading::NONE),
        };
        PreparedPhoto {
            images,
            headings,
            heading,
            note: self.note.clone(),
            framing: self.framing.clone(),
            prior: self.prior.clone(),
        }
    }
}

impl Orientation {
    /// The orientation of a photo with an `explicit` heading, else the heading of its metadata, else
    /// a search of `rotations` rotations.
    pub fn of(explicit: Option<Heading>, metadata: Option<Sourced<Degrees>>, rotations: usize) -> Orientation {
        match (explicit, metadata) {
            (Some(h), _) if h.deg.is_some() => Orientation::Known(h),
            (_, Some(d)) => {
                let source = if d.source.starts_with("EXIF") {
                    HeadingSource::Exif
                } else {
                    HeadingSource::Xmp
                };
                Orientation::Known(Heading::new(d.value, source))
            }
            _ => Orientation::Unknown { rotations },
        }
    }
}

/// A photo ready for the encoder: one square per rotation searched, each one's heading (`None`: as
/// taken), the heading the lookup reports, and why one the photo carried was not used.
#[derive(Debug, Clone)]
pub struct PreparedPhoto {
    pub images: Vec<Rgb32FImage>,
    pub headings: Vec<Option<f64>>,
    pub heading: Heading,
    pub note: Option<String>,
    pub framing: Option<Arc<Framing>>,
    pub prior: Option<HeightPrior>,
}
/// Which descriptor rows belong to one query, and the heading each row was turned to (`None`: as
/// taken).
#[derive(Debug, Clone)]
struct QueryRows {
    first: usize,
    headings: Vec<Option<f64>>,
    /// The heading of a query with one row.
    heading: Heading,
    note: Option<String>,
    framing: Option<Arc<Framing>>,
    prior: Option<HeightPrior>,
}

/// Encoded query photos: their descriptors (one row per rotation searched) and each query's share of
/// the encoder's time.
#[derive(Debug, Clone)]
pub struct QueryBatch {
    pub descriptors: Descriptors,
    pub encode_ms: Vec<f64>,
    rows: Vec<QueryRows>,
}

impl QueryBatch {
    /// Encodes `photos` in batches of `batch` images, each turned as its orientation says (the
    /// rotations of one photo are adjacent, so they share an encoder batch when it is large enough).
    pub fn encode(encoder: &Encoder, photos: &[QueryPhoto], batch: usize) -> Result<QueryBatch, EncoderError> {
        let size = encoder.config.image_size as u32;
        let prepared: Vec<PreparedPhoto> = photos.iter().map(|p| p.prepare(size)).collect();
        QueryBatch::encode_prepared(encoder, &prepared, batch)
    }

    /// Prepared photos (as the server makes them) encoded in batches of `batch` images.
    pub fn encode_prepared(
        encoder: &Encoder,
        photos: &[PreparedPhoto],
        batch: usize,
    ) -> Result<QueryBatch, EncoderError> {
        let mut images = Vec::new();
        let mut rows = Vec::with_capacity(photos.len());
        for p in photos {
            rows.push(QueryRows {
                first: images.len(),
                headings: p.headings.clone(),
                heading: p.heading,
                note: p.note.clone(),
                framing: p.framing.clone(),
                prior: p.prior.clone(),
            });
            images.extend(p.images.iter().cloned());
        }
        let mut descriptors = Descriptors::empty(encoder.config.height_dim, encoder.config.place_dim());
        let mut row_ms = Vec::with_capacity(images.len());
        for chunk in images.chunks(batch.max(1)) {
            let t = Instant::now();
            descriptors.append(encoder.encode_images(chunk, chunk.len())?);
            let ms = t.elapsed().as_secs_f64() * 1e3 / chunk.len() as f64;
            row_ms.extend(std::iter::repeat_n(ms, chunk.len()));
        }
        let encode_ms = rows
            .iter()
            .map(|r| row_ms[r.first..r.first + r.headings.len()].iter().sum())
            .collect();
        Ok(QueryBatch {
            descriptors,
            encode_ms,
            rows,
        })
    }

    /// How many queries.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Each query's first row: its only one, unless it searched rotations (then rotation 0, the photo as
    /// taken).
    pub fn first_rows(&self) -> Descriptors {
        self.descriptors.select(self.rows.iter().map(|r| r.first))
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Appends another batch's queries.
    pub fn append(&mut self, other: QueryBatch) {
        let offset = self.descriptors.count();
        self.descriptors.append(other.descriptors);
        self.encode_ms.extend(other.encode_ms);
        self.rows.extend(other.rows.into_iter().map(|r| QueryRows {
            first: r.first + offset,
            ..r
        }));
    }

    /// Answers query `i` with `opts[i]`: rows with the same options are searched as one batch; a query of
    /// several rotations gets each tile at its best rotation's score and that rotation as its estimated
    /// heading; each answer carries its query's encode time.
    pub fn answer(&self, searcher: &Searcher, opts: &[LookupOptions]) -> Result<Vec<Answer>, DatabaseError> {
        assert_eq!(opts.len(), self.len(), "one set of options per query");
        let n_rows = self.descriptors.count();
        let mut row_opts = vec![LookupOptions::default(); n_rows];
        let mut priors = vec![None; n_rows];
        for (r, o) in self.rows.iter().zip(opts) {
            for k in 0..r.headings.len() {
                row_opts[r.first + k] = *o;
                priors[r.first + k] = r.prior.clone();
            }
        }
        let mut by_row: Vec<Option<Answer>> = vec![None; n_rows];
        let mut groups: Vec<LookupOptions> = Vec::new();
        for o in &row_opts {
            if !groups.contains(o) {
                groups.push(*o);
            }
        }
        for g in groups {
            let who: Vec<usize> = (0..n_rows).filter(|&i| row_opts[i] == g).collect();
            let group_priors: Vec<Option<HeightPrior>> = who.iter().map(|&i| priors[i].clone()).collect();
            let answers =
                searcher.locate_batch_with(&self.descriptors.select(who.iter().copied()), g, &group_priors)?;
            for (&i, a) in who.iter().zip(answers) {
                by_row[i] = Some(a);
            }
        }
        Ok(self
            .rows
            .iter()
            .zip(opts)
            .zip(&self.encode_ms)
            .map(|((r, o), &ms)| {
                let answers: Vec<Answer> = (0..r.headings.len())
                    .map(|k| by_row[r.first + k].take().expect("every row answered"))
                    .collect();
                let mut a = merge(answers, r, o.top);
                a.times.encode_ms = ms;
                a
            })
            .collect())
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
        let batch = batch.max(1);
        for (c, chunk) in self.rows.chunks(batch).enumerate() {
            let mut part = QueryBatch {
                descriptors: Descriptors::empty(self.descriptors.height_dim, self.descriptors.place_dim),
                encode_ms: Vec::new(),
                rows: Vec::new(),
            };
            for (j, r) in chunk.iter().enumerate() {
                let i = c * batch + j;
                part.rows.push(QueryRows {
                    first: part.descriptors.count(),
                    ..r.clone()
                });
                part.encode_ms.push(self.encode_ms[i]);
                part.descriptors
                    .append(self.descriptors.select(r.first..r.first + r.headings.len()));
            }
            out.extend(part.answer(searcher, &vec![opts; chunk.len()])?);
        }
        Ok(out)
    }
}

/// One query's answer from the answers of its rows (rotations): every tile at its best score, the
/// levels any rotation searched, the bytes all of them searched.
fn merge(mut answers: Vec<Answer>, rows: &QueryRows, top: usize) -> Answer {
    if answers.len() == 1 {
        let mut a = answers.pop().expect("one");
        a.heading = rows.heading;
        a.heading_note = rows.note.clone();
        a.framing = rows.framing.clone();
        return a;
    }
    let mut hits: Vec<(PlaceHit, usize)> = Vec::new();
    let mut out = answers[0].clone();
    out.hits.clear();
    out.levels_searched.clear();
    out.fallback = false;
    out.bytes_searched = 0;
    out.bytes_loaded = 0;
    out.times.height_ms = 0.0;
    out.times.place_ms = 0.0;
    for (k, a) in answers.into_iter().enumerate() {
        out.levels_searched.extend(a.levels_searched);
        out.fallback |= a.fallback;
        out.bytes_searched += a.bytes_searched;
        out.bytes_loaded += a.bytes_loaded;
        out.times.height_ms += a.times.height_ms;
        out.times.place_ms += a.times.place_ms;
        hits.extend(a.hits.into_iter().map(|h| (h, k)));
    }
    out.levels_searched.sort_unstable();
    out.levels_searched.dedup();
    hits.sort_by(|(x, _), (y, _)| {
        y.score
            .total_cmp(&x.score)
            .then(x.record.tile_id.cmp(&y.record.tile_id))
    });
    let mut seen = std::collections::HashSet::new();
    hits.retain(|(h, _)| seen.insert(h.record.tile_id.clone()));
    out.heading = match hits.first() {
        Some((_, k)) => Heading {
            deg: rows.headings[*k],
            source: HeadingSource::Estimated,
        },
        None => Heading::NONE,
    };
    out.hits = hits.into_iter().take(top).map(|(h, _)| h).collect();
    out.heading_note = rows.note.clone();
    out.framing = rows.framing.clone();
    out
}
