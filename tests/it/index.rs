//! Compact place indexes on built databases: `hevpr index build` gives a database ivf-pq codes in a new
//! snapshot whose lookups find what exact search finds, with fewer bytes in memory; a rerun reuses its
//! files; a corrupt codebook and codes of another codebook are refused by name; budgets that do not split
//! the descriptor and too few tiles are said; an update encodes only its new tiles with the existing
//! codebooks; `hevpr eval --index` reports the kinds side by side.

use crate::common::*;
use hevpr::database::Manifest;
use hevpr::encoder::Encoder;
use hevpr::imagery::Mosaic;
use hevpr::recipe::Recipe;
use hevpr::search::{LookupOptions, Searcher};
use std::path::Path;

/// The tiny encoder's sample database of the 200-400 m levels (its tile count, for training).
fn database(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf, std::path::PathBuf) {
    let w = tiny_weights(dir);
    let r = sample_recipe(
        dir,
        &w,
        &[
            ("min_height_m = 100", "min_height_m = 200"),
            ("max_height_m = 600", "max_height_m = 400"),
            ("stride_fraction = 1.0", "stride_m = 125"),
            ("samples_per_level = 20", "samples_per_level = 6"),
        ],
    );
    let db = dir.join("db");
    hevpr_ok(&["build", r.to_str().unwrap(), "--out", db.to_str().unwrap(), "-q"]);
    (w, r, db)
}

fn json(out: &str) -> serde_json::Value {
    serde_json::from_str(out).unwrap_or_else(|e| panic!("{e}: {out}"))
}

/// Each level's middle tile as a query, looked up in full search: (tile id, answer's top tile, score).
fn own_tiles(db: &Path, w: &Path, r: &Path) -> Vec<(String, String, f32, u64)> {
    let s = Searcher::open(db).unwrap();
    let enc = Encoder::load_with(w, s.manifest.encoder.precision).unwrap();
    let recipe = Recipe::load(r).unwrap();
    let mosaic = Mosaic::open(&recipe).unwrap();
    let plan = hevpr::tiles::plan(&recipe, &mosaic, hevpr::tiles::DEFAULT_MAX_TILES).unwrap();
    let mut reader = mosaic.reader().unwrap();
    let opts = LookupOptions {
        heights_top: 1,
        top: 5,
        full: true,
        use_prior: false,
    };
    plan.levels
        .iter()
        .filter(|lp| !lp.tiles.is_empty())
        .map(|lp| {
            let t = &lp.tiles[lp.tiles.len() / 3];
            let d = encode_window(&mut reader, &enc, &t.window);
            let a = s.locate(&d.height, &d.place, opts).unwrap();
            (
                t.id.clone(),
                a.hits[0].record.tile_id.clone(),
                a.hits[0].score,
                a.bytes_searched,
            )
        })
        .collect()
}

#[test]
fn an_ivf_pq_index_finds_what_exact_search_finds_and_refuses_damage() {
    let tmp = tempfile::tempdir().unwrap();
    let (w, r, db) = database(tmp.path());
    let dbs = db.to_str().unwrap();
    let before = Manifest::load(&db).unwrap();
    assert!(before.tiles() >= 300, "{} tiles: too few to train", before.tiles());
    let exact = own_tiles(&db, &w, &r);

    let out = json(&hevpr_ok(&[
        "index",
        "build",
        dbs,
        "--kind",
        "ivf-pq",
        "--bytes-per-tile",
        "12",
        "--lists",
        "8",
        "--json",
    ]));
    let ix = &out["index"];
    assert_eq!(ix["kind"], "ivf-pq", "{out}");
    assert_eq!(ix["snapshot"].as_u64(), Some(before.snapshot + 1));
    assert_eq!(ix["codes_written"].as_u64(), Some(place_shards(&before) as u64));
    assert!(
        ix["memory_bytes"].as_u64().unwrap() < ix["exact_bytes"].as_u64().unwrap(),
        "{ix}"
    );
    let m = Manifest::load(&db).unwrap();
    m.verify(&db).unwrap();
    let entry = m.index.as_ref().expect("an index");
    assert_eq!(
        (entry.bytes_per_tile, entry.lists, entry.codes.len()),
        (12, 8, place_shards(&before))
    );

    // Every tile still finds itself first, exactly scored, from fewer bytes than the full descriptors.
    for ((id, exact_top, exact_score, full_bytes), (_, top, score, bytes)) in exact.iter().zip(own_tiles(&db, &w, &r)) {
        assert_eq!(exact_top, id);
        assert_eq!(&top, id, "the index lost tile {id}");
        assert!(
            (score - exact_score).abs() < 1e-5,
            "re-ranked scores are exact: {score} against {exact_score}"
        );
        assert!(bytes < *full_bytes, "{bytes} bytes searched against {full_bytes}");
    }
    let info = json(&hevpr_ok(&["info", dbs, "--json", "--verify"]));
    assert_eq!(info["place_index"]["kind"], "ivf-pq");
    assert_eq!(info["place_index"]["bytes_per_tile"], 12);
    assert_eq!(info["place_index"]["exact_bytes_per_tile"], 8448 * 2);
    let text = hevpr_ok(&["info", dbs]);
    assert!(
        text.contains("index    ivf-pq: 12 bytes per tile, 8 lists (1408 times smaller than 16896)"),
        "{text}"
    );

    // A rerun changes nothing and writes nothing.
    let again = json(&hevpr_ok(&[
        "index",
        "build",
        dbs,
        "--kind",
        "ivf-pq",
        "--bytes-per-tile",
        "12",
        "--lists",
        "8",
        "--json",
    ]));
    assert_eq!(again["index"]["snapshot"], ix["snapshot"]);
    assert_eq!(again["index"]["codes_written"], 0);

    // Lookups from the command line, with the index's own flags.
    let tiles = tmp.path().join("tiles");
    hevpr_ok(&[
        "tiles",
        r.to_str().unwrap(),
        "--out",
        tiles.to_str().unwrap(),
        "--levels",
        "325",
        "-q",
    ]);
    let one = std::fs::read_dir(tiles.join("centre_m=325"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let stem = one.file_stem().unwrap().to_str().unwrap().to_string();
    let query = |extra: &[&str]| {
        let mut args = vec![
            "query",
            dbs,
            one.to_str().unwrap(),
            "--full",
            "--json",
            "--refine",
            "0",
            "--weights",
        ];
        args.push(w.to_str().unwrap());
        args.extend(extra);
        json(&hevpr_ok(&args))["answers"][0].clone()
    };
    let all = query(&["--probes", "8"]);
    assert_eq!(all["hits"][0]["tile_id"], stem.as_str(), "{all}");
    let few = query(&["--probes", "2", "--rerank", "20"]);
    let bytes = |a: &serde_json::Value| a["bytes_searched"].as_u64().unwrap();
    assert!(
        bytes(&few) < bytes(&all),
        "2 probes and 20 re-ranked search less: {} against {}",
        bytes(&few),
        bytes(&all)
    );

    // Codes of another codebook in place of the snapshot's: refused on load, naming the file.
    let other = tmp.path().join("other");
    copy_dir(&db, &other);
    hevpr_ok(&[
        "index",
        "build",
        other.to_str().unwrap(),
        "--kind",
        "ivf-pq",
        "--bytes-per-tile",
        "12",
        "--lists",
        "8",
        "--seed",
        "5",
        "--no-self-check",
    ]);
    let theirs = Manifest::load(&other).unwrap().index.unwrap();
    let (mine, foreign) = (&entry.codes[0], &theirs.codes[0]);
    let victim = tmp.path().join("victim");
    copy_dir(&db, &victim);
    std::fs::copy(other.join(&foreign.path), victim.join(&mine.path)).unwrap();
    let e = hevpr_err(&[
        "query",
        victim.to_str().unwrap(),
        one.to_str().unwrap(),
        "--full",
        "--weights",
        w.to_str().unwrap(),
    ]);
    assert!(
        e.contains(&mine.path) && e.contains("holds codes of another codebook"),
        "{e}"
    );

    // A corrupt codebook: refused by its checksum, naming it.
    let cb = db.join(&entry.codebook.path);
    let mut bytes = std::fs::read(&cb).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x55;
    std::fs::write(&cb, bytes).unwrap();
    let e = hevpr_err(&["query", dbs, one.to_str().unwrap(), "--weights", w.to_str().unwrap()]);
    assert!(
        e.contains(&entry.codebook.path) && e.contains("the codebook is corrupt"),
        "{e}"
    );
    let e = hevpr_err(&["info", dbs, "--verify"]);
    assert!(e.contains(&entry.codebook.path), "{e}");

    // Rebuilding retrains and heals it; an exact index then drops it, and gc removes its files.
    let rb = json(&hevpr_ok(&["index", "rebuild", dbs, "--json", "--no-self-check"]));
    assert_eq!(rb["index"]["kind"], "ivf-pq");
    Manifest::load(&db).unwrap().verify(&db).unwrap();
    hevpr_ok(&["index", "build", dbs, "--kind", "exact", "--no-self-check"]);
    assert!(Manifest::load(&db).unwrap().index.is_none());
    hevpr_ok(&["gc", dbs, "--keep", "1"]);
    let left: Vec<_> = walk(&db.join("index"));
    assert!(left.is_empty(), "gc left {left:?}");
}

#[test]
fn bad_budgets_and_too_few_tiles_are_said() {
    let tmp = tempfile::tempdir().unwrap();
    let w = tiny_weights(tmp.path());
    let (db, _) = upper_levels_db(tmp.path(), &w);
    let dbs = db.to_str().unwrap();
    let e = hevpr_err(&["index", "build", dbs, "--kind", "pq", "--bytes-per-tile", "7"]);
    assert!(e.contains("7 bytes per tile does not split 8448 dimensions"), "{e}");
    assert!(e.contains("budgets that split it nearby: 3, 4, 6, 8, 11, 12"), "{e}");
    let e = hevpr_err(&["index", "build", dbs, "--kind", "pq", "--lists", "4"]);
    assert!(e.contains("--lists: applies to --kind ivf-pq only"), "{e}");
    let tiles = Manifest::load(&db).unwrap().tiles();
    let out = hevpr_ok(&[
        "index",
        "build",
        dbs,
        "--kind",
        "pq",
        "--bytes-per-tile",
        "8",
        "--no-self-check",
    ]);
    assert!(
        out.contains(&format!(
            "{tiles} tiles are too few to train pq codebooks (they need at least 256): the index stays exact"
        )),
        "{out}"
    );
    assert!(Manifest::load(&db).unwrap().index.is_none());
    let e = hevpr_err(&["index", "rebuild", dbs]);
    assert!(e.contains("has no compact index to rebuild"), "{e}");
}

#[test]
fn a_recipe_index_is_built_and_an_update_encodes_only_new_shards_with_its_codebooks() {
    let tmp = tempfile::tempdir().unwrap();
    let w = tiny_weights(tmp.path());
    let r = sample_recipe(
        tmp.path(),
        &w,
        &[
            ("min_height_m = 100", "min_height_m = 200"),
            ("max_height_m = 600", "max_height_m = 400"),
            ("stride_fraction = 1.0", "stride_m = 125"),
            ("samples_per_level = 20", "samples_per_level = 6"),
            (
                "[output]",
                "[index]\nkind = \"pq\"\nbytes_per_tile = 16\nseed = 3\n\n[output]",
            ),
        ],
    );
    let db = tmp.path().join("db");
    let dbs = db.to_str().unwrap();
    hevpr_ok(&["build", r.to_str().unwrap(), "--out", dbs, "-q"]);
    let m = Manifest::load(&db).unwrap();
    let ix = m.index.clone().expect("the recipe's index");
    assert_eq!(
        (ix.kind.to_string().as_str(), ix.bytes_per_tile, ix.seed, ix.since_tiles),
        ("pq", 16, 3, 0)
    );
    m.verify(&db).unwrap();

    let (new, _, _) = crate::update::modified_copy(tmp.path());
    hevpr_ok(&[
        "update",
        dbs,
        "--imagery",
        new.to_str().unwrap(),
        "--replace",
        "haiti_rgbn_5m",
        "-q",
    ]);
    let after = Manifest::load(&db).unwrap();
    after.verify(&db).unwrap();
    let ix2 = after.index.clone().expect("kept");
    assert_eq!(ix2.codebook, ix.codebook, "the same codebooks");
    let changed: Vec<_> = after
        .shards
        .iter()
        .filter(|s| s.kind == hevpr::database::ShardKind::Place && !m.shards.contains(s))
        .collect();
    assert!(!changed.is_empty());
    let changed_rows: usize = changed.iter().map(|s| s.rows).sum();
    assert_eq!(ix2.since_tiles, changed_rows, "only the new shards' tiles were encoded");
    assert!(ix2.since_error > 0.0);
    for c in &ix2.codes {
        let kept = ix.codes.iter().any(|o| o == c);
        let new_shard = changed.iter().any(|s| s.path == c.place);
        assert!(kept != new_shard, "{}: kept {kept}, new shard {new_shard}", c.path);
    }

    // eval compares the database's pq index with exact search and an ivf-pq index trained in memory.
    let q = tmp.path().join("q");
    hevpr_ok(&[
        "synth-queries",
        r.to_str().unwrap(),
        "--heights",
        "250,350",
        "--out",
        q.to_str().unwrap(),
        "--count",
        "12",
        "--seed",
        "1",
    ]);
    let out = tmp.path().join("eval");
    hevpr_ok(&[
        "eval",
        dbs,
        q.join("queries.csv").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--index",
        "exact,ivf-pq",
        "--ks",
        "1",
        "--refine",
        "0",
        "-q",
        "--weights",
        w.to_str().unwrap(),
    ]);
    let report = json(&std::fs::read_to_string(out.join("report.json")).unwrap());
    let names: Vec<(String, String)> = report["modes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| {
            (
                m["name"].as_str().unwrap().to_string(),
                m["index"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    assert!(
        names.iter().any(|(n, i)| n == "full" && i.starts_with("pq 16 B")),
        "{names:?}"
    );
    assert!(
        names.iter().any(|(n, i)| n == "full [exact]" && i == "exact"),
        "{names:?}"
    );
    assert!(
        names
            .iter()
            .any(|(n, i)| n == "full [ivf-pq]" && i.starts_with("ivf-pq 16 B")),
        "{names:?}"
    );
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("| full [exact] |") && md.contains("Read per lookup"),
        "{md}"
    );
}

fn place_shards(m: &Manifest) -> usize {
    m.shards
        .iter()
        .filter(|s| s.kind == hevpr::database::ShardKind::Place)
        .count()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    entries
        .flat_map(|e| {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(&p)
            } else {
                vec![p]
            }
        })
        .collect()
}
