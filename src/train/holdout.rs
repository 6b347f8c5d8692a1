//! The run's final evaluation on its held-out ground: validation queries simulated inside the holdout,
//! and the untrained and the trained weights each evaluated on a database of the holdout built with them.

use super::{curves, TrainError, TrainOptions};
use crate::encoder::Encoder;
use crate::eval::synth::{synth_queries, SynthOptions, QUERIES_CSV};
use crate::eval::{EvalOptions, HeadingMode, QueryFormat};
use crate::imagery::Mosaic;
use crate::recipe::{Recipe, RecipeEdit};
use crate::tiles::Region;
use crate::units::{Degrees, Metres};
use geo::Rect;
use std::path::Path;

/// The held-out ground of a run.
pub(super) struct Holdout<'a> {
    pub(super) recipe: &'a Recipe,
    pub(super) mosaic: &'a Mosaic,
    /// In the planning CRS.
    pub(super) rect: &'a Rect,
}

impl Holdout<'_> {
    fn bbox(&self) -> [f64; 4] {
        let (min, max) = (self.rect.min(), self.rect.max());
        [min.x, min.y, max.x, max.y]
    }

    /// The mission recipe cut to the holdout and encoded with `weights`, written to `path`.
    fn recipe(&self, weights: &Path, path: &Path) -> Result<Recipe, TrainError> {
        let mut edit = RecipeEdit::of(self.recipe)?;
        edit.set_area(self.mosaic.epsg, self.bbox());
        edit.set_weights(weights)?;
        crate::staging::write_atomic(path, edit.to_toml()?.as_bytes())?;
        Ok(Recipe::load(path)?)
    }

    /// Simulated queries inside the holdout (a new seed, another jitter), then the untrained (`start`)
    /// and trained weights each evaluated on their own database of the holdout. Returns the summary
    /// table.
    pub(super) fn evaluate(&self, start: &Path, o: &TrainOptions, report: &Path) -> Result<String, TrainError> {
        let queries = report.join("val-queries");
        let heights: Vec<Metres> = self.recipe.levels().iter().map(|l| l.centre_m).collect();
        let synth = SynthOptions {
            heights,
            count: o.sampling.eval_queries,
            width_px: 400,
            max_yaw: Degrees(180.0),
            jitter: 0.12,
            min_valid_fraction: 0.98,
            within: Some(Region::Bbox(self.bbox())),
            seed: o.schedule.seed.wrapping_add(1_000_003),
            realism: o.sampling.realism.realism(),
            camera: None,
        };
        synth_queries(self.recipe, None, &queries, &synth)?;
        let set = crate::eval::queries::read(&queries.join(QUERIES_CSV), QueryFormat::Auto, None)
            .map_err(crate::eval::EvalError::from)?;
        let mut rows = Vec::new();
        for (name, weights) in [("untrained", start.to_path_buf()), ("trained", o.out.clone())] {
            let r = self.recipe(&weights, &o.work.join(format!("holdout-{name}.toml")))?;
            let db = o.work.join(format!("holdout-db-{name}"));
            let encoder = Encoder::load_with(&weights, o.precision)?;
            let mut b = crate::indexer::BuildOptions::new(&db);
            b.force = true;
            b.progress = o.progress;
            b.weights_path = Some(weights.clone());
            crate::indexer::build(&r, &encoder, &b)?;
            let locator = crate::search::Locator::open(&db, Some(&weights), 1 << 30, o.precision)?;
            let eval_opts = EvalOptions {
                batch_size: o.batch_size,
                progress: o.progress,
                recipe: Some(r.path.clone()),
                command: o.command.clone(),
                fail_fast: true,
                headings: vec![HeadingMode::Known, HeadingMode::Unknown],
                ..EvalOptions::default()
            };
            rows.push((
                name,
                crate::eval::evaluate(&locator, &set, &report.join(name), &eval_opts)?,
            ));
        }
        Ok(curves::comparison(&rows))
    }
}
