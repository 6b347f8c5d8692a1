//! `hevpr sql` against hevpr's own search: the top 10 of one photo over every tile of the sample database,
//! ranked by `hevpr_ip` in SQL (the query as a scalar subquery and cross-joined), by DataFusion's built-in `array_distance` in SQL, and by hevpr's full
//! search, in one process, one after the other. Cold is the first statement of a fresh session (or the
//! first search of a fresh searcher, which loads every level); warm is the median of repeats. All three
//! must give the same tiles. A statement that only decodes the descriptors shows what SQL pays before
//! any arithmetic. Run with `cargo bench -p hevpr-sql --bench sql` after `bash scripts/sample.sh`.
//!
//! Environment: HEVPR_BENCH_DB (default build/sample-db), HEVPR_BENCH_WEIGHTS (models/default.safetensors),
//! HEVPR_BENCH_PHOTO (samples/queries/q0000.jpg), HEVPR_BENCH_OUT (build/bench-sql).

use arrow::array::AsArray;
use hevpr::encoder::{preprocess, Encoder};
use hevpr::search::{LookupOptions, Searcher};
use hevpr_sql::Sql;
use std::path::PathBuf;
use std::time::Instant;

fn env_or(name: &str, default: &str) -> PathBuf {
    PathBuf::from(std::env::var(name).unwrap_or_else(|_| default.to_string()))
}

/// Seconds of a first run, then the median of repeats (at least 5, about 2 s in all), and its result.
fn cold_warm<T>(mut f: impl FnMut() -> T) -> (f64, f64, T) {
    let t = Instant::now();
    let first = f();
    let cold = t.elapsed().as_secs_f64();
    let mut v = Vec::new();
    let start = Instant::now();
    while v.len() < 5 || (start.elapsed().as_secs_f64() < 2.0 && v.len() < 50) {
        let t = Instant::now();
        std::hint::black_box(f());
        v.push(t.elapsed().as_secs_f64());
    }
    v.sort_by(f64::total_cmp);
    (cold, v[v.len() / 2], first)
}

fn ids(sql: &Sql, statement: &str) -> Vec<String> {
    let (_, batches) = sql.query(statement).unwrap_or_else(|e| panic!("{e}"));
    batches
        .iter()
        .flat_map(|b| {
            b.column(0)
                .as_string::<i32>()
                .iter()
                .map(|s| s.unwrap().to_string())
                .collect::<Vec<_>>()
        })
        .collect()
}

fn main() {
    let db = env_or("HEVPR_BENCH_DB", "build/sample-db");
    let weights = env_or("HEVPR_BENCH_WEIGHTS", "models/default.safetensors");
    let photo = env_or("HEVPR_BENCH_PHOTO", "samples/queries/q0000.jpg");
    let out = env_or("HEVPR_BENCH_OUT", "build/bench-sql");
    std::fs::create_dir_all(&out).unwrap();
    let threads = rayon::current_num_threads();

    let enc = Encoder::load(&weights).unwrap_or_else(|e| panic!("{e} (bash scripts/default-model.sh)"));
    let img = preprocess::open_each(std::slice::from_ref(&photo)).remove(0).unwrap();
    let d = enc.encode_images(&[img], 1).unwrap();
    let q = out.join("q.parquet");
    hevpr::shards::write_descriptor_table(
        &q,
        vec![photo.display().to_string()],
        Vec::new(),
        (&d.height, d.height_dim),
        (&d.place, d.place_dim),
        "{}",
    )
    .unwrap();
    let tables = [("q".to_string(), q.clone())];

    // The query as a scalar subquery is evaluated once and reaches the function as a constant; as a
    // cross join it is copied into every row first.
    let ip = "SELECT tile_id, hevpr_ip(descriptor, (SELECT place FROM q)) AS s FROM place ORDER BY s DESC LIMIT 10";
    let ip_join =
        "SELECT p.tile_id, hevpr_ip(p.descriptor, q.place) AS s FROM place p CROSS JOIN q ORDER BY s DESC LIMIT 10";
    let l2 = "SELECT tile_id, array_distance(descriptor, (SELECT place FROM q)) AS d FROM place ORDER BY d LIMIT 10";

    let t = Instant::now();
    let sql =
        Sql::open(&db, &tables).unwrap_or_else(|e| panic!("{e} (build the sample first: bash scripts/sample.sh)"));
    let open_s = t.elapsed().as_secs_f64();
    let (ip_cold, ip_warm, ip_ids) = cold_warm(|| ids(&sql, ip));
    let sql = Sql::open(&db, &tables).unwrap();
    let (join_cold, join_warm, join_ids) = cold_warm(|| ids(&sql, ip_join));
    let sql = Sql::open(&db, &tables).unwrap();
    let (l2_cold, l2_warm, l2_ids) = cold_warm(|| ids(&sql, l2));
    // What every statement that touches the descriptors pays before any arithmetic: decoding them.
    let scan = "SELECT max(tile_id) FROM place WHERE array_length(descriptor) > 0";
    let sql = Sql::open(&db, &tables).unwrap();
    let (scan_cold, scan_warm, _) = cold_warm(|| ids(&sql, scan));

    let searcher = Searcher::open(&db).unwrap();
    let opts = LookupOptions {
        heights_top: 1,
        top: 10,
        full: true,
        use_prior: false,
    };
    let (s_cold, s_warm, answer) = cold_warm(|| searcher.locate(&d.height, &d.place, opts).unwrap());
    let s_ids: Vec<String> = answer.hits.iter().map(|h| h.record.tile_id.clone()).collect();
    let tiles: usize = searcher.existing_levels().len();
    let rows = hevpr::database::Manifest::load(&db).unwrap().tiles();

    println!(
        "top 10 of one photo over the whole database: {rows} tiles in {tiles} levels, {} dims, {threads} threads",
        d.place_dim
    );
    println!("session open (manifest, tables, query table): {:.1} ms", open_s * 1e3);
    println!("| ranking | cold ms | warm ms | warm / hevpr search |");
    println!("|---|---|---|---|");
    for (name, cold, warm) in [
        ("hevpr sql, hevpr_ip, query as a subquery", ip_cold, ip_warm),
        ("hevpr sql, hevpr_ip, query cross-joined", join_cold, join_warm),
        ("hevpr sql, array_distance", l2_cold, l2_warm),
        ("hevpr sql, decoding the descriptors only", scan_cold, scan_warm),
        ("hevpr search (full)", s_cold, s_warm),
    ] {
        println!(
            "| {name} | {:.1} | {:.1} | {:.1}x |",
            cold * 1e3,
            warm * 1e3,
            warm / s_warm
        );
    }
    assert_eq!(ip_ids, s_ids, "hevpr_ip's top 10 differs from the search's");
    assert_eq!(join_ids, s_ids, "the cross join's top 10 differs from the search's");
    assert_eq!(l2_ids, s_ids, "array_distance's top 10 differs from the search's");
    println!("the four rankings give the same 10 tiles in the same order");
}
