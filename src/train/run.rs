//! One training run, stage by stage: the start weights, the ground (training and validation places),
//! the caches of the frozen backbone's outputs, the loop, the trained weights, the report.

use super::batches::{height_batch, place_batch, step_rng, BatchShape};
use super::cache::{CacheWriter, RecordShape};
use super::loss::{self, MultiSimilarity};
use super::optim::AdamW;
use super::trainee::{
    load_checkpoint, same_norm_a, save_checkpoint, validate, CheckpointMeta, Trainee, ViewSet, CHECKPOINT,
};
use super::views::{self, Ground, PhotoStyle, Place, PlaceDraw, Scene};
use super::{curves, holdout, report_dir, BranchChoice, StepLog, TrainError, TrainOptions, TrainSummary};
use crate::encoder::weights::{self, Training, Weights};
use crate::encoder::{Dropout, Encoder};
use crate::error::AtPath;
use crate::imagery::Mosaic;
use crate::levels::Level;
use crate::recipe::Recipe;
use crate::units::Metres;
use candle_core::{Device, Tensor};
use geo::Rect;
use indicatif::ProgressBar;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;
use std::time::Instant;

/// The weights a run starts from.
struct StartWeights {
    path: PathBuf,
    weights: Weights,
}

/// The ground a run trains and validates on, and its places.
struct GroundPlan {
    mosaic: Mosaic,
    levels: Vec<Level>,
    holdout: Rect,
    guard: Metres,
    train_places: Vec<Place>,
    val_places: Vec<Place>,
    train_style: PhotoStyle,
    val_style: PhotoStyle,
}

/// The cached views of both sets.
struct Caches {
    train: ViewSet,
    val: ViewSet,
    shape: RecordShape,
    /// The cache stream of the height branch's inputs, then the place branch's.
    stream_of: (usize, usize),
    seconds: f64,
}

/// Where the loop ended.
struct Trained {
    trainee: Trainee,
    meta: CheckpointMeta,
    first_step: usize,
    views_done: usize,
    seconds: f64,
}

/// One cache to fill: a set of places and how their views are made.
struct CacheJob<'a> {
    file: &'static str,
    what: &'static str,
    places: &'a [Place],
    per_place: usize,
    style: &'a PhotoStyle,
    seed: u64,
}

/// A training run after its options are checked.
pub(super) struct TrainRun<'a> {
    recipe: &'a Recipe,
    o: &'a TrainOptions,
    start: StartWeights,
    ground: GroundPlan,
    recipe_sha: String,
}

impl<'a> TrainRun<'a> {
    /// The start weights and the ground, with their places drawn.
    pub(super) fn start(recipe: &'a Recipe, o: &'a TrainOptions) -> Result<TrainRun<'a>, TrainError> {
        let path = match &o.init {
            Some(p) => p.clone(),
            None => Encoder::weights_of(recipe, None)?,
        };
        let weights = weights::load(&path, &Device::Cpu)?;
        Ok(TrainRun {
            recipe,
            o,
            start: StartWeights { path, weights },
            ground: ground(recipe, o)?,
            recipe_sha: crate::checksum::sha256_hex(recipe.text.as_bytes()),
        })
    }

    /// The caches, the loop, the trained weights and the report.
    pub(super) fn finish(self) -> Result<TrainSummary, TrainError> {
        let caches = self.caches()?;
        let trained = self.train_loop(&caches)?;
        self.save_weights(&trained)?;
        self.report(caches, trained)
    }

    /// The fingerprint of one cache: what made its records.
    fn cache_fingerprint(&self, job: &CacheJob, streams: usize) -> serde_json::Value {
        let places = serde_json::to_string(job.places).expect("places serialise");
        serde_json::json!({
            "what": job.file.trim_end_matches(".f16"),
            "hevpr_version": env!("CARGO_PKG_VERSION"),
            "weights_sha256": self.start.weights.identity.weights_sha256,
            "recipe_sha256": self.recipe_sha,
            "branch": self.o.branch,
            "streams": streams,
            "places": crate::checksum::sha256_hex(places.as_bytes()),
            "style": job.style,
            "per_place": job.per_place,
            "seed": self.o.schedule.seed,
            "precision": self.o.precision,
        })
    }

    fn train_job(&self) -> CacheJob<'_> {
        CacheJob {
            file: "train.f16",
            what: "training",
            places: &self.ground.train_places,
            per_place: self.o.sampling.photos_per_place + 1,
            style: &self.ground.train_style,
            seed: self.o.schedule.seed,
        }
    }

    /// The backbone pass over every view of both sets, into the work folder's caches (resumed after
    /// their complete records).
    fn caches(&self) -> Result<Caches, TrainError> {
        let w = &self.start.weights;
        let cfg = &w.config;
        // The backbone pass for the cache reads the start tensors; the file is read once.
        let encoder = Encoder::from_weights(
            Weights {
                config: cfg.clone(),
                identity: w.identity.clone(),
                tensors: w.tensors.clone(),
            },
            crate::encoder::default_device(),
            self.o.precision,
        )?;
        let streams = if self.o.branch == BranchChoice::Both && !same_norm_a(cfg, &w.tensors)? {
            2
        } else {
            1
        };
        let shape = RecordShape {
            streams,
            depth: cfg.depth,
            tokens: cfg.grid() * cfg.grid() + 1,
            dim: cfg.hidden,
        };
        let t = Instant::now();
        let train = self.cache(&encoder, shape, &self.train_job())?;
        let val_job = CacheJob {
            file: "val.f16",
            what: "validation",
            places: &self.ground.val_places,
            per_place: 2,
            style: &self.ground.val_style,
            seed: self.o.schedule.seed ^ 0x0A11_DA7E,
        };
        let val = self.cache(&encoder, shape, &val_job)?;
        Ok(Caches {
            train,
            val,
            shape,
            stream_of: (0, if streams == 2 { 1 } else { 0 }),
            seconds: t.elapsed().as_secs_f64(),
        })
    }

    /// Renders and encodes the views of `job`'s places into its cache, resuming after its complete
    /// records.
    fn cache(&self, encoder: &Encoder, shape: RecordShape, job: &CacheJob) -> Result<ViewSet, TrainError> {
        let path = self.o.work.join("cache").join(job.file);
        let mut w = CacheWriter::open(&path, shape, &self.cache_fingerprint(job, shape.streams))?;
        let per_place = job.per_place;
        let total = job.places.len() * per_place;
        let bar = crate::progress::bar(self.o.progress, total as u64, &format!("caching {} views", job.what));
        bar.set_position(w.len.min(total) as u64);
        let camera = self.recipe.camera();
        let scene = Scene {
            mosaic: &self.ground.mosaic,
            camera: &camera,
            levels: &self.ground.levels,
        };
        let size = encoder.config.image_size as u32;
        let mut reader = self.ground.mosaic.reader()?;
        let model = encoder.model().branches();
        let mut first = w.len / per_place;
        while first < job.places.len() {
            let mut images = Vec::new();
            let mut p = first;
            while p < job.places.len() && images.len() < self.o.batch_size.max(per_place) {
                let seed = job.seed ^ (p as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
                let spec = views::ViewSpec {
                    views: per_place,
                    size,
                    style: job.style,
                    seed,
                };
                images.extend(views::render_place(&mut reader, scene, &job.places[p], &spec)?);
                p += 1;
            }
            let skip = w.len - first * per_place;
            let x = crate::encoder::preprocess::batch(&images[skip..], size as usize, &Device::Cpu)?;
            let blocks = encoder.model().blocks(&x.to_device(encoder.device())?)?;
            // Stream 0 feeds the height branch when it is trained (else the place branch); stream 1,
            // when there is one, the place branch.
            let mut streams = vec![if self.o.branch.he() {
                model.he_inputs(&blocks)?
            } else {
                model.vpr_inputs(&blocks)?
            }];
            if shape.streams == 2 {
                streams.push(model.vpr_inputs(&blocks)?);
            }
            for i in 0..images.len() - skip {
                let record: Vec<Vec<Tensor>> = streams
                    .iter()
                    .map(|s| s.iter().map(|t| t.get(i)?.to_device(&Device::Cpu)).collect())
                    .collect::<candle_core::Result<_>>()?;
                w.append(&record)?;
                bar.inc(1);
            }
            first = p;
        }
        bar.finish_and_clear();
        Ok(ViewSet {
            places: job.places.to_vec(),
            per_place,
            cache: super::cache::Cache::open(&path, shape, total)?,
        })
    }

    /// What a checkpoint must have been written by to be resumed.
    fn run_fingerprint(&self, streams: usize) -> serde_json::Value {
        let (o, s) = (self.o, &self.o.schedule);
        serde_json::json!({
            "weights_sha256": self.start.weights.identity.weights_sha256,
            "recipe_sha256": self.recipe_sha,
            "config": self.start.weights.config,
            "branch": o.branch,
            "holdout": o.holdout.to_string(),
            "seed": s.seed,
            "places_per_batch": s.places_per_batch,
            "views": s.views,
            "lr": s.lr,
            "weight_decay": s.weight_decay,
            "heading_known": o.sampling.heading_known,
            "dropout": s.dropout,
            "train_cache": self.cache_fingerprint(&self.train_job(), streams),
        })
    }

    /// The variables, the optimiser and where a resumed run stands.
    fn resume(&self, streams: usize) -> Result<(Trainee, AdamW, CheckpointMeta), TrainError> {
        let s = &self.o.schedule;
        let trainee = Trainee::new(&self.start.weights.config, &self.start.weights.tensors, self.o.branch)?;
        let mut opt = AdamW::new(&trainee.vars, s.lr, s.weight_decay)?;
        let fingerprint = self.run_fingerprint(streams);
        let ckpt = self.o.work.join(CHECKPOINT);
        let mut meta = CheckpointMeta {
            step: 0,
            fingerprint: fingerprint.clone(),
            history: Vec::new(),
            validation: Vec::new(),
            batch_places: Vec::new(),
        };
        if self.o.resume && ckpt.exists() {
            meta = load_checkpoint(&ckpt, &trainee, &mut opt)?;
            if meta.fingerprint != fingerprint {
                return Err(TrainError::OtherRun { path: ckpt });
            }
        } else if ckpt.exists() {
            std::fs::remove_file(&ckpt).at(&ckpt)?;
        }
        Ok((trainee, opt, meta))
    }

    /// The optimiser's steps, validated and checkpointed on the way.
    fn train_loop(&self, c: &Caches) -> Result<Trained, TrainError> {
        let s = &self.o.schedule;
        let (trainee, mut opt, mut meta) = self.resume(c.shape.streams)?;
        let ckpt = self.o.work.join(CHECKPOINT);
        let bar = crate::progress::bar(self.o.progress, s.steps as u64, "training");
        bar.set_position(meta.step as u64);
        let t = Instant::now();
        let first_step = meta.step;
        let mut views_done = 0usize;
        if meta.validation.is_empty() {
            meta.validation
                .push(validate(&trainee, &c.val, c.stream_of, self.o.branch, 0)?);
        }
        while meta.step < s.steps {
            let step = meta.step + 1;
            let (log, views) = self.step(step, &trainee, &mut opt, c, &mut meta.batch_places, &bar)?;
            views_done += views;
            meta.step = step;
            meta.history.push(log);
            if step.is_multiple_of(s.val_every.max(1)) || step == s.steps {
                meta.validation
                    .push(validate(&trainee, &c.val, c.stream_of, self.o.branch, step)?);
            }
            if step.is_multiple_of(s.checkpoint_every.max(1)) || step == s.steps {
                save_checkpoint(&ckpt, &trainee, &opt, &meta)?;
            }
            let last = meta.history.last().expect("logged");
            let rate = (step - first_step) as f64 / t.elapsed().as_secs_f64().max(1e-9);
            bar.set_message(format!(
                "loss place {} height {} | {rate:.2} steps/s",
                last.place_loss.map_or("-".into(), |l| format!("{l:.4}")),
                last.height_loss.map_or("-".into(), |l| format!("{l:.4}")),
            ));
            bar.inc(1);
        }
        bar.finish_and_clear();
        Ok(Trained {
            trainee,
            meta,
            first_step,
            views_done,
            seconds: t.elapsed().as_secs_f64(),
        })
    }

    /// One optimiser step: its batches' losses, the gradient step, and the check that nothing diverged.
    /// Returns its log and the views it read.
    fn step(
        &self,
        step: usize,
        t: &Trainee,
        opt: &mut AdamW,
        c: &Caches,
        batch_places: &mut Vec<usize>,
        bar: &ProgressBar,
    ) -> Result<(StepLog, usize), TrainError> {
        let s = &self.o.schedule;
        let ckpt = self.o.work.join(CHECKPOINT);
        let mut rng = step_rng(s.seed, step);
        let dropout = s
            .dropout
            .then(|| Dropout::new(ChaCha8Rng::seed_from_u64(rng.random()), 0.1, 0.3));
        let shape = BatchShape {
            places: s.places_per_batch,
            views: s.views,
        };
        let ms = MultiSimilarity::default();
        let mut log = StepLog {
            step,
            place_loss: None,
            height_loss: None,
            place_pairs: (0, 0),
            height_pairs: (0, 0),
        };
        let (mut total, mut views): (Option<Tensor>, usize) = (None, 0);
        if self.o.branch.vpr() {
            let (idx, labels) = place_batch(&c.train, &self.ground.levels, shape, &mut rng);
            batch_places.push(idx.len() / s.views);
            let x = c.train.cache.inputs(&idx, c.stream_of.1, &Device::Cpu)?;
            let (l, mined) = loss::loss(&t.branches.place(&x, dropout.as_ref())?, &labels, &ms)?;
            log.place_loss = Some(l.to_scalar::<f32>()?);
            log.place_pairs = (mined.positives(), mined.negatives());
            views += idx.len();
            total = Some(l);
        }
        if self.o.branch.he() {
            let (idx, labels) = height_batch(&c.train, shape, &mut rng);
            let x = c.train.cache.inputs(&idx, c.stream_of.0, &Device::Cpu)?;
            let (l, mined) = loss::loss(&t.branches.height(&x, dropout.as_ref())?, &labels, &ms)?;
            log.height_loss = Some(l.to_scalar::<f32>()?);
            log.height_pairs = (mined.positives(), mined.negatives());
            views += idx.len();
            total = Some(match total {
                Some(t) => (t + l)?,
                None => l,
            });
        }
        let total = total.expect("a branch is trained");
        let diverged = |loss: f32| {
            bar.abandon();
            TrainError::Diverged {
                step,
                loss,
                checkpoint: if ckpt.exists() {
                    ckpt.display().to_string()
                } else {
                    "none yet".into()
                },
            }
        };
        let value = total.to_scalar::<f32>()?;
        if !value.is_finite() {
            return Err(diverged(value));
        }
        opt.step(&t.vars, &total.backward()?)?;
        // A finite loss can still leave weights at infinity; the next forward pass would then be NaN.
        let blew_up = t.vars.iter().any(|(_, v)| {
            v.as_tensor()
                .sum_all()
                .and_then(|s| s.to_scalar::<f32>())
                .is_ok_and(|s| !s.is_finite())
        });
        if blew_up {
            return Err(diverged(f32::NAN));
        }
        Ok((log, views))
    }

    /// The mean of the last 20 logged losses of one branch.
    fn final_loss(meta: &CheckpointMeta, of: fn(&StepLog) -> Option<f32>) -> Option<f32> {
        let v: Vec<f32> = meta.history.iter().rev().take(20).filter_map(of).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f32>() / v.len() as f32)
    }

    /// The trained weights file: the start tensors with the trained ones in place, and its provenance.
    fn save_weights(&self, r: &Trained) -> Result<(), TrainError> {
        let (o, s, start) = (self.o, &self.o.schedule, &self.start.weights);
        let mut tensors = start.tensors.clone();
        for (name, v) in &r.trainee.vars {
            tensors.insert(name.clone(), v.as_tensor().detach());
        }
        let training = Training {
            recipe_sha256: self.recipe_sha.clone(),
            holdout: o.holdout.to_string(),
            guard_m: self.ground.guard.0,
            branch: o.branch.to_string(),
            heading: if o.sampling.heading_known { "known" } else { "unknown" }.into(),
            realism: o.sampling.realism,
            seed: s.seed,
            steps: s.steps,
            places_per_batch: s.places_per_batch,
            views: s.views,
            lr: s.lr,
            final_place_loss: Self::final_loss(&r.meta, |l| l.place_loss),
            final_height_loss: Self::final_loss(&r.meta, |l| l.height_loss),
            hevpr_version: env!("CARGO_PKG_VERSION").into(),
            start_weights_sha256: start.identity.weights_sha256.clone(),
            backbone_source: start.identity.source.clone(),
        };
        let identity = weights::Identity {
            architecture: start.config.architecture.clone(),
            source: format!(
                "{}; branches trained by hevpr train ({} steps, holdout {}, seed {}, realism {})",
                start.identity.source, s.steps, o.holdout, s.seed, o.sampling.realism
            ),
            seed: start.identity.seed,
            weights_sha256: String::new(),
            training: Some(training),
        };
        let config = start.config.clone();
        weights::save(
            &o.out,
            &Weights {
                config,
                identity,
                tensors,
            },
        )?;
        Ok(())
    }

    /// The summary, its curves, the holdout evaluation and training.json.
    fn report(self, c: Caches, r: Trained) -> Result<TrainSummary, TrainError> {
        let (o, s) = (self.o, &self.o.schedule);
        let batches = &r.meta.batch_places;
        let mut summary = TrainSummary {
            steps: s.steps,
            train_places: c.train.places.len(),
            val_places: c.val.places.len(),
            train_views: c.train.cache.len(),
            val_views: c.val.cache.len(),
            cache_bytes: (c.train.cache.len() + c.val.cache.len()) as u64 * c.shape.bytes(),
            cache_s: c.seconds,
            train_s: r.seconds,
            steps_per_s: (s.steps - r.first_step) as f64 / r.seconds.max(1e-9),
            views_per_s: r.views_done as f64 / r.seconds.max(1e-9),
            mean_places_per_batch: batches.iter().sum::<usize>() as f64 / batches.len().max(1) as f64,
            guard_m: self.ground.guard.0,
            final_place_loss: Self::final_loss(&r.meta, |l| l.place_loss),
            final_height_loss: Self::final_loss(&r.meta, |l| l.height_loss),
            history: r.meta.history,
            validation: r.meta.validation,
            evaluation: None,
        };
        let report = report_dir(&o.out);
        std::fs::create_dir_all(&report).at(&report)?;
        curves::draw(&report.join("curves.png"), &summary)?;
        if o.sampling.eval_queries > 0 {
            let h = holdout::Holdout {
                recipe: self.recipe,
                mosaic: &self.ground.mosaic,
                rect: &self.ground.holdout,
            };
            summary.evaluation = Some(h.evaluate(&self.start.path, o, &report)?);
        }
        let json = report.join("training.json");
        let text = serde_json::to_string_pretty(&summary).expect("the summary serialises");
        crate::staging::write_atomic(&json, text.as_bytes())?;
        Ok(summary)
    }
}

/// The mission area, the holdout in it and the places of both sets.
fn ground(recipe: &Recipe, o: &TrainOptions) -> Result<GroundPlan, TrainError> {
    let mut mosaic = Mosaic::open(recipe)?;
    mosaic.resolve_stretches()?;
    let area = crate::tiles::mission_area(recipe, &mosaic)?.rect;
    crate::tiles::check_scale(recipe, &mosaic, &area)?;
    let holdout_error = |problem: String| TrainError::Holdout {
        recipe: recipe.path.clone(),
        holdout: o.holdout.to_string(),
        problem,
    };
    let holdout = o
        .holdout
        .rect(&area)
        .ok_or_else(|| holdout_error("lies outside the mission area".into()))?;
    let camera = recipe.camera();
    let levels = recipe.levels();
    let train_style = PhotoStyle::training(o.sampling.heading_known, o.sampling.realism);
    let val_style = PhotoStyle::validation(o.sampling.heading_known, o.sampling.realism);
    let guard = views::guard_band(&levels);
    let g = Ground { area, holdout, guard };
    let scene = Scene {
        mosaic: &mosaic,
        camera: &camera,
        levels: &levels,
    };
    let draw = |style, per_level| PlaceDraw {
        area: &area,
        style,
        per_level,
        min_valid: recipe.tiles.min_valid_fraction,
    };
    let mut reader = mosaic.reader()?;
    let mut rng = ChaCha8Rng::seed_from_u64(o.schedule.seed);
    let train_draw = draw(&train_style, o.sampling.places_per_level);
    let train_places = views::sample_places(&mut reader, scene, &train_draw, |x, y, h| g.trains(x, y, h), &mut rng)?;
    if train_places.is_empty() {
        return Err(holdout_error(format!(
            "with its {:.0} m guard band leaves no training ground at any level",
            guard.0
        )));
    }
    let mut val_rng = ChaCha8Rng::seed_from_u64(o.schedule.seed ^ 0x005E_ED0F_0A11);
    let val_draw = draw(&val_style, o.sampling.val_places_per_level);
    let val_places = views::sample_places(
        &mut reader,
        scene,
        &val_draw,
        |x, y, h| g.validates(x, y, h),
        &mut val_rng,
    )?;
    drop(reader);
    if train_places.len() < o.schedule.places_per_batch {
        return Err(TrainError::TooFewPlaces {
            recipe: recipe.path.clone(),
            holdout: o.holdout.to_string(),
            have: train_places.len(),
            need: o.schedule.places_per_batch,
        });
    }
    if val_places.is_empty() {
        return Err(holdout_error("is too small to hold one validation place".into()));
    }
    Ok(GroundPlan {
        mosaic,
        levels,
        holdout,
        guard,
        train_places,
        val_places,
        train_style,
        val_style,
    })
}
