//! Photo headings: a tile of the sample photographed at a known heading (rendered in the test from the
//! imagery, with `hevpr synth-queries`' convention: degrees clockwise from north to the photo's top
//! edge) is found once its heading is given (CLI, XMP, HTTP, eval) or searched for by rotations.

use crate::common::*;
use hevpr::encoder::preprocess::bilinear;
use hevpr::imagery::{GroundWindow, Mosaic};
use hevpr::recipe::Recipe;
use hevpr::units::Metres;
use image::{Rgb, RgbImage};
use std::path::{Path, PathBuf};

/// The tiny encoder's database of the sample's 500-600 m levels, and its recipe.
fn tiny_db(dir: &Path) -> (PathBuf, PathBuf) {
    upper_levels_db(dir, &tiny_weights(dir))
}

/// A square photo of `tile`'s ground taken at `heading_deg`: its top edge faces that bearing.
fn photograph(recipe: &Path, tile: &hevpr::shards::PlaceRecord, heading_deg: f64, px: u32) -> RgbImage {
    let recipe = Recipe::load(recipe).unwrap();
    let mut mosaic = Mosaic::open(&recipe).unwrap();
    mosaic.resolve_stretches().unwrap();
    let side = tile.footprint_m;
    let diag = side * 2f64.sqrt();
    let window_px = (px as f64 * 2f64.sqrt()).ceil() as usize;
    let window = GroundWindow {
        min_x: Metres(tile.x - diag / 2.0),
        max_y: Metres(tile.y + diag / 2.0),
        side: Metres(diag),
        epsg: mosaic.epsg,
    };
    let img = mosaic.reader().unwrap().read(&window, window_px).unwrap().to_rgb32f();
    let t = heading_deg.to_radians();
    let (right, down) = ((t.cos(), -t.sin()), (-t.sin(), -t.cos()));
    let (m_per_px, px_m) = (side / px as f64, diag / window_px as f64);
    RgbImage::from_fn(px, px, |u, v| {
        let du = (u as f64 + 0.5 - px as f64 / 2.0) * m_per_px;
        let dv = (v as f64 + 0.5 - px as f64 / 2.0) * m_per_px;
        let (gx, gy) = (du * right.0 + dv * down.0, du * right.1 + dv * down.1);
        let p = bilinear(&img, (gx + diag / 2.0) / px_m, (diag / 2.0 - gy) / px_m);
        Rgb(p.map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8))
    })
}

fn top1(out: &str) -> (String, serde_json::Value) {
    let v: serde_json::Value = serde_json::from_str(out).unwrap();
    let a = &v["answers"][0];
    (
        a["hits"][0]["tile_id"].as_str().unwrap().to_string(),
        a["searched_heading"].clone(),
    )
}

/// A tile in the middle of the 525 m level, away from the imagery's edges.
fn middle_tile(db: &Path) -> hevpr::shards::PlaceRecord {
    let m = hevpr::database::Manifest::load(db).unwrap();
    let s = m.place_shards(0).next().unwrap();
    let mut rows = hevpr::shards::read_place_rows(&db.join(&s.path)).unwrap();
    let (cx, cy) = rows
        .iter()
        .fold((0.0, 0.0), |(x, y), r| (x + r.x / 20.0, y + r.y / 20.0));
    rows.sort_by(|a, b| (a.x - cx).hypot(a.y - cy).total_cmp(&(b.x - cx).hypot(b.y - cy)));
    rows.swap_remove(0)
}

#[test]
fn a_rotated_photo_is_found_with_its_heading() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let (db, r) = tiny_db(d);
    let dbs = db.to_str().unwrap();
    let tile = middle_tile(&db);
    let heading = 63.0;
    let photo = d.join("photo.png");
    photograph(&r, &tile, heading, 224).save(&photo).unwrap();
    let p = photo.to_str().unwrap();

    // As taken, the turned photo is not its tile; with its heading it is, first.
    let (as_taken, h) = top1(&hevpr_ok(&["query", dbs, p, "--full", "--rotations", "1", "--json"]));
    assert_eq!(h["source"], "none");
    assert_ne!(as_taken, tile.tile_id, "a turned photo should not match as taken");
    let (found, h) = top1(&hevpr_ok(&["query", dbs, p, "--full", "--yaw-deg", "63", "--json"]));
    assert_eq!(found, tile.tile_id);
    assert_eq!(
        (h["deg"].as_f64(), h["source"].as_str()),
        (Some(63.0), Some("explicit"))
    );
    let table = hevpr_ok(&["query", dbs, p, "--full", "--yaw-deg", "63"]);
    assert!(table.contains("heading 63.0 deg (explicit)"), "{table}");

    // The same heading from the photo's XMP packet; a broken packet is ignored and said so.
    let img = image::open(&photo).unwrap().to_rgb8();
    let xmp = d.join("dji.jpg");
    jpeg_with_xmp(
        &xmp,
        &img,
        "drone-dji:FlightYawDegree=\"+10.0\" drone-dji:GimbalYawDegree=\"+63.00\"",
    );
    let (found, h) = top1(&hevpr_ok(&["query", dbs, xmp.to_str().unwrap(), "--full", "--json"]));
    assert_eq!(found, tile.tile_id);
    assert_eq!((h["deg"].as_f64(), h["source"].as_str()), (Some(63.0), Some("xmp")));
    let broken = d.join("broken.jpg");
    jpeg_with_xmp(&broken, &img, "drone-dji:GimbalYawDegree=\"east\"");
    let out = hevpr(&[
        "query",
        dbs,
        broken.to_str().unwrap(),
        "--full",
        "--rotations",
        "1",
        "--json",
    ]);
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("GimbalYawDegree") && err.contains("searched without it"),
        "{err}"
    );
    let (_, h) = top1(&String::from_utf8_lossy(&out.stdout));
    assert_eq!(h["source"], "none");
    assert!(h["note"].as_str().unwrap().contains("not a number"));

    // Bad headings are clear errors (clap's argument error, exit 2).
    for bad in ["400", "nan", "inf", "north"] {
        let out = hevpr(&["query", dbs, p, "--yaw-deg", bad]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{bad}: {err}");
        assert!(err.contains("--yaw-deg") && !err.contains("panicked"), "{bad}: {err}");
    }
    let err = hevpr_err(&["query", dbs, p, p, "--yaw-deg", "10"]);
    assert!(err.contains("one image"), "{err}");

    // Over HTTP, and counted by source in /metrics.
    let w = d.join("tiny.safetensors");
    let server = Server::start(&db, &w, &[]);
    let body = std::fs::read(&photo).unwrap();
    let (s, v) = post(&server.base, "?full=true&yaw_deg=63", &body);
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["hits"][0]["tile_id"], tile.tile_id.as_str());
    assert_eq!(v["searched_heading"]["source"], "explicit");
    let (s, v) = post(&server.base, "?full=true", &std::fs::read(&xmp).unwrap());
    assert_eq!((s, v["searched_heading"]["source"].as_str()), (200, Some("xmp")));
    for bad in ["yaw_deg=1000", "yaw_deg=nan", "rotations=0", "rotations=99"] {
        let (s, v) = post(&server.base, &format!("?{bad}"), &body);
        assert_eq!(s, 400, "{bad}: {v}");
    }
    let metrics = get_text(&server.base, "/metrics");
    assert!(
        metrics.contains("hevpr_lookups_by_heading_total{source=\"explicit\"} 1"),
        "{metrics}"
    );
    assert!(
        metrics.contains("hevpr_lookups_by_heading_total{source=\"xmp\"} 1"),
        "{metrics}"
    );
    server.stop();

    // In eval, from the CSV's yaw_deg: the known-heading mode finds it, the as-taken one does not.
    let csv = write_recipe(
        d,
        "q.csv",
        &format!(
            "image,x,y,epsg,height_m,yaw_deg\n{p},{},{},32618,525,{heading}\n",
            tile.x, tile.y
        ),
    );
    let rep = d.join("rep");
    hevpr_ok(&[
        "eval",
        dbs,
        csv.to_str().unwrap(),
        "--out",
        rep.to_str().unwrap(),
        "--heading",
        "known,unknown",
        "--rotations",
        "1",
        "-q",
    ]);
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rep.join("report.json")).unwrap()).unwrap();
    let q = &v["per_query"][0]["modes"];
    assert_eq!(q["full"]["tile_ids"][0], tile.tile_id.as_str(), "{q}");
    assert_eq!(q["full"]["heading"]["source"], "csv");
    assert_ne!(q["full, heading unknown (R=1)"]["tile_ids"][0], tile.tile_id.as_str());
    assert_eq!(v["modes"][0]["heading"], "known");
}

/// Finds `tile` photographed at each heading by a search of `rotations` rotations, estimating the
/// heading within 45 degrees and searching every rotation.
fn rotation_search(d: &Path, db: &Path, r: &Path, headings: &[f64], rotations: u32) {
    let tile = middle_tile(db);
    for &heading in headings {
        let photo = d.join(format!("photo{heading}.png"));
        photograph(r, &tile, heading, 224).save(&photo).unwrap();
        let out = hevpr_ok(&[
            "query",
            db.to_str().unwrap(),
            photo.to_str().unwrap(),
            "--full",
            "--rotations",
            &rotations.to_string(),
            "--json",
        ]);
        let (found, h) = top1(&out);
        assert_eq!(found, tile.tile_id, "heading {heading}: {out}");
        assert_eq!(h["source"], "estimated");
        let est = h["deg"].as_f64().unwrap();
        let off = (est - heading).rem_euclid(360.0);
        assert!(off.min(360.0 - off) <= 45.0, "estimated {est} for {heading}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        let full = hevpr::database::Manifest::load(db).unwrap();
        let one_pass: u64 =
            full.levels.iter().map(|l| l.tiles as u64).sum::<u64>() * full.encoder.place_dims as u64 * 2;
        let searched = v["answers"][0]["bytes_searched"].as_u64();
        assert_eq!(searched, Some(rotations as u64 * one_pass), "every rotation searched");
    }
}

#[test]
fn a_rotation_search_finds_a_photo_and_estimates_its_heading() {
    let tmp = tempfile::tempdir().unwrap();
    let (db, r) = tiny_db(tmp.path());
    // The tiny random encoder only tells a tile from its neighbours when the pixels match, so its
    // photos are taken at one of the searched rotations.
    rotation_search(tmp.path(), &db, &r, &[90.0, -135.0], 8);
    // The default model finds photos between the searched rotations too.
    let Some(model) = default_model() else { return };
    let dir = tmp.path().join("default");
    std::fs::create_dir(&dir).unwrap();
    let (db, r) = upper_levels_db(&dir, &model);
    rotation_search(&dir, &db, &r, &[-100.0, 170.0, 33.0], 8);
}

#[test]
fn photos_from_synth_queries_turn_back_to_north_up() {
    // `hevpr synth-queries` records the heading as hevpr reads it: a photo of any heading turned back by
    // its yaw_deg shows what the north-up photo of the same centre shows, and turned the other way it
    // does not.
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let r = sample_recipe(d, Path::new("unused.safetensors"), &[]);
    let synth = |name: &str, max_yaw: &str| {
        let out = d.join(name);
        hevpr_ok(&[
            "synth-queries",
            r.to_str().unwrap(),
            "--heights",
            "300",
            "--count",
            "4",
            "--seed",
            "5",
            "--jitter",
            "0",
            "--max-yaw-deg",
            max_yaw,
            "--width-px",
            "400",
            "--out",
            out.to_str().unwrap(),
        ]);
        out
    };
    let (north, any) = (synth("north", "0"), synth("any", "180"));
    let csv = std::fs::read_to_string(any.join("queries.csv")).unwrap();
    let size = 200;
    let centre_diff = |a: &image::Rgb32FImage, b: &image::Rgb32FImage| {
        let (lo, hi) = (size / 4, 3 * size / 4);
        let mut sum = 0.0;
        for y in lo..hi {
            for x in lo..hi {
                let (p, q) = (a.get_pixel(x, y).0, b.get_pixel(x, y).0);
                sum += (0..3).map(|k| (p[k] - q[k]).abs()).sum::<f32>();
            }
        }
        sum / (3 * (hi - lo) * (hi - lo)) as f32
    };
    for line in csv.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let yaw: f64 = f[7].parse().unwrap();
        let open = |dir: &Path| hevpr::encoder::preprocess::open(&dir.join(f[0])).unwrap();
        let want = hevpr::encoder::preprocess::square(&open(&north), size);
        let photo = open(&any);
        let turn = |deg: f64| {
            hevpr::encoder::preprocess::square(
                &hevpr::encoder::preprocess::north_up(&photo, hevpr::units::Degrees(deg), size),
                size,
            )
        };
        let (right, wrong) = (centre_diff(&turn(yaw), &want), centre_diff(&turn(-yaw), &want));
        assert!(right < 0.04, "{} turned back by {yaw}: mean difference {right}", f[0]);
        if yaw.abs() > 20.0 && (yaw.abs() - 180.0).abs() > 20.0 {
            assert!(
                wrong > 2.0 * right,
                "{} turned by -{yaw}: {wrong} against {right}",
                f[0]
            );
        }
    }
}
