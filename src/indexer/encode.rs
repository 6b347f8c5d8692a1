//! The read and encode stages: tile windows are read in parallel (one GDAL reader per worker) on a
//! reader thread that feeds encoder batches through a bounded queue, so memory stays flat; windows whose
//! pixels an earlier snapshot already encoded keep their descriptors.

use super::BuildError;
use crate::checksum::sha256_hex;
use crate::encoder::Encoder;
use crate::imagery::{GroundWindow, Mosaic, TilePixels};
use indicatif::ProgressBar;
use std::sync::mpsc::sync_channel;
use std::time::{Duration, Instant};

/// Time per stage, and how many windows were encoded or kept.
#[derive(Default)]
pub(super) struct Timings {
    pub read: Duration,
    pub encode: Duration,
    pub write: Duration,
    pub encoded: usize,
    pub reused: usize,
}

/// What is kept of a tile's pixels once encoded: their hash and the sources that gave them.
pub(super) struct Provenance {
    pub fingerprint: String,
    pub sources: Vec<usize>,
}

impl Provenance {
    /// The names of the sources that gave pixels (`;`-joined), and their dates when known.
    pub fn names_and_dates(&self, mosaic: &Mosaic) -> (String, Option<String>) {
        let names = self
            .sources
            .iter()
            .map(|&i| mosaic.sources[i].name.as_str())
            .collect::<Vec<_>>()
            .join(";");
        let dates: Vec<&str> = self
            .sources
            .iter()
            .filter_map(|&i| mosaic.sources[i].date.as_deref())
            .collect();
        (names, (!dates.is_empty()).then(|| dates.join(";")))
    }
}

/// One valid window: its index in the input, its provenance, its height and place descriptors.
pub(super) struct Encoded {
    pub index: usize,
    pub provenance: Provenance,
    pub height: Vec<f32>,
    pub place: Vec<f32>,
}

/// Descriptors kept from the previous snapshot: (window index, pixel fingerprint) -> (height, place).
pub(super) type ReuseFn<'a> = &'a dyn Fn(usize, &str) -> Option<(Vec<f32>, Vec<f32>)>;

/// How windows are read and encoded.
pub(super) struct ReadJob<'a> {
    pub mosaic: &'a Mosaic,
    pub encoder: &'a Encoder,
    pub px: usize,
    pub batch: usize,
    pub min_valid: f64,
}

/// A hash of the pixels a descriptor was computed from.
fn fingerprint(p: &TilePixels) -> String {
    sha256_hex(&p.rgb)[..32].to_string()
}

/// Tiles read in parallel (one reader per worker) for one encoder batch.
fn read_batch(mosaic: &Mosaic, windows: &[GroundWindow], px: usize) -> Result<Vec<TilePixels>, BuildError> {
    mosaic.read_each(windows, px, |_, pixels| Ok::<_, BuildError>(pixels))
}

impl ReadJob<'_> {
    /// Reads `windows` and encodes the valid ones whose descriptors `reuse` does not give; returns them in
    /// input order.
    pub fn run(
        &self,
        windows: &[GroundWindow],
        reuse: ReuseFn,
        bar: &ProgressBar,
        t: &mut Timings,
    ) -> Result<Vec<Encoded>, BuildError> {
        let (mosaic, px, batch) = (self.mosaic, self.px, self.batch);
        let (tx, rx) = sync_channel::<Result<(usize, Vec<TilePixels>, Duration), BuildError>>(2);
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
                let mut fresh = Vec::new();
                for (j, p) in pixels.into_iter().enumerate() {
                    if p.valid_fraction < self.min_valid {
                        continue;
                    }
                    let index = first + j;
                    let fp = fingerprint(&p);
                    match reuse(index, &fp) {
                        Some((height, place)) => {
                            t.reused += 1;
                            out.push(Encoded {
                                index,
                                provenance: Provenance {
                                    fingerprint: fp,
                                    sources: p.sources,
                                },
                                height,
                                place,
                            });
                        }
                        None => fresh.push((index, fp, p)),
                    }
                }
                if fresh.is_empty() {
                    continue;
                }
                let start = Instant::now();
                let images: Vec<_> = fresh.iter().map(|(_, _, p)| p.to_rgb32f()).collect();
                let d = self.encoder.encode_images(&images, batch)?;
                t.encode += start.elapsed();
                t.encoded += fresh.len();
                for (k, (index, fp, p)) in fresh.into_iter().enumerate() {
                    out.push(Encoded {
                        index,
                        provenance: Provenance {
                            fingerprint: fp,
                            sources: p.sources,
                        },
                        height: d.height_row(k).to_vec(),
                        place: d.place_row(k).to_vec(),
                    });
                }
            }
            Ok::<(), BuildError>(())
        })?;
        out.sort_by_key(|e| e.index);
        Ok(out)
    }
}
