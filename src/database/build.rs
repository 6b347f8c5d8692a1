//! `hevpr build`: plan -> tile reads -> encoder -> shards -> manifest, streamed through bounded queues
//! so memory stays flat, and resumable: each finished shard is recorded in `DB/.build/journal.json`, a
//! rerun reuses the recorded shards whose checksums still hold, and the manifest is replaced last.

use super::{
    db_err, sha256_hex, DatabaseError, EncoderEntry, LevelEntry, Manifest, ShardEntry, ShardKind, FORMAT_VERSION,
    MANIFEST,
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
use std::collections::BTreeMap;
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

/// Reads `windows` and encodes the valid ones: a reader thread feeds batches through a bounded queue
/// while this thread encodes. Returns (index into `windows`, pixels, height descriptor, place descriptor).
#[allow(clippy::too_many_arguments)]
fn read_and_encode(
    mosaic: &Mosaic,
    encoder: &Encoder,
    windows: &[GroundWindow],
    px: usize,
    batch: usize,
    min_valid: f64,
    bar: &ProgressBar,
    t: &mut Timings,
) -> Result<Vec<Encoded>, DatabaseError> {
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
            if valid.is_empty() {
                continue;
            }
            let start = Instant::now();
            let images: Vec<_> = valid.iter().map(|(_, p)| p.to_rgb32f()).collect();
            let d = encoder.encode_images(&images, batch)?;
            t.encode += start.elapsed();
            for (k, (i, p)) in valid.into_iter().enumerate() {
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
    let start = Instant::now();
    let db = &opts.out;
    let recipe_sha = sha256_hex(recipe.text.as_bytes());
    let weights_sha = encoder.identity.weights_sha256.clone();
    let mut previous = None;
    if db.join(MANIFEST).exists() {
        let old = Manifest::load(db)?;
        let same = old.recipe_sha256 == recipe_sha && old.encoder.weights_sha256 == weights_sha;
        if !opts.force && !same {
            return Err(db_err(
                db,
                "holds a database of another recipe or encoder; pass --force to build over it (its snapshot stays valid until the new manifest replaces it)",
            ));
        }
        if same {
            previous = Some(old);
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
    if let Some(m) = &previous {
        journal.adopt(m);
    }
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
            let encoded = read_and_encode(
                mosaic,
                encoder,
                &windows,
                px,
                batch,
                min_valid,
                &tiles_bar,
                &mut timings,
            )?;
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
                let encoded = read_and_encode(
                    mosaic,
                    encoder,
                    &windows,
                    px,
                    batch,
                    min_valid,
                    &ProgressBar::hidden(),
                    &mut timings,
                )?;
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
                    });
                    desc.extend_from_slice(h);
                }
            }
            let w = Instant::now();
            let kv = shards::shard_metadata("height", &identity_json, mosaic.epsg.0, cfg.height_dim);
            let info = shards::write_height_shard(&db.join("height"), "part", &rows, &desc, cfg.height_dim, dtype, kv)?;
            timings.write += w.elapsed();
            summary.shards_written += 1;
            let entry = ShardEntry {
                kind: ShardKind::Height,
                level: None,
                path: format!("height/{}", info.path),
                rows: info.rows,
                bytes: info.bytes,
                sha256: info.sha256,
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
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        snapshot: 1,
        created_by: format!("hevpr {}", env!("CARGO_PKG_VERSION")),
        area: recipe.area.name.clone(),
        epsg: mosaic.epsg.0,
        recipe_sha256: recipe_sha,
        recipe: recipe.text.clone(),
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
    manifest.store(db)?;
    let _ = std::fs::remove_dir_all(db.join(JOURNAL_DIR));
    summary.bytes = manifest.total_bytes();
    summary.read_s = timings.read.as_secs_f64();
    summary.encode_s = timings.encode.as_secs_f64();
    summary.write_s = timings.write.as_secs_f64();
    summary.total_s = start.elapsed().as_secs_f64();
    Ok((manifest, summary))
}
