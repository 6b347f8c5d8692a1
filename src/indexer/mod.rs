//! `hevpr build` and `hevpr update`: the pipeline plan -> read -> encode -> write -> publish, streamed
//! so memory stays flat, and resumable: each finished shard is recorded in the build journal, a rerun
//! reuses the recorded shards whose checksums still hold, and the manifest is published last. An update
//! is the same pipeline started from the previous snapshot ([`update`]).

mod encode;
mod height;
pub mod index;
mod map;
mod parts;
mod update;

pub use parts::{assemble, AssembleSummary, Part, PartManifest, PART_MANIFEST};
pub use update::{update, ChangePolicy, LevelChange, UpdateSummary};

use crate::checksum::sha256_hex;
use crate::database::journal::Journal;
use crate::database::{layout, snapshots, DatabaseError, EncoderEntry, LevelEntry, Manifest, MapEntry, ShardEntry};
use crate::database::{FORMAT_VERSION, MANIFEST};
use crate::encoder::Encoder;
use crate::error::{AtPath, FileError, FileProblem};
use crate::imagery::{srs_from_epsg, GroundWindow, Mosaic};
use crate::recipe::Recipe;
use crate::shards::{self, PlaceRecord, SHARD_ROWS};
use crate::tiles::{self, LevelPlan, TilePlan, TileSpec};
use encode::{ReadJob, Timings};
use indicatif::{MultiProgress, ProgressBar};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;
use update::{OldLevel, Previous};

/// A build or update problem.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error(transparent)]
    File(#[from] FileError),
    /// The output holds a finished database of another recipe or encoder.
    #[error("{}: holds a database of another recipe or encoder (its snapshot stays valid until a new manifest replaces it)", db.display())]
    OtherDatabase { db: PathBuf },
    /// The output holds something other than a database or an interrupted build.
    #[error("{}: exists, is not empty and holds no manifest.json nor an interrupted build; choose an empty or new directory", db.display())]
    NotADatabase { db: PathBuf },
    /// A change that alters every descriptor or footprint: only a rebuild makes it.
    #[error("{}: {what}: differs from the database's, so every {affected} changes: rebuild the database instead", path.display())]
    NeedsRebuild {
        path: PathBuf,
        what: &'static str,
        affected: &'static str,
    },
    /// No tile of any level kept enough valid pixels: there is nothing to search.
    #[error("{}: no tile of any level has at least {min_valid} valid pixels ({candidates} tiles read): the imagery is nodata over the area, or its bands or area are wrong; nothing was published", recipe.display())]
    Empty {
        recipe: PathBuf,
        min_valid: f64,
        candidates: usize,
    },
    /// An update that would change the CRS or area, drop too many of a level's tiles or empty a level.
    #[error("{}: the update would {}; nothing was published (snapshot {live} stays live){}", db.display(), changes.join("; "), if *kept_shards { "; the shards it encoded are kept for a rerun that accepts it" } else { "" })]
    Refused {
        db: PathBuf,
        changes: Vec<String>,
        live: u64,
        kept_shards: bool,
    },
    #[error("opening the imagery for reading: {0}")]
    Reader(String),
    #[error(transparent)]
    Database(#[from] DatabaseError),
    #[error(transparent)]
    Tiles(#[from] crate::tiles::TilesError),
    #[error(transparent)]
    Imagery(#[from] crate::imagery::ImageryError),
    #[error(transparent)]
    Shard(#[from] shards::ShardError),
    #[error(transparent)]
    Encoder(#[from] crate::encoder::EncoderError),
}

impl BuildError {
    /// What the user can change to get past this error.
    pub fn remedy(&self) -> Option<crate::error::Remedy> {
        use crate::error::Remedy;
        match self {
            BuildError::OtherDatabase { .. } => Some(Remedy::Overwrite),
            BuildError::NeedsRebuild { .. } => Some(Remedy::Rebuild),
            BuildError::Refused { .. } => Some(Remedy::AcceptChanges),
            BuildError::Tiles(e) => e.remedy(),
            BuildError::Encoder(e) => e.remedy(),
            _ => None,
        }
    }
}

/// How to build.
#[derive(Debug, Clone)]
pub struct BuildOptions {
    /// The database directory.
    pub out: PathBuf,
    /// Build over a database of another recipe or encoder.
    pub force: bool,
    pub progress: bool,
    /// Grid tiles a level may have (see [`tiles::DEFAULT_MAX_TILES`]).
    pub max_tiles: usize,
    /// The weights file the encoder was loaded from, recorded in the manifest.
    pub weights_path: Option<PathBuf>,
    /// Build only this part of the plan, into a part folder for [`assemble`].
    pub part: Option<Part>,
}

impl BuildOptions {
    /// Options for `out` with the default limits, no progress bars and no force.
    pub fn new(out: &Path) -> BuildOptions {
        BuildOptions {
            out: out.to_path_buf(),
            force: false,
            progress: false,
            max_tiles: tiles::DEFAULT_MAX_TILES,
            weights_path: None,
            part: None,
        }
    }
}

/// What a build did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct BuildSummary {
    pub tiles_kept: usize,
    pub tiles_dropped: usize,
    pub height_samples: usize,
    pub shards_written: usize,
    pub shards_reused: usize,
    pub bytes: u64,
    pub read_s: f64,
    pub encode_s: f64,
    pub write_s: f64,
    /// Bytes of the map the snapshot lists (0 without one) and the seconds it took to write.
    pub map_bytes: u64,
    pub map_s: f64,
    pub total_s: f64,
    /// Why the snapshot's index is exact although the recipe asks for another kind.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub index_note: Option<String>,
}

/// The index a snapshot gets: the recipe's; where the recipe says exact, the kind the previous snapshot
/// was given (`hevpr index build`); its lists where the recipe leaves them to the tile count and the
/// rest agrees, so that the codebooks are reused.
fn index_spec(
    recipe: &crate::recipe::IndexSection,
    keep: Option<&crate::database::IndexEntry>,
    tiles: usize,
) -> crate::quantise::IndexSpec {
    use crate::quantise::{IndexKind, IndexSpec};
    match keep {
        Some(ix) if recipe.kind == IndexKind::Exact => IndexSpec {
            kind: ix.kind,
            bytes_per_tile: ix.bytes_per_tile,
            lists: ix.lists,
            seed: ix.seed,
        },
        Some(ix)
            if recipe.lists.is_none()
                && recipe.kind == ix.kind
                && recipe.bytes_per_tile == ix.bytes_per_tile
                && recipe.seed == ix.seed =>
        {
            IndexSpec {
                lists: ix.lists,
                ..recipe.spec(tiles)
            }
        }
        _ => recipe.spec(tiles),
    }
}

/// Builds the database of `recipe` with `encoder` into `opts.out`.
pub fn build(recipe: &Recipe, encoder: &Encoder, opts: &BuildOptions) -> Result<(Manifest, BuildSummary), BuildError> {
    let db = &opts.out;
    let recipe_sha = sha256_hex(recipe.text.as_bytes());
    let mut adopt = None;
    if let Some(part) = opts.part {
        if db.join(MANIFEST).exists() {
            return Err(BuildError::NotADatabase { db: db.clone() });
        }
        if let Some(done) = parts::finished_part(db, &recipe_sha, &encoder.key(), part) {
            let m = done.manifest;
            let summary = BuildSummary {
                tiles_kept: m.levels.iter().map(|l| l.tiles).sum(),
                tiles_dropped: m.levels.iter().map(|l| l.dropped).sum(),
                height_samples: m.height_shard().map_or(0, |e| e.rows),
                shards_reused: m.shards.len(),
                bytes: m.total_bytes(),
                ..BuildSummary::default()
            };
            return Ok((m, summary));
        }
        if db.join(PART_MANIFEST).exists() && !opts.force {
            return Err(BuildError::OtherDatabase { db: db.clone() });
        }
        database_at(db, &recipe_sha, &encoder.key(), opts.force)?;
    } else {
        adopt = database_at(db, &recipe_sha, &encoder.key(), opts.force)?;
    }
    let created = crate::staging::first_missing(db);
    let result = Pipeline::prepare(recipe, encoder, opts, adopt, None).and_then(|p| p.run(None));
    if result.is_err() && is_only_journal(db) {
        // Nothing a resume could use was made: leave no folder behind, nor the parents it needed.
        match &created {
            Some(c) => {
                let _ = std::fs::remove_dir_all(c);
            }
            None => {
                Journal::remove(db);
                let _ = layout::remove_partials(db);
            }
        }
    }
    let (m, summary, _) = result?;
    Ok((m, summary))
}

/// The database already in `db` when it is of this recipe and encoder (a rerun adopts its shards), or
/// none. A database of another recipe or encoder is refused unless `force`; a folder holding anything
/// but a database, an interrupted build or a part folder is refused.
fn database_at(db: &Path, recipe_sha: &str, encoder_key: &str, force: bool) -> Result<Option<Manifest>, BuildError> {
    if db.join(MANIFEST).exists() {
        let old = Manifest::load(db)?;
        let same = old.recipe_sha256 == recipe_sha && old.encoder.key() == encoder_key;
        if !force && !same {
            return Err(BuildError::OtherDatabase { db: db.to_path_buf() });
        }
        return Ok(same.then_some(old));
    }
    let resumable = db.join(PART_MANIFEST).exists() || layout::is_resumable(db);
    if db.exists() && !resumable && std::fs::read_dir(db).at(db)?.next().is_some() {
        return Err(BuildError::NotADatabase { db: db.to_path_buf() });
    }
    Ok(None)
}

/// Whether a folder this run created holds nothing but an empty journal.
fn is_only_journal(db: &Path) -> bool {
    layout::shard_dirs(db).iter().all(|d| !d.exists())
        && std::fs::read_dir(db).is_ok_and(|e| {
            e.filter_map(|e| e.ok()).all(|e| {
                e.file_name() == layout::JOURNAL_DIR || crate::staging::is_partial(&e.file_name().to_string_lossy())
            })
        })
}

/// Counts of a run that only an update reports.
#[derive(Default)]
pub(crate) struct RunCounts {
    pub encoded: usize,
    pub reused: usize,
    pub height_changed: usize,
    /// Tiles kept, changed, added and removed per level, against the previous snapshot.
    pub levels: Vec<LevelChange>,
}

/// The progress bars of a run.
struct Bars {
    multi: MultiProgress,
    levels: ProgressBar,
    tiles: ProgressBar,
}

impl Bars {
    fn new(show: bool, levels: usize, tiles: usize) -> Bars {
        let multi = MultiProgress::new();
        if !show {
            multi.set_draw_target(indicatif::ProgressDrawTarget::hidden());
        }
        let style = |bar: &ProgressBar, what: &str| bar.set_style(crate::progress::style(what));
        let l = multi.add(ProgressBar::new(levels as u64 + 1));
        style(&l, "levels");
        let t = multi.add(ProgressBar::new(tiles as u64));
        style(&t, "tiles ");
        Bars {
            multi,
            levels: l,
            tiles: t,
        }
    }
}

/// One run of the pipeline: the plan, the journal and what every stage adds up.
struct Pipeline<'a> {
    recipe: &'a Recipe,
    encoder: &'a Encoder,
    opts: &'a BuildOptions,
    db: &'a Path,
    mosaic: Mosaic,
    plan: TilePlan,
    /// The plan's encoding units (every level's candidate tiles, then its height windows) this run does.
    units: parts::Units,
    projjson: String,
    identity_json: String,
    journal: Journal,
    summary: BuildSummary,
    timings: Timings,
    start: Instant,
    /// The index of the snapshot this run follows (a rerun's or an update's), kept where it still fits.
    keep_index: Option<crate::database::IndexEntry>,
}

impl<'a> Pipeline<'a> {
    /// The plan stage: opens the imagery, plans every level (refusing sizes over the limits before
    /// anything is allocated), checks an update's CRS and area against the previous snapshot, resolves
    /// the stretches, and opens the journal (recorded before any shard is written, so an interrupted
    /// first build is recognised as resumable).
    fn prepare(
        recipe: &'a Recipe,
        encoder: &'a Encoder,
        opts: &'a BuildOptions,
        adopt: Option<Manifest>,
        previous: Option<&Previous>,
    ) -> Result<Pipeline<'a>, BuildError> {
        let start = Instant::now();
        let db = opts.out.as_path();
        let mut mosaic = Mosaic::open(recipe)?;
        let plan = tiles::plan(recipe, &mosaic, opts.max_tiles)?;
        if let Some(p) = previous {
            p.accept_area(mosaic.epsg, &plan.area.rect)?;
        }
        mosaic.resolve_stretches()?;
        let units = parts::Units::of(recipe, &mosaic, &plan, opts.part);
        let projjson = srs_from_epsg(mosaic.epsg)
            .and_then(|s| s.to_projjson())
            .map_err(|e| BuildError::file(&recipe.path, format!("area.crs: {e}")))?;
        std::fs::create_dir_all(db).map_err(|e| BuildError::file(db, format!("cannot create: {e}")))?;
        layout::remove_partials(db)?;
        let recipe_sha = sha256_hex(recipe.text.as_bytes());
        let mut journal = Journal::load(db, &recipe_sha, &encoder.key());
        if let Some(m) = &adopt {
            journal.adopt(m);
        }
        journal.store(db)?;
        let keep_index = adopt
            .as_ref()
            .and_then(|m| m.index.clone())
            .or_else(|| previous.and_then(|p| p.index().cloned()));
        Ok(Pipeline {
            recipe,
            encoder,
            opts,
            db,
            mosaic,
            plan,
            units,
            projjson,
            identity_json: serde_json::to_string(&encoder.identity).expect("identity serialises"),
            journal,
            summary: BuildSummary::default(),
            timings: Timings::default(),
            start,
            keep_index,
        })
    }

    fn read_job(&self) -> ReadJob<'_> {
        ReadJob {
            mosaic: &self.mosaic,
            encoder: self.encoder,
            px: self.recipe.tiles.input_px as usize,
            batch: self.recipe.encoder.batch_size,
            min_valid: self.recipe.tiles.min_valid_fraction,
        }
    }

    /// The read and encode stages of some windows, counted in this run's timings.
    fn read_and_encode(
        &mut self,
        windows: &[GroundWindow],
        reuse: encode::ReuseFn,
        bar: &ProgressBar,
    ) -> Result<Vec<encode::Encoded>, BuildError> {
        let mut timings = std::mem::take(&mut self.timings);
        let encoded = self.read_job().run(windows, reuse, bar, &mut timings);
        self.timings = timings;
        encoded
    }

    /// Every stage after the plan: each level's place shards, the height database, then the manifest.
    /// `previous` is the snapshot an update keeps unchanged descriptors and shards from.
    fn run(mut self, previous: Option<&Previous>) -> Result<(Manifest, BuildSummary, RunCounts), BuildError> {
        let min_valid = self.recipe.tiles.min_valid_fraction;
        let candidates: usize = self.plan.levels.iter().map(|l| l.candidates(min_valid).count()).sum();
        let bars = Bars::new(self.opts.progress, self.plan.levels.len(), candidates);
        let mut shard_entries = Vec::new();
        let mut level_entries = Vec::new();
        let plan = std::mem::take(&mut self.plan.levels);
        for lp in &plan {
            bars.levels.set_message(format!("level {:.0} m", lp.level.centre_m.0));
            let old = match previous {
                Some(p) => p.level(lp.level.centre_m.0)?,
                None => OldLevel::default(),
            };
            let (entry, shards) = self.place_level(lp, &old, &bars.tiles)?;
            level_entries.push(entry);
            shard_entries.extend(shards);
            bars.levels.inc(1);
        }
        self.plan.levels = plan;
        if self.summary.tiles_kept == 0 && self.opts.part.is_none() {
            return Err(BuildError::Empty {
                recipe: self.recipe.path.clone(),
                min_valid,
                candidates,
            });
        }
        bars.levels.set_message("height database");
        let (height_entry, height_changed) = self.height_database(previous)?;
        bars.levels.inc(1);
        bars.multi.clear().ok();
        self.summary.height_samples = height_entry.as_ref().map_or(0, |e| e.rows);
        let mut all: Vec<ShardEntry> = height_entry.into_iter().collect();
        all.extend(shard_entries);
        let map = self.map_stage()?;
        self.publish(level_entries, all, map, height_changed, previous)
    }

    /// The read, encode and write stages of one level: its candidate tiles in chunks of a shard each.
    fn place_level(
        &mut self,
        lp: &LevelPlan,
        old: &OldLevel,
        bar: &ProgressBar,
    ) -> Result<(LevelEntry, Vec<ShardEntry>), BuildError> {
        let min_valid = self.recipe.tiles.min_valid_fraction;
        let candidates: Vec<&TileSpec> = lp.candidates(min_valid).collect();
        let (mut kept, mut dropped) = (0, self.units.footprint_drops(lp));
        let centres: Vec<_> = candidates.iter().map(|t| t.window.centre()).collect();
        let lonlat = self.mosaic.to_lonlat(&centres)?;
        let mut entries = Vec::new();
        for (chunk_no, whole) in candidates.chunks(SHARD_ROWS).enumerate() {
            let Some(first) = self
                .units
                .place_range(lp.level.index, chunk_no * SHARD_ROWS, whole.len())
            else {
                continue;
            };
            let chunk = &whole[first.clone()];
            let base = chunk_no * SHARD_ROWS + first.start;
            let key = Journal::place_key(lp.level.index, chunk_no);
            if let Some(entry) = self.journal.reusable(self.db, &key) {
                bar.inc(chunk.len() as u64);
                kept += entry.rows;
                dropped += chunk.len() - entry.rows;
                self.summary.shards_reused += 1;
                entries.push(entry);
                continue;
            }
            let windows: Vec<GroundWindow> = chunk.iter().map(|t| t.window).collect();
            let reuse = |i: usize, fp: &str| {
                let (r, d) = old.tiles.get(&chunk[i].id)?;
                (r.source_fingerprint == fp).then(|| (Vec::new(), d.clone()))
            };
            let encoded = self.read_and_encode(&windows, &reuse, bar)?;
            let place_dim = self.encoder.config.place_dim();
            let mut rows = Vec::with_capacity(encoded.len());
            let mut desc = Vec::with_capacity(encoded.len() * place_dim);
            for e in &encoded {
                let t = chunk[e.index];
                let (x, y) = t.window.centre();
                let (lon, lat) = lonlat[base + e.index];
                let (source, source_date) = e.provenance.names_and_dates(&self.mosaic);
                rows.push(PlaceRecord {
                    tile_id: t.id.clone(),
                    level: lp.level.index as u32,
                    height_m: lp.level.centre_m.0,
                    footprint_m: lp.level.footprint_m.0,
                    x: x.0,
                    y: y.0,
                    lon: lon.0,
                    lat: lat.0,
                    source,
                    source_date,
                    source_fingerprint: e.provenance.fingerprint.clone(),
                });
                desc.extend_from_slice(&e.place);
            }
            dropped += chunk.len() - rows.len();
            kept += rows.len();
            if rows.is_empty() {
                continue;
            }
            let entry = match old.chunks.get(&chunk_no) {
                Some((entry, old_rows)) if *old_rows == rows => {
                    self.summary.shards_reused += 1;
                    entry.clone()
                }
                _ => self.write_place(lp, chunk_no, &rows, &desc)?,
            };
            self.journal.record(self.db, key, entry.clone())?;
            entries.push(entry);
        }
        self.summary.tiles_kept += kept;
        self.summary.tiles_dropped += dropped;
        let level = LevelEntry {
            index: lp.level.index,
            centre_m: lp.level.centre_m.0,
            min_m: lp.level.min_m.0,
            max_m: lp.level.max_m.0,
            footprint_m: lp.level.footprint_m.0,
            tiles: kept,
            dropped,
        };
        Ok((level, entries))
    }

    /// The write stage of one place shard.
    fn write_place(
        &mut self,
        lp: &LevelPlan,
        chunk_no: usize,
        rows: &[PlaceRecord],
        desc: &[f32],
    ) -> Result<ShardEntry, BuildError> {
        let w = Instant::now();
        let dims = self.encoder.config.place_dim();
        let dir_rel = layout::place_dir(lp.level.label());
        let kv = shards::shard_metadata("place", &self.identity_json, self.mosaic.epsg.0, dims);
        let info = shards::write_place_shard(
            &self.db.join(&dir_rel),
            &layout::place_stem(chunk_no),
            rows,
            shards::DescriptorColumn {
                values: desc,
                dims,
                dtype: self.recipe.encoder.dtype,
            },
            kv,
            &self.projjson,
        )?;
        self.timings.write += w.elapsed();
        self.summary.shards_written += 1;
        Ok(ShardEntry::written(Some(lp.level.index), &dir_rel, info))
    }

    /// The publish stage: an update's changes are checked against its policy, then the manifest joins
    /// the history and becomes live; the journal goes.
    /// The map stage: the plan's map, written by a single build and by a partitioned build's first part.
    fn map_stage(&mut self) -> Result<Option<MapEntry>, BuildError> {
        let Some(grid) = self.plan.map else {
            return Ok(None);
        };
        if self.opts.part.is_some_and(|p| p.index != 1) {
            return Ok(None);
        }
        let start = Instant::now();
        let entry = map::write(self.db, &self.mosaic, &grid)?;
        self.summary.map_bytes = entry.bytes;
        self.summary.map_s = start.elapsed().as_secs_f64();
        Ok(Some(entry))
    }

    fn publish(
        mut self,
        levels: Vec<LevelEntry>,
        shards: Vec<ShardEntry>,
        map: Option<MapEntry>,
        height_changed: usize,
        previous: Option<&Previous>,
    ) -> Result<(Manifest, BuildSummary, RunCounts), BuildError> {
        let cfg = &self.encoder.config;
        let shards = shards
            .into_iter()
            .map(|e| layout::to_current_layout(self.db, e))
            .collect::<Result<Vec<_>, _>>()?;
        let absolute = |p: &Path| std::path::absolute(p).ok().map(|p| p.display().to_string());
        let mut manifest = Manifest {
            format_version: FORMAT_VERSION,
            snapshot: 0,
            created_by: format!("hevpr {}", env!("CARGO_PKG_VERSION")),
            area: self.recipe.area.name.clone(),
            epsg: self.mosaic.epsg.0,
            recipe_sha256: sha256_hex(self.recipe.text.as_bytes()),
            recipe: self.recipe.text.clone(),
            recipe_path: absolute(&self.recipe.path),
            weights_path: self.opts.weights_path.as_deref().and_then(absolute),
            area_bounds_m: Some({
                let r = &self.plan.area.rect;
                [r.min().x, r.min().y, r.max().x, r.max().y]
            }),
            camera: self.recipe.camera(),
            levels,
            encoder: EncoderEntry {
                architecture: cfg.architecture.clone(),
                weights_sha256: self.encoder.identity.weights_sha256.clone(),
                source: self.encoder.identity.source.clone(),
                height_dims: cfg.height_dim,
                place_dims: cfg.place_dim(),
                dtype: self.recipe.encoder.dtype,
                precision: self.encoder.precision,
            },
            shards,
            map,
            self_check: None,
            index: None,
        };
        let level_changes = match previous {
            Some(p) => p.accept_levels(&manifest)?,
            None => Vec::new(),
        };
        match self.opts.part {
            Some(part) => parts::publish_part(
                self.db,
                part,
                &self.units,
                &manifest,
                &self.identity_json,
                &self.projjson,
            )?,
            None => {
                let spec = index_spec(&self.recipe.index, self.keep_index.as_ref(), manifest.tiles());
                let index::IndexMade { entry, note, .. } =
                    index::index_for(self.db, &manifest, spec, self.keep_index.as_ref())?;
                manifest.index = entry;
                self.summary.index_note = note;
                snapshots::number_and_keep_check(self.db, &mut manifest);
                snapshots::publish(self.db, &manifest)?;
            }
        }
        Journal::remove(self.db);
        let t = &self.timings;
        let mut summary = self.summary;
        summary.bytes = manifest.total_bytes();
        summary.read_s = t.read.as_secs_f64();
        summary.encode_s = t.encode.as_secs_f64();
        summary.write_s = t.write.as_secs_f64();
        summary.total_s = self.start.elapsed().as_secs_f64();
        let counts = RunCounts {
            encoded: t.encoded,
            reused: t.reused,
            height_changed,
            levels: level_changes,
        };
        Ok((manifest, summary, counts))
    }
}
