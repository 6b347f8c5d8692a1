//! The encoder worker: one thread owns the model, takes the queries waiting in its queue as one batch
//! (never waiting for more), encodes them in one pass and searches them as one batch on one snapshot.

use super::error::ApiError;
use super::snapshot::{Served, Snapshots};
use crate::encoder::Encoder;
use crate::search::PreparedPhoto;
use crate::search::{Answer, LookupOptions, QueryBatch};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::mpsc::Receiver;
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::oneshot;

/// One query waiting for the encoder: its preprocessed square images (one per rotation searched).
pub struct Job {
    pub prepared: PreparedPhoto,
    pub opts: LookupOptions,
    pub queued: Instant,
    pub reply: oneshot::Sender<Result<Located, ApiError>>,
}

/// A query's answer with the snapshot it came from.
pub struct Located {
    pub answer: Answer,
    pub snapshot: Served,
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

type Results = Vec<(Answer, Served)>;

fn locate(encoder: &Encoder, snapshots: &Snapshots, batch: &[Job]) -> Result<Results, ApiError> {
    let photos: Vec<PreparedPhoto> = batch.iter().map(|j| j.prepared.clone()).collect();
    let opts: Vec<LookupOptions> = batch.iter().map(|j| j.opts).collect();
    let images = photos.iter().map(|p| p.images.len()).sum();
    let q = QueryBatch::encode_prepared(encoder, &photos, images).map_err(ApiError::internal)?;
    let snapshot = snapshots.served();
    let answers = q.answer(&snapshot.searcher, &opts).map_err(ApiError::internal)?;
    Ok(answers.into_iter().map(|a| (a, snapshot.clone())).collect())
}
