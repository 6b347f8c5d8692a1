//! A database checks itself: `build` ends with photos simulated from its imagery, and records what they
//! measured (the lookup it chose, by the stated rule, and a calibration) in the manifest; `info` shows
//! it, a rerun keeps it, `hevpr check` redoes it with other photos, and `query`, `serve` and `eval` use
//! the recorded lookup and calibration unless a flag says otherwise.

use crate::common::*;
use hevpr::database::{snapshots, Manifest};
use std::path::{Path, PathBuf};

/// The sample's 500-600 m levels (two levels, three height samples each) with the tiny encoder and a
/// self-check of `photos`.
fn recipe(dir: &Path, photos: &str) -> PathBuf {
    let w = tiny_weights(dir);
    sample_recipe(
        dir,
        &w,
        &[
            ("min_height_m = 100", "min_height_m = 500"),
            ("samples_per_level = 20", "samples_per_level = 3"),
            ("photos = 0", photos),
        ],
    )
}

/// Edits the live manifest's self-check (as a check of other photos could have chosen).
fn edit_check(db: &Path, edit: impl FnOnce(&mut hevpr::database::SelfCheckEntry)) {
    let mut m = Manifest::load(db).unwrap();
    edit(m.self_check.as_mut().unwrap());
    m.store(db).unwrap();
}

fn levels_searched(v: &serde_json::Value) -> usize {
    v["levels_searched"].as_array().unwrap().len()
}

#[test]
fn a_build_checks_itself_and_lookups_use_what_it_chose() {
    let dir = tempfile::tempdir().unwrap();
    let r = recipe(dir.path(), "photos = 24");
    let (rs, db) = (r.to_str().unwrap(), dir.path().join("db"));
    let dbs = db.to_str().unwrap();
    let out = hevpr_ok(&["build", rs, "--out", dbs, "-q"]);
    assert!(
        out.contains("self-check: 24 simulated photos (mild realism, seed 0)"),
        "{out}"
    );
    let m = Manifest::load(&db).unwrap();
    crate::shard_schemas::manifest_agrees(&serde_json::to_value(&m).unwrap());
    let c = m.self_check.clone().expect("the build recorded its self-check");
    assert_eq!((c.photos, c.seed, c.tolerance_points), (24, 0, 2.0));
    assert!(!db.join(".self-check").exists(), "the check's work folder is removed");
    // Height hits up to the height database's six samples, and the rule: the fewest within 2 points of
    // full search's R@1 at the gap's upper bound, else full search.
    let ks: Vec<usize> = c.two_stage.iter().map(|t| t.heights_top).collect();
    assert_eq!(ks, [1, 2, 3, 5]);
    for t in &c.two_stage {
        let gap = (c.full_recall_at_1 - t.recall_at_1) * 100.0;
        assert!(t.gap_bound_points >= gap - 1e-9, "{t:?}");
    }
    let within = c.two_stage.iter().find(|t| t.gap_bound_points <= 2.0 + 1e-9);
    match within {
        Some(t) => assert_eq!((c.lookup.heights_top, c.lookup.full), (t.heights_top, false)),
        None => assert!(c.lookup.full),
    }
    assert_eq!(c.advice.is_some(), c.height_level_near_at_1 < 0.5, "{c:?}");
    assert!(c.threshold_m >= 100.0 && (0.0..=1.0).contains(&c.refined));
    let info = hevpr_ok(&["info", dbs]);
    assert!(info.contains("self-check: 24 simulated photos"), "{info}");

    // A rerun changes nothing and keeps the check rather than measuring again.
    hevpr_ok(&["build", rs, "--out", dbs, "-q"]);
    let again = Manifest::load(&db).unwrap();
    assert_eq!((again.snapshot, again.self_check.as_ref()), (m.snapshot, Some(&c)));

    // Lookups take the recorded lookup: full search here, unless a flag asks for the height stage.
    edit_check(&db, |c| {
        c.lookup.full = true;
        c.calibration = Some(hevpr::database::Calibration {
            refined: [-50.0, 0.0, 0.0, 0.0],
            unrefined: 0.125,
            provenance: "a test's".into(),
        });
    });
    let photo = sample("queries/q0004.jpg");
    let ps = photo.to_str().unwrap();
    let q = |extra: &[&str]| -> serde_json::Value {
        let mut args = vec!["query", dbs, ps, "--json", "--refine", "0", "--rotations", "1"];
        args.extend(extra);
        serde_json::from_str(&hevpr_ok(&args)).unwrap()
    };
    assert_eq!(levels_searched(&q(&[])["answers"][0]), 2);
    let two_stage = q(&["--heights-top", "1"]);
    assert_eq!(levels_searched(&two_stage["answers"][0]), 1);
    assert_eq!(
        two_stage["answers"][0]["confidence"], 0.125,
        "the recorded calibration's"
    );
    let server = Server::start(&db, &dir.path().join("tiny.safetensors"), &[]);
    let body = std::fs::read(&photo).unwrap();
    let (s, v) = post(&server.base, "?refine=0&rotations=1", &body);
    assert_eq!((s, levels_searched(&v)), (200, 2), "{v}");
    let (s, v) = post(&server.base, "?refine=0&rotations=1&heights_top=1", &body);
    assert_eq!((s, levels_searched(&v)), (200, 1), "{v}");
    drop(server);

    // `hevpr check` measures again with other photos, in the same snapshot.
    let v: serde_json::Value = serde_json::from_str(&hevpr_ok(&[
        "check",
        dbs,
        "--photos",
        "12",
        "--seed",
        "3",
        "--realism",
        "hard",
        "--json",
    ]))
    .unwrap();
    assert_eq!((v["photos"].as_u64(), v["seed"].as_u64()), (Some(12), Some(3)));
    let checked = Manifest::load(&db).unwrap();
    assert_eq!(checked.snapshot, m.snapshot);
    let c = checked.self_check.clone().unwrap();
    assert_eq!((c.photos, c.realism), (12, hevpr::render::RealismLevel::Hard));
    assert_eq!(
        snapshots::history(&db).unwrap().len(),
        1,
        "the check joins its snapshot, it does not make one"
    );

    // A check of a snapshot that is no longer live is not recorded.
    let stale = Manifest {
        snapshot: checked.snapshot + 1,
        ..checked.clone()
    };
    let err = snapshots::record_check(&db, &stale, c).unwrap_err().to_string();
    assert!(err.contains("went live while the self-check"), "{err}");
}

#[test]
fn without_a_self_check_lookups_use_hevprs_defaults() {
    let dir = tempfile::tempdir().unwrap();
    let r = recipe(dir.path(), "photos = 24");
    let db = dir.path().join("db");
    let out = hevpr_ok(&[
        "build",
        r.to_str().unwrap(),
        "--out",
        db.to_str().unwrap(),
        "-q",
        "--no-self-check",
    ]);
    assert!(out.contains("self-check: off"), "{out}");
    assert!(Manifest::load(&db).unwrap().self_check.is_none());
    let info = hevpr_ok(&["info", db.to_str().unwrap()]);
    assert!(info.contains("self-check: none"), "{info}");
    let err = hevpr_err(&["check", db.to_str().unwrap(), "--photos", "0"]);
    assert!(err.contains("--photos"), "{err}");
}
