//! `hevpr build`: plan -> tile reads -> encoder -> shards -> manifest, streamed through bounded queues
//! so memory stays flat, and resumable: each finished shard is recorded in `DB/.build/journal.json`, a
//! rerun reuses the recorded shards whose checksums still hold, and the manifest is replaced last.

use super::{
    db_err, sha256_hex, snapshots, DatabaseError, EncoderEntry, LevelEntry, Manifest, ShardEntry, ShardKind,
    FORMAT_VERSION, MANIFEST,
};
use crate::encoder::Encoder;
use crate::imagery::{srs_from_epsg, GroundWindow, Mosaic, TilePixels, TileReader};
use crate::recipe::Recipe;
use crate::shards::{self, HeightRecord, PlaceRecord, ShardInfo, SHARD_ROWS};
use crate::tiles::{self, LevelPlan, TileSpec};
use crate::units::Metres;
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::mpsc::sync_channel;
use std::time::{Duration, Instant};

/// How to build.
#[derive(Debug, Clone)]
pub struct BuildOptions {
    /// The database directory.
    pub out: PathBuf,
    /// Build over a database of another recipe or encoder.
    pub force: bool,
    pub progress: bool,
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
    pub total_s: f64,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct Journal {
    recipe_sha256: String,
    weights_sha256: String,
    /// Finished shards by key (`place/<level>/<chunk>`, `height`).
    done: BTreeMap<String, ShardEntry>,
}

const JOURNAL_DIR: &str = ".build";
const JOURNAL: &str = "journal.json";

impl Journal {
    fn load(db: &Path, recipe_sha: &str, weights_sha: &str) -> Journal {
        let fresh = Journal {
            recipe_sha256: recipe_sha.into(),
            weights_sha256: weights_sha.into(),
            done: BTreeMap::new(),
        };
        let Ok(text) = std::fs::read_to_string(db.join(JOURNAL_DIR).join(JOURNAL)) else {
            return fresh;
        };
        match serde_json::from_str::<Journal>(&text) {
            Ok(j) if j.recipe_sha256 == recipe_sha && j.weights_sha256 == weights_sha => j,
            _ => fresh,
        }
    }

    fn store(&self, db: &Path) -> Result<(), DatabaseError> {
        let dir = db.join(JOURNAL_DIR);
        std::fs::create_dir_all(&dir).map_err(|e| db_err(&dir, e))?;
        let tmp = dir.join(format!("{JOURNAL}.tmp"));
        std::fs::write(&tmp, serde_json::to_vec(self).expect("journal serialises")).map_err(|e| db_err(&tmp, e))?;
        std::fs::rename(&tmp, dir.join(JOURNAL)).map_err(|e| db_err(&dir, e))
    }

    /// A recorded shard whose file still has its checksum.
    fn reusable(&self, db: &Path, key: &str) -> Option<ShardEntry> {
        let entry = self.done.get(key)?;
        let bytes = std::fs::read(db.join(&entry.path)).ok()?;
        (sha256_hex(&bytes) == entry.sha256).then(|| entry.clone())
    }

    /// Adds the shards of a finished snapshot of the same recipe and encoder, so a rerun reuses them.
    fn adopt(&mut self, m: &Manifest) {
        for e in &m.shards {
            let key = match (e.kind, e.level) {
                (ShardKind::Height, _) => "height".to_string(),
                (ShardKind::Place, Some(level)) => {
                    let name = e.path.rsplit('/').next().unwrap_or("");
                    let Some(chunk) = name
                        .strip_prefix("part-")
                        .and_then(|n| n.split('-').next())
                        .and_then(|n| n.parse::<usize>().ok())
                    else {
                        continue;
                    };
                    format!("place/{level}/{chunk}")
                }
                (ShardKind::Place, None) => continue,
            };
            self.done.entry(key).or_insert_with(|| e.clone());
        }
    }
}

#[derive(Default)]
struct Timings {
    read: Duration,
    encode: Duration,
    write: Duration,
    /// Windows encoded, and windows whose descriptors were kept.
    encoded: usize,
    reused: usize,
}

/// Tiles read in parallel (one reader per worker) for one encoder batch.
fn read_batch(mosaic: &Mosaic, windows: &[GroundWindow], px: usize) -> Result<Vec<TilePixels>, DatabaseError> {
    windows
        .par_iter()
        .map_init(
            || mosaic.reader(),
            |reader: &mut Result<TileReader, _>, w| {
                let r = reader.as_mut().map_err(|e| db_err(Path::new("(imagery)"), e))?;
                Ok(r.read(w, px)?)
            },
        )
        .collect()
}

/// What is kept of a tile's pixels once encoded: their hash and the sources that gave them.
struct Provenance {
    fingerprint: String,
    sources: Vec<usize>,
}

/// One valid window: its index in the input, its provenance, its height and place descriptors.
type Encoded = (usize, Provenance, Vec<f32>, Vec<f32>);

/// Descriptors kept from the previous snapshot: (window index, pixel fingerprint) -> (height, place).
type ReuseFn<'a> = &'a dyn Fn(usize, &str) -> Option<(Vec<f32>, Vec<f32>)>;

/// How windows are read and encoded.
struct ReadJob<'a> {
    mosaic: &'a Mosaic,
    encoder: &'a Encoder,
    px: usize,
    batch: usize,
    min_valid: f64,
}

/// Reads `windows` and encodes the valid ones whose descriptors `reuse` does not give: a reader thread
/// feeds batches through a bounded queue while this thread encodes. Returns (index into `windows`,
/// provenance, height descriptor, place descriptor).
fn read_and_encode(
    job: &ReadJob,
    windows: &[GroundWindow],
    reuse: ReuseFn,
    bar: &ProgressBar,
    t: &mut Timings,
) -> Result<Vec<Encoded>, DatabaseError> {
    let ReadJob {
        mosaic,
        encoder,
        px,
        batch,
        min_valid,
    } = *job;
    let (tx, rx) = sync_channel::<Result<(usize, Vec<TilePixels>, Duration), DatabaseError>>(2);
    let mut out = Vec::new();
    std::thread::scope(|s| {
        // The sender moves into the reader so the queue closes when it is done.
        s.spawn(move || {
            for (i, chunk) in windows.chunks(batch).enumerate() {
                let start = Instant::now();
                let r = read_batch(mosaic, chunk, px).map(|p| (i * batch, p, start.elapsed()));
                let failed = r.is_err();
                if tx.send(r).is_err() || failed {
                    return;
                }
            }
        });
        for msg in rx {
            let (first, pixels, read) = msg?;
            t.read += read;
            bar.inc(pixels.len() as u64);
            let valid: Vec<(usize, TilePixels)> = pixels
                .into_iter()
                .enumerate()
                .filter(|(_, p)| p.valid_fraction >= min_valid)
                .map(|(j, p)| (first + j, p))
                .collect();
            let mut fresh = Vec::new();
            for (i, p) in valid {
                let fp = fingerprint(&p);
                match reuse(i, &fp) {
                    Some((h, pl)) => {
                        t.reused += 1;
                        out.push((
                            i,
                            Provenance {
                                fingerprint: fp,
                                sources: p.sources,
                            },
                            h,
                            pl,
                        ));
                    }
                    None => fresh.push((i, p)),
                }
            }
            if fresh.is_empty() {
                continue;
            }
            let start = Instant::now();
            let images: Vec<_> = fresh.iter().map(|(_, p)| p.to_rgb32f()).collect();
            let d = encoder.encode_images(&images, batch)?;
            t.encode += start.elapsed();
            t.encoded += fresh.len();
            for (k, (i, p)) in fresh.into_iter().enumerate() {
                let h = d.height[k * d.height_dim..(k + 1) * d.height_dim].to_vec();
                let pl = d.place[k * d.place_dim..(k + 1) * d.place_dim].to_vec();
                out.push((
                    i,
                    Provenance {
                        fingerprint: fingerprint(&p),
                        sources: p.sources,
                    },
                    h,
                    pl,
                ));
            }
        }
        Ok::<(), DatabaseError>(())
    })?;
    out.sort_by_key(|e| e.0);
    Ok(out)
}

fn fingerprint(p: &TilePixels) -> String {
    sha256_hex(&p.rgb)[..32].to_string()
}

fn names_and_dates(mosaic: &Mosaic, p: &Provenance) -> (String, Option<String>) {
    let names = p
        .sources
        .iter()
        .map(|&i| mosaic.sources[i].name.as_str())
        .collect::<Vec<_>>()
        .join(";");
    let dates: Vec<&str> = p
        .sources
        .iter()
        .filter_map(|&i| mosaic.sources[i].date.as_deref())
        .collect();
    (names, (!dates.is_empty()).then(|| dates.join(";")))
}

/// Random windows of one level's footprint inside the mission area, kept when valid enough.
fn height_windows(recipe: &Recipe, mosaic: &Mosaic, lp: &LevelPlan, area: &tiles::MissionArea) -> Vec<GroundWindow> {
    let side = lp.level.footprint_m.0;
    let r = area.rect;
    let seed = recipe.height_database.seed ^ ((lp.level.index as u64 + 1) * 0x9E37_79B9_7F4A_7C15);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let want = recipe.height_database.samples_per_level as usize;
    let mut out = Vec::new();
    let span = |lo: f64, hi: f64| {
        if hi - lo > side {
            (lo, hi - side)
        } else {
            ((lo + hi - side) / 2.0, (lo + hi - side) / 2.0)
        }
    };
    let (x0, x1) = span(r.min().x, r.max().x);
    let (y0, y1) = span(r.min().y, r.max().y);
    for _ in 0..want * 20 {
        if out.len() == want {
            break;
        }
        let x = if x1 > x0 { rng.random_range(x0..x1) } else { x0 };
        let y = if y1 > y0 { rng.random_range(y0..y1) } else { y0 };
        let w = GroundWindow {
            min_x: Metres(x),
            max_y: Metres(y + side),
            side: lp.level.footprint_m,
            epsg: mosaic.epsg,
        };
        if mosaic.footprint_fraction(&w) >= recipe.tiles.min_valid_fraction {
            out.push(w);
        }
    }
    out
}

/// Removes the temporary files an interrupted build left (`.<name>.tmp-<pid>`): never listed anywhere.
fn remove_temporaries(db: &Path) -> Result<(), DatabaseError> {
    let mut dirs = vec![db.to_path_buf(), db.join("height")];
    if let Ok(levels) = std::fs::read_dir(db.join("place")) {
        dirs.extend(levels.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_dir()));
    }
    for dir in dirs {
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        for e in entries.filter_map(|e| e.ok()) {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') && name.contains(".tmp-") {
                std::fs::remove_file(e.path()).map_err(|err| db_err(&e.path(), err))?;
            }
        }
    }
    Ok(())
}

/// The snapshot an update starts from: its rows and descriptors, loaded a level at a time.
struct Previous<'a> {
    db: &'a Path,
    manifest: Manifest,
}

/// One level of the previous snapshot.
#[derive(Default)]
struct OldLevel {
    /// By tile id: the row and its place descriptor.
    tiles: HashMap<String, (PlaceRecord, Vec<f32>)>,
    /// By chunk number: the shard and its rows, to keep a shard whose rows are unchanged.
    chunks: HashMap<usize, (ShardEntry, Vec<PlaceRecord>)>,
}

/// The chunk number in a place shard's file name (`part-<chunk>-<sha>.parquet`).
fn chunk_of(path: &str) -> Option<usize> {
    path.rsplit('/')
        .next()?
        .strip_prefix("part-")?
        .split('-')
        .next()?
        .parse()
        .ok()
}

impl Previous<'_> {
    /// The previous snapshot's level with this centre height, if it had one.
    fn level(&self, centre_m: f64) -> Result<OldLevel, DatabaseError> {
        let mut out = OldLevel::default();
        let Some(old) = self.manifest.levels.iter().find(|l| l.centre_m == centre_m) else {
            return Ok(out);
        };
        for e in self
            .manifest
            .shards
            .iter()
            .filter(|e| e.kind == ShardKind::Place && e.level == Some(old.index))
        {
            let path = self.db.join(&e.path);
            let rows = shards::read_place_rows(&path)?;
            let desc = shards::read_descriptors(&path)?;
            for (i, r) in rows.iter().enumerate() {
                out.tiles.insert(r.tile_id.clone(), (r.clone(), desc.row_f32(i)));
            }
            if let Some(c) = chunk_of(&e.path) {
                out.chunks.insert(c, (e.clone(), rows));
            }
        }
        Ok(out)
    }

    /// The height database: its shard, rows, and by sample centre the fingerprint and descriptor.
    #[allow(clippy::type_complexity)]
    fn height(
        &self,
    ) -> Result<
        Option<(
            ShardEntry,
            Vec<HeightRecord>,
            HashMap<(u32, u64, u64), (String, Vec<f32>)>,
        )>,
        DatabaseError,
    > {
        let Some(e) = self.manifest.shards.iter().find(|e| e.kind == ShardKind::Height) else {
            return Ok(None);
        };
        let path = self.db.join(&e.path);
        let rows = shards::read_height_rows(&path)?;
        let desc = shards::read_descriptors(&path)?;
        let by_centre = rows
            .iter()
            .enumerate()
            .map(|(i, r)| {
                (
                    (r.level, r.x.to_bits(), r.y.to_bits()),
                    (r.source_fingerprint.clone(), desc.row_f32(i)),
                )
            })
            .collect();
        Ok(Some((e.clone(), rows, by_centre)))
    }
}

/// What an update changed in one level, comparing the tiles of the two snapshots.
#[derive(Debug, Clone, Default, Serialize, PartialEq, Eq)]
pub struct LevelChange {
    pub centre_m: u32,
    /// Same tile, same pixels: the descriptor is kept.
    pub kept: usize,
    /// Same tile, changed pixels.
    pub changed: usize,
    pub added: usize,
    pub removed: usize,
}

/// What `update` did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct UpdateSummary {
    pub from_snapshot: u64,
    pub to_snapshot: u64,
    pub levels: Vec<LevelChange>,
    /// Tiles and height samples encoded in this run, and those whose descriptors were kept.
    pub encoded: usize,
    pub reused: usize,
    pub height_samples_changed: usize,
    pub shards_written: usize,
    pub shards_kept: usize,
    pub bytes_written: u64,
    pub total_s: f64,
}

fn level_changes(old: &Manifest, new: &Manifest, db: &Path) -> Result<Vec<LevelChange>, DatabaseError> {
    let rows = |m: &Manifest, index: usize| -> Result<HashMap<String, String>, DatabaseError> {
        let mut out = HashMap::new();
        for e in m
            .shards
            .iter()
            .filter(|e| e.kind == ShardKind::Place && e.level == Some(index))
        {
            for r in shards::read_place_rows(&db.join(&e.path))? {
                out.insert(r.tile_id, r.source_fingerprint);
            }
        }
        Ok(out)
    };
    let mut centres: Vec<f64> = old.levels.iter().chain(&new.levels).map(|l| l.centre_m).collect();
    centres.sort_by(f64::total_cmp);
    centres.dedup();
    let mut out = Vec::new();
    for c in centres {
        let get = |m: &Manifest| match m.levels.iter().find(|l| l.centre_m == c) {
            Some(l) => rows(m, l.index),
            None => Ok(HashMap::new()),
        };
        let (a, b) = (get(old)?, get(new)?);
        let mut ch = LevelChange {
            centre_m: c.round() as u32,
            ..LevelChange::default()
        };
        for (id, fp) in &b {
            match a.get(id) {
                Some(f) if f == fp => ch.kept += 1,
                Some(_) => ch.changed += 1,
                None => ch.added += 1,
            }
        }
        ch.removed = a.keys().filter(|id| !b.contains_key(*id)).count();
        out.push(ch);
    }
    Ok(out)
}

fn style(bar: &ProgressBar, what: &str) {
    let t =
        format!("{{spinner}} {what} {{bar:40}} {{pos}}/{{len}} [{{elapsed_precise}}] {{per_sec}} ETA {{eta}} {{msg}}");
    bar.set_style(ProgressStyle::with_template(&t).expect("valid template"));
}

/// Builds the database of `recipe` with `encoder` into `opts.out`.
pub fn build(
    recipe: &Recipe,
    encoder: &Encoder,
    opts: &BuildOptions,
) -> Result<(Manifest, BuildSummary), DatabaseError> {
    let db = &opts.out;
    let recipe_sha = sha256_hex(recipe.text.as_bytes());
    let weights_sha = &encoder.identity.weights_sha256;
    let mut adopt = None;
    if db.join(MANIFEST).exists() {
        let old = Manifest::load(db)?;
        let same = old.recipe_sha256 == recipe_sha && old.encoder.weights_sha256 == *weights_sha;
        if !opts.force && !same {
            return Err(db_err(
                db,
                "holds a database of another recipe or encoder; pass --force to build over it (its snapshot stays valid until the new manifest replaces it)",
            ));
        }
        if same {
            adopt = Some(old);
        }
    } else if db.exists()
        && !db.join(JOURNAL_DIR).join(JOURNAL).exists()
        && std::fs::read_dir(db).map_err(|e| db_err(db, e))?.next().is_some()
    {
        return Err(db_err(
            db,
            "exists, is not empty and holds no manifest.json; choose an empty or new directory",
        ));
    }
    let (m, summary, _) = run(recipe, encoder, opts, adopt, None)?;
    Ok((m, summary))
}

/// Brings the database in `opts.out` up to `recipe` (edited imagery, areas or dates) with the encoder it
/// was built with: every tile is read again, and only tiles and height samples whose pixels changed, or
/// that are new, are encoded; shards whose rows are unchanged are kept; the result is published as a new
/// snapshot. A changed encoder or camera changes every descriptor, so it is refused: rebuild instead.
pub fn update(
    recipe: &Recipe,
    encoder: &Encoder,
    opts: &BuildOptions,
) -> Result<(Manifest, UpdateSummary), DatabaseError> {
    let start = Instant::now();
    let db = &opts.out;
    let old = Manifest::load(db)?;
    if old.encoder.weights_sha256 != encoder.identity.weights_sha256 {
        return Err(db_err(
            &db.join(MANIFEST),
            format!(
                "was built with encoder {}, not {}: every descriptor changes, so rebuild with hevpr build --force",
                old.encoder.weights_sha256, encoder.identity.weights_sha256
            ),
        ));
    }
    if old.camera != recipe.camera() {
        return Err(db_err(
            &recipe.path,
            "camera: differs from the database's: every footprint changes, so rebuild with hevpr build --force",
        ));
    }
    if old.encoder.dtype != recipe.encoder.dtype {
        return Err(db_err(
            &recipe.path,
            "encoder.dtype: differs from the database's: rebuild with hevpr build --force",
        ));
    }
    let previous = Previous {
        db,
        manifest: old.clone(),
    };
    let (m, _, t) = run(recipe, encoder, opts, None, Some(&previous))?;
    let written: Vec<&ShardEntry> = m.shards.iter().filter(|s| !old.shards.contains(s)).collect();
    let summary = UpdateSummary {
        from_snapshot: old.snapshot,
        to_snapshot: m.snapshot,
        levels: level_changes(&old, &m, db)?,
        encoded: t.encoded,
        reused: t.reused,
        height_samples_changed: t.height_changed,
        shards_written: written.len(),
        shards_kept: m.shards.len() - written.len(),
        bytes_written: written.iter().map(|s| s.bytes).sum(),
        total_s: start.elapsed().as_secs_f64(),
    };
    Ok((m, summary))
}

/// Counts of a run that only an update reports.
#[derive(Default)]
struct RunCounts {
    encoded: usize,
    reused: usize,
    height_changed: usize,
}

/// The pipeline shared by build and update: `adopt` is a finished snapshot of the same recipe whose shards
/// a rerun reuses; `previous` is the snapshot an update keeps unchanged descriptors and shards from.
fn run(
    recipe: &Recipe,
    encoder: &Encoder,
    opts: &BuildOptions,
    adopt: Option<Manifest>,
    previous: Option<&Previous>,
) -> Result<(Manifest, BuildSummary, RunCounts), DatabaseError> {
    let start = Instant::now();
    let db = &opts.out;
    let recipe_sha = sha256_hex(recipe.text.as_bytes());
    let weights_sha = encoder.identity.weights_sha256.clone();
    std::fs::create_dir_all(db).map_err(|e| db_err(db, e))?;
    let probe = db.join(format!(".write-test-{}", std::process::id()));
    std::fs::write(&probe, b"").map_err(|e| db_err(db, format!("cannot write here: {e}")))?;
    let _ = std::fs::remove_file(&probe);

    let mut mosaic = Mosaic::open(recipe)?;
    let plan = tiles::plan(recipe, &mosaic)?;
    mosaic.resolve_stretches()?;
    let mosaic = &mosaic;
    let projjson = srs_from_epsg(mosaic.epsg)
        .and_then(|s| s.to_projjson())
        .map_err(|e| db_err(db, e))?;
    let cfg = &encoder.config;
    let dtype = recipe.encoder.dtype;
    let identity_json = serde_json::to_string(&encoder.identity).expect("identity serialises");
    let px = recipe.tiles.input_px as usize;
    let batch = recipe.encoder.batch_size;
    let min_valid = recipe.tiles.min_valid_fraction;

    remove_temporaries(db)?;
    let mut journal = Journal::load(db, &recipe_sha, &weights_sha);
    if let Some(m) = &adopt {
        journal.adopt(m);
    }
    let job = ReadJob {
        mosaic,
        encoder,
        px,
        batch,
        min_valid,
    };
    // Recorded before any shard is written, so an interrupted first build is recognised as resumable.
    journal.store(db)?;
    let mut summary = BuildSummary::default();
    let mut timings = Timings::default();
    let multi = MultiProgress::new();
    if !opts.progress {
        multi.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let levels_bar = multi.add(ProgressBar::new(plan.levels.len() as u64 + 1));
    style(&levels_bar, "levels");
    let total: usize = plan.levels.iter().map(|l| l.candidates(min_valid).count()).sum();
    let tiles_bar = multi.add(ProgressBar::new(total as u64));
    style(&tiles_bar, "tiles ");

    let mut shard_entries = Vec::new();
    let mut level_entries = Vec::new();
    for lp in &plan.levels {
        levels_bar.set_message(format!("level {:.0} m", lp.level.centre_m.0));
        let candidates: Vec<&TileSpec> = lp.candidates(min_valid).collect();
        let mut kept = 0;
        let mut dropped = lp.dropped_by_footprint;
        let lonlat = mosaic.to_lonlat(&candidates.iter().map(|t| t.window.centre()).collect::<Vec<_>>())?;
        let old = match previous {
            Some(p) => p.level(lp.level.centre_m.0)?,
            None => OldLevel::default(),
        };
        for (chunk_no, chunk) in candidates.chunks(SHARD_ROWS).enumerate() {
            let key = format!("place/{}/{chunk_no}", lp.level.index);
            if let Some(entry) = journal.reusable(db, &key) {
                tiles_bar.inc(chunk.len() as u64);
                kept += entry.rows;
                dropped += chunk.len() - entry.rows;
                summary.shards_reused += 1;
                shard_entries.push(entry);
                continue;
            }
            let windows: Vec<GroundWindow> = chunk.iter().map(|t| t.window).collect();
            let reuse = |i: usize, fp: &str| {
                let (r, d) = old.tiles.get(&chunk[i].id)?;
                (r.source_fingerprint == fp).then(|| (Vec::new(), d.clone()))
            };
            let encoded = read_and_encode(&job, &windows, &reuse, &tiles_bar, &mut timings)?;
            let base = chunk_no * SHARD_ROWS;
            let mut rows = Vec::with_capacity(encoded.len());
            let mut desc = Vec::with_capacity(encoded.len() * cfg.place_dim());
            for (i, p, _, pl) in &encoded {
                let t = chunk[*i];
                let (x, y) = t.window.centre();
                let (lon, lat) = lonlat[base + i];
                let (source, source_date) = names_and_dates(mosaic, p);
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
                    source_fingerprint: p.fingerprint.clone(),
                });
                desc.extend_from_slice(pl);
            }
            let chunk_dropped = chunk.len() - rows.len();
            dropped += chunk_dropped;
            kept += rows.len();
            if rows.is_empty() {
                continue;
            }
            if let Some((entry, old_rows)) = old.chunks.get(&chunk_no) {
                if *old_rows == rows {
                    summary.shards_reused += 1;
                    journal.done.insert(key, entry.clone());
                    journal.store(db)?;
                    shard_entries.push(entry.clone());
                    continue;
                }
            }
            let w = Instant::now();
            let dir_rel = format!("place/level={}", lp.level.label());
            let kv = shards::shard_metadata("place", &identity_json, mosaic.epsg.0, cfg.place_dim());
            let info: ShardInfo = shards::write_place_shard(
                &db.join(&dir_rel),
                &format!("part-{chunk_no:05}"),
                &rows,
                &desc,
                cfg.place_dim(),
                dtype,
                kv,
                &projjson,
            )?;
            timings.write += w.elapsed();
            let entry = ShardEntry {
                kind: ShardKind::Place,
                level: Some(lp.level.index),
                path: format!("{dir_rel}/{}", info.path),
                rows: info.rows,
                bytes: info.bytes,
                sha256: info.sha256,
            };
            summary.shards_written += 1;
            journal.done.insert(key, entry.clone());
            journal.store(db)?;
            shard_entries.push(entry);
        }
        summary.tiles_kept += kept;
        summary.tiles_dropped += dropped;
        level_entries.push(LevelEntry {
            index: lp.level.index,
            centre_m: lp.level.centre_m.0,
            min_m: lp.level.min_m.0,
            max_m: lp.level.max_m.0,
            footprint_m: lp.level.footprint_m.0,
            tiles: kept,
            dropped,
        });
        levels_bar.inc(1);
    }

    levels_bar.set_message("height database");
    let old_height = match previous {
        Some(p) => p.height()?,
        None => None,
    };
    let mut height_changed = 0;
    let height_entry = match journal.reusable(db, "height") {
        Some(entry) => {
            summary.shards_reused += 1;
            entry
        }
        None => {
            let mut rows = Vec::new();
            let mut desc = Vec::new();
            for lp in &plan.levels {
                let windows = height_windows(recipe, mosaic, lp, &plan.area);
                let reuse = |i: usize, fp: &str| {
                    let (_, _, by_centre) = old_height.as_ref()?;
                    let (x, y) = windows[i].centre();
                    let (f, d) = by_centre.get(&(lp.level.index as u32, x.0.to_bits(), y.0.to_bits()))?;
                    (f == fp).then(|| (d.clone(), Vec::new()))
                };
                let before = timings.encoded;
                let encoded = read_and_encode(&job, &windows, &reuse, &ProgressBar::hidden(), &mut timings)?;
                height_changed += timings.encoded - before;
                for (n, (i, p, h, _)) in encoded.iter().enumerate() {
                    let (x, y) = windows[*i].centre();
                    rows.push(HeightRecord {
                        sample_id: format!("h{:04}-s{n:04}", lp.level.label()),
                        level: lp.level.index as u32,
                        height_m: lp.level.centre_m.0,
                        footprint_m: lp.level.footprint_m.0,
                        x: x.0,
                        y: y.0,
                        source: names_and_dates(mosaic, p).0,
                        source_fingerprint: p.fingerprint.clone(),
                    });
                    desc.extend_from_slice(h);
                }
            }
            let unchanged = old_height
                .as_ref()
                .filter(|(_, old_rows, _)| *old_rows == rows)
                .map(|(e, _, _)| e.clone());
            let entry = match unchanged {
                Some(entry) => {
                    summary.shards_reused += 1;
                    entry
                }
                None => {
                    let w = Instant::now();
                    let kv = shards::shard_metadata("height", &identity_json, mosaic.epsg.0, cfg.height_dim);
                    let info = shards::write_height_shard(
                        &db.join("height"),
                        "part",
                        &rows,
                        &desc,
                        cfg.height_dim,
                        dtype,
                        kv,
                    )?;
                    timings.write += w.elapsed();
                    summary.shards_written += 1;
                    ShardEntry {
                        kind: ShardKind::Height,
                        level: None,
                        path: format!("height/{}", info.path),
                        rows: info.rows,
                        bytes: info.bytes,
                        sha256: info.sha256,
                    }
                }
            };
            journal.done.insert("height".into(), entry.clone());
            journal.store(db)?;
            entry
        }
    };
    summary.height_samples = height_entry.rows;
    levels_bar.inc(1);
    multi.clear().ok();

    let mut all = vec![height_entry];
    all.extend(shard_entries);
    let mut manifest = Manifest {
        format_version: FORMAT_VERSION,
        snapshot: 0,
        created_by: format!("hevpr {}", env!("CARGO_PKG_VERSION")),
        area: recipe.area.name.clone(),
        epsg: mosaic.epsg.0,
        recipe_sha256: recipe_sha,
        recipe: recipe.text.clone(),
        recipe_path: std::path::absolute(&recipe.path).ok().map(|p| p.display().to_string()),
        camera: recipe.camera(),
        levels: level_entries,
        encoder: EncoderEntry {
            architecture: cfg.architecture.clone(),
            weights_sha256: weights_sha,
            source: encoder.identity.source.clone(),
            height_dims: cfg.height_dim,
            place_dims: cfg.place_dim(),
            dtype,
        },
        shards: all,
    };
    manifest.snapshot = snapshots::number_for(db, &manifest);
    snapshots::publish(db, &manifest)?;
    let _ = std::fs::remove_dir_all(db.join(JOURNAL_DIR));
    summary.bytes = manifest.total_bytes();
    summary.read_s = timings.read.as_secs_f64();
    summary.encode_s = timings.encode.as_secs_f64();
    summary.write_s = timings.write.as_secs_f64();
    summary.total_s = start.elapsed().as_secs_f64();
    let counts = RunCounts {
        encoded: timings.encoded,
        reused: timings.reused,
        height_changed,
    };
    Ok((manifest, summary, counts))
}
