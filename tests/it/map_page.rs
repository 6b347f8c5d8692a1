//! The map page's server side, over a real `hevpr serve` on loopback: the map imagery endpoints (tiles
//! checked pixel by pixel against an independent gdalwarp of the database's COG), the coverage, the
//! page's assets and headers, ETags and 304s, a locate answer's truth, and a database without a map.

use crate::common::*;
use std::path::{Path, PathBuf};
use std::process::Command;

/// A database of the sample's 500-600 m levels with the tiny encoder; `edit` changes the recipe text.
fn database(dir: &Path, edit: impl Fn(String) -> String) -> (PathBuf, PathBuf) {
    let w = tiny_weights(dir);
    let r = sample_recipe(
        dir,
        &w,
        &[
            ("min_height_m = 100", "min_height_m = 500"),
            ("samples_per_level = 20", "samples_per_level = 3"),
        ],
    );
    std::fs::write(&r, edit(std::fs::read_to_string(&r).unwrap())).unwrap();
    let db = dir.join("db");
    hevpr_ok(&["build", r.to_str().unwrap(), "--out", db.to_str().unwrap(), "-q"]);
    (w, db)
}

/// (status, headers, body) of a GET, with `if_none_match` when given.
fn fetch(base: &str, path: &str, if_none_match: Option<&str>) -> (u16, ureq::http::HeaderMap, Vec<u8>) {
    let mut req = agent().get(format!("{base}{path}"));
    if let Some(tag) = if_none_match {
        req = req.header("If-None-Match", tag);
    }
    let mut res = req.call().unwrap();
    let body = res.body_mut().with_config().limit(64 << 20).read_to_vec().unwrap();
    (res.status().as_u16(), res.headers().clone(), body)
}

fn header<'a>(h: &'a ureq::http::HeaderMap, name: &str) -> &'a str {
    h.get(name).map_or("", |v| v.to_str().unwrap())
}

/// The COG's pixels of a ground window, warped by the gdalwarp program (not hevpr's reader), as RGBA.
fn gdalwarp_rgba(cog: &Path, epsg: u32, (west, north, side): (f64, f64, f64), out: &Path) -> image::RgbaImage {
    let status = Command::new("gdalwarp")
        .args(["-q", "-overwrite", "-r", "bilinear", "-dstalpha", "-ts", "256", "256"])
        .args(["-t_srs", &format!("EPSG:{epsg}"), "-te"])
        .args([west, north - side, west + side, north].map(|v| v.to_string()))
        .arg(cog)
        .arg(out)
        .status()
        .unwrap();
    assert!(status.success());
    image::open(out).unwrap().to_rgba8()
}

/// Mean absolute difference of the colour of pixels both images cover, and the share of pixels whose
/// coverage (alpha above half) differs.
fn compare(a: &image::RgbaImage, b: &image::RgbaImage) -> (f64, f64) {
    let (mut diff, mut both, mut cover_differs) = (0.0, 0usize, 0usize);
    for (p, q) in a.pixels().zip(b.pixels()) {
        if (p[3] > 127) != (q[3] > 127) {
            cover_differs += 1;
        } else if p[3] > 127 {
            diff += (0..3).map(|c| (p[c] as f64 - q[c] as f64).abs()).sum::<f64>() / 3.0;
            both += 1;
        }
    }
    (
        diff / both.max(1) as f64,
        cover_differs as f64 / a.pixels().len() as f64,
    )
}

#[test]
fn map_tiles_coverage_and_the_page() {
    let tmp = tempfile::tempdir().unwrap();
    let (w, db) = database(tmp.path(), |t| t);
    let manifest = hevpr::database::Manifest::load(&db).unwrap();
    let map = manifest.map.clone().expect("the recipe keeps a map");
    let server = Server::start(&db, &w, &[]);
    let base = server.base.clone();

    let (s, info) = get(&base, "/v1/map/info");
    assert_eq!(s, 200, "{info}");
    assert_eq!(info["epsg"], manifest.epsg);
    let g = map.grid;
    assert_eq!(info["extent_m"][0].as_f64(), Some(g.min_x_m));
    assert_eq!(info["extent_m"][3].as_f64(), Some(g.max_y_m));
    let native = &info["tileMatrixSets"]["native"];
    let (zoom0, z) = (
        native["zoom0_side_m"].as_f64().unwrap(),
        native["native_zoom"].as_u64().unwrap() as u32,
    );
    assert_eq!(
        zoom0 / 2f64.powi(z as i32) / 256.0,
        g.gsd_m,
        "the native zoom's pixel is the map's"
    );
    let (s, b) = get(&base, "/v1/map/bounds");
    let b: Vec<f64> = b["bounds"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!(
        s == 200 && b[0] < b[2] && b[1] < b[3] && (-73.0..-72.0).contains(&b[0]),
        "{b:?}"
    );

    // Native tiles against gdalwarp of the COG: the north-west tile at the native zoom (covered, JPEG)
    // and the one tile of zoom 0 (the map and transparency beyond it, PNG).
    let cog = db.join(&map.path);
    for (path, zoom, kind) in [
        (format!("/v1/map/tiles/native/{z}/0/0"), z, "image/jpeg"),
        ("/v1/map/tiles/native/0/0/0".to_string(), 0, "image/png"),
    ] {
        let (s, h, body) = fetch(&base, &path, None);
        assert_eq!((s, header(&h, "content-type")), (200, kind), "{path}");
        let side = zoom0 / 2f64.powi(zoom as i32);
        let want = gdalwarp_rgba(
            &cog,
            manifest.epsg,
            (g.min_x_m, g.max_y_m, side),
            &tmp.path().join("want.tif"),
        );
        let got = image::load_from_memory(&body).unwrap().to_rgba8();
        let (colour, cover) = compare(&got, &want);
        assert!(
            colour < 6.0 && cover < 0.01,
            "{path}: colour off by {colour:.2}, coverage in {cover:.4}"
        );
        // Cached: the same ETag, and 304 when the browser has it.
        let tag = header(&h, "etag").to_string();
        let (s2, h2, _) = fetch(&base, &path, None);
        assert_eq!((s2, header(&h2, "etag")), (200, tag.as_str()));
        let (s3, _, body3) = fetch(&base, &path, Some(&tag));
        assert!(s3 == 304 && body3.is_empty(), "{path}: {s3}");
    }
    let (s, h, _) = fetch(&base, &format!("/v1/map/tiles/native/{z}/0/0.png"), None);
    assert_eq!((s, header(&h, "content-type")), (200, "image/png"));
    for (path, status) in [
        (format!("/v1/map/tiles/native/{z}/7/7"), 404),
        (format!("/v1/map/tiles/native/{}/0/0", z + 9), 404),
        ("/v1/map/tiles/mercator/1/0/0".to_string(), 404),
        ("/v1/map/tiles/native/0/0/0.gif".to_string(), 400),
        ("/v1/map/tiles/native/0/0/x.png".to_string(), 400),
        ("/v1/map/tiles/native/-1/0/0".to_string(), 400),
        ("/v1/map/tiles/native/300/0/0".to_string(), 404),
    ] {
        let (s, v) = get(&base, &path);
        assert_eq!(s, status, "{path}: {v}");
        assert!(v["error"]["message"].as_str().unwrap().len() > 10);
    }

    // WebMercatorQuad: the tile under the map's centre, against gdalwarp to EPSG:3857.
    let (lon, lat) = ((b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0);
    let wz = info["tileMatrixSets"]["WebMercatorQuad"]["native_zoom"]
        .as_u64()
        .unwrap() as i32;
    let n = 2f64.powi(wz);
    let tx = ((lon + 180.0) / 360.0 * n).floor();
    let lat_r = lat.to_radians();
    let ty = ((1.0 - (lat_r.tan() + 1.0 / lat_r.cos()).ln() / std::f64::consts::PI) / 2.0 * n).floor();
    let (s, _, body) = fetch(
        &base,
        &format!("/v1/map/tiles/WebMercatorQuad/{wz}/{tx}/{ty}.png"),
        None,
    );
    assert_eq!(s, 200);
    let half = 20_037_508.342_789_244;
    let side = 2.0 * half / n;
    let want = gdalwarp_rgba(
        &cog,
        3857,
        (-half + tx * side, half - ty * side, side),
        &tmp.path().join("wm.tif"),
    );
    let (colour, cover) = compare(&image::load_from_memory(&body).unwrap().to_rgba8(), &want);
    assert!(
        colour < 6.0 && cover < 0.01,
        "WebMercatorQuad: colour off by {colour:.2}, coverage in {cover:.4}"
    );
    let (s, tj) = get(&base, "/v1/map/WebMercatorQuad/tilejson.json");
    assert_eq!(s, 200);
    assert!(tj["tiles"][0]
        .as_str()
        .unwrap()
        .starts_with(&format!("{base}/v1/map/tiles/WebMercatorQuad/")));
    let (_, tms) = get(&base, "/v1/map/tileMatrixSets/WebMercatorQuad");
    assert_eq!(tms["tileMatrices"][0]["pointOfOrigin"][0].as_f64(), Some(-half));

    // Coverage: every tile of every level, at its centre.
    let (s, cov) = get(&base, "/v1/map/coverage");
    assert_eq!(s, 200);
    let levels = cov["levels"].as_array().unwrap();
    assert_eq!(levels.len(), manifest.levels.len());
    for (l, m) in levels.iter().zip(&manifest.levels) {
        assert_eq!(l["tiles"].as_u64(), Some(m.tiles as u64));
        assert_eq!(l["centres"].as_array().unwrap().len(), m.tiles);
    }

    // The page and its assets: content types with charset, nosniff and the policy on every response,
    // vendored files cached for a year and byte-identical to the npm package's.
    let (s, h, html) = fetch(&base, "/", None);
    assert_eq!((s, header(&h, "content-type")), (200, "text/html; charset=utf-8"));
    assert!(String::from_utf8(html)
        .unwrap()
        .contains("/ui/vendor/leaflet-1.9.4/leaflet.js"));
    for path in ["/", "/v1/info", "/v1/map/coverage", "/ui/nothing-here"] {
        let (_, h, _) = fetch(&base, path, None);
        assert_eq!(header(&h, "x-content-type-options"), "nosniff", "{path}");
        assert!(
            header(&h, "content-security-policy").starts_with("default-src 'self'"),
            "{path}"
        );
    }
    let vendor: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("src/serve/ui/vendor/leaflet-1.9.4/VENDOR.json"),
        )
        .unwrap(),
    )
    .unwrap();
    let (s, h, js) = fetch(&base, "/ui/vendor/leaflet-1.9.4/leaflet.js", None);
    assert_eq!((s, header(&h, "content-type")), (200, "text/javascript; charset=utf-8"));
    assert!(header(&h, "cache-control").contains("immutable"));
    assert_eq!(
        hevpr::checksum::sha256_hex(&js),
        vendor["sha256"]["leaflet.js"].as_str().unwrap()
    );
    // Gzipped ahead for browsers that take it: the same bytes once gunzipped (by the gzip program).
    let mut res = agent()
        .get(format!("{base}/ui/vendor/leaflet-1.9.4/leaflet.js"))
        .header("Accept-Encoding", "gzip, deflate")
        .call()
        .unwrap();
    assert_eq!(header(res.headers(), "content-encoding"), "gzip");
    assert_eq!(header(res.headers(), "vary"), "accept-encoding");
    let gz = tmp.path().join("leaflet.js.gz");
    std::fs::write(&gz, res.body_mut().with_config().limit(1 << 20).read_to_vec().unwrap()).unwrap();
    let plain = Command::new("gzip").arg("-dc").arg(&gz).output().unwrap().stdout;
    assert_eq!(plain, js);
    let (s, h, text) = fetch(&base, "/ui/licenses.txt", None);
    assert_eq!((s, header(&h, "content-type")), (200, "text/plain; charset=utf-8"));
    assert!(String::from_utf8(text).unwrap().contains("BSD 2-Clause License"));
    let (s, h, _) = fetch(&base, "/favicon.ico", None);
    assert_eq!((s, header(&h, "content-type")), (200, "image/svg+xml"));
    let (_, h, _) = fetch(&base, "/ui/app.js", None);
    assert_eq!(header(&h, "cache-control"), "no-cache");
    let (s, _, _) = fetch(&base, "/ui/app.js", Some(header(&h, "etag")));
    assert_eq!(s, 304);
    let (s, _, _) = fetch(&base, "/ui/../Cargo.toml", None);
    assert_eq!(s, 404);

    // A locate answer against a true position given with the request: each hit's distance from it.
    let photos = tmp.path().join("photos");
    let recipe = tmp.path().join("sample.toml");
    hevpr_ok(&[
        "synth-queries",
        recipe.to_str().unwrap(),
        "--heights",
        "550",
        "--count",
        "1",
        "--out",
        photos.to_str().unwrap(),
    ]);
    let body = std::fs::read(photos.join("q0000.jpg")).unwrap();
    let (tx, ty) = (g.min_x_m + 1000.0, g.max_y_m - 1000.0);
    let (s, v) = post(&base, &format!("?top=3&refine=0&truth_x={tx}&truth_y={ty}"), &body);
    assert_eq!(s, 200, "{v}");
    let t = &v["truth"];
    assert!(t["source"].as_str().unwrap().contains("truth_x"), "{t}");
    let dist = |x: f64, y: f64| (x - tx).hypot(y - ty);
    let pos = &v["position"];
    let err = dist(pos["x_m"].as_f64().unwrap(), pos["y_m"].as_f64().unwrap());
    assert!((t["error_m"].as_f64().unwrap() - err).abs() < 1e-6);
    for (h, e) in v["hits"]
        .as_array()
        .unwrap()
        .iter()
        .zip(t["hit_errors_m"].as_array().unwrap())
    {
        let d = dist(h["x"].as_f64().unwrap(), h["y"].as_f64().unwrap());
        assert!((e.as_f64().unwrap() - d).abs() < 1e-6);
    }
    // Without one, the photo's own GPS is the truth.
    let (_, v) = post(&base, "?top=3&refine=0", &body);
    assert!(v["truth"]["source"].as_str().unwrap().contains("GPS"), "{}", v["truth"]);
    for (query, field) in [
        ("?truth_x=1", "truth_x and truth_y"),
        ("?truth_lon=10&truth_lat=95", "truth_lat"),
        ("?truth_x=1&truth_y=2&truth_lon=3&truth_lat=4", "one pair"),
        ("?heading=sideways", "heading"),
    ] {
        let (s, v) = post(&base, query, &body);
        assert_eq!(s, 400, "{query}: {v}");
        assert!(v["error"]["message"].as_str().unwrap().contains(field), "{query}: {v}");
    }
    let (s, v) = post(&base, "?heading=unknown&rotations=2&refine=0", &body);
    assert_eq!(s, 200, "{v}");
    assert_eq!(
        v["searched_heading"]["source"], "estimated",
        "the metadata's heading is left out"
    );
    let (status, err) = server.stop();
    assert!(status.success(), "{err}");
}

#[test]
fn a_database_without_a_map_renders_from_its_imagery_while_it_is_there() {
    let tmp = tempfile::tempdir().unwrap();
    let image = tmp.path().join("haiti.tif");
    std::fs::copy(sample("haiti_rgbn_5m.tif"), &image).unwrap();
    let (w, db) = database(tmp.path(), |t| {
        let t: Vec<String> = t
            .lines()
            .map(
                |l| match l.starts_with("path = ") && l.ends_with("haiti_rgbn_5m.tif\"") {
                    true => format!("path = {:?}", image.display().to_string()),
                    false => l.to_string(),
                },
            )
            .collect();
        format!("{}\n[refine]\nmap = false\n", t.join("\n"))
    });
    assert!(std::fs::read_to_string(tmp.path().join("sample.toml"))
        .unwrap()
        .contains(&*image.to_string_lossy()));
    assert!(hevpr::database::Manifest::load(&db).unwrap().map.is_none());
    let server = Server::start(&db, &w, &[]);
    let (s, info) = get(&server.base, "/v1/map/info");
    assert_eq!(s, 200, "{info}");
    assert!(info["from"].as_str().unwrap().contains("recipe's imagery"), "{info}");
    let z = info["tileMatrixSets"]["native"]["native_zoom"].as_u64().unwrap();
    let (s, h, body) = fetch(&server.base, &format!("/v1/map/tiles/native/{z}/0/0"), None);
    assert_eq!((s, header(&h, "content-type")), (200, "image/jpeg"));
    let tile = image::load_from_memory(&body).unwrap().to_rgb8();
    assert!(tile.pixels().any(|p| p[0] > 40), "the tile shows the imagery");
    server.stop();

    // The imagery gone: the map endpoints say why, the page's other data still answers.
    std::fs::remove_file(&image).unwrap();
    let server = Server::start(&db, &w, &[]);
    let (s, v) = get(&server.base, "/v1/map/info");
    assert_eq!(s, 404, "{v}");
    let message = v["error"]["message"].as_str().unwrap();
    assert!(message.contains("no map") && message.contains("haiti.tif"), "{message}");
    let (s, _) = get(&server.base, "/v1/map/tiles/native/0/0/0");
    assert_eq!(s, 404);
    let (s, _) = get(&server.base, "/v1/map/coverage");
    assert_eq!(s, 200);
    server.stop();
}
