//! `hevpr synth-flight` and `hevpr track` on the sample with the default model: a straight flight fuses
//! within the bounds and recovers after its dropout, and the outputs parse (GeoJSON with a JSON
//! parser, GPX against the GPX 1.1 schema's track part, the CSV's columns, the plot), `hevpr eval` of the
//! flight reports the same track, and streaming it to `hevpr serve` gives the batch command's track.

use crate::common::*;
use std::path::Path;

/// The sample's 400-600 m levels, tiles a side apart, with `weights`; its recipe and database.
fn database(dir: &Path, weights: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let r = sample_recipe(dir, weights, &[("min_height_m = 100", "min_height_m = 400")]);
    let db = dir.join("db");
    hevpr_ok(&["build", r.to_str().unwrap(), "--out", db.to_str().unwrap(), "-q"]);
    (r, db)
}

/// Each frame's error from flight.csv's truth, per-frame answers and the fused track, from track.csv.
fn errors(flight: &Path, track: &Path) -> Vec<(String, f64, f64, String)> {
    let mut truth = std::collections::HashMap::new();
    for r in csv::Reader::from_path(flight)
        .unwrap()
        .deserialize::<std::collections::HashMap<String, String>>()
    {
        let r = r.unwrap();
        let xy: (f64, f64) = (r["x"].parse().unwrap(), r["y"].parse().unwrap());
        truth.insert(r["image"].clone(), (xy, r["dropout"] == "1"));
    }
    let mut out = Vec::new();
    for r in csv::Reader::from_path(track)
        .unwrap()
        .deserialize::<std::collections::HashMap<String, String>>()
    {
        let r = r.unwrap();
        let ((x, y), dropout) = truth[&r["image"]];
        let d = |a: &str, b: &str| match (r[a].parse::<f64>(), r[b].parse::<f64>()) {
            (Ok(px), Ok(py)) => (px - x).hypot(py - y),
            _ => f64::INFINITY,
        };
        let kind = if dropout { "dropout".into() } else { r["fix"].clone() };
        out.push((r["image"].clone(), d("x", "y"), d("absolute_x", "absolute_y"), kind));
    }
    out
}

#[test]
fn a_straight_flight_fuses_recovers_after_a_dropout_and_its_files_parse() {
    let Some(model) = default_model() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let (recipe, db) = database(tmp.path(), &model);
    let flight = tmp.path().join("flight");
    let s = hevpr_ok(&[
        "synth-flight",
        recipe.to_str().unwrap(),
        "--path",
        "transit",
        "--frames",
        "40",
        "--speed-mps",
        "12",
        "--heights",
        "420,520",
        "--realism",
        "mild",
        "--dropouts",
        "1:6",
        "--seed",
        "4",
        "--out",
        flight.to_str().unwrap(),
    ]);
    assert!(s.contains("40 frames") && s.contains("6 blank"), "{s}");
    let mut frames: Vec<String> = std::fs::read_dir(&flight)
        .unwrap()
        .map(|e| e.unwrap().path().display().to_string())
        .filter(|p| p.ends_with(".jpg"))
        .collect();
    // Given out of order: the EXIF times put them back.
    frames.reverse();
    let out = tmp.path().join("track");
    let csv_path = flight.join("flight.csv");
    let mut args = vec!["track".to_string(), db.display().to_string()];
    args.extend(frames.iter().cloned());
    args.extend(["--csv", csv_path.to_str().unwrap(), "--out", out.to_str().unwrap()].map(String::from));
    let text = hevpr_ok(&args);
    assert!(text.contains("40 frames (Exif times)"), "{text}");

    let e = errors(&csv_path, &out.join("track.csv"));
    assert_eq!(e.len(), 40);
    assert!(e.windows(2).all(|w| w[0].0 < w[1].0), "in time order");
    let fused: Vec<f64> = e.iter().map(|r| r.1).collect();
    let mean = fused.iter().sum::<f64>() / fused.len() as f64;
    let max = fused.iter().copied().fold(0.0, f64::max);
    assert!(
        mean <= 10.0 && max <= 100.0,
        "fused: mean {mean:.1} m, max {max:.1} m: {e:?}"
    );
    // The dropout's frames are propagated, and within five frames after it the track is fused again.
    let last_drop = e.iter().rposition(|r| r.3 == "dropout").unwrap();
    assert!(e.iter().filter(|r| r.3 == "dropout").count() == 6);
    let back = e[last_drop + 1..]
        .iter()
        .position(|r| r.3 == "fused" || r.3 == "absolute")
        .unwrap();
    assert!(back < 5, "fused again {back} frames after the dropout");

    // track.geojson: a line and a point a placed frame.
    let gj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("track.geojson")).unwrap()).unwrap();
    let features = gj["features"].as_array().unwrap();
    assert_eq!(features[0]["geometry"]["type"], "LineString");
    assert_eq!(features.len(), 41);
    assert!(features[1]["properties"]["fix"].is_string() && features[1]["properties"]["error_radius_m"].is_number());
    // track.gpx: valid against GPX 1.1 (the part of its schema a track uses, tests/fixtures/gpx), by
    // libxml2's xmllint; its times the frames' EXIF times.
    let xsd = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/gpx/gpx-1.1-track.xsd");
    let v = std::process::Command::new("xmllint")
        .args(["--noout", "--schema"])
        .arg(&xsd)
        .arg(out.join("track.gpx"))
        .output()
        .expect("xmllint (Debian's libxml2-utils, which scripts/setup.sh installs)");
    assert!(v.status.success(), "{}", String::from_utf8_lossy(&v.stderr));
    let gpx = std::fs::read_to_string(out.join("track.gpx")).unwrap();
    let doc = roxmltree::Document::parse(&gpx).unwrap();
    let times: Vec<&str> = (doc.descendants())
        .filter(|n| n.has_tag_name("time") && n.parent().is_some_and(|p| p.has_tag_name("trkpt")))
        .filter_map(|n| n.text())
        .collect();
    assert_eq!(times.len(), 40);
    assert!(
        times
            .iter()
            .all(|t| t.starts_with("2026-06-01T10:00:") && t.ends_with('Z')),
        "{times:?}"
    );
    // track.png: the track over the map.
    let png = image::open(out.join("track.png")).unwrap();
    assert_eq!((png.width(), png.height()), (1000, 1000));
    // track.csv: the columns first.
    let head = std::fs::read_to_string(out.join("track.csv")).unwrap();
    let cols = "image,time_s,x,y,epsg,lon,lat,heading_deg,height_m,error_radius_m,fix";
    assert!(head.starts_with(cols), "{}", head.lines().next().unwrap());

    // `hevpr eval` of the flight's folder tracks it the same way, and reports both sides.
    let report = tmp.path().join("eval");
    let text = hevpr_ok(&[
        "eval",
        db.to_str().unwrap(),
        flight.to_str().unwrap(),
        "--out",
        report.to_str().unwrap(),
    ]);
    assert!(text.contains("a flight of 40 frames"), "{text}");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("report.json")).unwrap()).unwrap();
    let t = &r["track"];
    assert!(
        (t["fused"]["error_m"]["mean"].as_f64().unwrap() - mean).abs() < 0.01,
        "{t}"
    );
    assert!(
        (t["fused"]["error_m"]["max"].as_f64().unwrap() - max).abs() < 0.01,
        "{t}"
    );
    let own: Vec<f64> = e.iter().map(|r| r.2).filter(|d| d.is_finite()).collect();
    let own_mean = own.iter().sum::<f64>() / own.len() as f64;
    assert!(
        (t["per_frame"]["error_m"]["mean"].as_f64().unwrap() - own_mean).abs() < 0.01,
        "{t}"
    );
    let rec = t["recoveries"].as_array().unwrap();
    assert_eq!((rec.len(), rec[0]["frames"].as_u64()), (1, Some(6)), "{t}");
    assert!(rec[0]["fused_after"].as_u64().is_some_and(|n| n < 5), "{t}");
    assert!(t["fused"]["heading_error_deg"]["mean"].as_f64().unwrap() < 10.0, "{t}");
    assert_eq!(t["fused"]["first_fix_s"], 0.0);
    for f in ["report.md", "track.csv", "track.geojson", "track.gpx", "track.png"] {
        assert!(report.join(f).is_file(), "{f}");
    }

    // The same flight streamed to `hevpr serve`, a frame a request in time order: the same track.
    let server = Server::start(&db, &model, &[]);
    let mut sorted = frames.clone();
    sorted.sort();
    let batch: Vec<csv::StringRecord> = csv::Reader::from_path(out.join("track.csv"))
        .unwrap()
        .records()
        .map(|r| r.unwrap())
        .collect();
    for (i, path) in sorted.iter().enumerate() {
        let name = Path::new(path).file_name().unwrap().to_str().unwrap().to_string();
        let body = std::fs::read(path).unwrap();
        let (s, v) = json(
            agent()
                .post(format!("{}/v1/track/flight-1/frames?image={name}", server.base))
                .send(&body[..]),
        );
        assert_eq!(s, 200, "{v}");
        assert_eq!(
            (v["frame"].as_u64(), v["image"].as_str()),
            (Some(i as u64), Some(name.as_str()))
        );
        let b = &batch[i];
        assert_eq!(&b[0], name);
        assert_eq!(v["fix"], &b[10], "frame {i}");
        let (bx, by): (f64, f64) = (b[2].parse().unwrap(), b[3].parse().unwrap());
        let d = (v["x"].as_f64().unwrap() - bx).hypot(v["y"].as_f64().unwrap() - by);
        assert!(d < 1.0, "frame {i}: streamed {d:.2} m from the batch command's");
    }
    let (s, all) = get(&server.base, "/v1/track/flight-1");
    assert_eq!((s, all["frames"].as_array().unwrap().len()), (200, 40));
    let (s, _) = json(
        agent()
            .post(format!("{}/v1/track/bad%20id/frames", server.base))
            .send(&b"x"[..]),
    );
    assert_eq!(s, 400);
    let (s, _) = json(
        agent()
            .delete(format!("{}/v1/track/flight-1", server.base))
            .call()
            .map(|mut r| {
                *r.body_mut() = ureq::Body::builder().data("{}");
                r
            }),
    );
    assert_eq!(s, 204);
    let (s, _) = get(&server.base, "/v1/track/flight-1");
    assert_eq!(s, 404);
    server.stop();
}

#[test]
fn bad_frames_are_said_and_the_track_goes_on() {
    let Some(model) = default_model() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let (recipe, db) = database(tmp.path(), &model);
    let flight = tmp.path().join("flight");
    hevpr_ok(&[
        "synth-flight",
        recipe.to_str().unwrap(),
        "--path",
        "transit",
        "--frames",
        "8",
        "--heights",
        "450,450",
        "--out",
        flight.to_str().unwrap(),
    ]);
    std::fs::write(flight.join("f00003.jpg"), b"not a jpeg").unwrap();
    let mut args = vec!["track".to_string(), db.display().to_string()];
    for i in 0..8 {
        args.push(flight.join(format!("f{i:05}.jpg")).display().to_string());
    }
    args.extend([
        "--csv".into(),
        flight.join("flight.csv").display().to_string(),
        "--json".into(),
    ]);
    let out = hevpr(&args);
    assert_eq!(out.status.code(), Some(1), "a frame was left out");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("f00003.jpg") && !stderr.contains("panicked"),
        "{stderr}"
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let frames = v["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 8);
    assert_eq!(
        v["times"], "csv",
        "the broken frame has no EXIF time, so the CSV's are used"
    );
    let bad = &frames[3];
    assert!(bad["problems"][0].as_str().unwrap().contains("f00003.jpg"));
    assert_eq!(bad["fix"], "propagated");
    assert_eq!(frames[7]["fix"], "fused");
}
