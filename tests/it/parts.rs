//! Partitioned builds: `hevpr build --part I/N` in any order, killed and resumed, then `hevpr assemble`,
//! equal a single build (same tile ids, descriptors within f16 rounding, same levels and height samples);
//! a finished part is a no-op; bad sets of parts are refused with the folder and what is wrong.

use crate::common::*;
use hevpr::database::Manifest;
use hevpr::shards::{read_descriptors, read_height_rows, read_place_rows};
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

/// The sample's 300-600 m levels with `samples` height samples a level.
fn recipe(dir: &Path, w: &Path, samples: u32) -> std::path::PathBuf {
    let r = sample_recipe(
        dir,
        w,
        &[
            ("min_height_m = 100", "min_height_m = 300"),
            ("samples_per_level = 20", &format!("samples_per_level = {samples}")),
        ],
    );
    let named = dir.join(format!("r{samples}.toml"));
    std::fs::rename(&r, &named).unwrap();
    named
}

/// Every place row by tile id with its descriptor, and every height row by sample id with its level.
type Rows = (BTreeMap<String, (u32, Vec<f32>)>, BTreeMap<String, (u32, Vec<f32>)>);

fn rows(db: &Path) -> Rows {
    let m = Manifest::load(db).unwrap();
    let (mut place, mut height) = (BTreeMap::new(), BTreeMap::new());
    for s in &m.shards {
        let path = db.join(&s.path);
        let d = read_descriptors(&path).unwrap();
        if s.level.is_some() {
            for (i, r) in read_place_rows(&path).unwrap().into_iter().enumerate() {
                place.insert(r.tile_id, (r.level, d.row_f32(i)));
            }
        } else {
            for (i, r) in read_height_rows(&path).unwrap().into_iter().enumerate() {
                height.insert(r.sample_id, (r.level, d.row_f32(i)));
            }
        }
    }
    (place, height)
}

fn close(a: &BTreeMap<String, (u32, Vec<f32>)>, b: &BTreeMap<String, (u32, Vec<f32>)>) {
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, (la, da)) in a {
        let (lb, db) = &b[k];
        assert_eq!(la, lb, "{k}");
        // f16 storage: one rounding step of a value below 1 is under 1e-3.
        assert!(da.iter().zip(db).all(|(x, y)| (x - y).abs() <= 1e-3), "{k}");
    }
}

#[test]
fn parts_assemble_to_the_single_build() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let w = tiny_weights(d);
    let r = recipe(d, &w, 3);
    let rs = r.to_str().unwrap();
    let single = d.join("single");
    hevpr_ok(&["build", rs, "--out", single.to_str().unwrap(), "-q"]);
    let want = Manifest::load(&single).unwrap();
    let parts = d.join("parts");
    for n in [1u32, 2, 4] {
        let dirs: Vec<String> = (1..=n)
            .map(|i| parts.join(format!("{n}-{i}")).display().to_string())
            .collect();
        // Built last to first: no part depends on another.
        for i in (1..=n).rev() {
            let part = format!("{i}/{n}");
            let out = &dirs[i as usize - 1];
            if i == 1 && n == 4 {
                // Killed once its journal records a shard, then resumed.
                let mut child = Command::new(bin())
                    .args(["build", rs, "--part", &part, "--out", out, "-q"])
                    .spawn()
                    .unwrap();
                let journal = Path::new(out).join(".build/journal.json");
                let start = std::time::Instant::now();
                while start.elapsed().as_secs() < 120
                    && !std::fs::read_to_string(&journal)
                        .unwrap_or_default()
                        .contains("\"sha256\"")
                {
                    std::thread::sleep(std::time::Duration::from_millis(5));
                }
                child.kill().unwrap();
                child.wait().unwrap();
            }
            let out_json = hevpr_ok(&["build", rs, "--part", &part, "--out", out, "--json"]);
            let v: serde_json::Value = serde_json::from_str(&out_json).unwrap();
            if i == 1 && n == 4 {
                // Killed after its journal recorded a shard (or after it finished): that work is kept.
                assert!(v["summary"]["shards_reused"].as_u64().unwrap() > 0, "{out_json}");
            }
            // A finished part is a no-op.
            let again = hevpr_ok(&["build", rs, "--part", &part, "--out", out, "--json"]);
            let v: serde_json::Value = serde_json::from_str(&again).unwrap();
            assert_eq!(v["summary"]["shards_written"], 0, "{again}");
            assert!(!Path::new(out).join(".build").exists());
        }
        let db = d.join(format!("db-{n}"));
        let mut args = vec!["assemble"];
        args.extend(dirs.iter().map(String::as_str));
        args.extend(["--out", db.to_str().unwrap()]);
        hevpr_ok(&args);
        let got = Manifest::load(&db).unwrap();
        got.verify(&db).unwrap();
        let strip = |m: &Manifest| Manifest {
            shards: Vec::new(),
            ..m.clone()
        };
        assert_eq!(
            strip(&got),
            strip(&want),
            "{n} parts: the same manifest but for the shard list"
        );
        assert_eq!(got.shards.len(), want.shards.len());
        let (gp, gh) = rows(&db);
        let (wp, wh) = rows(&single);
        close(&gp, &wp);
        close(&gh, &wh);
        assert_eq!(
            hevpr_ok(&["info", db.to_str().unwrap()]).lines().count(),
            hevpr_ok(&["info", single.to_str().unwrap()]).lines().count()
        );
    }

    // Bad sets of parts: each a clear error naming the folder, nothing written.
    let p = |name: &str| parts.join(name).display().to_string();
    let bad = d.join("bad");
    let bads = bad.to_str().unwrap();
    let err = hevpr_err(&["assemble", &p("4-1"), &p("4-2"), &p("4-4"), "--out", bads]);
    assert!(err.contains("part(s) 3/4 are missing"), "{err}");
    let err = hevpr_err(&[
        "assemble",
        &p("4-1"),
        &p("4-2"),
        &p("4-2"),
        &p("4-3"),
        &p("4-4"),
        "--out",
        bads,
    ]);
    assert!(
        err.contains("holds part 2/4") && err.contains("give each part once"),
        "{err}"
    );
    let err = hevpr_err(&["assemble", &p("2-1"), &p("4-2"), "--out", bads]);
    assert!(err.contains("different splits"), "{err}");
    let other = recipe(d, &w, 4);
    hevpr_ok(&[
        "build",
        other.to_str().unwrap(),
        "--part",
        "2/2",
        "--out",
        &p("other-2"),
        "-q",
    ]);
    let err = hevpr_err(&["assemble", &p("2-1"), &p("other-2"), "--out", bads]);
    assert!(
        err.contains("other-2/part.json: recipe sha256") && err.contains("different builds"),
        "{err}"
    );
    let m = hevpr::indexer::PartManifest::load(&parts.join("2-2")).unwrap();
    let shard = parts.join("2-2").join(&m.manifest.shards[0].path);
    let mut bytes = std::fs::read(&shard).unwrap();
    bytes[100] ^= 0xff;
    std::fs::write(&shard, bytes).unwrap();
    let err = hevpr_err(&["assemble", &p("2-1"), &p("2-2"), "--out", bads]);
    assert!(
        err.contains(&m.manifest.shards[0].path) && err.contains("the shard is damaged"),
        "{err}"
    );
    assert!(!bad.exists(), "a refused assemble writes nothing");
    // Part 1 carries the map, and its checksum is checked too.
    assert!(m.manifest.map.is_none(), "only part 1 writes the map");
    let map = (hevpr::indexer::PartManifest::load(&parts.join("2-1"))
        .unwrap()
        .manifest
        .map)
        .expect("part 1 writes the map");
    let file = parts.join("2-1").join(&map.path);
    let mut bytes = std::fs::read(&file).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&file, bytes).unwrap();
    let err = hevpr_err(&["assemble", &p("2-1"), &p("2-2"), "--out", bads]);
    assert!(err.contains(&map.path) && err.contains("the map is damaged"), "{err}");
    assert!(!bad.exists(), "a refused assemble writes nothing");
    let err = hevpr_err(&["build", rs, "--part", "1/2", "--out", &p("other-2"), "-q"]);
    assert!(err.contains("another recipe or encoder"), "{err}");
    let err = hevpr_err(&["build", rs, "--part", "1/2", "--out", single.to_str().unwrap(), "-q"]);
    assert!(err.contains("single"), "a database is not a part folder: {err}");
}
