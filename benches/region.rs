//! A region-sized compact index (issue 35). N place descriptors (default 2,000,000) are drawn to match
//! the sample database's: each the sample's mean plus a combination of four of its centred descriptors
//! with Gaussian weights of unit squared sum (so the mean and covariance are the sample's), normalised.
//! They are written as real place shards (f16, 2,048 rows each) under OUT/region/place, an ivf-pq index
//! (256 bytes per tile, 1,024 lists) is trained on 65,536 of them and encodes all, and Q queries (a
//! tile's descriptor plus another combination at 0.6 of its weight, normalised: the same place looking
//! different) are looked up through `CompactIndex::search`, the code scan and the exact re-ranking of
//! the short list read from the shards on disk (every shard's footer read before the first lookup, as a
//! database's level load does). Reported at nested prefixes of 10^4 to N tiles, each probe count and
//! re-rank length: time per lookup (scan, re-rank), recall@100 (whether exact search's best tile is
//! among the 100 answered) and R@1 against exact search over the same f16 descriptors, and the index's
//! bytes in memory. It writes what benches/region_faiss.py needs to run FAISS IndexIVFPQ on the same
//! data. Run through `bash benches/region.sh`. A rerun of the same region reuses OUT/cache (the exact
//! answers, the codebooks and the codes) and times the lookups only.
//!
//! Environment: HEVPR_BENCH_DB (build/sample-db), HEVPR_BENCH_OUT (build/bench-region), HEVPR_REGION_TILES
//! (2000000), HEVPR_REGION_QUERIES (200), HEVPR_REGION_PROBES (16,32,64), HEVPR_REGION_RERANK (100,400).

use hevpr::database::{IndexEntry, IndexFile};
use hevpr::kernel::products_into;
use hevpr::quantise::{training_rows, Codebooks, IndexKind, IndexSpec};
use hevpr::search::{CompactIndex, IndexParams, LevelCodes, Searcher, ShardCodes};
use hevpr::shards::{self, CodebookTables, DescriptorColumn, DescriptorDtype, PlaceRecord, SHARD_ROWS};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

const SEED: u64 = 35;
const MIX: usize = 4;
const LOOK: f32 = 0.6;

fn env_or(name: &str, default: &str) -> String {
    std::env::var(name).unwrap_or_else(|_| default.to_string())
}

/// The sample's mean and centred descriptors, the model every region descriptor is drawn from.
struct Model {
    dims: usize,
    mean: Vec<f32>,
    centred: Vec<f32>,
    rows: usize,
}

impl Model {
    fn load(db: &Path) -> Model {
        let s = Searcher::open(db).unwrap_or_else(|e| panic!("{e}: run scripts/sample.sh first"));
        let dims = s.manifest.encoder.place_dims;
        let mut all = Vec::new();
        for (lm, _) in s.levels_with_shards().unwrap() {
            for r in 0..lm.descriptors.rows() {
                all.extend(lm.descriptors.row_f32(r));
            }
        }
        let rows = all.len() / dims;
        let mut mean = vec![0f32; dims];
        for row in all.chunks_exact(dims) {
            for (m, v) in mean.iter_mut().zip(row) {
                *m += v / rows as f32;
            }
        }
        for row in all.chunks_exact_mut(dims) {
            for (v, m) in row.iter_mut().zip(&mean) {
                *v -= m;
            }
        }
        Model {
            dims,
            mean,
            centred: all,
            rows,
        }
    }

    /// A combination of `MIX` centred sample descriptors with unit squared weights, from `rng`.
    fn mix(&self, rng: &mut rand_chacha::ChaCha8Rng, out: &mut [f32], scale: f32) {
        let w: Vec<f32> = (0..MIX).map(|_| StandardNormal.sample(rng)).collect();
        let norm = w.iter().map(|x| x * x).sum::<f32>().sqrt();
        for &wk in &w {
            let j = rng.random_range(0..self.rows);
            let c = &self.centred[j * self.dims..(j + 1) * self.dims];
            for (o, v) in out.iter_mut().zip(c) {
                *o += scale * wk / norm * v;
            }
        }
    }

    /// Region descriptor `i`, as stored (rounded through f16).
    fn row(&self, i: usize, out: &mut [f32]) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(SEED ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        out.copy_from_slice(&self.mean);
        self.mix(&mut rng, out, 1.0);
        normalise(out);
        for v in out.iter_mut() {
            *v = half::f16::from_f32(*v).to_f32();
        }
    }

    fn rows(&self, range: std::ops::Range<usize>) -> Vec<f32> {
        let mut out = vec![0f32; range.len() * self.dims];
        out.par_chunks_mut(self.dims)
            .zip(range.into_par_iter())
            .for_each(|(o, i)| self.row(i, o));
        out
    }
}

fn normalise(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.iter_mut().for_each(|x| *x /= n);
}

fn record(i: usize) -> PlaceRecord {
    PlaceRecord {
        tile_id: format!("r{i:07}"),
        level: 0,
        height_m: 300.0,
        footprint_m: 420.0,
        x: (i % 1000) as f64 * 125.0,
        y: (i / 1000) as f64 * 125.0,
        lon: 0.0,
        lat: 0.0,
        source: "synthetic".into(),
        source_date: None,
        source_fingerprint: String::new(),
    }
}

fn as_bytes<T>(v: &[T]) -> &[u8] {
    // SAFETY: f32 and u32 are plain old data; the slice is read as bytes only.
    unsafe { std::slice::from_raw_parts(v.as_ptr() as *const u8, std::mem::size_of_val(v)) }
}

fn rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
        })
        .map_or(0, |kb| kb * 1024)
}

fn main() {
    let db = PathBuf::from(env_or("HEVPR_BENCH_DB", "build/sample-db"));
    let out = PathBuf::from(env_or("HEVPR_BENCH_OUT", "build/bench-region"));
    let n: usize = env_or("HEVPR_REGION_TILES", "2000000").parse().unwrap();
    let q_count: usize = env_or("HEVPR_REGION_QUERIES", "200").parse().unwrap();
    let probes: Vec<usize> = env_or("HEVPR_REGION_PROBES", "16,32,64")
        .split(',')
        .map(|p| p.parse().unwrap())
        .collect();
    let reranks: Vec<usize> = env_or("HEVPR_REGION_RERANK", "100,400")
        .split(',')
        .map(|p| p.parse().unwrap())
        .collect();
    let (bytes, lists) = (256usize, 1024usize);
    // What a rerun of the same region reuses: the exact answers, the codebooks and the codes.
    let cache = out.join(format!("cache/n{n}-q{q_count}-seed{SEED}-b{bytes}-l{lists}"));
    std::fs::create_dir_all(&cache).unwrap();
    std::fs::create_dir_all(&out).unwrap();
    let model = Model::load(&db);
    let dims = model.dims;
    let shard_count = n.div_ceil(SHARD_ROWS);
    let checkpoints: Vec<usize> = [10_000usize, 100_000, 1_000_000, n]
        .iter()
        .filter(|&&c| c <= n)
        .map(|&c| (c.div_ceil(SHARD_ROWS) * SHARD_ROWS).min(n))
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    eprintln!("region: {n} tiles of {dims} dims in {shard_count} shards, checkpoints {checkpoints:?}");

    // Queries: a tile of the region, looking different.
    let mut qrng = rand_chacha::ChaCha8Rng::seed_from_u64(SEED + 1);
    let targets: Vec<usize> = (0..q_count).map(|_| qrng.random_range(0..checkpoints[0])).collect();
    let mut queries = vec![0f32; q_count * dims];
    for (q, &t) in queries.chunks_exact_mut(dims).zip(&targets) {
        model.row(t, q);
        model.mix(&mut qrng, q, LOOK);
        normalise(q);
    }

    // The region's shards, and exact search's best row of each query at each checkpoint.
    let region = out.join("region");
    let place_dir = region.join("place");
    std::fs::create_dir_all(&place_dir).unwrap();
    let exact_file = cache.join("exact.json");
    let (exact, shard_paths, write_s): (Vec<Vec<usize>>, Vec<String>, f64) = match std::fs::read(&exact_file) {
        Ok(b) => {
            eprintln!("  shards and exact answers from {}", exact_file.display());
            serde_json::from_slice(&b).unwrap()
        }
        Err(_) => {
            let t = Instant::now();
            let mut best = vec![(f32::NEG_INFINITY, 0usize); q_count];
            let mut exact: Vec<Vec<usize>> = Vec::new();
            let mut shard_paths = Vec::new();
            let projjson = r#"{"type":"ProjectedCRS","name":"synthetic region"}"#;
            for s in 0..shard_count {
                let range = s * SHARD_ROWS..((s + 1) * SHARD_ROWS).min(n);
                let rows = model.rows(range.clone());
                let m = range.len();
                let mut scores = vec![0f32; q_count * m];
                products_into(&mut scores, &queries, q_count, &rows, m, dims);
                for (qi, row) in scores.chunks_exact(m).enumerate() {
                    for (k, &v) in row.iter().enumerate() {
                        if v > best[qi].0 {
                            best[qi] = (v, range.start + k);
                        }
                    }
                }
                if checkpoints.contains(&range.end) {
                    exact.push(best.iter().map(|b| b.1).collect());
                }
                let stem = format!("part-{s:05}");
                let existing = std::fs::read_dir(&place_dir)
                    .unwrap()
                    .filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .find(|f| f.starts_with(&format!("{stem}-")) && f.ends_with(".parquet"));
                let name = match existing {
                    Some(f) => f,
                    None => {
                        let records: Vec<PlaceRecord> = range.clone().map(record).collect();
                        let info = shards::write_place_shard(
                            &place_dir,
                            &stem,
                            &records,
                            DescriptorColumn {
                                values: &rows,
                                dims,
                                dtype: DescriptorDtype::F16,
                            },
                            vec![],
                            projjson,
                        )
                        .unwrap();
                        info.path
                    }
                };
                shard_paths.push(format!("place/{name}"));
                if s % 100 == 0 {
                    eprintln!("  shard {s} of {shard_count}, {:.0} s", t.elapsed().as_secs_f64());
                }
            }
            let write_s = t.elapsed().as_secs_f64();
            std::fs::write(
                &exact_file,
                serde_json::to_vec(&(&exact, &shard_paths, write_s)).unwrap(),
            )
            .unwrap();
            (exact, shard_paths, write_s)
        }
    };

    // Codebooks on the seeded training sample, then every tile's codes.
    let picks = training_rows(n, SEED);
    let mut train = vec![0f32; picks.len() * dims];
    train
        .par_chunks_mut(dims)
        .zip(picks.par_iter())
        .for_each(|(o, &i)| model.row(i, o));
    let spec = IndexSpec {
        kind: IndexKind::IvfPq,
        bytes_per_tile: bytes,
        lists,
        seed: SEED,
    };
    let cached_book = std::fs::read_dir(&cache)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .find(|p| {
            p.file_name()
                .is_some_and(|f| f.to_string_lossy().starts_with("codebook-"))
        });
    let times_file = cache.join("times.json");
    let (books, train_s, encode_s, all_lists, all_codes) = match (&cached_book, std::fs::read(&times_file)) {
        (Some(book), Ok(times)) => {
            eprintln!("  codebooks and codes from {}", cache.display());
            let books = shards::read_codebook(book).unwrap().into_codebooks(IndexKind::IvfPq);
            let (train_s, encode_s): (f64, f64) = serde_json::from_slice(&times).unwrap();
            let lists: Vec<u32> = std::fs::read(cache.join("lists.u32"))
                .unwrap()
                .chunks_exact(4)
                .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            (
                books,
                train_s,
                encode_s,
                lists,
                std::fs::read(cache.join("codes.u8")).unwrap(),
            )
        }
        _ => {
            let t = Instant::now();
            let books = Codebooks::train(&train, dims, spec).unwrap();
            let train_s = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let (mut all_lists, mut all_codes) = (Vec::with_capacity(n), Vec::with_capacity(n * bytes));
            for s in 0..shard_count {
                let rows = model.rows(s * SHARD_ROWS..((s + 1) * SHARD_ROWS).min(n));
                let (l, c) = books.encode(&rows);
                all_lists.extend(l);
                all_codes.extend(c);
                if s % 100 == 0 {
                    eprintln!(
                        "  encoded shard {s} of {shard_count}, {:.0} s",
                        t.elapsed().as_secs_f64()
                    );
                }
            }
            let encode_s = t.elapsed().as_secs_f64();
            shards::write_codebook(&cache, "codebook", &CodebookTables::of(&books), vec![]).unwrap();
            std::fs::write(cache.join("lists.u32"), as_bytes(&all_lists)).unwrap();
            std::fs::write(cache.join("codes.u8"), &all_codes).unwrap();
            std::fs::write(&times_file, serde_json::to_vec(&(train_s, encode_s)).unwrap()).unwrap();
            (books, train_s, encode_s, all_lists, all_codes)
        }
    };
    drop(train);
    let parts: Vec<ShardCodes> = shard_paths
        .iter()
        .enumerate()
        .map(|(s, path)| {
            let range = s * SHARD_ROWS..((s + 1) * SHARD_ROWS).min(n);
            ShardCodes {
                place: path.clone(),
                lists: all_lists[range.clone()].to_vec(),
                codes: all_codes[range.start * bytes..range.end * bytes].to_vec(),
                records: range.map(record).collect(),
            }
        })
        .collect();
    drop((all_lists, all_codes));
    let entry = IndexEntry {
        kind: IndexKind::IvfPq,
        bytes_per_tile: bytes,
        lists,
        seed: SEED,
        created_by: "benches/region.rs".into(),
        trained_rows: picks.len(),
        trained_tiles: n,
        trained_error: 0.0,
        since_tiles: 0,
        since_error: 0.0,
        codebook: IndexFile {
            path: String::new(),
            bytes: books.bytes(),
            sha256: String::new(),
        },
        codes: Vec::new(),
    };

    // Lookups at each checkpoint, smallest first: each index holds only its prefix.
    let mut results = Vec::new();
    for (ci, &size) in checkpoints.iter().enumerate() {
        let shards_in = size.div_ceil(SHARD_ROWS);
        let rss_before = rss_bytes();
        let level = LevelCodes::from_shards(parts[..shards_in].to_vec(), books.lists(), bytes);
        // As a database's level is loaded: every place shard's footer read before the first lookup.
        level.open_readers(&region).unwrap();
        let index_bytes = level.bytes() + books.bytes() + strings_bytes(&parts[..shards_in]);
        let index = CompactIndex::from_levels(entry.clone(), books.clone(), vec![Arc::new(level)]);
        let rss_after = rss_bytes();
        for (&p, &rerank) in probes.iter().flat_map(|p| reranks.iter().map(move |r| (p, r))) {
            let params = IndexParams { rerank, probes: p };
            let (mut total, mut scan, mut reranking) = (Vec::new(), Vec::new(), Vec::new());
            let (mut in_list, mut at1) = (0usize, 0usize);
            for (qi, q) in queries.chunks_exact(dims).enumerate() {
                let t = Instant::now();
                let (hits, cost) = index.search(&region, None, q, &[0], params, 100).unwrap();
                total.push(t.elapsed().as_secs_f64() * 1e3);
                scan.push(cost.scan_ms);
                reranking.push(cost.rerank_ms);
                let want = format!("r{:07}", exact[ci][qi]);
                in_list += hits.iter().any(|h| h.record.tile_id == want) as usize;
                at1 += (hits[0].record.tile_id == want) as usize;
            }
            let med = |v: &mut Vec<f64>| {
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            let (lookup, scan_ms, rerank_ms) = (med(&mut total), med(&mut scan), med(&mut reranking));
            let p95 = total[total.len() * 95 / 100];
            let r = serde_json::json!({
                "tiles": size, "probes": p, "rerank": rerank,
                "lookup_ms_median": lookup, "scan_ms_median": scan_ms, "rerank_ms_median": rerank_ms, "lookup_ms_p95": p95,
                "recall_at_100": in_list as f64 / q_count as f64, "r_at_1_after_rerank": at1 as f64 / q_count as f64,
                "index_bytes": index_bytes, "rss_growth_bytes": rss_after.saturating_sub(rss_before), "rss_bytes": rss_after,
            });
            eprintln!("{r}");
            results.push(r);
        }
        drop(index);
    }

    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_default();
    let report = serde_json::json!({
        "tiles": n, "dims": dims, "bytes_per_tile": bytes, "lists": lists, "queries": q_count, "checkpoints": checkpoints,
        "probes": probes, "reranks": reranks, "seed": SEED, "cpu": cpu, "threads": rayon::current_num_threads(),
        "scan_path": format!("{:?}", hevpr::quantise::ScanPath::best()),
        "write_s": write_s, "train_s": train_s, "encode_s": encode_s, "training_rows": picks.len(),
        "exact_best": exact, "shards": shard_paths, "results": results,
    });
    std::fs::write(out.join("region.json"), serde_json::to_string_pretty(&report).unwrap()).unwrap();
    std::fs::File::create(out.join("queries.f32"))
        .unwrap()
        .write_all(as_bytes(&queries))
        .unwrap();
    let picks32: Vec<u32> = picks.iter().map(|&i| i as u32).collect();
    std::fs::File::create(out.join("train_rows.u32"))
        .unwrap()
        .write_all(as_bytes(&picks32))
        .unwrap();
    eprintln!("wrote {}", out.join("region.json").display());
}

/// Heap bytes of the records' strings.
fn strings_bytes(parts: &[ShardCodes]) -> u64 {
    parts
        .iter()
        .flat_map(|p| &p.records)
        .map(|r| (r.tile_id.capacity() + r.source.capacity() + r.source_fingerprint.capacity()) as u64)
        .sum()
}
