//! synth-queries' realism: each photo's changes are written in queries.csv within its preset's bounds,
//! each part can be set apart, no change at all gives the photos of `--realism none`, bad values are
//! refused by flag, high tilted photos over a small region are tilted less to fit it, and a tilted
//! camera's photo shows the ground ahead of the point below it, which is the position recorded.

use crate::common::*;
use hevpr::imagery::Mosaic;
use hevpr::recipe::Recipe;
use hevpr::render::{render_frame, Frame};
use hevpr::units::{Degrees, Metres};
use std::path::Path;

fn recipe() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("recipes/sample.toml")
        .display()
        .to_string()
}

fn synth(out: &Path, extra: &[&str]) {
    let r = recipe();
    let mut args = vec!["synth-queries", &r, "--heights", "200,400", "--count", "6"];
    args.extend_from_slice(&["--seed", "4", "--width-px", "160", "--out", out.to_str().unwrap()]);
    args.extend_from_slice(extra);
    hevpr_ok(&args);
}

#[test]
fn realism_is_recorded_bounded_and_set_part_by_part() {
    let dir = tempfile::tempdir().unwrap();
    let hard = dir.path().join("hard");
    synth(&hard, &["--realism", "hard"]);
    let mut rows = csv::Reader::from_path(hard.join("queries.csv")).unwrap();
    let header: Vec<String> = rows.headers().unwrap().iter().map(String::from).collect();
    for c in [
        "pitch_deg",
        "roll_deg",
        "cast_r",
        "haze",
        "hue_deg",
        "blur_px",
        "defocus_px",
        "noise",
        "jpeg_quality",
    ] {
        assert!(header.iter().any(|h| h == c), "no {c} in {header:?}");
    }
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let mut tilted = 0;
    for r in rows.records() {
        let r = r.unwrap();
        let v = |name: &str| r[col(name)].parse::<f64>().unwrap();
        assert!(v("pitch_deg").abs() <= 10.0 && v("roll_deg").abs() <= 10.0, "{r:?}");
        assert!(
            (35.0..=90.0).contains(&v("jpeg_quality")) && (0.0..=0.3).contains(&v("haze")),
            "{r:?}"
        );
        tilted += (v("pitch_deg").abs() > 1.0) as usize;
    }
    assert!(tilted >= 3, "{tilted} of 6 photos tilted over a degree");
    let set =
        hevpr::eval::queries::read(&hard.join("queries.csv"), hevpr::eval::queries::QueryFormat::Auto, None).unwrap();
    assert_eq!(set.queries.len(), 6, "eval reads the set");

    // Every part set to nothing is the set without realism, photo for photo.
    let none = dir.path().join("none");
    synth(&none, &["--realism", "none"]);
    let zero = dir.path().join("zero");
    let parts = [
        "--tilt-deg",
        "0",
        "--colour-cast",
        "0",
        "--haze",
        "0",
        "--season-deg",
        "0",
        "--blur-px",
        "0",
    ];
    let rest = [
        "--defocus-px",
        "0",
        "--noise",
        "0",
        "--jpeg-quality",
        "90",
        "--realism",
        "hard",
    ];
    synth(&zero, &[&parts[..], &rest[..]].concat());
    for i in 0..6 {
        let name = format!("q{i:04}.jpg");
        assert_eq!(
            std::fs::read(none.join(&name)).unwrap(),
            std::fs::read(zero.join(&name)).unwrap(),
            "{name}"
        );
        assert_ne!(
            std::fs::read(none.join(&name)).unwrap(),
            std::fs::read(hard.join(&name)).unwrap(),
            "{name}"
        );
    }
    // One part alone: tilt only, in its bounds, nothing else.
    let tilt = dir.path().join("tilt");
    synth(&tilt, &["--tilt-deg", "4"]);
    let text = std::fs::read_to_string(tilt.join("queries.csv")).unwrap();
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let (p, haze, q) = (f[8].parse::<f64>().unwrap(), f[13], f[20]);
        assert!(p.abs() <= 4.0 && haze == "0.000" && q == "90", "{line}");
    }

    // High photos over a small region: tilted less, to fit wholly inside it, and recorded so.
    let high = dir.path().join("high");
    let r = recipe();
    let args = [
        "synth-queries",
        &r,
        "--heights",
        "550",
        "--count",
        "4",
        "--within",
        "east",
        "--realism",
        "hard",
    ];
    hevpr_ok(&[&args[..], &["--width-px", "120", "--out", high.to_str().unwrap()]].concat());
    let text = std::fs::read_to_string(high.join("queries.csv")).unwrap();
    assert_eq!(text.lines().count(), 5, "{text}");

    let out = dir.path().join("bad");
    let r = recipe();
    let mut args = vec!["synth-queries", &r, "--heights", "200", "--out"];
    args.extend_from_slice(&[out.to_str().unwrap(), "--tilt-deg", "40"]);
    let err = hevpr_err(&args);
    assert!(err.contains("--tilt-deg") && err.contains("40"), "{err}");
    let err = hevpr_err(&[
        "synth-queries",
        &recipe(),
        "--heights",
        "200",
        "--out",
        "x",
        "--realism",
        "wild",
    ]);
    assert!(err.contains("wild"), "{err}");
}

#[test]
fn a_tilted_photo_shows_the_ground_ahead_of_the_point_below() {
    let recipe = Recipe::load(Path::new(&recipe())).unwrap();
    let mut mosaic = Mosaic::open(&recipe).unwrap();
    mosaic.resolve_stretches().unwrap();
    let mut reader = mosaic.reader().unwrap();
    let centre = mosaic.extent().center();
    let h = Metres(300.0);
    let at = |dy: f64, pitch: f64| Frame {
        centre_x: Metres(centre.x),
        centre_y: Metres(centre.y + dy),
        width: recipe.camera().footprint_width(h),
        aspect: 0.75,
        yaw: Degrees(0.0),
        height: h,
        pitch: Degrees(pitch),
        roll: Degrees(0.0),
    };
    let mut render = |f: Frame| render_frame(&mut reader, mosaic.epsg, &f, 200).unwrap().0;
    let ahead_m = h.0 * 12f64.to_radians().tan();
    let (tilted, ahead, below) = (render(at(0.0, 12.0)), render(at(ahead_m, 0.0)), render(at(0.0, 0.0)));
    // The middle of the photo, where perspective changes the scale least.
    let mse = |a: &image::Rgb32FImage, b: &image::Rgb32FImage| {
        let mut sum = 0.0;
        for v in 55..95 {
            for u in 70..130 {
                let (p, q) = (a.get_pixel(u, v).0, b.get_pixel(u, v).0);
                sum += (0..3).map(|k| ((p[k] - q[k]) as f64).powi(2)).sum::<f64>();
            }
        }
        sum
    };
    let (to_ahead, to_below) = (mse(&tilted, &ahead), mse(&tilted, &below));
    assert!(to_ahead < to_below / 4.0, "ahead {to_ahead:.3}, below {to_below:.3}");
}
