//! `hevpr eval` and `hevpr synth-queries`: each query-set reader on a fixture in its real format, the
//! report of a small database against known answers, and simulated photos against the imagery.

use crate::common::*;
use hevpr::eval::queries::{read, Position, QueryFormat};
use hevpr::units::{Degrees, Epsg, Metres};
use std::path::{Path, PathBuf};

fn lonlat(lon: f64, lat: f64) -> Position {
    Position::LonLat {
        lon: Degrees(lon),
        lat: Degrees(lat),
    }
}

fn fixture(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/queries")
        .join(p)
}

#[test]
fn readers_take_each_format() {
    let s = read(&fixture("lonlat.csv"), QueryFormat::Auto, None).unwrap();
    assert_eq!(s.format, QueryFormat::Csv);
    assert_eq!(s.queries.len(), 2);
    assert_eq!(s.queries[0].image, fixture("img/a.jpg"));
    assert_eq!(s.queries[0].position, lonlat(-72.2116584, 18.5158806));
    assert_eq!(
        (s.queries[0].height, s.queries[0].yaw),
        (Some(Metres(300.0)), Some(Degrees(-110.5)))
    );
    assert_eq!(s.queries[1].yaw, None);

    let s = read(&fixture("projected.csv"), QueryFormat::Csv, None).unwrap();
    assert_eq!(
        s.queries[0].position,
        Position::Projected {
            x: Metres(794404.33),
            y: Metres(2049538.34),
            epsg: Epsg(32618)
        }
    );

    let s = read(&fixture("visloc/01.csv"), QueryFormat::Auto, None).unwrap();
    assert_eq!(s.format, QueryFormat::Visloc);
    assert_eq!(s.queries[1].image, fixture("visloc/drone/01_0002.JPG"));
    assert_eq!(s.queries[1].height, Some(Metres(473.4)));
    assert_eq!(s.queries[0].position, lonlat(115.970635, 29.774065));
    assert_eq!(s.queries[1].yaw, Some(Degrees(102.1)), "Phi1 is the heading");

    let s = read(&fixture("vpr"), QueryFormat::Auto, None).unwrap();
    assert_eq!(s.format, QueryFormat::Vpr);
    assert_eq!(s.queries.len(), 2, "readme.txt is not a query");
    assert_eq!(s.queries[0].height, Some(Metres(250.0)));
    assert_eq!(s.queries[1].height, None);
    assert!(matches!(
        s.queries[0].position,
        Position::Projected { epsg: Epsg(32610), .. }
    ));
    let s = read(&fixture("vpr"), QueryFormat::Vpr, Some(Epsg(32611))).unwrap();
    assert!(matches!(
        s.queries[0].position,
        Position::Projected { epsg: Epsg(32611), .. }
    ));

    let g = read(&fixture("gestudio"), QueryFormat::Gestudio, None).unwrap();
    assert_eq!(g.queries[0].position, lonlat(121.473701, 31.230416));
    let m = read(&fixture("mhflight"), QueryFormat::Mhflight, None).unwrap();
    assert_eq!(m.queries[0].position, lonlat(120.381620, 36.067082));
    assert_eq!(m.queries[0].height, Some(Metres(412.5)));

    // VPAir's poses.csv: its altitude is above sea level, so heights come only from a given height.
    let v = read(&fixture("vpair/poses.csv"), QueryFormat::Auto, None).unwrap();
    assert_eq!(v.format, QueryFormat::Vpair);
    assert_eq!(v.queries[0].image, fixture("vpair/queries/00001.png"));
    assert_eq!(v.queries[0].position, lonlat(-72.2116584, 18.5158806));
    assert_eq!((v.queries[0].height, v.queries[0].yaw), (None, None));
    let labels = hevpr::eval::formats::PhotoLabels {
        height_m: Some(550.0),
        ..Default::default()
    };
    let v = hevpr::eval::queries::read_with(&fixture("vpair/poses.csv"), QueryFormat::Auto, None, &labels).unwrap();
    assert_eq!(v.queries[1].height, Some(Metres(550.0)));
    // AerialVL's names, both forms; its frames face east.
    let a = read(&fixture("aerialvl"), QueryFormat::Auto, None).unwrap();
    assert_eq!(a.format, QueryFormat::Aerialvl);
    assert_eq!(a.queries.len(), 2);
    assert!(a.queries.iter().all(|q| q.yaw == Some(Degrees(90.0))));
    assert!(a.queries.iter().any(|q| q.position == lonlat(-72.2116584, 18.5158806)));
    assert!(a.queries.iter().any(|q| q.position == lonlat(-72.2106, 18.5162)));
}

#[test]
fn malformed_sets_name_the_file_and_line() {
    let cases = [
        (
            "bad_number.csv",
            "bad_number.csv: line 3: lon: \"west\" is not a number",
        ),
        ("bad_range.csv", "bad_range.csv: line 2: lat: 98.5 is outside [-90, 90]"),
        ("bad_header.csv", "bad_header.csv: header: no `image` column"),
        ("no_height.csv", "no_height.csv: line 2: height_m: empty"),
        ("badnames", "not-at-separated.jpg: file name: not @-separated fields"),
        ("missing.csv", "missing.csv: no such file or folder"),
    ];
    for (f, want) in cases {
        let format = if f == "badnames" {
            QueryFormat::Vpr
        } else {
            QueryFormat::Auto
        };
        let e = read(&fixture(f), format, None).unwrap_err().to_string();
        assert!(e.contains(want), "{f}: {e}");
    }
    // Through the command line: exit 2, one line, no report.
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("report");
    let err = hevpr_err(&[
        "eval",
        "no-db",
        fixture("bad_number.csv").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(err.contains("line 3: lon"), "{err}");
    assert!(!out.exists());
}

#[test]
fn report_of_tiles_as_queries() {
    let tmp = tempfile::tempdir().unwrap();
    let w = tiny_weights(tmp.path());
    let r = sample_recipe(
        tmp.path(),
        &w,
        &[
            ("min_height_m = 100", "min_height_m = 400"),
            ("samples_per_level = 20", "samples_per_level = 3"),
        ],
    );
    let (db, tiles, index) = build_and_cut(tmp.path(), &r);
    // Every third tile at its own centre and height, and one of them 50 km away: no tile within reach.
    let mut csv = String::from("image,x,y,epsg,height_m\n");
    let picks: Vec<_> = index.iter().step_by(3).collect();
    for t in &picks {
        csv.push_str(&format!(
            "{},{},{},{},{}\n",
            tiles.join(&t.path).display(),
            t.x.0,
            t.y.0,
            t.epsg.0,
            t.height_m.0
        ));
    }
    let far = picks[0];
    csv.push_str(&format!(
        "{},{},{},{},{}\n",
        tiles.join(&far.path).display(),
        far.x.0 + 50_000.0,
        far.y.0,
        far.epsg.0,
        far.height_m.0
    ));
    let queries = write_recipe(tmp.path(), "queries.csv", &csv);
    let out = tmp.path().join("report");
    let stdout = hevpr_ok(&[
        "eval",
        db.to_str().unwrap(),
        queries.to_str().unwrap(),
        "--weights",
        w.to_str().unwrap(),
        "--recipe",
        r.to_str().unwrap(),
        "--ks",
        "1,2,1000",
        "--examples",
        "3",
        // Tiles are north-up and the set gives no heading: search them as taken.
        "--rotations",
        "1",
        "--out",
        out.to_str().unwrap(),
        "-q",
    ]);
    assert!(stdout.contains("HE-VPR(1000)"), "{stdout}");
    for f in [
        "report.json",
        "report.md",
        "recall.png",
        "memory.png",
        "height_confusion.png",
        "examples.png",
        "descriptors.parquet",
    ] {
        assert!(out.join(f).metadata().unwrap().len() > 0, "{f}");
    }
    let rep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let n = picks.len() + 1;
    assert_eq!(rep["queries"]["count"], n);
    assert_eq!(rep["no_positive"]["100"], 1);
    assert_eq!(rep["no_positive"]["200"], 1);
    let modes = rep["modes"].as_array().unwrap();
    let full = &modes[0];
    assert_eq!(full["name"], "full");
    // Each tile finds itself first, at distance 0.
    for t in ["100", "200"] {
        assert_eq!(full["place_recall"][t], serde_json::json!([1.0, 1.0, 1.0, 1.0]), "{t}");
    }
    assert_eq!(full["memory_usage"], 1.0);
    // K past the height database's size searches every level: the same as full search.
    let all = &modes[3];
    assert_eq!(all["k"], 1000);
    assert_eq!(all["place_recall"], full["place_recall"]);
    assert_eq!(all["memory_usage"], 1.0);
    assert_eq!(all["performance_ratio"]["100"], 1.0);
    let one = &modes[1];
    assert_eq!(one["levels_searched_mean"], 1.0);
    assert!(one["memory_usage"].as_f64().unwrap() < 1.0);
    // The confusion matrix counts every query once (all heights are level centres).
    let total: u64 = rep["height"]["confusion"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_u64().unwrap()))
        .sum();
    assert_eq!(total as usize, n);
    for q in rep["per_query"].as_array().unwrap().iter().take(picks.len()) {
        assert_eq!(q["modes"]["full"]["distances_m"][0], 0.0);
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| HE-VPR(2) |") && md.contains("## Height estimation") && md.contains("examples.png"));

    // A second run replaces the report; a folder of something else is refused.
    hevpr_ok(&[
        "eval",
        db.to_str().unwrap(),
        queries.to_str().unwrap(),
        "--weights",
        w.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "-q",
    ]);
    let other = tmp.path().join("other");
    std::fs::create_dir(&other).unwrap();
    std::fs::write(other.join("notes.txt"), "mine").unwrap();
    let err = hevpr_err(&[
        "eval",
        db.to_str().unwrap(),
        queries.to_str().unwrap(),
        "--weights",
        w.to_str().unwrap(),
        "--out",
        other.to_str().unwrap(),
        "-q",
    ]);
    assert!(err.contains("is not an evaluation report"), "{err}");
    assert!(other.join("notes.txt").exists());
}

#[test]
fn simulated_photos_follow_the_imagery() {
    let tmp = tempfile::tempdir().unwrap();
    let w = tiny_weights(tmp.path());
    let r = sample_recipe(tmp.path(), &w, &[]);
    let out = tmp.path().join("q");
    let args = |out: &Path, yaw: &str, jitter: &str| -> Vec<String> {
        [
            "synth-queries",
            r.to_str().unwrap(),
            "--heights",
            "200,400",
            "--count",
            "6",
            "--width-px",
            "200",
        ]
        .iter()
        .map(|s| s.to_string())
        .chain(["--max-yaw-deg", yaw, "--jitter", jitter, "--out", out.to_str().unwrap()].map(String::from))
        .collect()
    };
    let run = |a: Vec<String>| hevpr_ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    run(args(&out, "0", "0"));
    let set = read(&out.join("queries.csv"), QueryFormat::Auto, None).unwrap();
    assert_eq!(set.queries.len(), 6);
    let recipe = hevpr::recipe::Recipe::load(&r).unwrap();
    let mosaic = hevpr::imagery::Mosaic::open(&recipe).unwrap();
    let mut reader = mosaic.reader().unwrap();
    let camera = recipe.camera();
    for (i, q) in set.queries.iter().enumerate() {
        let h = if i % 2 == 0 { 200.0 } else { 400.0 };
        assert_eq!(q.height, Some(Metres(h)));
        let img = image::open(&q.image).unwrap().to_rgb8();
        assert_eq!((img.width(), img.height()), (200, 150), "the camera's 4:3 frame");
        let Position::Projected { x, y, epsg } = q.position else {
            panic!("projected")
        };
        // With no yaw and no jitter the photo's centre square is the imagery's square window there.
        let side = camera.footprint_width(Metres(h)).0 * 0.75;
        let window = hevpr::imagery::GroundWindow {
            min_x: Metres(x.0 - side / 2.0),
            max_y: Metres(y.0 + side / 2.0),
            side: Metres(side),
            epsg,
        };
        let tile = reader.read(&window, 150).unwrap();
        let crop = image::imageops::crop_imm(&img, 25, 0, 150, 150).to_image();
        let diff: f64 = crop
            .as_raw()
            .iter()
            .zip(&tile.rgb)
            .map(|(&a, &b)| (a as f64 - b as f64).abs())
            .sum::<f64>()
            / tile.rgb.len() as f64;
        assert!(diff < 8.0, "query {i}: mean difference {diff:.1} DN from the imagery");
    }
    // The same seed gives the same photos; jitter and yaw change them.
    let again = tmp.path().join("q2");
    run(args(&again, "0", "0"));
    assert_eq!(
        std::fs::read(out.join("q0003.jpg")).unwrap(),
        std::fs::read(again.join("q0003.jpg")).unwrap()
    );
    let jittered = tmp.path().join("q3");
    run(args(&jittered, "180", "0.2"));
    assert_ne!(
        std::fs::read(out.join("q0003.jpg")).unwrap(),
        std::fs::read(jittered.join("q0003.jpg")).unwrap()
    );
    let err = hevpr_err(&[
        "synth-queries",
        r.to_str().unwrap(),
        "--heights",
        "90000",
        "--out",
        tmp.path().join("q4").to_str().unwrap(),
    ]);
    assert!(err.contains("does not fit in the mission area"), "{err}");
}
