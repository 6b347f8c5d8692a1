//! Updates: the pipeline run again from the live snapshot. Every tile is read again; only tiles and
//! height samples whose pixels changed, or that are new, are encoded; shards whose rows are unchanged
//! are kept; the result is published as a new snapshot.

use super::{BuildError, BuildOptions, Pipeline};
use crate::checksum::sha256_hex;
use crate::database::journal::Journal;
use crate::database::{layout, DatabaseError, Manifest, ShardEntry, MANIFEST};
use crate::encoder::Encoder;
use crate::recipe::Recipe;
use crate::shards::{self, HeightRecord, PlaceRecord};
use crate::units::Epsg;
use geo::Rect;
use serde::Serialize;
use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

/// What an update may change without being told to: it is refused when it would move the CRS or the
/// area, drop more than `max_drop_share` of a level's tiles, or leave a level empty.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChangePolicy {
    /// Accept every such change.
    pub allow: bool,
    /// The share of a level's tiles (0-1) an update may remove.
    pub max_drop_share: f64,
}

impl Default for ChangePolicy {
    fn default() -> Self {
        ChangePolicy {
            allow: false,
            max_drop_share: 0.1,
        }
    }
}

/// The snapshot an update starts from: its rows and descriptors, loaded a level at a time.
pub(super) struct Previous<'a> {
    db: &'a Path,
    manifest: Manifest,
    policy: ChangePolicy,
}

impl Previous<'_> {
    /// The previous snapshot's compact index.
    pub(super) fn index(&self) -> Option<&crate::database::IndexEntry> {
        self.manifest.index.as_ref()
    }
}

/// One level of the previous snapshot.
#[derive(Default)]
pub(super) struct OldLevel {
    /// By tile id: the row and its place descriptor.
    pub tiles: HashMap<String, (PlaceRecord, Vec<f32>)>,
    /// By chunk number: the shard and its rows, to keep a shard whose rows are unchanged.
    pub chunks: HashMap<usize, (ShardEntry, Vec<PlaceRecord>)>,
}

/// The previous snapshot's height database.
pub(super) struct OldHeight {
    pub entry: ShardEntry,
    pub rows: Vec<HeightRecord>,
    /// By (level, x bits, y bits) of the sample centre: its pixel fingerprint and descriptor.
    pub by_centre: HashMap<(u32, u64, u64), (String, Vec<f32>)>,
}

/// How far an area's edge may move before it counts as another area (floating-point noise, not ground).
const SAME_EDGE_M: f64 = 0.01;

impl Previous<'_> {
    fn refuse(&self, changes: Vec<String>, kept_shards: bool) -> Result<(), BuildError> {
        if changes.is_empty() || self.policy.allow {
            return Ok(());
        }
        Err(BuildError::Refused {
            db: self.db.to_path_buf(),
            changes,
            live: self.manifest.snapshot,
            kept_shards,
        })
    }

    /// Refuses a planning CRS or area other than the previous snapshot's, before anything is encoded.
    pub fn accept_area(&self, epsg: Epsg, rect: &Rect) -> Result<(), BuildError> {
        let old = &self.manifest;
        let mut changes = Vec::new();
        if epsg.0 != old.epsg {
            changes.push(format!("change the CRS from EPSG:{} to {epsg}", old.epsg));
        }
        let new = [rect.min().x, rect.min().y, rect.max().x, rect.max().y];
        if let Some(b) = old.area_bounds_m {
            if epsg.0 != old.epsg || b.iter().zip(&new).any(|(a, n)| (a - n).abs() > SAME_EDGE_M) {
                let km = |b: &[f64; 4]| format!("{:.2} x {:.2} km", (b[2] - b[0]) / 1e3, (b[3] - b[1]) / 1e3);
                changes.push(format!(
                    "move the area from [{:.0}, {:.0}, {:.0}, {:.0}] ({}) to [{:.0}, {:.0}, {:.0}, {:.0}] ({})",
                    b[0],
                    b[1],
                    b[2],
                    b[3],
                    km(&b),
                    new[0],
                    new[1],
                    new[2],
                    new[3],
                    km(&new)
                ));
            }
        }
        self.refuse(changes, false)
    }

    /// What the update changes per level, refused when a level loses more than the policy's share of
    /// its tiles or is left empty.
    pub fn accept_levels(&self, new: &Manifest) -> Result<Vec<LevelChange>, BuildError> {
        let changes = level_changes(&self.manifest, new, self.db)?;
        let mut refused = Vec::new();
        for c in &changes {
            let before = c.kept + c.changed + c.removed;
            let after = c.kept + c.changed + c.added;
            if before > 0 && after == 0 {
                refused.push(format!("leave level {} m empty (it had {before} tiles)", c.centre_m));
            } else if before > 0 && c.removed as f64 > self.policy.max_drop_share * before as f64 {
                refused.push(format!(
                    "remove {} of level {} m's {before} tiles ({:.0}%, more than the {:.0}% allowed)",
                    c.removed,
                    c.centre_m,
                    100.0 * c.removed as f64 / before as f64,
                    100.0 * self.policy.max_drop_share
                ));
            }
        }
        self.refuse(refused, true)?;
        Ok(changes)
    }

    /// The previous snapshot's level with this centre height, if it had one.
    pub fn level(&self, centre_m: f64) -> Result<OldLevel, DatabaseError> {
        let mut out = OldLevel::default();
        let Some(old) = self.manifest.levels.iter().find(|l| l.centre_m == centre_m) else {
            return Ok(out);
        };
        for e in self.manifest.place_shards(old.index) {
            let path = self.db.join(&e.path);
            let rows = shards::read_place_rows(&path)?;
            let desc = shards::read_descriptors(&path)?;
            for (i, r) in rows.iter().enumerate() {
                out.tiles.insert(r.tile_id.clone(), (r.clone(), desc.row_f32(i)));
            }
            if let Some(c) = layout::chunk_of(&e.path) {
                out.chunks.insert(c, (e.clone(), rows));
            }
        }
        Ok(out)
    }

    /// The height database.
    pub fn height(&self) -> Result<Option<OldHeight>, DatabaseError> {
        let Some(e) = self.manifest.height_shard() else {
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
        Ok(Some(OldHeight {
            entry: e.clone(),
            rows,
            by_centre,
        }))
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
        for e in m.place_shards(index) {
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

/// Brings the database in `opts.out` up to `recipe` (edited imagery, areas or dates) with the encoder it
/// was built with. A changed encoder, camera or descriptor type changes every descriptor or footprint,
/// so it is refused: rebuild instead.
pub fn update(
    recipe: &Recipe,
    encoder: &Encoder,
    opts: &BuildOptions,
    policy: ChangePolicy,
) -> Result<(Manifest, UpdateSummary), BuildError> {
    let start = Instant::now();
    let db = &opts.out;
    let old = Manifest::load(db)?;
    let rebuild = |path: &Path, what, affected| BuildError::NeedsRebuild {
        path: path.to_path_buf(),
        what,
        affected,
    };
    if old.encoder.weights_sha256 != encoder.identity.weights_sha256 {
        return Err(rebuild(&db.join(MANIFEST), "encoder", "descriptor"));
    }
    if old.encoder.precision != encoder.precision {
        return Err(rebuild(&db.join(MANIFEST), "encoder precision", "descriptor"));
    }
    if old.camera != recipe.camera() {
        return Err(rebuild(&recipe.path, "camera", "footprint"));
    }
    if old.encoder.dtype != recipe.encoder.dtype {
        return Err(rebuild(&recipe.path, "encoder.dtype", "descriptor"));
    }
    let previous = Previous {
        db,
        manifest: old.clone(),
        policy,
    };
    let had_journal = db.join(layout::JOURNAL_DIR).exists();
    let result = Pipeline::prepare(recipe, encoder, opts, None, Some(&previous)).and_then(|p| p.run(Some(&previous)));
    if result.is_err() && !had_journal {
        let journal = Journal::load(db, &sha256_hex(recipe.text.as_bytes()), &encoder.key());
        if !journal.holds_new_shards(&old) {
            // Nothing a rerun could reuse was made: leave the live database as it was.
            Journal::remove(db);
        }
    }
    let (m, _, t) = result?;
    let written: Vec<&ShardEntry> = m.shards.iter().filter(|s| !old.shards.contains(s)).collect();
    let summary = UpdateSummary {
        from_snapshot: old.snapshot,
        to_snapshot: m.snapshot,
        levels: t.levels,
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
