//! The map a database keeps: a COG of the composited imagery, listed in the manifest with its checksum,
//! holding the tiles' own pixels, checked by `info --verify`, estimated by `plan`; a recipe can turn it
//! off, and a bad `refine.gsd_m` is named. Updates and gc of the map are in update.rs, partitioned builds in parts.rs.

use crate::common::*;
use gdal::Metadata;
use hevpr::database::Manifest;
use hevpr::imagery::{MapRaster, Mosaic};
use hevpr::recipe::Recipe;
use hevpr::tiles;

#[test]
fn the_map_is_a_listed_checked_cog_of_the_tiles_pixels() {
    let dir = tempfile::tempdir().unwrap();
    let w = tiny_weights(dir.path());
    let (db, r) = upper_levels_db(dir.path(), &w);
    let dbs = db.to_str().unwrap();
    let map = Manifest::load(&db).unwrap().map.expect("the manifest lists the map");
    let path = db.join(&map.path);
    assert_eq!(hevpr::checksum::sha256_file(&path).unwrap(), map.sha256);
    assert_eq!(std::fs::metadata(&path).unwrap().len(), map.bytes);
    assert!(
        map.path.starts_with("map/") && map.path.ends_with(".tif"),
        "{}",
        map.path
    );
    assert!(partials(&db.join("map")).is_empty());

    // A COG with overviews and a mask, at the sample's 5 m pixel, over the whole area.
    let ds = gdal::Dataset::open(&path).unwrap();
    assert_eq!(ds.metadata_item("LAYOUT", "IMAGE_STRUCTURE").as_deref(), Some("COG"));
    assert!(ds
        .metadata_item("COMPRESSION", "IMAGE_STRUCTURE")
        .unwrap()
        .contains("JPEG"));
    let band = ds.rasterband(1).unwrap();
    assert!(band.overview_count().unwrap() >= 1);
    assert!(band.mask_flags().unwrap().is_per_dataset());
    assert!((map.grid.gsd_m - 5.0).abs() < 0.01, "{:?}", map.grid);

    // Every tile's window read back from the map is the tile's pixels, within JPEG's error.
    let recipe = Recipe::load(&r).unwrap();
    let mut mosaic = Mosaic::open(&recipe).unwrap();
    mosaic.resolve_stretches().unwrap();
    let plan = tiles::plan(&recipe, &mosaic, tiles::DEFAULT_MAX_TILES).unwrap();
    assert_eq!(plan.map, Some(map.grid), "the plan's grid is the one written");
    let raster = MapRaster::open(&path).unwrap();
    assert_eq!(raster.grid(), &map.grid);
    let mut reader = mosaic.reader().unwrap();
    let mut tiles_read = 0;
    for level in &plan.levels {
        for t in level.candidates(recipe.tiles.min_valid_fraction) {
            let want = reader.read(&t.window, 96).unwrap();
            let (got, covered) = raster.read(&t.window, 96).unwrap();
            assert!(
                (covered - want.valid_fraction).abs() < 0.02,
                "{}: {covered} covered",
                t.id
            );
            let diff: f64 = (got.iter().zip(&want.rgb))
                .map(|(a, b)| (*a as f64 - *b as f64).abs())
                .sum::<f64>()
                / got.len() as f64;
            assert!(
                diff < 6.0,
                "{}: the map's pixels differ from the tile's by {diff:.1} on average",
                t.id
            );
            tiles_read += 1;
        }
    }
    assert!(tiles_read > 20, "{tiles_read}");

    // plan's estimate of its size holds to a factor of 2.
    let plan: serde_json::Value = serde_json::from_str(&hevpr_ok(&["plan", r.to_str().unwrap(), "--json"])).unwrap();
    assert_eq!(plan["map"]["width_px"].as_u64(), Some(map.grid.width_px as u64));
    let estimate = plan["map"]["bytes_estimate"].as_u64().unwrap() as f64;
    let ratio = estimate / map.bytes as f64;
    assert!(
        (0.5..2.0).contains(&ratio),
        "estimated {estimate} bytes, wrote {}",
        map.bytes
    );

    // info shows it; --verify checks it, and names a damaged map.
    let info = hevpr_ok(&["info", dbs, "--verify"]);
    assert!(
        info.contains(&map.path) && info.contains("COG, JPEG quality 85"),
        "{info}"
    );
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x55;
    std::fs::write(&path, &bytes).unwrap();
    let err = hevpr_err(&["info", dbs, "--verify"]);
    assert!(err.contains(&map.path) && err.contains("sha256"), "{err}");
}

#[test]
fn a_recipe_can_keep_no_map() {
    let dir = tempfile::tempdir().unwrap();
    let w = tiny_weights(dir.path());
    let r = upper_levels_recipe(dir.path(), &w);
    let text = std::fs::read_to_string(&r).unwrap() + "\n[refine]\nmap = false\n";
    let off = write_recipe(dir.path(), "nomap.toml", &text);
    let plan: serde_json::Value = serde_json::from_str(&hevpr_ok(&["plan", off.to_str().unwrap(), "--json"])).unwrap();
    assert!(plan["map"].is_null(), "{plan}");
    let db = dir.path().join("nomap");
    let out = hevpr_ok(&["build", off.to_str().unwrap(), "--out", db.to_str().unwrap()]);
    assert!(out.contains("map: none"), "{out}");
    assert!(Manifest::load(&db).unwrap().map.is_none());
    assert!(!db.join("map").exists());
    let info = hevpr_ok(&["info", db.to_str().unwrap(), "--verify"]);
    assert!(info.contains("map      none"), "{info}");

    let bad = write_recipe(
        dir.path(),
        "bad.toml",
        &(std::fs::read_to_string(&r).unwrap() + "\n[refine]\ngsd_m = -1\n"),
    );
    let err = hevpr_err(&["plan", bad.to_str().unwrap()]);
    assert!(err.contains("bad.toml") && err.contains("refine.gsd_m"), "{err}");
}
