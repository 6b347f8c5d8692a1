//! `hevpr update`, `rollback` and `gc`: unchanged imagery re-encodes nothing; a changed sub-area
//! re-encodes exactly the tiles over it and ends equal to a clean build; an update killed midway leaves
//! the previous snapshot and a retry completes; a running server moves to the new snapshot without a
//! failed request.

use crate::common::*;
use gdal::raster::Buffer;
use hevpr::database::Manifest;
use hevpr::shards::{read_descriptors, read_place_rows, PlaceRecord};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The changed block of the modified imagery, in source pixels (col0, row0, cols, rows).
const BLOCK: (usize, usize, usize, usize) = (120, 90, 80, 60);

/// A copy of the sample imagery with `BLOCK` inverted in every band; returns its path and the block's
/// ground rectangle (min x, min y, max x, max y) and pixel size.
pub(crate) fn modified_copy(dir: &Path) -> (PathBuf, [f64; 4], f64) {
    let src = gdal::Dataset::open(sample("haiti_rgbn_5m.tif")).unwrap();
    let out = dir.join("haiti_rgbn_5m_new.tif");
    let driver = gdal::DriverManager::get_driver_by_name("GTiff").unwrap();
    let ds = src
        .create_copy(&driver, &out, &gdal::cpl::CslStringList::new())
        .unwrap();
    let (c0, r0, w, h) = BLOCK;
    for b in 1..=ds.raster_count() {
        let mut band = ds.rasterband(b).unwrap();
        let buf: Buffer<u8> = band.read_as((c0 as isize, r0 as isize), (w, h), (w, h), None).unwrap();
        let mut data = buf.data().to_vec();
        data.iter_mut().for_each(|v| *v = 255 - *v);
        let mut nb = Buffer::new((w, h), data);
        band.write((c0 as isize, r0 as isize), (w, h), &mut nb).unwrap();
    }
    drop(ds);
    let gt = src.geo_transform().unwrap();
    let (x0, y1) = (gt[0] + c0 as f64 * gt[1], gt[3] + r0 as f64 * gt[5]);
    let (x1, y0) = (x0 + w as f64 * gt[1], y1 + h as f64 * gt[5]);
    (out, [x0, y0, x1, y1], gt[1])
}

/// Rows (and descriptors) of every place shard of the live snapshot, by tile id.
fn tiles(db: &Path) -> BTreeMap<String, (PlaceRecord, Vec<f32>)> {
    let m = Manifest::load(db).unwrap();
    let mut out = BTreeMap::new();
    for s in m.shards.iter().filter(|s| s.kind == hevpr::database::ShardKind::Place) {
        let p = db.join(&s.path);
        let d = read_descriptors(&p).unwrap();
        for (i, r) in read_place_rows(&p).unwrap().into_iter().enumerate() {
            out.insert(r.tile_id.clone(), (r, d.row_f32(i)));
        }
    }
    out
}

fn setup(dir: &Path, levels: (&str, &str)) -> (PathBuf, PathBuf, PathBuf) {
    let w = tiny_weights(dir);
    let r = sample_recipe(
        dir,
        &w,
        &[
            ("min_height_m = 100", levels.0),
            ("max_height_m = 600", levels.1),
            ("samples_per_level = 20", "samples_per_level = 6"),
        ],
    );
    let db = dir.join("db");
    hevpr_ok(&["build", r.to_str().unwrap(), "--out", db.to_str().unwrap(), "-q"]);
    (w, r, db)
}

/// `hevpr update DB --imagery IMAGERY --replace haiti_rgbn_5m -q`.
fn replace_with<'a>(db: &'a Path, imagery: &'a Path) -> [&'a str; 7] {
    [
        "update",
        db.to_str().unwrap(),
        "--imagery",
        imagery.to_str().unwrap(),
        "--replace",
        "haiti_rgbn_5m",
        "-q",
    ]
}

/// The summary of an update run with `args` (from "update" on).
fn update_json(args: &[&str]) -> serde_json::Value {
    let mut a = args.to_vec();
    a.push("--json");
    let v: serde_json::Value = serde_json::from_str(&hevpr_ok(&a)).unwrap();
    v["summary"].clone()
}

#[test]
fn unchanged_imagery_reencodes_nothing_and_a_changed_block_only_its_tiles() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, r, db) = setup(tmp.path(), ("min_height_m = 200", "max_height_m = 400"));
    let dbs = db.to_str().unwrap();
    let before = tiles(&db);
    let map = |db: &Path| Manifest::load(db).unwrap().map.expect("the database keeps its map");
    let first_map = map(&db);

    // The same recipe, and the same pixels under another file name.
    let s = update_json(&["update", dbs, "--recipe", r.to_str().unwrap(), "-q"]);
    assert_eq!(
        (s["encoded"].as_u64(), s["shards_written"].as_u64()),
        (Some(0), Some(0)),
        "{s}"
    );
    assert_eq!(
        (s["from_snapshot"].as_u64(), s["to_snapshot"].as_u64()),
        (Some(1), Some(1))
    );
    let same = tmp.path().join("copy.tif");
    std::fs::copy(sample("haiti_rgbn_5m.tif"), &same).unwrap();
    let s = update_json(&replace_with(&db, &same));
    assert_eq!(s["encoded"], 0, "{s}");
    assert_eq!(s["shards_written"], 0, "{s}");
    assert_eq!(s["to_snapshot"], 2, "the recipe changed, so a new snapshot");
    assert!(s["levels"]
        .as_array()
        .unwrap()
        .iter()
        .all(|l| l["changed"] == 0 && l["added"] == 0));
    assert_eq!(map(&db), first_map, "the same pixels make the same map file");

    // A changed block: exactly the tiles over it are re-encoded, and the map is a new file beside the old.
    let (new, [bx0, by0, bx1, by1], px) = modified_copy(tmp.path());
    let s = update_json(&replace_with(&db, &new));
    assert_eq!(s["to_snapshot"], 3);
    let new_map = map(&db);
    assert_ne!(new_map.sha256, first_map.sha256);
    assert!(
        db.join(&first_map.path).exists(),
        "the older snapshots' map stays until gc"
    );
    let after = tiles(&db);
    assert_eq!(after.keys().collect::<Vec<_>>(), before.keys().collect::<Vec<_>>());
    let mut changed = 0;
    for (id, (r, d)) in &after {
        let (old, old_d) = &before[id];
        let half = r.footprint_m / 2.0;
        // Overlap with the block, in metres, along each axis.
        let ox = (r.x + half).min(bx1) - (r.x - half).max(bx0);
        let oy = (r.y + half).min(by1) - (r.y - half).max(by0);
        let moved = r.source_fingerprint != old.source_fingerprint;
        if ox > px && oy > px {
            assert!(
                moved,
                "{id} overlaps the change by {ox:.0} x {oy:.0} m but kept its pixels"
            );
        } else if ox < -px || oy < -px {
            assert!(
                !moved,
                "{id} lies {:.0} m from the change but was re-encoded",
                -ox.min(oy)
            );
            assert_eq!(d, old_d, "{id}: a kept tile keeps its descriptor");
        }
        changed += moved as u64;
    }
    let reported: u64 = s["levels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["changed"].as_u64().unwrap())
        .sum();
    assert_eq!(reported, changed);
    assert!(changed > 0);
    let samples_changed = s["height_samples_changed"].as_u64().unwrap();
    assert_eq!(s["encoded"].as_u64().unwrap(), changed + samples_changed, "{s}");

    // The database equals a clean build from the new imagery (the source keeps its recipe name).
    let text: String = std::fs::read_to_string(&r)
        .unwrap()
        .lines()
        .map(|l| {
            if l.starts_with("path = ") && l.contains("haiti_rgbn_5m.tif") {
                format!("path = {:?}\n", new.display().to_string())
            } else {
                format!("{l}\n")
            }
        })
        .collect();
    let clean_recipe = write_recipe(tmp.path(), "clean.toml", &text);
    let clean = tmp.path().join("clean");
    hevpr_ok(&[
        "build",
        clean_recipe.to_str().unwrap(),
        "--out",
        clean.to_str().unwrap(),
        "-q",
    ]);
    let fresh = tiles(&clean);
    assert_eq!(fresh.len(), after.len());
    for (id, (r, d)) in &fresh {
        let (u, ud) = &after[id];
        assert_eq!(r, u, "{id}: rows equal a clean build");
        let worst = d.iter().zip(ud).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(worst < 2e-3, "{id}: descriptor off by {worst}");
    }
    let (um, cm) = (Manifest::load(&db).unwrap(), Manifest::load(&clean).unwrap());
    assert_eq!(um.levels, cm.levels);
    assert_eq!(um.map, cm.map, "the map equals a clean build's");
    let height = |m: &Manifest, db: &Path| {
        let h = m.height_shard().unwrap();
        hevpr::shards::read_height_rows(&db.join(&h.path)).unwrap()
    };
    assert_eq!(
        height(&um, &db),
        height(&cm, &clean),
        "height samples equal a clean build's"
    );

    // History, rollback and gc.
    let info: serde_json::Value = serde_json::from_str(&hevpr_ok(&["info", dbs, "--json"])).unwrap();
    let hist: Vec<u64> = info["history"]
        .as_array()
        .unwrap()
        .iter()
        .map(|h| h["snapshot"].as_u64().unwrap())
        .collect();
    assert_eq!(hist, vec![1, 2, 3]);
    hevpr_ok(&["rollback", dbs, "--to", "1"]);
    assert_eq!(
        tiles(&db).values().map(|t| &t.0).collect::<Vec<_>>(),
        before.values().map(|t| &t.0).collect::<Vec<_>>()
    );
    hevpr_ok(&["info", dbs, "--verify"]);
    let out = hevpr_ok(&["gc", dbs]);
    assert!(
        out.contains("removed 0 files"),
        "every file is in a kept snapshot: {out}"
    );
    let out = hevpr_ok(&["gc", dbs, "--keep", "1"]);
    assert!(out.contains("snapshots [2, 3]"), "{out}");
    assert!(
        !db.join(&new_map.path).exists(),
        "gc removes the map no kept snapshot lists"
    );
    assert!(db.join(&first_map.path).exists());
    hevpr_ok(&["info", dbs, "--verify"]);
    let err = hevpr_err(&["rollback", dbs, "--to", "3"]);
    assert!(err.contains("holds no snapshot 3"), "{err}");
}

#[test]
fn killed_update_keeps_the_previous_snapshot_and_a_retry_completes() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, _, db) = setup(tmp.path(), ("min_height_m = 100", "max_height_m = 400"));
    let dbs = db.to_str().unwrap();
    let live = std::fs::read(db.join("manifest.json")).unwrap();
    let (new, _, _) = modified_copy(tmp.path());
    let args = replace_with(&db, &new);
    for delay_ms in [100, 300, 600] {
        let mut child = std::process::Command::new(bin()).args(args).spawn().unwrap();
        std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        child.kill().unwrap();
        child.wait().unwrap();
        let now = std::fs::read(db.join("manifest.json")).unwrap();
        if now != live {
            // Only a finished update publishes, and then it is complete.
            hevpr_ok(&["info", dbs, "--verify"]);
        }
    }
    hevpr_ok(&args);
    hevpr_ok(&["info", dbs, "--verify"]);
    let m = Manifest::load(&db).unwrap();
    assert_eq!(m.snapshot, 2);
    let first = tempfile::tempdir().unwrap();
    let (_, _, db2) = setup(first.path(), ("min_height_m = 100", "max_height_m = 400"));
    hevpr_ok(&replace_with(&db2, &new));
    let (a, b) = (tiles(&db), tiles(&db2));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (id, (r, _)) in &a {
        assert_eq!(r, &b[id].0, "{id}: the retried update equals an uninterrupted one");
    }
}

#[test]
fn serve_moves_to_the_update_without_a_failed_request() {
    let tmp = tempfile::tempdir().unwrap();
    let (w, _, db) = setup(tmp.path(), ("min_height_m = 300", "max_height_m = 500"));
    let server = Server::start(&db, &w, &[]);
    let base = server.base.clone();
    let body = {
        let img = image::RgbImage::from_fn(112, 112, |x, y| image::Rgb([(x * 2) as u8, (y * 2) as u8, 90]));
        let mut c = std::io::Cursor::new(Vec::new());
        img.write_to(&mut c, image::ImageFormat::Png).unwrap();
        c.into_inner()
    };
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stream = {
        let (base, body, stop) = (base.clone(), body.clone(), stop.clone());
        std::thread::spawn(move || {
            let mut seen = Vec::new();
            while !stop.load(std::sync::atomic::Ordering::SeqCst) {
                let (status, v) = post(&base, "?full=true&rotations=1", &body);
                assert_eq!(status, 200, "{v}");
                seen.push((v["snapshot"].as_u64().unwrap(), v["bytes_searched"].as_u64().unwrap()));
            }
            seen
        })
    };
    std::thread::sleep(std::time::Duration::from_millis(300));
    let (new, _, _) = modified_copy(tmp.path());
    hevpr_ok(&replace_with(&db, &new));
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    while get(&base, "/v1/health").1["snapshot"] != 2 {
        assert!(
            std::time::Instant::now() < deadline,
            "the server did not move to snapshot 2"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    let seen = stream.join().unwrap();
    let full = Manifest::load(&db).unwrap();
    let bytes: u64 = full.levels.iter().map(|l| l.tiles as u64).sum::<u64>() * full.encoder.place_dims as u64 * 2;
    assert!(seen.iter().any(|s| s.0 == 1) && seen.last().unwrap().0 == 2, "{seen:?}");
    // Every answer searched one whole snapshot (both hold the same tiles).
    assert!(seen.iter().all(|&(n, b)| (n == 1 || n == 2) && b == bytes), "{seen:?}");
    let (status, _) = server.stop();
    assert!(status.success());
}
