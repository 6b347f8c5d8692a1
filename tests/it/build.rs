//! `hevpr build` and `hevpr info` end to end: shards against the tile plan and the encoder, resume after
//! SIGKILL equal to a clean build, refusals and bad input. A tiny encoder keeps it quick; the sample
//! with the default model is README's main command.

use crate::common::*;
use hevpr::database::Manifest;
use hevpr::encoder::{Encoder, Precision};
use hevpr::imagery::Mosaic;
use hevpr::recipe::Recipe;
use hevpr::shards::{read_descriptors, read_place_rows};
use std::path::{Path, PathBuf};
use std::process::Command;

fn recipe(dir: &Path, weights: &Path, dtype: &str, levels: (u32, u32)) -> PathBuf {
    let text = format!(
        r#"[area]
name = "haiti"
[[imagery]]
path = "{}"
bands = [1, 2, 3]
date = "2019-05-01"
[camera]
width_px = 1000
height_px = 1000
focal_px = 1000
[levels]
min_height_m = {}
max_height_m = {}
[tiles]
stride_fraction = 1.0
[height_database]
samples_per_level = 4
seed = 11
[encoder]
weights = "{}"
dtype = "{dtype}"
batch_size = 8
[self_check]
photos = 0
[output]
path = "db"
"#,
        sample("haiti_rgbn_5m.tif").display(),
        levels.0,
        levels.1,
        weights.display()
    );
    write_recipe(dir, &format!("r-{dtype}-{}.toml", levels.0), &text)
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    fn walk(base: &Path, d: &Path, out: &mut Vec<(String, Vec<u8>)>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(base, &p, out);
            } else {
                out.push((
                    p.strip_prefix(base).unwrap().display().to_string(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    walk(dir, dir, &mut out);
    out.sort();
    out
}

#[test]
fn built_shards_match_the_plan_and_the_encoder() {
    let tmp = tempfile::tempdir().unwrap();
    let w = tiny_weights(tmp.path());
    for dtype in ["f16", "f32"] {
        let r = recipe(tmp.path(), &w, dtype, (400, 500));
        let db = tmp.path().join(format!("db-{dtype}"));
        let out = hevpr_ok(&["build", r.to_str().unwrap(), "--out", db.to_str().unwrap(), "--json"]);
        let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
        let m = Manifest::load(&db).unwrap();
        m.verify(&db).unwrap();
        let recipe = Recipe::load(&r).unwrap();
        let mosaic = Mosaic::open(&recipe).unwrap();
        let plan = hevpr::tiles::plan(&recipe, &mosaic, hevpr::tiles::DEFAULT_MAX_TILES).unwrap();
        assert_eq!(m.levels.len(), 2);
        assert_eq!(summary["summary"]["height_samples"], 8);
        // The build's `auto` precision: bf16 on CPUs with native bf16.
        let enc = Encoder::load_with(&w, m.encoder.precision).unwrap();
        let mut reader = mosaic.reader().unwrap();
        for (lp, entry) in plan.levels.iter().zip(&m.levels) {
            let shard = m.shards.iter().find(|s| s.level == Some(lp.level.index)).unwrap();
            assert!(
                shard
                    .path
                    .starts_with(&format!("place/centre_m={}/part-00000-", lp.level.label())),
                "{}",
                shard.path
            );
            let rows = read_place_rows(&db.join(&shard.path)).unwrap();
            assert_eq!(rows.len(), lp.tiles.len());
            assert_eq!(entry.tiles, rows.len());
            for (row, t) in rows.iter().zip(&lp.tiles) {
                assert_eq!(row.tile_id, t.id);
                let (x, y) = t.window.centre();
                assert_eq!(
                    (row.x, row.y, row.footprint_m, row.height_m),
                    (x.0, y.0, lp.level.footprint_m.0, lp.level.centre_m.0)
                );
                assert_eq!(row.source, "haiti_rgbn_5m");
                assert_eq!(row.source_date.as_deref(), Some("2019-05-01"));
                assert!((row.lat - 18.52).abs() < 0.05 && (row.lon + 72.21).abs() < 0.05);
            }
            let m_desc = read_descriptors(&db.join(&shard.path)).unwrap();
            assert_eq!((m_desc.rows(), m_desc.dims()), (rows.len(), 8448));
            // Re-encode three of the tiles independently of the build's pipeline.
            for i in [0, rows.len() / 2, rows.len() - 1] {
                let d = encode_window(&mut reader, &enc, &lp.tiles[i].window);
                let got = m_desc.row_f32(i);
                // In bf16 a batch's f32 parts (summed in another order, ~1e-7 apart) can round an
                // activation to the next bf16, which moves descriptors by ~1e-4.
                let tol = match (dtype, m.encoder.precision) {
                    ("f16", _) => 2e-3,
                    (_, Precision::Bf16) => 5e-4,
                    _ => 1e-5,
                };
                let worst = got
                    .iter()
                    .zip(&d.place)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                assert!(worst < tol, "{dtype} tile {i}: descriptor off by {worst}");
                let norm: f32 = got.iter().map(|v| v * v).sum::<f32>().sqrt();
                assert!((norm - 1.0).abs() < 1e-2);
            }
        }
        let h = m.height_shard().unwrap();
        assert_eq!(read_descriptors(&db.join(&h.path)).unwrap().dims(), 128);
        let info: serde_json::Value =
            serde_json::from_str(&hevpr_ok(&["info", db.to_str().unwrap(), "--json", "--verify"])).unwrap();
        assert_eq!(info["verified"], true);
        assert_eq!(info["total_bytes"].as_u64().unwrap(), m.total_bytes());
    }
}

#[test]
fn killed_build_resumes_to_the_clean_database() {
    let tmp = tempfile::tempdir().unwrap();
    let w = tiny_weights(tmp.path());
    let r = recipe(tmp.path(), &w, "f16", (300, 600));
    let clean = tmp.path().join("clean");
    hevpr_ok(&["build", r.to_str().unwrap(), "--out", clean.to_str().unwrap(), "-q"]);
    let want = files(&clean);
    let db = tmp.path().join("killed");
    for delay_ms in [150, 500, 900, 1300] {
        let mut child = Command::new(bin())
            .args(["build", r.to_str().unwrap(), "--out", db.to_str().unwrap(), "-q"])
            .spawn()
            .unwrap();
        std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        child.kill().unwrap();
        child.wait().unwrap();
        if db.join("manifest.json").exists() {
            // Only a complete build publishes a manifest, and it is the complete one.
            assert_eq!(
                std::fs::read(db.join("manifest.json")).unwrap(),
                std::fs::read(clean.join("manifest.json")).unwrap()
            );
        }
    }
    // One more kill once the journal records a finished shard, however slow the machine is today.
    if !db.join("manifest.json").exists() {
        let mut child = Command::new(bin())
            .args(["build", r.to_str().unwrap(), "--out", db.to_str().unwrap(), "-q"])
            .spawn()
            .unwrap();
        let journal = db.join(".build/journal.json");
        let start = std::time::Instant::now();
        while start.elapsed().as_secs() < 120 {
            let text = std::fs::read_to_string(&journal).unwrap_or_default();
            if text.contains("\"sha256\"") {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        child.kill().unwrap();
        child.wait().unwrap();
    }
    let out = hevpr_ok(&["build", r.to_str().unwrap(), "--out", db.to_str().unwrap(), "--json"]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let reused = v["summary"]["shards_reused"].as_u64().unwrap();
    assert!(reused > 0, "finished shards are reused: {v}");
    let got = files(&db);
    let names: Vec<&String> = got.iter().map(|(p, _)| p).collect();
    assert_eq!(got.len(), want.len(), "same files, no temporaries left: {names:?}");
    for ((pa, a), (pb, b)) in got.iter().zip(&want) {
        assert_eq!(pa, pb);
        assert!(a == b, "{pa} differs from the clean build");
    }
}

#[test]
fn refusals_and_bad_input() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let w = tiny_weights(d);
    let r1 = recipe(d, &w, "f16", (500, 600));
    let r2 = recipe(d, &w, "f32", (500, 600));
    let db = d.join("db");
    let dbs = db.to_str().unwrap();
    hevpr_ok(&["build", r1.to_str().unwrap(), "--out", dbs, "-q"]);
    let before = std::fs::read(db.join("manifest.json")).unwrap();
    let err = hevpr_err(&["build", r2.to_str().unwrap(), "--out", dbs, "-q"]);
    assert!(
        err.contains("holds a database of another recipe or encoder")
            && err.contains("; pass --force to build over it"),
        "{err}"
    );
    assert_eq!(std::fs::read(db.join("manifest.json")).unwrap(), before);

    // A build that fails midway (imagery gone) leaves the previous snapshot as it was.
    let broken = std::fs::read_to_string(&r2)
        .unwrap()
        .replace(sample("haiti_rgbn_5m.tif").to_str().unwrap(), "gone.tif");
    let r3 = write_recipe(d, "broken.toml", &broken);
    let err = hevpr_err(&["build", r3.to_str().unwrap(), "--out", dbs, "-q", "--force"]);
    assert!(err.contains("gone.tif: cannot open as a raster"), "{err}");
    assert_eq!(std::fs::read(db.join("manifest.json")).unwrap(), before);
    hevpr_ok(&["info", dbs, "--verify"]);
    hevpr_ok(&["build", r2.to_str().unwrap(), "--out", dbs, "-q", "--force"]);
    assert_ne!(std::fs::read(db.join("manifest.json")).unwrap(), before);

    // Nonsense manifests are clear errors.
    let good = std::fs::read_to_string(db.join("manifest.json")).unwrap();
    for (text, want) in [
        ("{ not json".to_string(), "manifest.json: not a valid manifest"),
        (
            good.replace("\"format_version\": 1", "\"format_version\": 7"),
            "format_version 7 is not 1",
        ),
        (
            good.replacen("\"path\": \"", "\"path\": \"../", 1),
            "leaves the database directory",
        ),
        (good.replacen("\"tiles\": ", "\"tiles\": 9", 1), "shards hold"),
    ] {
        std::fs::write(db.join("manifest.json"), &text).unwrap();
        let err = hevpr_err(&["info", dbs]);
        assert!(err.contains(want), "wanted {want:?}: {err}");
    }
    std::fs::write(db.join("manifest.json"), &good).unwrap();
    let m = Manifest::load(&db).unwrap();
    let shard = db.join(&m.shards[1].path);
    let mut bytes = std::fs::read(&shard).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 0xFF;
    std::fs::write(&shard, &bytes).unwrap();
    let err = hevpr_err(&["info", dbs, "--verify"]);
    assert!(err.contains("sha256 is"), "{err}");

    // Unwritable output: a path below a file, and a non-empty directory that is no database.
    std::fs::write(d.join("a-file"), "x").unwrap();
    let err = hevpr_err(&[
        "build",
        r1.to_str().unwrap(),
        "--out",
        d.join("a-file/db").to_str().unwrap(),
        "-q",
    ]);
    assert!(err.contains("a-file/db"), "{err}");
    std::fs::create_dir_all(d.join("mine")).unwrap();
    std::fs::write(d.join("mine/notes.txt"), "x").unwrap();
    let err = hevpr_err(&[
        "build",
        r1.to_str().unwrap(),
        "--out",
        d.join("mine").to_str().unwrap(),
        "-q",
    ]);
    assert!(err.contains("holds no manifest.json"), "{err}");
}

#[test]
fn full_disk_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let w = tiny_weights(d);
    let r = recipe(d, &w, "f32", (300, 600));
    let mnt = d.join("small");
    std::fs::create_dir_all(&mnt).unwrap();
    let ok = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=256k", "tmpfs", mnt.to_str().unwrap()])
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        eprintln!("cannot mount a tmpfs here (needs root); skipping the full-disk case");
        return;
    }
    let err = hevpr_err(&[
        "build",
        r.to_str().unwrap(),
        "--out",
        mnt.join("db").to_str().unwrap(),
        "-q",
    ]);
    assert!(
        err.contains("small/db") && (err.contains("No space left") || err.contains("space")),
        "{err}"
    );
    assert!(!mnt.join("db/manifest.json").exists());
    Command::new("umount").arg(&mnt).status().unwrap();
}

#[test]
fn sample_builds_with_the_default_model() {
    let Some(model) = default_model() else {
        return;
    };
    // recipes/sample.toml on its two highest levels, so the real ViT-S encoder stays quick.
    let tmp = tempfile::tempdir().unwrap();
    let r = sample_recipe(
        tmp.path(),
        &model,
        &[
            ("min_height_m = 100", "min_height_m = 500"),
            ("samples_per_level = 20", "samples_per_level = 3"),
        ],
    );
    let db = tmp.path().join("db");
    hevpr_ok(&["build", r.to_str().unwrap(), "--out", db.to_str().unwrap(), "-q"]);
    let m = Manifest::load(&db).unwrap();
    m.verify(&db).unwrap();
    assert_eq!(
        (m.encoder.architecture.as_str(), m.encoder.place_dims, m.levels.len()),
        ("vits14", 8448, 2)
    );
    let recipe = Recipe::load(&r).unwrap();
    let mosaic = Mosaic::open(&recipe).unwrap();
    let plan = hevpr::tiles::plan(&recipe, &mosaic, hevpr::tiles::DEFAULT_MAX_TILES).unwrap();
    let enc = Encoder::load_with(&model, m.encoder.precision).unwrap();
    let mut reader = mosaic.reader().unwrap();
    for lp in &plan.levels {
        let shard = m.shards.iter().find(|s| s.level == Some(lp.level.index)).unwrap();
        let rows = read_place_rows(&db.join(&shard.path)).unwrap();
        let ids: Vec<&str> = rows.iter().map(|r| r.tile_id.as_str()).collect();
        let want: Vec<&str> = lp.tiles.iter().map(|t| t.id.as_str()).collect();
        assert_eq!(ids, want);
        let desc = read_descriptors(&db.join(&shard.path)).unwrap();
        let d = encode_window(&mut reader, &enc, &lp.tiles[1].window);
        let worst = desc
            .row_f32(1)
            .iter()
            .zip(&d.place)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(worst < 2e-3, "descriptor off by {worst}");
    }
}

#[test]
fn a_legacy_level_layout_is_read_and_moved_by_the_next_build() {
    let tmp = tempfile::tempdir().unwrap();
    let w = tiny_weights(tmp.path());
    let r = recipe(tmp.path(), &w, "f16", (400, 500));
    let (rs, db) = (r.to_str().unwrap(), tmp.path().join("db"));
    let dbs = db.to_str().unwrap();
    hevpr_ok(&["build", rs, "--out", dbs, "-q"]);
    let current = Manifest::load(&db).unwrap();
    // What hevpr 0.1 wrote: `place/level=<centre m>/`, a key that repeats the in-file `level` column.
    for l in &current.levels {
        let label = l.centre_m.round() as u32;
        std::fs::rename(
            db.join(format!("place/centre_m={label}")),
            db.join(format!("place/level={label}")),
        )
        .unwrap();
    }
    for f in [db.join("manifest.json"), db.join("snapshots/000001.json")] {
        let text = std::fs::read_to_string(&f).unwrap();
        std::fs::write(&f, text.replace("place/centre_m=", "place/level=")).unwrap();
    }
    hevpr_ok(&["info", dbs, "--verify"]);
    let img = tmp.path().join("tile.png");
    let legacy = Manifest::load(&db).unwrap();
    let first = legacy.place_shards(0).next().unwrap();
    let rows = read_place_rows(&db.join(&first.path)).unwrap();
    let recipe = Recipe::load(&r).unwrap();
    let mosaic = Mosaic::open(&recipe).unwrap();
    let mut reader = mosaic.reader().unwrap();
    let plan = hevpr::tiles::plan(&recipe, &mosaic, hevpr::tiles::DEFAULT_MAX_TILES).unwrap();
    let tile = plan.levels[0].tiles.iter().find(|t| t.id == rows[0].tile_id).unwrap();
    let px = reader.read(&tile.window, 112).unwrap();
    image::save_buffer(&img, &px.rgb, 112, 112, image::ColorType::Rgb8).unwrap();
    let hit = hevpr_ok(&["query", dbs, img.to_str().unwrap(), "--full", "--top", "1", "--json"]);
    assert!(hit.contains(&rows[0].tile_id), "the legacy layout is read: {hit}");

    // The next build of the same recipe encodes nothing and publishes the current layout.
    let out = hevpr_ok(&["build", rs, "--out", dbs, "--json"]);
    let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(summary["summary"]["shards_written"], 0, "{out}");
    let moved = Manifest::load(&db).unwrap();
    assert_eq!(moved.snapshot, 2);
    for (a, b) in moved.shards.iter().zip(&current.shards) {
        assert_eq!((&a.path, &a.sha256), (&b.path, &b.sha256));
    }
    moved.verify(&db).unwrap();
    hevpr_ok(&["gc", dbs, "--keep", "1"]);
    let mut dirs: Vec<_> = std::fs::read_dir(db.join("place"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    dirs.sort();
    assert_eq!(dirs, vec!["centre_m=425", "centre_m=475"]);
    moved.verify(&db).unwrap();
}
