//! The search core on a built database: a tile used as its own query comes back first, in every level;
//! two-stage search equals full search when the height stage's K covers every level.

use crate::common::*;
use hevpr::encoder::Descriptors;
use hevpr::encoder::Encoder;
use hevpr::imagery::Mosaic;
use hevpr::recipe::Recipe;
use hevpr::search::{LookupOptions, Searcher};

#[test]
fn tiles_find_themselves_and_two_stage_covers_full() {
    let tmp = tempfile::tempdir().unwrap();
    let w = tiny_weights(tmp.path());
    let r = sample_recipe(
        tmp.path(),
        &w,
        &[
            ("min_height_m = 100", "min_height_m = 400"),
            ("dtype = \"f16\"", "dtype = \"f32\""),
            ("samples_per_level = 20", "samples_per_level = 3"),
        ],
    );
    let db = tmp.path().join("db");
    hevpr_ok(&["build", r.to_str().unwrap(), "--out", db.to_str().unwrap(), "-q"]);
    let s = Searcher::open(&db).unwrap();
    let enc = Encoder::load_with(&w, s.manifest.encoder.precision).unwrap();
    let recipe = Recipe::load(&r).unwrap();
    let mosaic = Mosaic::open(&recipe).unwrap();
    let plan = hevpr::tiles::plan(&recipe, &mosaic, hevpr::tiles::DEFAULT_MAX_TILES).unwrap();
    let mut reader = mosaic.reader().unwrap();
    let all_samples = s.manifest.height_shard().unwrap().rows;
    let full_bytes: u64 = (0..s.manifest.levels.len())
        .map(|l| s.level(l).unwrap().0.bytes())
        .sum();
    assert_eq!(full_bytes, s.full_bytes());
    let opts = |k, full| LookupOptions {
        heights_top: k,
        top: 5,
        full,
        use_prior: false,
    };
    let (mut heights, mut places) = (Vec::new(), Vec::new());
    let mut singles = Vec::new();
    for lp in &plan.levels {
        let t = &lp.tiles[lp.tiles.len() / 2];
        let d = encode_window(&mut reader, &enc, &t.window);
        let full = s.locate(&d.height, &d.place, opts(5, true)).unwrap();
        assert_eq!(full.hits[0].record.tile_id, t.id, "level {}", lp.level.label());
        assert!((full.hits[0].score - 1.0).abs() < 1e-4);
        assert!(full.hits.windows(2).all(|w| w[0].score >= w[1].score));
        assert_eq!(full.bytes_searched, full_bytes);
        let two = s.locate(&d.height, &d.place, opts(all_samples, false)).unwrap();
        assert_eq!(two.levels_searched.len(), s.manifest.levels.len());
        assert_eq!(two.hits, full.hits);
        let one = s.locate(&d.height, &d.place, opts(1, false)).unwrap();
        assert_eq!(one.levels_searched.len(), 1);
        assert!(one.bytes_searched < full_bytes);
        assert_eq!(one.bytes_loaded, 0, "every level is cached by now");
        heights.extend_from_slice(&d.height);
        places.extend_from_slice(&d.place);
        singles.push((one, two));
    }

    // A batch gives each query the answer it gets alone.
    let q = &Descriptors {
        height: heights.clone(),
        place: places.clone(),
        height_dim: s.manifest.encoder.height_dims,
        place_dim: s.manifest.encoder.place_dims,
    };
    let batch_one = s.locate_batch(q, opts(1, false)).unwrap();
    let batch_all = s.locate_batch(q, opts(all_samples, false)).unwrap();
    for ((one, all), (b1, ball)) in singles.iter().zip(batch_one.iter().zip(&batch_all)) {
        assert_eq!(b1.levels_searched, one.levels_searched);
        assert_eq!(b1.bytes_searched, one.bytes_searched);
        assert_eq!(ball.levels_searched, all.levels_searched);
        for (x, y) in b1.hits.iter().chain(&ball.hits).zip(one.hits.iter().chain(&all.hits)) {
            assert_eq!(x.record.tile_id, y.record.tile_id);
            assert!((x.score - y.score).abs() < 1e-5);
        }
    }

    // A budget smaller than any level holds one level at a time: full searches still answer the same,
    // evicting as they go, and count the bytes they load.
    let small = Searcher::open_with_budget(&db, 1).unwrap();
    let last = s.level(s.manifest.levels.len() - 1).unwrap().0.bytes();
    let tight = small.locate_batch(q, opts(5, true)).unwrap();
    for (t, (_, all)) in tight.iter().zip(&singles) {
        assert_eq!(t.hits[0].record.tile_id, all.hits[0].record.tile_id);
    }
    let st = small.cache_stats();
    assert_eq!((st.resident_bytes, st.levels), (last, 1), "{st:?}");
    assert_eq!(st.loaded_bytes, full_bytes);
    assert_eq!(st.evictions as usize, s.manifest.levels.len() - 1);
    assert_eq!(tight[0].bytes_loaded, full_bytes);
    let again = small
        .locate(
            &heights[..s.manifest.encoder.height_dims],
            &places[..s.manifest.encoder.place_dims],
            opts(5, true),
        )
        .unwrap();
    assert_eq!(again.bytes_loaded, full_bytes, "every level reloaded");
    assert_eq!(small.cache_stats().loaded_bytes, 2 * full_bytes);

    // The same through `hevpr query`: tiles cut by `hevpr tiles` as query images.
    let tiles = tmp.path().join("tiles");
    hevpr_ok(&["tiles", r.to_str().unwrap(), "--out", tiles.to_str().unwrap(), "-q"]);
    let index = hevpr::tiles::read_tile_index(&tiles.join(hevpr::tiles::TILE_INDEX_FILE))
        .unwrap()
        .0;
    let picks: Vec<&hevpr::tiles::TileRecord> = [0, index.len() / 2, index.len() - 1]
        .iter()
        .map(|&i| &index[i])
        .collect();
    let mut args = vec![
        "query".to_string(),
        db.display().to_string(),
        "--weights".into(),
        w.display().to_string(),
        "--full".into(),
        "--json".into(),
    ];
    args.extend(picks.iter().map(|p| tiles.join(&p.path).display().to_string()));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let v: serde_json::Value = serde_json::from_str(&hevpr_ok(&args)).unwrap();
    for (ans, pick) in v["answers"].as_array().unwrap().iter().zip(&picks) {
        assert_eq!(ans["hits"][0]["tile_id"], pick.tile_id.as_str());
        assert_eq!(
            ans["levels_searched"].as_array().unwrap().len(),
            s.manifest.levels.len()
        );
    }
    let other = tmp.path().join("other.safetensors");
    hevpr_ok(&import_tiny(&["--seed", "9", "--out", other.to_str().unwrap()]));
    let err = hevpr_err(&[
        "query",
        db.to_str().unwrap(),
        "--weights",
        other.to_str().unwrap(),
        tiles.join(&picks[0].path).to_str().unwrap(),
    ]);
    assert!(err.contains("is not the encoder"), "{err}");
}

#[test]
fn sample_tiles_find_themselves_with_the_default_model() {
    let Some(model) = default_model() else {
        return;
    };
    // recipes/sample.toml on its 400-600 m levels, f16 as shipped, with the real ViT-S encoder.
    let tmp = tempfile::tempdir().unwrap();
    let r = sample_recipe(
        tmp.path(),
        &model,
        &[
            ("min_height_m = 100", "min_height_m = 400"),
            ("samples_per_level = 20", "samples_per_level = 4"),
        ],
    );
    let (db, tiles, index) = build_and_cut(tmp.path(), &r);
    let s = Searcher::open(&db).unwrap();
    let levels = s.manifest.levels.len();
    assert!(levels >= 4);
    // Two tiles of every level.
    let mut picks = Vec::new();
    for l in 0..levels as u32 {
        let of_level: Vec<_> = index.iter().filter(|t| t.level == l).collect();
        picks.push(of_level[0]);
        picks.push(of_level[of_level.len() * 2 / 3]);
    }
    let run = |extra: &[&str]| -> serde_json::Value {
        let mut args = vec![
            "query".to_string(),
            db.display().to_string(),
            "--weights".into(),
            model.display().to_string(),
            "--json".into(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        args.extend(picks.iter().map(|p| tiles.join(&p.path).display().to_string()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        serde_json::from_str(&hevpr_ok(&args)).unwrap()
    };
    let all_samples = (levels * 4).to_string();
    let full = run(&["--full"]);
    let two = run(&["--heights-top", &all_samples]);
    for ((f, t), pick) in full["answers"]
        .as_array()
        .unwrap()
        .iter()
        .zip(two["answers"].as_array().unwrap())
        .zip(&picks)
    {
        assert_eq!(f["hits"][0]["tile_id"], pick.tile_id.as_str());
        assert!(f["hits"][0]["score"].as_f64().unwrap() > 0.99);
        assert_eq!(t["levels_searched"].as_array().unwrap().len(), levels);
        assert_eq!(t["hits"], f["hits"], "K covering every level equals full search");
    }
}
