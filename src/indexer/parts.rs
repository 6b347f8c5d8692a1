//! Partitioned builds: `build --part I/N` encodes a deterministic, disjoint 1/N of a recipe's plan into a
//! part folder (ordinary shards plus `part.json`), on any machine; [`assemble`] checks a complete set of
//! parts and writes the database a single build makes. The plan's encoding units are every level's
//! candidate tiles in plan order, then every level's height windows; part I of N takes the I-th of N
//! contiguous, equal runs of them, so parts balance by tiles encoded.

use super::height::{height_sample_id, height_windows};
use super::BuildError;
use crate::checksum::sha256_file;
use crate::database::{layout, snapshots, LevelEntry, Manifest, MapEntry, ShardEntry};
use crate::error::{AtPath, FileError, FileProblem};
use crate::imagery::Mosaic;
use crate::recipe::Recipe;
use crate::shards::{self, DescriptorDtype, HeightRecord};
use crate::staging::write_atomic;
use crate::tiles::{LevelPlan, TilePlan};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The file a finished part folder holds.
pub const PART_MANIFEST: &str = "part.json";

/// Part `index` (1-based) of `count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Part {
    pub index: u32,
    pub count: u32,
}

impl std::str::FromStr for Part {
    type Err = String;

    fn from_str(s: &str) -> Result<Part, String> {
        let bad = || format!("{s:?} is not I/N with 1 <= I <= N (for example 2/3)");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if index == 0 || index > count {
            return Err(bad());
        }
        Ok(Part { index, count })
    }
}

impl std::fmt::Display for Part {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// Which of the plan's encoding units a run does: all of them, or a part's run.
pub(super) struct Units {
    /// Units [start, end) of this run.
    range: Range<usize>,
    total: usize,
    /// The first unit of each level's candidate tiles and of each level's height windows.
    place_start: Vec<usize>,
    height_start: Vec<usize>,
    first_part: bool,
}

impl Units {
    /// The units of `plan` (its candidate tiles and height windows, from metadata only) that `part` does.
    pub fn of(recipe: &Recipe, mosaic: &Mosaic, plan: &TilePlan, part: Option<Part>) -> Units {
        let min_valid = recipe.tiles.min_valid_fraction;
        let mut next = 0;
        let mut place_start = Vec::new();
        for lp in &plan.levels {
            place_start.push(next);
            next += lp.candidates(min_valid).count();
        }
        let mut height_start = Vec::new();
        for lp in &plan.levels {
            height_start.push(next);
            next += height_windows(recipe, mosaic, lp, &plan.area).len();
        }
        let range = match part {
            Some(p) => {
                let at = |i: u32| next * i as usize / p.count as usize;
                at(p.index - 1)..at(p.index)
            }
            None => 0..next,
        };
        Units {
            range,
            total: next,
            place_start,
            height_start,
            first_part: part.is_none_or(|p| p.index == 1),
        }
    }

    fn clip(&self, start: usize, len: usize) -> Option<Range<usize>> {
        let (a, b) = (start.max(self.range.start), (start + len).min(self.range.end));
        (a < b).then(|| a - start..b - start)
    }

    /// Which of a level's candidates `first..first + len` this run encodes, as a range within them.
    pub fn place_range(&self, level: usize, first: usize, len: usize) -> Option<Range<usize>> {
        self.clip(self.place_start[level] + first, len)
    }

    /// Which of a level's `len` height windows this run encodes.
    pub fn height_range(&self, level: usize, len: usize) -> Option<Range<usize>> {
        self.clip(self.height_start[level], len)
    }

    /// Tiles a level drops from the plan alone, counted by the first part only so the parts add up.
    pub fn footprint_drops(&self, lp: &LevelPlan) -> usize {
        if self.first_part {
            lp.dropped_by_footprint
        } else {
            0
        }
    }
}

/// What a finished part folder holds: the part, the plan units it encoded, and its shards and per-level
/// counts in a database manifest's terms (the levels count this part's tiles only).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PartManifest {
    pub part: Part,
    /// The plan's encoding units [start, end) this part did, of `total_units`.
    pub units: [usize; 2],
    pub total_units: usize,
    /// The encoder identity as the shards' `hevpr.encoder` metadata holds it.
    pub encoder_identity: String,
    /// The planning CRS as PROJJSON, for the assembled shards' GeoParquet metadata.
    pub projjson: String,
    pub manifest: Manifest,
}

impl PartManifest {
    /// Reads `PART/part.json`.
    pub fn load(dir: &Path) -> Result<PartManifest, FileError> {
        let path = dir.join(PART_MANIFEST);
        let text = std::fs::read_to_string(&path).at(&path)?;
        serde_json::from_str(&text).map_err(|e| FileError::new(&path, format!("not a part manifest: {e}")))
    }
}

/// Writes a finished part's manifest (its shards are written and recorded).
pub(super) fn publish_part(
    dir: &Path,
    part: Part,
    units: &Units,
    manifest: &Manifest,
    identity_json: &str,
    projjson: &str,
) -> Result<(), BuildError> {
    let pm = PartManifest {
        part,
        units: [units.range.start, units.range.end],
        total_units: units.total,
        encoder_identity: identity_json.to_string(),
        projjson: projjson.to_string(),
        manifest: manifest.clone(),
    };
    write_atomic(
        &dir.join(PART_MANIFEST),
        serde_json::to_string_pretty(&pm)
            .expect("part manifest serialises")
            .as_bytes(),
    )?;
    Ok(())
}

/// A finished part of this recipe and encoder in `dir`, if it holds one.
pub(super) fn finished_part(dir: &Path, recipe_sha: &str, encoder_key: &str, part: Part) -> Option<PartManifest> {
    let pm = PartManifest::load(dir).ok()?;
    (pm.part == part && pm.manifest.recipe_sha256 == recipe_sha && pm.manifest.encoder.key() == encoder_key)
        .then_some(pm)
}

/// What `assemble` did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct AssembleSummary {
    pub parts: usize,
    pub tiles: usize,
    pub height_samples: usize,
    /// Shards copied whole from one part, and shards written from several parts' rows.
    pub shards_copied: usize,
    pub shards_merged: usize,
    pub bytes: u64,
    pub total_s: f64,
    /// Why the database's index is exact although the recipe asks for another kind.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub index_note: Option<String>,
}

/// Checks that `parts` are every part of one build (one recipe, one encoder, each part once, every
/// shard's checksum), then writes the database `out`: the shards and manifest a single `hevpr build` of
/// the recipe makes, published as a snapshot.
pub fn assemble(parts: &[PathBuf], out: &Path) -> Result<(Manifest, AssembleSummary), BuildError> {
    let start = Instant::now();
    let loaded = check_parts(parts)?;
    let first = &loaded[0].1;
    let template = &first.manifest;
    if out.join(PART_MANIFEST).exists() {
        return Err(BuildError::NotADatabase { db: out.to_path_buf() });
    }
    super::database_at(out, &template.recipe_sha256, &template.encoder.key(), false)?;
    std::fs::create_dir_all(out).map_err(|e| BuildError::file(out, format!("cannot create: {e}")))?;
    layout::remove_partials(out)?;
    let dtype = template.encoder.dtype;
    let mut summary = AssembleSummary {
        parts: loaded.len(),
        ..AssembleSummary::default()
    };
    let mut shard_entries = Vec::new();
    let mut levels = Vec::new();
    for level in &template.levels {
        // The parts' shards of each single-build chunk, in part order.
        let mut chunks: BTreeMap<usize, Vec<(&Path, &ShardEntry)>> = BTreeMap::new();
        let (mut tiles, mut dropped) = (0, 0);
        for (dir, pm) in &loaded {
            let l = pm.manifest.levels.iter().find(|l| l.index == level.index);
            tiles += l.map_or(0, |l| l.tiles);
            dropped += l.map_or(0, |l| l.dropped);
            for e in pm.manifest.place_shards(level.index) {
                let chunk = layout::chunk_of(&e.path).ok_or_else(|| {
                    BuildError::file(&dir.join(PART_MANIFEST), format!("{}: not a place shard name", e.path))
                })?;
                chunks.entry(chunk).or_default().push((dir.as_path(), e));
            }
        }
        let dir_rel = layout::place_dir(level.centre_m.round() as u32);
        for (chunk, pieces) in chunks {
            let entry = if let [(dir, e)] = pieces.as_slice() {
                summary.shards_copied += 1;
                copy_shard(&dir.join(&e.path), out, e)?
            } else {
                summary.shards_merged += 1;
                let (mut rows, mut desc) = (Vec::new(), Vec::new());
                for (dir, e) in &pieces {
                    let path = dir.join(&e.path);
                    rows.extend(shards::read_place_rows(&path)?);
                    append_rows(&mut desc, &shards::read_descriptors(&path)?);
                }
                let dims = template.encoder.place_dims;
                let kv = shards::shard_metadata("place", &first.encoder_identity, template.epsg, dims);
                let info = shards::write_place_shard(
                    &out.join(&dir_rel),
                    &layout::place_stem(chunk),
                    &rows,
                    shards::DescriptorColumn {
                        values: &desc,
                        dims,
                        dtype,
                    },
                    kv,
                    &first.projjson,
                )?;
                ShardEntry::written(Some(level.index), &dir_rel, info)
            };
            shard_entries.push(entry);
        }
        summary.tiles += tiles;
        levels.push(LevelEntry {
            tiles,
            dropped,
            ..level.clone()
        });
    }
    let height = assemble_height(&loaded, out, dtype)?;
    summary.height_samples = height.rows;
    let map = assemble_map(&loaded[0].0, out, template)?;
    let mut all = vec![height];
    all.extend(shard_entries);
    let mut manifest = Manifest {
        snapshot: 0,
        levels,
        shards: all,
        map,
        self_check: None,
        index: None,
        ..template.clone()
    };
    // The codebooks are trained once, on the assembled database's descriptors.
    let made = assemble_index(out, &manifest)?;
    manifest.index = made.entry;
    summary.index_note = made.note;
    snapshots::number_and_keep_check(out, &mut manifest);
    snapshots::publish(out, &manifest)?;
    summary.bytes = manifest.total_bytes();
    summary.total_s = start.elapsed().as_secs_f64();
    Ok((manifest, summary))
}

/// The map part 1 wrote, linked or copied into `out` (once).
fn assemble_map(part1: &Path, out: &Path, template: &Manifest) -> Result<Option<MapEntry>, BuildError> {
    let Some(m) = &template.map else {
        return Ok(None);
    };
    let to = out.join(&m.path);
    std::fs::create_dir_all(out.join(layout::MAP_DIR)).at(out)?;
    if !to.exists() {
        layout::link_or_copy(&part1.join(&m.path), &to)?;
    }
    Ok(Some(m.clone()))
}

/// The index the stored recipe's `[index]` asks for, trained on the assembled `manifest`'s descriptors.
fn assemble_index(out: &Path, manifest: &Manifest) -> Result<super::index::IndexMade, BuildError> {
    let recipe_path = Path::new(manifest.recipe_path.as_deref().unwrap_or("recipe.toml"));
    let section = Recipe::parse(recipe_path, &manifest.recipe)
        .map(|r| r.index)
        .map_err(|e| BuildError::file(recipe_path, e))?;
    super::index::index_for(out, manifest, section.spec(manifest.tiles()), None)
}

/// Every part loaded and checked against the first: the same recipe and encoder, one copy of each of
/// 1..=N, every shard's checksum; sorted by part.
fn check_parts(parts: &[PathBuf]) -> Result<Vec<(PathBuf, PartManifest)>, BuildError> {
    let mut loaded: Vec<(PathBuf, PartManifest)> = Vec::new();
    for dir in parts {
        let pm = PartManifest::load(dir)?;
        if let Some((first, f)) = loaded.first() {
            let differ = |what: &str, a: &str, b: &str| {
                BuildError::file(
                    &dir.join(PART_MANIFEST),
                    format!(
                        "{what} {} differs from {}'s {}: the parts are of different builds",
                        short(b),
                        first.display(),
                        short(a)
                    ),
                )
            };
            if f.manifest.recipe_sha256 != pm.manifest.recipe_sha256 {
                return Err(differ(
                    "recipe sha256",
                    &f.manifest.recipe_sha256,
                    &pm.manifest.recipe_sha256,
                ));
            }
            if f.manifest.encoder.key() != pm.manifest.encoder.key() {
                return Err(differ(
                    "encoder sha256 (+precision)",
                    &f.manifest.encoder.key(),
                    &pm.manifest.encoder.key(),
                ));
            }
            if f.part.count != pm.part.count || f.total_units != pm.total_units {
                return Err(BuildError::file(
                    &dir.join(PART_MANIFEST),
                    format!(
                        "is part {} where {} is part {}: the parts are of different splits",
                        pm.part,
                        first.display(),
                        f.part
                    ),
                ));
            }
        }
        if let Some((other, _)) = loaded.iter().find(|(_, o)| o.part == pm.part) {
            return Err(BuildError::file(
                dir,
                format!(
                    "holds part {}, as {} does: give each part once",
                    pm.part,
                    other.display()
                ),
            ));
        }
        let files = pm.manifest.shards.iter().map(|e| ("shard", &e.path, &e.sha256));
        let map = pm.manifest.map.iter().map(|m| ("map", &m.path, &m.sha256));
        for (what, file, want) in files.chain(map) {
            let path = dir.join(file);
            let sha = sha256_file(&path).at(&path)?;
            if &sha != want {
                return Err(BuildError::file(
                    &path,
                    format!(
                        "sha256 {} is not the part manifest's {}: the {what} is damaged; rebuild this part",
                        short(&sha),
                        short(want)
                    ),
                ));
            }
        }
        loaded.push((dir.clone(), pm));
    }
    let Some((first, f)) = loaded.first() else {
        return Err(BuildError::Reader("assemble needs at least one part folder".into()));
    };
    let count = f.part.count;
    let missing: Vec<String> = (1..=count)
        .filter(|i| !loaded.iter().any(|(_, p)| p.part.index == *i))
        .map(|i| format!("{i}/{count}"))
        .collect();
    if !missing.is_empty() {
        return Err(BuildError::file(
            first,
            format!("is part {}, and part(s) {} are missing", f.part, missing.join(", ")),
        ));
    }
    loaded.sort_by_key(|(_, p)| p.part.index);
    Ok(loaded)
}

fn short(sha: &str) -> &str {
    &sha[..sha.len().min(12)]
}

/// A part's shard put into the database under the same name (the name is its content hash).
fn copy_shard(from: &Path, db: &Path, e: &ShardEntry) -> Result<ShardEntry, BuildError> {
    let to = db.join(&e.path);
    if sha256_file(&to).ok().as_deref() != Some(e.sha256.as_str()) {
        // A damaged leftover of an interrupted assemble is replaced, not linked over.
        let _ = std::fs::remove_file(&to);
        layout::link_or_copy(from, &to)?;
    }
    Ok(e.clone())
}

fn append_rows(out: &mut Vec<f32>, m: &shards::DescriptorMatrix) {
    for i in 0..m.rows() {
        out.extend(m.row_f32(i));
    }
}

/// The height shard of all parts together, in part order (which is plan order), numbered per level as
/// a single build numbers its samples.
fn assemble_height(
    loaded: &[(PathBuf, PartManifest)],
    out: &Path,
    dtype: DescriptorDtype,
) -> Result<ShardEntry, BuildError> {
    let first = &loaded[0].1;
    let (mut rows, mut desc): (Vec<HeightRecord>, Vec<f32>) = (Vec::new(), Vec::new());
    for (dir, pm) in loaded {
        if let Some(e) = pm.manifest.height_shard() {
            let path = dir.join(&e.path);
            rows.extend(shards::read_height_rows(&path)?);
            append_rows(&mut desc, &shards::read_descriptors(&path)?);
        }
    }
    let mut per_level: BTreeMap<u32, usize> = BTreeMap::new();
    let labels: BTreeMap<usize, u32> = first
        .manifest
        .levels
        .iter()
        .map(|l| (l.index, l.centre_m.round() as u32))
        .collect();
    for r in &mut rows {
        let n = per_level.entry(r.level).or_default();
        r.sample_id = height_sample_id(labels[&(r.level as usize)], *n);
        *n += 1;
    }
    let dims = first.manifest.encoder.height_dims;
    let kv = shards::shard_metadata("height", &first.encoder_identity, first.manifest.epsg, dims);
    let info = shards::write_height_shard(
        &out.join(layout::HEIGHT_DIR),
        layout::HEIGHT_STEM,
        &rows,
        &desc,
        dims,
        dtype,
        kv,
    )?;
    Ok(ShardEntry::written(None, layout::HEIGHT_DIR, info))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_parse_and_split_the_units_disjointly() {
        assert_eq!("2/3".parse::<Part>().unwrap(), Part { index: 2, count: 3 });
        for bad in ["0/3", "4/3", "3", "a/b", "1/0"] {
            assert!(bad.parse::<Part>().is_err(), "{bad}");
        }
        let total = 1037;
        let mut covered = 0;
        for i in 1..=4u32 {
            let at = |i: u32| total * i as usize / 4;
            let r = at(i - 1)..at(i);
            assert_eq!(r.start, covered);
            covered = r.end;
            assert!(r.len().abs_diff(total / 4) <= 1);
        }
        assert_eq!(covered, total);
    }
}
