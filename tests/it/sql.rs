//! `hevpr sql` on a real database and tile set: the tables are the live snapshot's rows, `hevpr_ip`
//! ranks like hevpr's own full search, a filter before ranking keeps only what it selects, Parquet and
//! JSON outputs hold the same rows, and bad statements, paths and tables are one-line errors. `hevpr sql`
//! runs the hevpr-sql binary that `$HEVPR_SQL` names (scripts/test.sh builds it first, in the quick
//! profile), else the one beside hevpr (`cargo test --release --workspace` builds it there).

use crate::common::*;
use hevpr::database::Manifest;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;

fn json_rows(out: &str) -> Vec<Value> {
    serde_json::from_str::<Value>(out).unwrap().as_array().unwrap().clone()
}

fn sql_json(path: &Path, extra: &[&str], statement: &str) -> Vec<Value> {
    let mut args = vec!["sql", path.to_str().unwrap()];
    args.extend_from_slice(extra);
    args.extend_from_slice(&[statement, "--json"]);
    json_rows(&hevpr_ok(&args))
}

/// (tile id, score) of a ranking, from SQL rows or a lookup's hits.
fn ranking(rows: &[Value], score: &str) -> Vec<(String, f64)> {
    rows.iter()
        .map(|r| (r["tile_id"].as_str().unwrap().to_string(), r[score].as_f64().unwrap()))
        .collect()
}

#[test]
fn sql_over_a_database_and_a_tile_set() {
    let dir = tempfile::tempdir().unwrap();
    let w = tiny_weights(dir.path());
    // The sample's 500-600 m levels and their tile set.
    let recipe = upper_levels_recipe(dir.path(), &w);
    let (db, tiles, index) = build_and_cut(dir.path(), &recipe);
    let m = Manifest::load(&db).unwrap();

    // Rows per level, joined with the levels table, equal the manifest's.
    let rows = sql_json(
        &db,
        &[],
        "SELECT l.centre_m, count(*) AS n FROM place p JOIN levels l ON p.level = l.level GROUP BY l.centre_m ORDER BY l.centre_m",
    );
    let got: Vec<(f64, u64)> = rows
        .iter()
        .map(|r| (r["centre_m"].as_f64().unwrap(), r["n"].as_u64().unwrap()))
        .collect();
    let want: Vec<(f64, u64)> = m.levels.iter().map(|l| (l.centre_m, l.tiles as u64)).collect();
    assert_eq!(got, want);
    let n = sql_json(&db, &[], "SELECT count(*) AS n FROM height")[0]["n"]
        .as_u64()
        .unwrap();
    assert_eq!(
        n as usize,
        m.shards
            .iter()
            .filter(|s| s.level.is_none())
            .map(|s| s.rows)
            .sum::<usize>()
    );

    // A stray copy of a shard in a level folder (what a superseded snapshot leaves) is not a row: the
    // tables read the manifest's list.
    let shard = m.place_shards(0).next().unwrap();
    let stray = db.join(&shard.path).with_file_name("part-9999-stray.parquet");
    std::fs::copy(db.join(&shard.path), &stray).unwrap();
    let n = sql_json(&db, &[], "SELECT count(*) AS n FROM place")[0]["n"]
        .as_u64()
        .unwrap();
    assert_eq!(n as usize, m.tiles());
    std::fs::remove_file(&stray).unwrap();

    // A tile's photo, encoded by `hevpr encode`, ranked by hevpr_ip over every level equals the full
    // search of the same photo: the same tiles in the same order, scores within f16 rounding.
    let photo = tiles.join(&index[index.len() / 2].path);
    let q = dir.path().join("q.parquet");
    hevpr_ok(&[
        "encode",
        "--weights",
        w.to_str().unwrap(),
        photo.to_str().unwrap(),
        "--out",
        q.to_str().unwrap(),
    ]);
    let table = format!("q={}", q.display());
    let top = "SELECT p.tile_id, hevpr_ip(p.descriptor, q.place) AS score FROM place p CROSS JOIN q ORDER BY score DESC, p.tile_id LIMIT 10";
    let by_sql = ranking(&sql_json(&db, &["--table", &table], top), "score");
    let lookup: Value = serde_json::from_str(&hevpr_ok(&[
        "query",
        db.to_str().unwrap(),
        photo.to_str().unwrap(),
        "--full",
        "--rotations",
        "1",
        "--top",
        "10",
        "--json",
    ]))
    .unwrap();
    let by_search = ranking(lookup["answers"][0]["hits"].as_array().unwrap(), "score");
    assert_eq!(by_sql.len(), 10);
    for ((a, sa), (b, sb)) in by_sql.iter().zip(&by_search) {
        assert!((sa - sb).abs() < 2e-3, "{a} {sa} against {b} {sb}");
    }
    let ids = |r: &[(String, f64)]| r.iter().map(|(t, _)| t.clone()).collect::<Vec<_>>();
    assert_eq!(ids(&by_sql), ids(&by_search));
    assert_eq!(by_sql[0].0, index[index.len() / 2].tile_id);

    // A filter before ranking: only the upper level's tiles, in the order the full ranking gives them.
    let upper = m.levels.last().unwrap().index;
    let filtered = format!(
        "SELECT p.tile_id, hevpr_ip(p.descriptor, q.place) AS score FROM place p CROSS JOIN q WHERE p.level = {upper} ORDER BY score DESC LIMIT 5"
    );
    let by_level = ranking(&sql_json(&db, &["--table", &table], &filtered), "score");
    let all = ranking(
        &sql_json(
            &db,
            &["--table", &table],
            &format!("SELECT p.tile_id, p.level, hevpr_ip(p.descriptor, q.place) AS score FROM place p CROSS JOIN q WHERE p.level = {upper} ORDER BY score DESC"),
        ),
        "score",
    );
    assert_eq!(by_level, all[..5]);
    let levels: BTreeMap<String, u32> =
        hevpr::shards::read_place_rows(&db.join(&m.place_shards(upper).next().unwrap().path))
            .unwrap()
            .into_iter()
            .map(|r| (r.tile_id, r.level))
            .collect();
    assert!(by_level.iter().all(|(t, _)| levels.contains_key(t)), "{by_level:?}");

    // Parquet output: the same rows, the statement in its metadata, nothing left aside.
    let out = dir.path().join("top.parquet");
    hevpr_ok(&[
        "sql",
        db.to_str().unwrap(),
        "--table",
        &table,
        top,
        "--out",
        out.to_str().unwrap(),
    ]);
    let file = std::fs::File::open(&out).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap();
    let kv = reader.metadata().file_metadata().key_value_metadata().unwrap().clone();
    assert!(kv
        .iter()
        .any(|k| k.key == "hevpr.sql" && k.value.as_deref() == Some(top)));
    let mut written = Vec::new();
    for b in reader.build().unwrap() {
        let b = b.unwrap();
        let ids = arrow::array::AsArray::as_string::<i32>(b.column(0));
        written.extend(ids.iter().map(|s| s.unwrap().to_string()));
    }
    assert_eq!(written, ids(&by_sql));
    assert_eq!(partials(dir.path()), Vec::<String>::new());

    // The table output cuts descriptors and footprints short.
    let text = hevpr_ok(&[
        "sql",
        db.to_str().unwrap(),
        "SELECT tile_id, geometry, descriptor FROM place LIMIT 2",
    ]);
    assert!(
        text.contains("values)]") && text.contains("<93 bytes>") && text.ends_with("2 rows\n"),
        "{text}"
    );

    // A tile set's index is the table `tiles`.
    let rows = sql_json(
        &tiles,
        &[],
        "SELECT count(*) AS n, count(DISTINCT level) AS levels FROM tiles",
    );
    assert_eq!(rows[0]["n"].as_u64().unwrap() as usize, index.len());
    assert_eq!(rows[0]["levels"].as_u64().unwrap() as usize, m.levels.len());

    // DataFusion's own array_distance sees the same descriptors: a tile is at distance 0 from itself.
    let d = sql_json(
        &db,
        &[],
        "SELECT max(array_distance(descriptor, descriptor)) AS d, min(hevpr_ip(descriptor, descriptor)) AS ip FROM place",
    );
    assert!(d[0]["d"].as_f64().unwrap() < 1e-6);
    assert!((d[0]["ip"].as_f64().unwrap() - 1.0).abs() < 2e-3, "{d:?}");

    // Errors: one line naming the folder and what is wrong.
    let dbs = db.to_str().unwrap();
    let e = hevpr_err(&["sql", dbs, "SELECT * FROM nowhere"]);
    assert!(
        e.contains(dbs) && e.contains("nowhere") && e.contains("(tables: place, height, levels)"),
        "{e}"
    );
    let e = hevpr_err(&["sql", dbs, "SELECT hevpr_ip(tile_id, descriptor) FROM place"]);
    assert!(e.contains("hevpr_ip: argument 1 is Utf8"), "{e}");
    let e = hevpr_err(&["sql", dbs, "SELEC 1"]);
    assert!(e.contains("SQL:") && e.lines().count() == 1, "{e}");
    let e = hevpr_err(&["sql", dbs, "SELECT hevpr_ip(descriptor, [1.0, 2.0]) FROM place"]);
    assert!(e.contains("vectors of"), "{e}");
    let e = hevpr_err(&["sql", dir.path().to_str().unwrap(), "SELECT 1"]);
    assert!(e.contains("is neither a database"), "{e}");
    let e = hevpr_err(&["sql", dbs, "--table", "place=q.parquet", "SELECT 1"]);
    assert!(e.contains("already taken"), "{e}");
    let e = hevpr_err(&["sql", dbs, "--table", &format!("q={}", recipe.display()), "SELECT 1"]);
    assert!(
        e.contains(&recipe.display().to_string()) && e.contains("cannot read as Parquet"),
        "{e}"
    );
    let nodir = dir.path().join("nodir/x.parquet");
    let e = hevpr_err(&["sql", dbs, "SELECT 1", "--out", nodir.to_str().unwrap()]);
    assert!(e.contains("x.parquet") && e.contains("is not a directory"), "{e}");
    assert!(!dir.path().join("nodir").exists());
}

#[test]
fn sql_names_the_binary_it_cannot_run() {
    let out = std::process::Command::new(bin())
        .args(["sql", "db", "SELECT 1"])
        .env("HEVPR_SQL", "/nonexistent/hevpr-sql")
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{e}");
    assert!(
        e.contains("/nonexistent/hevpr-sql") && e.contains("$HEVPR_SQL names no file"),
        "{e}"
    );
}
