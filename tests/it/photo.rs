//! Photos' own metadata: simulated photos carry EXIF and DJI-style XMP that `hevpr photo info` reads
//! back; a folder of them evaluates as its CSV does; another camera is cropped to the recipe's frame, a
//! known tilt warped to nadir and a steep one refused; a height above take-off restricts the height
//! stage; damaged and impossible metadata is said, never a panic.

use crate::common::*;
use std::path::{Path, PathBuf};

fn synth(recipe: &Path, out: &Path, extra: &[&str]) {
    let mut args = vec![
        "synth-queries",
        recipe.to_str().unwrap(),
        "--heights",
        "525,575",
        "--out",
        out.to_str().unwrap(),
        "--seed",
        "3",
    ];
    args.extend_from_slice(extra);
    hevpr_ok(&args);
}

fn json(out: &str) -> serde_json::Value {
    serde_json::from_str(out).unwrap_or_else(|e| panic!("{e}: {out}"))
}

fn csv_column(dir: &Path, col: &str) -> Vec<f64> {
    let mut r = csv::Reader::from_path(dir.join("queries.csv")).unwrap();
    let i = r.headers().unwrap().iter().position(|h| h == col).unwrap();
    r.records().map(|x| x.unwrap()[i].parse().unwrap()).collect()
}

fn eval_report(db: &Path, set: &Path, out: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "eval",
        db.to_str().unwrap(),
        set.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "-q",
        "--refine",
        "0",
        "--ks",
        "1",
        "--examples",
        "0",
    ];
    args.extend_from_slice(extra);
    let run = hevpr(&args);
    // Exit 1 when photos were left out (each said), else 0.
    assert!(
        matches!(run.status.code(), Some(0 | 1)),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    json(&std::fs::read_to_string(out.join("report.json")).unwrap())
}

fn recalls(r: &serde_json::Value) -> Vec<(String, serde_json::Value)> {
    r["modes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| (m["name"].as_str().unwrap().to_string(), m["place_recall"].clone()))
        .collect()
}

#[test]
fn simulated_photos_carry_their_metadata_and_evaluate_as_their_csv() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let (db, recipe) = upper_levels_db(d, &tiny_weights(d));
    let q = d.join("q");
    synth(&recipe, &q, &["--count", "6", "--realism", "mild"]);

    let info = json(&hevpr_ok(&[
        "photo",
        "info",
        q.join("q0001.jpg").to_str().unwrap(),
        "--json",
    ]));
    let p = &info["photos"][0];
    assert!(
        p["camera"]["focal_source"]
            .as_str()
            .unwrap()
            .contains("FocalPlaneXResolution"),
        "{p}"
    );
    assert!((p["camera"]["hfov_deg"].as_f64().unwrap() - 70.0).abs() < 0.1, "{p}");
    assert_eq!(p["height"]["relative_m"], 575.0);
    assert!(p["heading"]["source"].as_str().unwrap().contains("drone-dji:Gimbal"));
    let yaw = csv_column(&q, "yaw_deg")[1];
    assert!(
        (p["heading"]["deg"].as_f64().unwrap() - yaw).abs() < 1e-3,
        "{p} against {yaw}"
    );
    assert!(p["tilt"]["off_nadir_deg"].as_f64().unwrap() <= 3.0 * 2f64.sqrt() + 1e-6);
    assert_eq!(p["gps"]["source"], "EXIF GPSLatitude/GPSLongitude");
    let lat = csv_column(&q, "lat")[1];
    assert!((p["gps"]["lat"].as_f64().unwrap() - lat).abs() < 1e-6);
    let text = hevpr_ok(&["photo", "info", q.join("q0000.jpg").to_str().unwrap()]);
    for want in [
        "camera: focal",
        "heading:",
        "tilt:",
        "above take-off 525.0 m (XMP drone-dji:RelativeAltitude)",
        "time: 2026-06-01T10:00:00",
    ] {
        assert!(text.contains(want), "{want}: {text}");
    }

    // The folder read as geotagged photos gives the CSV's figures, height priors included.
    let csv = eval_report(&db, &q.join("queries.csv"), &d.join("e-csv"), &["--height-prior"]);
    let photos = eval_report(&db, &q, &d.join("e-photos"), &["--height-prior"]);
    assert_eq!(photos["queries"]["format"], "photos");
    assert_eq!(
        photos["queries"]["labels"]["position"]["EXIF GPSLatitude/GPSLongitude"],
        6
    );
    assert_eq!(
        photos["queries"]["labels"]["height"]["XMP drone-dji:RelativeAltitude"],
        6
    );
    assert_eq!(recalls(&csv), recalls(&photos));
    let prior = photos["modes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["name"] == "HE-VPR(1), height prior")
        .unwrap();
    assert_eq!(prior["prior"]["queries"], 6, "{prior}");
    assert_eq!(prior["prior"]["true_level_in_prior"], 1.0, "{prior}");

    // A photo without a position is skipped with the reason; the rest go on.
    image::RgbImage::from_pixel(64, 48, image::Rgb([90, 100, 80]))
        .save(q.join("plain.png"))
        .unwrap();
    let r = eval_report(&db, &q, &d.join("e-plain"), &["--format", "photos"]);
    let skipped = r["skipped"].as_array().unwrap();
    assert_eq!(skipped.len(), 1, "{skipped:?}");
    assert!(
        skipped[0]["error"].as_str().unwrap().contains("no GPS position"),
        "{skipped:?}"
    );
    assert_eq!(r["queries"]["count"], 6);
}

/// A JPEG of `img` written with metadata as a drone would, at `lat`, `lon`, `relative_m` up.
fn geotagged(path: &Path, img: &image::RgbImage, focal_px: f64, (lat, lon): (f64, f64), relative_m: f64) {
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
        .encode_image(img)
        .unwrap();
    let rec = hevpr::photo::write::PhotoRecord {
        width_px: img.width(),
        height_px: img.height(),
        focal_px,
        lat: hevpr::units::Degrees(lat),
        lon: hevpr::units::Degrees(lon),
        relative_altitude: hevpr::units::Metres(relative_m),
        time: "2026:06:01 10:00:00".into(),
        attitude: hevpr::photo::Attitude::nadir(hevpr::units::Degrees(0.0)),
    };
    std::fs::write(path, hevpr::photo::write::with_metadata(&jpeg, &rec).unwrap()).unwrap();
}

fn answer(db: &Path, photo: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "query",
        db.to_str().unwrap(),
        photo.to_str().unwrap(),
        "--json",
        "--refine",
        "0",
    ];
    args.extend_from_slice(extra);
    json(&hevpr_ok(&args))["answers"][0].clone()
}

#[test]
fn other_cameras_tilts_priors_and_bad_metadata() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let w = tiny_weights(d);
    let (db, recipe) = upper_levels_db(d, &w);

    // A camera 50% wider than the recipe's: cropped to the recipe's frame, said in the answer.
    let wide = d.join("wide");
    synth(&recipe, &wide, &["--count", "2", "--hfov-deg", "105"]);
    let a = answer(&db, &wide.join("q0000.jpg"), &["--relative-altitude"]);
    let actions = a["photo"]["actions"].to_string();
    assert!(
        actions.contains("cropped to the ground the recipe camera's frame covers"),
        "{actions}"
    );
    assert!((a["photo"]["camera"]["focal_px"].as_f64().unwrap() - 200.0 / (52.5f64).to_radians().tan()).abs() < 0.5);
    // Its height above take-off is the height prior: the levels near 525 m, and the stage's own pick.
    let prior = &a["height_prior"];
    assert_eq!(prior["height_m"], 525.0, "{a}");
    assert_eq!(prior["source"], "XMP drone-dji:RelativeAltitude");
    assert!(!prior["levels"].as_array().unwrap().is_empty());
    let given = answer(
        &db,
        &wide.join("q0000.jpg"),
        &["--height-m", "575", "--height-tolerance-m", "10"],
    );
    assert_eq!(given["height_prior"]["levels"], serde_json::json!([1]), "{given}");
    assert_eq!(given["levels_searched"], serde_json::json!([1]), "{given}");

    // Tilted photos are warped to nadir; past the limit they are refused, and the batch goes on.
    let tilted = d.join("tilted");
    synth(&recipe, &tilted, &["--count", "4", "--tilt-deg", "12"]);
    let a = answer(&db, &tilted.join("q0000.jpg"), &[]);
    assert!(
        a["photo"]["actions"][0]
            .as_str()
            .unwrap()
            .starts_with("warped to straight down"),
        "{a}"
    );
    // Its hits say where the photo was taken if each is its tile: behind the ground the view shows.
    let hit = &a["hits"][0];
    let behind = (hit["x"].as_f64().unwrap() - hit["photo_x"].as_f64().unwrap())
        .hypot(hit["y"].as_f64().unwrap() - hit["photo_y"].as_f64().unwrap());
    let tilt = a["photo"]["tilt_deg"].as_f64().unwrap().to_radians();
    assert!(
        (behind - hit["height_m"].as_f64().unwrap() * tilt.tan()).abs() < 1e-6,
        "{hit}"
    );
    let photos: Vec<PathBuf> = (0..4).map(|i| tilted.join(format!("q{i:04}.jpg"))).collect();
    let mut args: Vec<&str> = vec![
        "query",
        db.to_str().unwrap(),
        "--json",
        "--max-tilt-deg",
        "4",
        "--refine",
        "0",
    ];
    args.extend(photos.iter().map(|p| p.to_str().unwrap()));
    let out = hevpr(&args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("past the limit of 4 degrees") && !err.contains("panicked"),
        "{err}"
    );
    let v = json(&String::from_utf8_lossy(&out.stdout));
    let (answered, failed) = (
        v["answers"].as_array().unwrap().len(),
        v["failed"].as_array().unwrap().len(),
    );
    assert_eq!(answered + failed, 4);
    assert!(failed >= 1);

    // Impossible and damaged metadata: said in the answer, the photo searched without it.
    let plain = image::open(wide.join("q0001.jpg")).unwrap().to_rgb8();
    let bad = d.join("bad.jpg");
    jpeg_with_xmp(
        &bad,
        &plain,
        "drone-dji:GimbalYawDegree=\"720\" drone-dji:CalibratedFocalLength=\"0\" drone-dji:GpsLatitude=\"91\" drone-dji:GpsLongitude=\"8\"",
    );
    let a = answer(&db, &bad, &["--rotations", "1"]);
    let notes = a["photo"]["notes"].to_string();
    for want in [
        "GimbalYawDegree: 720",
        "CalibratedFocalLength: 0",
        "latitude 91",
        "no focal length in the metadata",
    ] {
        assert!(notes.contains(want), "{want}: {notes}");
    }
    assert!(
        a["searched_heading"]["note"]
            .as_str()
            .unwrap()
            .contains("searched without it"),
        "{a}"
    );
    // A damaged EXIF block: its IFD offset points past the block.
    let mut cut = std::fs::read(wide.join("q0001.jpg")).unwrap();
    let at = cut.windows(6).position(|w| w == b"Exif\0\0").unwrap() + 6;
    cut[at + 4..at + 8].copy_from_slice(&[0, 0, 0xff, 0xf0]);
    let damaged = d.join("damaged.jpg");
    std::fs::write(&damaged, &cut).unwrap();
    let a = answer(&db, &damaged, &[]);
    assert!(a["photo"]["notes"].to_string().contains("EXIF"), "{a}");

    // A GPS position outside the database's area: eval skips the photo and says why.
    let far = d.join("far");
    std::fs::create_dir(&far).unwrap();
    std::fs::copy(wide.join("q0000.jpg"), far.join("in.jpg")).unwrap();
    geotagged(&far.join("out.jpg"), &plain, 285.0, (47.37, 8.54), 525.0);
    let r = eval_report(&db, &far, &d.join("e-far"), &[]);
    let skipped = r["skipped"].to_string();
    assert!(
        skipped.contains("out.jpg") && skipped.contains("outside the database's area"),
        "{skipped}"
    );

    // Odd EXIF layouts (kamadak-exif's own test files) read without a panic.
    let k = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/photo/kamadak-exif");
    let files: Vec<String> = ["exif.jpg", "exif.tif", "exif.png", "yaminabe.tif", "yaminale.tif"]
        .iter()
        .map(|f| k.join(f).to_string_lossy().into_owned())
        .collect();
    let mut args = vec!["photo", "info", "--json"];
    args.extend(files.iter().map(String::as_str));
    let v = json(&hevpr_ok(&args));
    assert_eq!(v["photos"][0]["exif_size"], serde_json::json!([15, 7]));
    assert_eq!(v["photos"][1]["exif_size"], serde_json::json!([15, 7]));

    // Over HTTP: the height prior and the framing in the answer, a steep tilt a 422.
    let server = Server::start(&db, &w, &[]);
    let body = std::fs::read(wide.join("q0000.jpg")).unwrap();
    let (s, v) = post(&server.base, "?relative_altitude=true&refine=0", &body);
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["height_prior"]["height_m"], 525.0, "{v}");
    assert!(v["photo"]["actions"][0].as_str().unwrap().starts_with("cropped"), "{v}");
    let (s, v) = post(&server.base, "?height_m=-3", &body);
    assert_eq!(s, 400, "{v}");
    server.stop();
}
