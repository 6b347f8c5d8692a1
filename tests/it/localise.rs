//! Localisation: a map window warped by a known homography is recovered; a photo rendered at a known
//! pose (tilted) refines to its position, heading and height from the database's own COG; photos without
//! texture, without matches or mirrored answer unrefined with their reason; a database without a map
//! answers unrefined and says why; the DINOv2 matcher refines the same photo given its heading; `query` and `serve` give the same answer shape, and `--refine 0` turns
//! it off.

use crate::common::*;
use hevpr::database::Manifest;
use hevpr::heading::{Heading, HeadingSource};
use hevpr::imagery::{GroundWindow, MapRaster, Mosaic};
use hevpr::localise::pose::{apply, Mat3};
use hevpr::localise::{features, fit, Localisation, Matcher, Reason, Refiner};
use hevpr::recipe::Recipe;
use hevpr::render::{render_frame, Frame};
use hevpr::search::{Answer, PlaceHit, StageTimes};
use hevpr::units::{Degrees, Epsg, Metres};
use image::Rgb32FImage;
use std::path::Path;

/// The sample's 500-600 m database with its map (tiny random encoder: retrieval is not what is tested).
fn db(dir: &Path) -> std::path::PathBuf {
    let w = tiny_weights(dir);
    upper_levels_db(dir, &w).0
}

/// An answer whose hits are the tiles of level 0 nearest (`x`, `y`), best first.
fn answer_near(db: &Path, x: f64, y: f64, n: usize) -> Answer {
    let m = Manifest::load(db).unwrap();
    let mut rows = Vec::new();
    for s in m.place_shards(0) {
        rows.extend(hevpr::shards::read_place_rows(&db.join(&s.path)).unwrap());
    }
    rows.sort_by(|a, b| (a.x - x).hypot(a.y - y).total_cmp(&(b.x - x).hypot(b.y - y)));
    Answer {
        hits: rows
            .into_iter()
            .take(n)
            .map(|record| PlaceHit { record, score: 0.5 })
            .collect(),
        levels_searched: vec![0],
        fallback: false,
        bytes_searched: 0,
        bytes_loaded: 0,
        times: StageTimes::default(),
        heading: Heading::NONE,
        heading_note: None,
        prior: None,
        framing: None,
    }
}

/// A photo of the sample rendered at a pose, 400 px wide, in the recipe camera's 4:3 frame.
fn render(recipe: &Path, frame: &Frame) -> Rgb32FImage {
    let recipe = Recipe::load(recipe).unwrap();
    let mut mosaic = Mosaic::open(&recipe).unwrap();
    mosaic.resolve_stretches().unwrap();
    let epsg = mosaic.epsg;
    let mut reader = mosaic.reader().unwrap();
    render_frame(&mut reader, epsg, frame, 400).unwrap().0
}

fn frame(x: f64, y: f64, height: f64, yaw: f64, pitch: f64, roll: f64) -> Frame {
    // The sample camera: 4000 px wide at 70 degrees.
    let width = height * 4000.0 / (2000.0 / 35f64.to_radians().tan());
    Frame {
        centre_x: Metres(x),
        centre_y: Metres(y),
        width: Metres(width),
        aspect: 0.75,
        yaw: Degrees(yaw),
        height: Metres(height),
        pitch: Degrees(pitch),
        roll: Degrees(roll),
    }
}

#[test]
fn a_map_window_warped_by_a_known_homography_is_recovered_within_half_a_pixel() {
    let dir = tempfile::tempdir().unwrap();
    let db = db(dir.path());
    let m = Manifest::load(&db).unwrap();
    let raster = MapRaster::open(&db.join(&m.map.unwrap().path)).unwrap();
    let g = *raster.grid();
    // 1000 m of the sample's middle at its own 5 m pixel.
    let window = GroundWindow {
        min_x: Metres(g.min_x_m + 700.0),
        max_y: Metres(g.max_y_m - 500.0),
        side: Metres(1000.0),
        epsg: Epsg(g.epsg.0),
    };
    let n = 200;
    let (rgb, covered) = raster.read(&window, n).unwrap();
    assert!(covered > 0.99);
    let map = Rgb32FImage::from_fn(n as u32, n as u32, |c, r| {
        let p = (r as usize * n + c as usize) * 3;
        image::Rgb([0, 1, 2].map(|k| rgb[p + k] as f32 / 255.0))
    });
    // The photo: the map seen through a perspective homography (photo pixel -> map pixel), turned 40
    // degrees, scaled and shifted.
    let (t, s) = (40f64.to_radians(), 0.6);
    let truth: Mat3 = [
        [s * t.cos(), -s * t.sin(), 75.0],
        [s * t.sin(), s * t.cos(), 30.0],
        [3e-4, -2e-4, 1.0],
    ];
    let (pw, ph) = (240u32, 180u32);
    let photo = Rgb32FImage::from_fn(pw, ph, |u, v| {
        let (x, y) = apply(&truth, u as f64 + 0.5, v as f64 + 0.5).unwrap();
        image::Rgb(hevpr::encoder::preprocess::bilinear(&map, x, y))
    });
    let grey = |img: &Rgb32FImage| features::grey(img.as_raw(), img.width() as usize, img.height() as usize, None);
    let a = features::sift(&grey(&photo), pw as usize, ph as usize);
    let b = features::sift(&grey(&map), n, n);
    let pairs: Vec<_> = features::matches(&a, &b)
        .into_iter()
        .map(|(i, j)| (a.points[i], b.points[j]))
        .collect();
    let f = fit::fit(&pairs, &fit::FitOptions::default()).expect("a fit");
    assert_eq!(f.model, fit::Model::Homography);
    assert!(
        f.inlier_count() >= 40,
        "{} inliers of {}",
        f.inlier_count(),
        pairs.len()
    );
    let mut worst: f64 = 0.0;
    for (u, v) in [(0.0, 0.0), (240.0, 0.0), (240.0, 180.0), (0.0, 180.0), (120.0, 90.0)] {
        let (x, y) = apply(&truth, u, v).unwrap();
        let (x2, y2) = apply(&f.h, u, v).unwrap();
        worst = worst.max((x - x2).hypot(y - y2));
    }
    assert!(worst < 0.5, "the fit is {worst:.2} px off at the worst corner");
}

/// The tilted photo's case: the sample's 500-600 m database with its map and its refiner; a camera 540 m
/// up over the sample's middle, pitched 7 and rolled -4 degrees, heading 125, its position and photo;
/// and the candidates, the five tiles nearest a point 60 m off, as retrieval might return them.
struct Tilted {
    db: std::path::PathBuf,
    m: Manifest,
    refiner: Refiner,
    at: (f64, f64),
    photo: Rgb32FImage,
    answer: Answer,
}

fn tilted(dir: &Path) -> Tilted {
    let w = tiny_weights(dir);
    let (db, recipe) = upper_levels_db(dir, &w);
    let m = Manifest::load(&db).unwrap();
    let refiner = Refiner::open(&db, &m);
    let g = m.map.as_ref().unwrap().grid;
    let (x, y) = (g.min_x_m + 1300.0, g.max_y_m - 1000.0);
    let photo = render(&recipe, &frame(x, y, 540.0, 125.0, 7.0, -4.0));
    let answer = answer_near(&db, x + 45.0, y - 40.0, 5);
    Tilted {
        db,
        m,
        refiner,
        at: (x, y),
        photo,
        answer,
    }
}

/// Asserts `l` places the tilted photo within 5 m of `(x, y)`, its heading within 1.5 degrees and its
/// height within 3%.
fn assert_placed(l: &Localisation, (x, y): (f64, f64)) {
    assert!(l.refined, "{:?}", l.reason);
    let err = (l.x_m - x).hypot(l.y_m - y);
    assert!(err < 5.0, "{err:.1} m off: {l:?}");
    let dh = (l.heading.deg.unwrap() - 125.0 + 540.0).rem_euclid(360.0) - 180.0;
    assert!(dh.abs() < 1.5, "heading {dh:.2} degrees off");
    assert!((l.height_m - 540.0).abs() < 0.03 * 540.0, "height {}", l.height_m);
}

#[test]
fn a_tilted_photo_refines_to_its_position_heading_and_height_and_bad_photos_say_why() {
    let dir = tempfile::tempdir().unwrap();
    let Tilted {
        db,
        m,
        refiner,
        at: (x, y),
        photo,
        answer,
    } = tilted(dir.path());
    assert_eq!(refiner.available(), Ok(()));
    let g = m.map.as_ref().unwrap().grid;
    let l = refiner.localise(&photo, &answer, 5);
    assert_placed(&l, (x, y));
    let tilt = (7f64.to_radians().cos() * 4f64.to_radians().cos()).acos().to_degrees();
    assert!(
        (l.tilt_deg.unwrap() - tilt).abs() < 1.5,
        "tilt {:?} for {tilt}",
        l.tilt_deg
    );
    assert!(l.inliers >= 20 && l.rank >= 1 && l.rank <= 5, "{l:?}");
    assert!((0.0..=1.0).contains(&l.confidence));
    assert_eq!(l.footprint.len(), 4);
    // Its lon/lat is its x/y in WGS 84.
    let ll = hevpr::imagery::transform_points(Epsg(m.epsg), Epsg::WGS84, &[(l.x_m, l.y_m)], Path::new("t")).unwrap();
    assert!((ll[0].0 - l.lon).abs() < 1e-9 && (ll[0].1 - l.lat).abs() < 1e-9);

    // K = 0 answers with the top tile, and says so.
    let off = refiner.localise(&photo, &answer, 0);
    assert!(!off.refined && off.reason == Some(Reason::Off));
    assert_eq!((off.x_m, off.y_m), (answer.hits[0].record.x, answer.hits[0].record.y));

    // A blank frame (water, cloud) has no texture.
    let blank = Rgb32FImage::from_pixel(400, 300, image::Rgb([0.3, 0.4, 0.5]));
    let l = refiner.localise(&blank, &answer, 5);
    assert!(matches!(l.reason, Some(Reason::NoTexture { .. })), "{:?}", l.reason);
    assert!(!l.refined && l.x_m == answer.hits[0].record.x);

    // Texture that is nowhere on the map: too few matches or inliers.
    let mut state = 12345u64;
    let noise = Rgb32FImage::from_fn(400, 300, |_, _| {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let v = ((state >> 33) % 256) as f32 / 255.0;
        image::Rgb([v; 3])
    });
    let noise = image::imageops::blur(&noise, 1.5);
    let l = refiner.localise(&noise, &answer, 5);
    assert!(
        matches!(
            l.reason,
            Some(Reason::TooFewMatches { .. } | Reason::TooFewInliers { .. })
        ),
        "{:?}",
        l.reason
    );

    // The photo mirrored: no camera over the ground sees that, so it is not placed.
    let mirrored = image::imageops::flip_horizontal(&photo);
    let l = refiner.localise(&mirrored, &answer, 5);
    assert!(!l.refined, "a mirrored photo was placed at {}, {}", l.x_m, l.y_m);
    assert!(l.reason.is_some());

    // The candidates elsewhere in the area: the photo is not placed there.
    let far = answer_near(&db, g.min_x_m + 150.0, g.max_y_m - 150.0, 2);
    let l = refiner.localise(&photo, &far, 5);
    if l.refined {
        assert!((l.x_m - x).hypot(l.y_m - y) < 5.0, "placed {l:?}");
    }
}

#[test]
fn the_dinov2_matcher_refines_a_tilted_photo_given_its_heading_and_a_blank_one_says_why() {
    let Some(model) = default_model() else { return };
    let encoder = hevpr::encoder::Encoder::load(&model).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let Tilted {
        refiner,
        at,
        photo,
        mut answer,
        ..
    } = tilted(dir.path());
    // Its tokens are not rotation-invariant: the photo is turned by the heading it was searched with.
    answer.heading = Heading::new(Degrees(125.0), HeadingSource::Explicit);
    let dense = Matcher::Dense(&encoder);
    assert_eq!(dense.name(), "dinov2");
    let l = refiner.localise_with(&photo, &answer, 5, dense);
    assert_placed(&l, at);
    assert!(l.times.features > 0.0 && l.times.read > 0.0, "{:?}", l.times);

    let blank = Rgb32FImage::from_pixel(400, 300, image::Rgb([0.3, 0.4, 0.5]));
    let l = refiner.localise_with(&blank, &answer, 5, dense);
    assert!(matches!(l.reason, Some(Reason::NoTexture { .. })), "{:?}", l.reason);
    // Mirrored, it is not placed.
    let l = refiner.localise_with(&image::imageops::flip_horizontal(&photo), &answer, 5, dense);
    assert!(!l.refined, "a mirrored photo was placed at {}, {}", l.x_m, l.y_m);
}

#[test]
fn query_and_serve_answer_with_a_position_and_a_database_without_a_map_says_why() {
    let dir = tempfile::tempdir().unwrap();
    let w = tiny_weights(dir.path());
    let (db, recipe) = upper_levels_db(dir.path(), &w);
    let g = Manifest::load(&db).unwrap().map.unwrap().grid;
    let photo = dir.path().join("photo.png");
    let (x, y) = (g.min_x_m + 1300.0, g.max_y_m - 1000.0);
    let img = render(&recipe, &frame(x, y, 560.0, 30.0, 0.0, 0.0));
    image::DynamicImage::ImageRgb32F(img).to_rgb8().save(&photo).unwrap();
    let (dbs, ps) = (db.to_str().unwrap(), photo.to_str().unwrap());

    // Full search returns the nearby tiles of the photo's level among its top 10; refining them places it.
    let geo = dir.path().join("answers.geojson");
    let out = hevpr_ok(&[
        "query",
        dbs,
        ps,
        "--full",
        "--top",
        "10",
        "--refine",
        "10",
        "--json",
        "--out",
        geo.to_str().unwrap(),
    ]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let a = &v["answers"][0];
    for k in [
        "position",
        "heading",
        "height_m",
        "confidence",
        "refined",
        "inliers",
        "rank",
        "searched_heading",
    ] {
        assert!(!a[k].is_null(), "answer lacks {k}: {a}");
    }
    if a["refined"] == true {
        let err = (a["position"]["x_m"].as_f64().unwrap() - x).hypot(a["position"]["y_m"].as_f64().unwrap() - y);
        assert!(err < 10.0, "{err} m: {a}");
        assert_eq!(a["heading"]["source"], "fitted");
    } else {
        assert!(a["reason"].is_string(), "{a}");
    }
    let fc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&geo).unwrap()).unwrap();
    let kinds: Vec<&str> = fc["features"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["properties"]["kind"].as_str().unwrap())
        .collect();
    assert_eq!(kinds, ["position", "footprint"]);
    let text = hevpr_ok(&["query", dbs, ps, "--refine", "0"]);
    assert!(text.contains("not refined: refinement is off"), "{text}");
    let err = hevpr_err(&["query", dbs, ps, "--refine", "99"]);
    assert!(err.contains("--refine") && err.contains("50"), "{err}");

    // The same shape over HTTP, with ?refine=.
    let server = Server::start(&db, &w, &[]);
    let body = std::fs::read(&photo).unwrap();
    let (s, v) = post(&server.base, "?full=true&top=10&refine=10", &body);
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["refined"], a["refined"], "{v}");
    assert!(v["position"]["lat"].is_f64() && v["confidence"].is_f64(), "{v}");
    let (s, v) = post(&server.base, "?refine=0", &body);
    assert_eq!((s, v["refined"].as_bool()), (200, Some(false)), "{v}");
    assert_eq!(v["reason_kind"]["kind"], "off");
    let (s, v) = post(&server.base, "?refine=51", &body);
    assert_eq!(s, 400, "{v}");
    server.stop();

    // A database built without its map still answers, unrefined, and says why.
    let nomap = dir.path().join("nomap.toml");
    std::fs::write(
        &nomap,
        std::fs::read_to_string(&recipe).unwrap() + "\n[refine]\nmap = false\n",
    )
    .unwrap();
    let db2 = dir.path().join("db2");
    hevpr_ok(&["build", nomap.to_str().unwrap(), "--out", db2.to_str().unwrap(), "-q"]);
    let out = hevpr_ok(&["query", db2.to_str().unwrap(), ps, "--json"]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let a = &v["answers"][0];
    assert_eq!(a["refined"], false);
    assert_eq!(a["reason_kind"]["kind"], "no_map");
    assert!(a["reason"].as_str().unwrap().contains("keeps no map"), "{a}");
    assert_eq!(a["position"]["x_m"], a["hits"][0]["x"]);
}
