//! The encoder worker: one thread owns the model, takes the queries waiting in its queue as one batch
//! (never waiting for more), encodes them in one pass and searches them as one batch on one snapshot.

use super::error::ApiError;
use super::snapshot::Snapshots;
use crate::encoder::Encoder;
use crate::search::{Answer, LookupOptions, Queries, Searcher};
use image::Rgb32FImage;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::mpsc::Receiver;
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::oneshot;

/// One query waiting for the encoder: a preprocessed square image.
pub struct Job {
    pub image: Rgb32FImage,
    pub opts: LookupOptions,
    pub queued: Instant,
    pub reply: oneshot::Sender<Result<Located, ApiError>>,
}

/// A query's answer with the snapshot it came from.
pub struct Located {
    pub answer: Answer,
    pub snapshot: Arc<Searcher>,
    pub queue_ms: f64,
    pub batch: usize,
}

/// Runs until every sender of `jobs` is dropped.
pub fn run(encoder: Encoder, snapshots: Arc<Snapshots>, jobs: Receiver<Job>, max_batch: usize) {
    while let Ok(first) = jobs.recv() {
        let mut batch = vec![first];
        while batch.len() < max_batch {
            match jobs.try_recv() {
                Ok(j) => batch.push(j),
                Err(_) => break,
            }
        }
        let queue_ms: Vec<f64> = batch.iter().map(|j| j.queued.elapsed().as_secs_f64() * 1e3).collect();
        let results = catch_unwind(AssertUnwindSafe(|| locate(&encoder, &snapshots, &batch)))
            .unwrap_or_else(|_| Err(ApiError::internal("the encoder worker panicked on this batch")));
        let n = batch.len();
        match results {
            Ok(results) => {
                for ((job, (answer, snapshot)), queue_ms) in batch.into_iter().zip(results).zip(queue_ms) {
                    let _ = job.reply.send(Ok(Located {
                        answer,
                        snapshot,
                        queue_ms,
                        batch: n,
                    }));
                }
            }
            Err(e) => {
                for job in batch {
                    let _ = job.reply.send(Err(e.clone()));
                }
            }
        }
    }
}

type Results = Vec<(Answer, Arc<Searcher>)>;

fn locate(encoder: &Encoder, snapshots: &Snapshots, batch: &[Job]) -> Result<Results, ApiError> {
    let images: Vec<Rgb32FImage> = batch.iter().map(|j| j.image.clone()).collect();
    let t = Instant::now();
    let d = encoder
        .encode_images(&images, images.len())
        .map_err(ApiError::internal)?;
    let encode_ms = t.elapsed().as_secs_f64() * 1e3 / images.len() as f64;
    let snapshot = snapshots.current();
    let mut out: Vec<Option<Answer>> = vec![None; batch.len()];
    // Queries with the same options are searched together.
    let mut groups: Vec<LookupOptions> = Vec::new();
    for j in batch {
        if !groups.contains(&j.opts) {
            groups.push(j.opts);
        }
    }
    for opts in groups {
        let who: Vec<usize> = (0..batch.len()).filter(|&i| batch[i].opts == opts).collect();
        let rows = |v: &[f32], dim: usize| -> Vec<f32> {
            who.iter().flat_map(|&i| v[i * dim..(i + 1) * dim].to_vec()).collect()
        };
        let (height, place) = (rows(&d.height, d.height_dim), rows(&d.place, d.place_dim));
        let q = Queries {
            height: &height,
            place: &place,
            count: who.len(),
        };
        let answers = snapshot.locate_batch(q, opts).map_err(ApiError::internal)?;
        for (&i, mut a) in who.iter().zip(answers) {
            a.times.encode_ms = encode_ms;
            out[i] = Some(a);
        }
    }
    Ok(out
        .into_iter()
        .map(|a| (a.expect("every query answered"), snapshot.clone()))
        .collect())
}
