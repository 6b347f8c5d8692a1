//! The height database stage: random windows of each level's footprint inside the mission area, read,
//! encoded (or kept from the previous snapshot when their pixels are unchanged) and written as one shard.

use super::update::Previous;
use super::{BuildError, Pipeline};
use crate::database::journal::Journal;
use crate::database::{layout, ShardEntry};
use crate::imagery::{GroundWindow, Mosaic};
use crate::recipe::Recipe;
use crate::shards::{self, HeightRecord};
use crate::tiles::{self, LevelPlan};
use crate::units::Metres;
use indicatif::ProgressBar;
use rand::{Rng, SeedableRng};
use std::time::Instant;

impl Pipeline<'_> {
    /// The height shard (none for a part without height samples), and how many samples were encoded
    /// anew.
    pub(super) fn height_database(
        &mut self,
        previous: Option<&Previous>,
    ) -> Result<(Option<ShardEntry>, usize), BuildError> {
        if let Some(entry) = self.journal.reusable(self.db, Journal::HEIGHT_KEY) {
            self.summary.shards_reused += 1;
            return Ok((Some(entry), 0));
        }
        let old = match previous {
            Some(p) => p.height()?,
            None => None,
        };
        let (mut rows, mut desc) = (Vec::new(), Vec::new());
        let mut changed = 0;
        let levels = std::mem::take(&mut self.plan.levels);
        for lp in &levels {
            let all = height_windows(self.recipe, &self.mosaic, lp, &self.plan.area);
            let Some(range) = self.units.height_range(lp.level.index, all.len()) else {
                continue;
            };
            let windows = &all[range.clone()];
            let reuse = |i: usize, fp: &str| {
                let old = old.as_ref()?;
                let (x, y) = windows[i].centre();
                let (f, d) = old
                    .by_centre
                    .get(&(lp.level.index as u32, x.0.to_bits(), y.0.to_bits()))?;
                (f == fp).then(|| (d.clone(), Vec::new()))
            };
            let before = self.timings.encoded;
            let encoded = self.read_and_encode(windows, &reuse, &ProgressBar::hidden())?;
            changed += self.timings.encoded - before;
            for (n, e) in encoded.iter().enumerate() {
                let (x, y) = windows[e.index].centre();
                rows.push(HeightRecord {
                    sample_id: match self.opts.part {
                        None => height_sample_id(lp.level.label(), n),
                        // Numbered by `assemble`, which knows the other parts' samples.
                        Some(_) => format!("h{:04}-w{:04}", lp.level.label(), range.start + e.index),
                    },
                    level: lp.level.index as u32,
                    height_m: lp.level.centre_m.0,
                    footprint_m: lp.level.footprint_m.0,
                    x: x.0,
                    y: y.0,
                    source: e.provenance.names_and_dates(&self.mosaic).0,
                    source_fingerprint: e.provenance.fingerprint.clone(),
                });
                desc.extend_from_slice(&e.height);
            }
        }
        self.plan.levels = levels;
        if rows.is_empty() && self.opts.part.is_some() {
            return Ok((None, 0));
        }
        let entry = match old.filter(|o| o.rows == rows) {
            Some(o) => {
                self.summary.shards_reused += 1;
                o.entry
            }
            None => self.write_height(&rows, &desc)?,
        };
        self.journal
            .record(self.db, Journal::HEIGHT_KEY.into(), entry.clone())?;
        Ok((Some(entry), changed))
    }

    fn write_height(&mut self, rows: &[HeightRecord], desc: &[f32]) -> Result<ShardEntry, BuildError> {
        let w = Instant::now();
        let dims = self.encoder.config.height_dim;
        let kv = shards::shard_metadata("height", &self.identity_json, self.mosaic.epsg.0, dims);
        let info = shards::write_height_shard(
            &self.db.join(layout::HEIGHT_DIR),
            layout::HEIGHT_STEM,
            rows,
            desc,
            dims,
            self.recipe.encoder.dtype,
            kv,
        )?;
        self.timings.write += w.elapsed();
        self.summary.shards_written += 1;
        Ok(ShardEntry::written(None, layout::HEIGHT_DIR, info))
    }
}

/// The id of a level's `n`th kept height sample.
pub(super) fn height_sample_id(label: u32, n: usize) -> String {
    format!("h{label:04}-s{n:04}")
}

/// Random windows of one level's footprint inside the mission area, kept when valid enough.
pub(super) fn height_windows(
    recipe: &Recipe,
    mosaic: &Mosaic,
    lp: &LevelPlan,
    area: &tiles::MissionArea,
) -> Vec<GroundWindow> {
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
