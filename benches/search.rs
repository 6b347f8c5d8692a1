//! The place stage: hevpr's exact search over one level of the sample database, the whole sample
//! database and a large synthetic matrix, in f16 and f32, for one query and a batch of 64, next to this
//! machine's memory bandwidth; and the bytes two-stage search scores at K = 1, 5, 10 on the sample with the
//! default model. It writes every matrix and query set it times as raw files, so benches/search_peers.py
//! can time numpy and FAISS on the same data. Run through `bash benches/search.sh`.
//!
//! Environment: HEVPR_BENCH_DB (default build/sample-db), HEVPR_BENCH_OUT (build/bench-search),
//! HEVPR_BENCH_ROWS (rows of the synthetic matrix, default 60000), HEVPR_BENCH_WEIGHTS
//! (models/default.safetensors), HEVPR_BENCH_RECIPE (the recipe the database was built from,
//! recipes/sample.toml).

use hevpr::encoder::Encoder;
use hevpr::imagery::Mosaic;
use hevpr::recipe::Recipe;
use hevpr::search::{dot, scores_batch, top_n, LookupOptions, Searcher};
use hevpr::shards::DescriptorMatrix;
use rayon::prelude::*;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

fn env_or(name: &str, default: &str) -> String {
    std::env::var(name).unwrap_or_else(|_| default.to_string())
}

/// Median seconds of `f`, repeated until about 1 s has passed (at least 3 times, at most 50).
fn time(f: impl FnMut()) -> f64 {
    let v = runs(f);
    v[v.len() / 2]
}

/// Seconds of each run of `f` after a warm-up, fastest first.
fn runs(mut f: impl FnMut()) -> Vec<f64> {
    f();
    let mut v = Vec::new();
    let start = Instant::now();
    while v.len() < 3 || (start.elapsed().as_secs_f64() < 1.0 && v.len() < 50) {
        let t = Instant::now();
        f();
        v.push(t.elapsed().as_secs_f64());
    }
    v.sort_by(f64::total_cmp);
    v
}

fn write_raw(path: &Path, bytes: &[u8]) {
    std::fs::File::create(path).unwrap().write_all(bytes).unwrap();
}

fn as_bytes<T>(v: &[T]) -> &[u8] {
    // SAFETY: f16 and f32 are plain old data; the slice is read as bytes only.
    unsafe { std::slice::from_raw_parts(v.as_ptr() as *const u8, std::mem::size_of_val(v)) }
}

fn f32_of(m: &DescriptorMatrix) -> DescriptorMatrix {
    let (rows, dims) = (m.rows(), m.dims());
    let values = match m {
        DescriptorMatrix::F16 { values, .. } => values.iter().map(|v| v.to_f32()).collect(),
        DescriptorMatrix::F32 { values, .. } => values.clone(),
    };
    DescriptorMatrix::F32 { rows, dims, values }
}

/// Memory bandwidth: the fastest of repeated parallel copies of 1 GiB, GB/s counting the bytes read and
/// written; and the fastest parallel read of it (each value squared and summed, as the search reads).
fn bandwidth() -> (f64, f64) {
    let n = (1usize << 30) / 4;
    let src: Vec<f32> = (0..n).into_par_iter().map(|i| (i % 7) as f32).collect();
    let mut dst = vec![0f32; n];
    let chunk = 1 << 19;
    let read = runs(|| {
        let s: f32 = src.par_chunks(chunk).map(|c| dot(c, c)).sum();
        std::hint::black_box(s);
    })[0];
    let copy = runs(|| {
        dst.par_chunks_mut(chunk)
            .zip(src.par_chunks(chunk))
            .for_each(|(d, s)| d.copy_from_slice(s));
        std::hint::black_box(&dst);
    })[0];
    let gb = (n * 4) as f64 / 1e9;
    (gb / read, 2.0 * gb / copy)
}

struct Case {
    name: String,
    matrix: DescriptorMatrix,
}

fn main() {
    let db = PathBuf::from(env_or("HEVPR_BENCH_DB", "build/sample-db"));
    let out = PathBuf::from(env_or("HEVPR_BENCH_OUT", "build/bench-search"));
    let synth_rows: usize = env_or("HEVPR_BENCH_ROWS", "60000").parse().expect("HEVPR_BENCH_ROWS");
    let weights = PathBuf::from(env_or("HEVPR_BENCH_WEIGHTS", "models/default.safetensors"));
    let recipe_path = PathBuf::from(env_or("HEVPR_BENCH_RECIPE", "recipes/sample.toml"));
    std::fs::create_dir_all(&out).unwrap();
    let threads = rayon::current_num_threads();

    let s = Searcher::open(&db).unwrap_or_else(|e| panic!("{e} (build the sample first: bash scripts/sample.sh)"));
    let dims = s.manifest.encoder.place_dims;
    let biggest = (0..s.manifest.levels.len())
        .max_by_key(|&l| s.manifest.levels[l].tiles)
        .unwrap();
    let level = s.level(biggest).unwrap().0;
    let mut whole: Vec<half::f16> = Vec::new();
    for l in s.existing_levels() {
        match &s.level(l).unwrap().0.descriptors {
            DescriptorMatrix::F16 { values, .. } => whole.extend_from_slice(values),
            DescriptorMatrix::F32 { values, .. } => whole.extend(values.iter().map(|&v| half::f16::from_f32(v))),
        }
    }
    let whole_rows = whole.len() / dims;
    // The synthetic matrix: unit rows of a fixed pseudo-random sequence.
    let mut state = 7u64;
    let mut synth: Vec<f32> = (0..synth_rows * dims)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        })
        .collect();
    synth.par_chunks_mut(dims).for_each(|r| {
        let n = r.iter().map(|v| v * v).sum::<f32>().sqrt();
        r.iter_mut().for_each(|v| *v /= n);
    });
    let synth16: Vec<half::f16> = synth.par_iter().map(|&v| half::f16::from_f32(v)).collect();
    drop(synth);
    let to_f16 = |m: &DescriptorMatrix| match m {
        DescriptorMatrix::F16 { values, .. } => values.clone(),
        DescriptorMatrix::F32 { values, .. } => values.iter().map(|&v| half::f16::from_f32(v)).collect(),
    };
    let level_name = format!("level {:.0} m", s.manifest.levels[biggest].centre_m);
    let mut cases = [
        Case {
            name: level_name,
            matrix: DescriptorMatrix::F16 {
                rows: level.descriptors.rows(),
                dims,
                values: to_f16(&level.descriptors),
            },
        },
        Case {
            name: "whole sample".into(),
            matrix: DescriptorMatrix::F16 {
                rows: whole_rows,
                dims,
                values: whole,
            },
        },
        Case {
            name: "synthetic".into(),
            matrix: DescriptorMatrix::F16 {
                rows: synth_rows,
                dims,
                values: synth16,
            },
        },
    ];
    // Queries: 64 rows of the sample level, so the best hit is known.
    let queries: Vec<f32> = (0..64)
        .flat_map(|i| level.descriptors.row_f32(i * level.descriptors.rows() / 64))
        .collect();
    write_raw(&out.join("queries.f32"), as_bytes(&queries));

    let (read_gbs, copy_gbs) = bandwidth();
    println!("machine: {threads} threads; memory bandwidth: read {read_gbs:.1} GB/s, copy {copy_gbs:.1} GB/s");
    let mut results = Vec::new();
    for (k, case) in cases.iter_mut().enumerate() {
        let file = format!("matrix{k}.f16");
        if let DescriptorMatrix::F16 { values, .. } = &case.matrix {
            write_raw(&out.join(&file), as_bytes(values));
        }
        for dtype in ["f16", "f32"] {
            let m = if dtype == "f16" {
                None
            } else {
                Some(f32_of(&case.matrix))
            };
            let m = m.as_ref().unwrap_or(&case.matrix);
            let bytes = (m.rows() * dims) as f64 * if dtype == "f16" { 2.0 } else { 4.0 };
            for q in [1usize, 64] {
                let qs = &queries[..q * dims];
                let secs = time(|| {
                    let all = scores_batch(m, qs, q);
                    for i in 0..q {
                        std::hint::black_box(top_n(&all[i * m.rows()..(i + 1) * m.rows()], 5));
                    }
                });
                let gbs = bytes / secs / 1e9;
                println!(
                    "{:<14} {dtype} rows {:>6} batch {q:>2}: {:>9.3} ms per batch, {:>8.1} queries/s, {:>6.1} GB/s ({:.0}% of read bandwidth)",
                    case.name,
                    m.rows(),
                    secs * 1e3,
                    q as f64 / secs,
                    gbs,
                    100.0 * gbs / read_gbs
                );
                results.push(serde_json::json!({
                    "case": case.name, "file": file, "rows": m.rows(), "dims": dims, "dtype": dtype,
                    "batch": q, "seconds": secs, "queries_per_s": q as f64 / secs, "gb_per_s": gbs,
                }));
            }
        }
    }

    // Bytes searched at K = 1, 5, 10 on the sample with the real encoder, tiles as queries.
    let mut fractions = serde_json::Value::Null;
    if weights.exists() {
        let recipe = Recipe::load(&recipe_path).unwrap_or_else(|e| panic!("{e}"));
        let mosaic = Mosaic::open(&recipe).unwrap();
        let plan = hevpr::tiles::plan(&recipe, &mosaic, hevpr::tiles::DEFAULT_MAX_TILES).unwrap();
        let enc = Encoder::load(&weights).unwrap();
        let mut reader = mosaic.reader().unwrap();
        let mut images = Vec::new();
        let mut ids = Vec::new();
        for lp in &plan.levels {
            for j in 0..4 {
                let t = &lp.tiles[j * lp.tiles.len() / 4];
                images.push(reader.read(&t.window, enc.config.image_size).unwrap().to_rgb32f());
                ids.push(t.id.clone());
            }
        }
        let d = enc.encode_images(&images, 16).unwrap();
        let full_bytes = s.full_bytes() as f64;
        let mut rows = Vec::new();
        for (label, k, full) in [
            ("K=1", 1, false),
            ("K=5", 5, false),
            ("K=10", 10, false),
            ("full", 1, true),
        ] {
            let opts = LookupOptions {
                heights_top: k,
                top: 5,
                full,
                use_prior: false,
            };
            let a = s.locate_batch(&d, opts).unwrap();
            let frac = a.iter().map(|a| a.bytes_searched as f64 / full_bytes).sum::<f64>() / a.len() as f64;
            let levels = a.iter().map(|a| a.levels_searched.len() as f64).sum::<f64>() / a.len() as f64;
            let r1 = a
                .iter()
                .zip(&ids)
                .filter(|(a, id)| a.hits[0].record.tile_id == **id)
                .count() as f64
                / a.len() as f64;
            println!(
                "two-stage {label:<5}: {:.1}% of the database's bytes searched, {levels:.2} levels, tile itself first for {:.0}% of {} queries",
                100.0 * frac,
                100.0 * r1,
                a.len()
            );
            rows.push(serde_json::json!({"mode": label, "fraction": frac, "levels": levels, "self_first": r1}));
        }
        fractions = serde_json::json!({"queries": images.len(), "rows": rows});
    } else {
        println!(
            "{} is absent: skipping bytes searched at K = 1, 5, 10",
            weights.display()
        );
    }
    let report = serde_json::json!({
        "threads": threads, "read_gb_per_s": read_gbs, "copy_gb_per_s": copy_gbs,
        "results": results, "bytes_searched": fractions,
    });
    write_raw(
        &out.join("hevpr.json"),
        serde_json::to_string_pretty(&report).unwrap().as_bytes(),
    );
}
