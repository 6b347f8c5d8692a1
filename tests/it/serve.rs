//! `hevpr serve` as a real process on a random loopback port: every endpoint, the limits, concurrent
//! requests, a snapshot switch under load and a graceful SIGTERM. No answer may be a panic.

use crate::common::*;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Place descriptor bytes of every level (f16).
fn full_bytes(m: &hevpr::database::Manifest) -> u64 {
    m.levels.iter().map(|l| l.tiles as u64).sum::<u64>() * m.encoder.place_dims as u64 * 2
}

/// The CRC-32 of a PNG chunk's type and data.
fn png_crc(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xedb8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

fn png_bytes(img: &image::DynamicImage) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// A small f16 database of the sample's 400-600 m levels with the tiny encoder, and tile images of it.
fn database(dir: &Path, max_height: &str) -> (PathBuf, PathBuf, PathBuf, Vec<hevpr::tiles::TileRecord>) {
    let w = tiny_weights(dir);
    let r = sample_recipe(
        dir,
        &w,
        &[
            ("min_height_m = 100", "min_height_m = 400"),
            ("max_height_m = 600", max_height),
            ("samples_per_level = 20", "samples_per_level = 3"),
        ],
    );
    let (db, tiles, index) = build_and_cut(dir, &r);
    (w, db, tiles, index)
}

#[test]
fn endpoints_limits_and_concurrency() {
    let tmp = tempfile::tempdir().unwrap();
    let (w, db, tiles, index) = database(tmp.path(), "max_height_m = 600");
    let server = Server::start(&db, &w, &["--max-body", "1MiB", "--max-pixels", "20000000"]);
    let base = server.base.clone();

    let (s, v) = get(&base, "/v1/health");
    assert_eq!((s, v["status"].as_str()), (200, Some("ok")));
    let (s, info) = get(&base, "/v1/info");
    assert_eq!(s, 200);
    let manifest = hevpr::database::Manifest::load(&db).unwrap();
    assert_eq!(info["levels"].as_array().unwrap().len(), manifest.levels.len());
    assert_eq!(
        info["encoder"]["weights_sha256"],
        manifest.encoder.weights_sha256.as_str()
    );
    assert_eq!(info["limits"]["max_body_bytes"], 1 << 20);

    // Tiles as query photos come back first, in two-stage and full search.
    let picks: Vec<&hevpr::tiles::TileRecord> = [0, index.len() / 2, index.len() - 1]
        .iter()
        .map(|&i| &index[i])
        .collect();
    let mut searched_two_stage = 0;
    for pick in &picks {
        let body = std::fs::read(tiles.join(&pick.path)).unwrap();
        let (s, v) = post(&base, "?full=true&top=3&rotations=1", &body);
        assert_eq!(s, 200, "{v}");
        assert_eq!(v["hits"][0]["tile_id"], pick.tile_id.as_str());
        assert_eq!(v["hits"].as_array().unwrap().len(), 3);
        assert_eq!(v["levels_searched"].as_array().unwrap().len(), manifest.levels.len());
        let h = &v["hits"][0];
        let side = h["footprint"]["side_m"].as_f64().unwrap();
        assert_eq!(h["footprint"]["epsg"], manifest.epsg);
        assert!(
            (h["footprint"]["bbox"][2].as_f64().unwrap() - h["footprint"]["bbox"][0].as_f64().unwrap() - side).abs()
                < 1e-6
        );
        for stage in ["encode", "height", "place", "decode", "queue", "total"] {
            assert!(v["time_ms"][stage].as_f64().unwrap() >= 0.0, "{stage}");
        }
        let (s, two) = post(
            &base,
            &format!("?heights_top={}&rotations=1", manifest.levels.len() * 3),
            &body,
        );
        assert_eq!(s, 200);
        assert_eq!(
            two["hits"][0]["tile_id"],
            pick.tile_id.as_str(),
            "K covering every level"
        );
        let (_, one) = post(&base, "?heights_top=1&rotations=1", &body);
        searched_two_stage += two["bytes_searched"].as_u64().unwrap() + one["bytes_searched"].as_u64().unwrap();
        assert_eq!(v["bytes_searched"].as_u64().unwrap(), full_bytes(&manifest));
        assert_eq!(one["levels_searched"].as_array().unwrap().len(), 1);
        assert!(one["bytes_searched"].as_u64().unwrap() < v["bytes_searched"].as_u64().unwrap());
    }

    // Refusals, each a JSON error with a fitting status.
    let tile = std::fs::read(tiles.join(&picks[0].path)).unwrap();
    let err = |s: u16, v: &serde_json::Value, want: u16, says: &str| {
        assert_eq!(s, want, "{v}");
        assert_eq!(v["error"]["status"], want);
        let msg = v["error"]["message"].as_str().unwrap();
        assert!(msg.contains(says), "{msg:?} should say {says:?}");
    };
    // The server answers 413 as soon as the length is known and closes; a client still sending may see
    // the connection close before it reads that answer, so a transport error is accepted here and the
    // 413 is checked in /metrics below.
    match agent().post(format!("{base}/v1/locate")).send(&vec![7u8; 2 << 20][..]) {
        Ok(res) => {
            let (s, v) = json(Ok(res));
            err(s, &v, 413, "size limit");
        }
        Err(e) => eprintln!("oversized body: the connection closed first ({e})"),
    }
    let (s, v) = post(&base, "", b"these bytes are not an image at all");
    err(s, &v, 415, "not a JPEG, PNG or TIFF");
    let (s, v) = post(&base, "", &tile[..tile.len() / 2]);
    err(s, &v, 400, "cannot decode");
    let (s, v) = post(&base, "", b"");
    err(s, &v, 400, "empty");
    let (s, v) = post(&base, "?top=0", &tile);
    err(s, &v, 400, "top: 0");
    let (s, v) = post(&base, "?top=lots", &tile);
    err(s, &v, 400, "query string");
    let (s, v) = post(&base, "?bogus=1", &tile);
    err(s, &v, 400, "query string");
    let (s, v) = get(&base, "/v2/nothing");
    err(s, &v, 404, "no such endpoint");
    // A decompression bomb: 25 megapixels of zeros deflate to a few tens of kilobytes.
    let bomb = png_bytes(&image::DynamicImage::ImageLuma8(image::GrayImage::new(5000, 5000)));
    assert!(bomb.len() < 1 << 20, "{} bytes", bomb.len());
    let (s, v) = post(&base, "", &bomb);
    err(s, &v, 413, "5000 x 5000 = 25000000 pixels is over the limit");
    // A header that claims 10^10 pixels, with four bytes of data behind it.
    let mut liar = bomb[..33].to_vec();
    liar[16..24].copy_from_slice(&[0, 1, 0x86, 0xa0, 0, 1, 0x86, 0xa0]);
    let crc = png_crc(&liar[12..29]);
    liar[29..33].copy_from_slice(&crc.to_be_bytes());
    let idat = [b'I', b'D', b'A', b'T', 0x78, 0x9c, 0, 0];
    liar.extend_from_slice(&4u32.to_be_bytes());
    liar.extend_from_slice(&idat);
    liar.extend_from_slice(&png_crc(&idat).to_be_bytes());
    let (s, v) = post(&base, "", &liar);
    err(s, &v, 413, "100000 x 100000 = 10000000000 pixels is over the limit");

    // 32 concurrent requests, each for a different tile, all answered correctly.
    let searched_before: u64 = picks.len() as u64 * full_bytes(&manifest) + searched_two_stage;
    let t = Instant::now();
    let handles: Vec<_> = (0..32)
        .map(|k| {
            let pick = index[k * (index.len() - 1) / 31].clone();
            let (base, body) = (base.clone(), std::fs::read(tiles.join(&pick.path)).unwrap());
            std::thread::spawn(move || (pick.tile_id, post(&base, "?full=true&rotations=1", &body)))
        })
        .collect();
    for h in handles {
        let (id, (s, v)) = h.join().unwrap();
        assert_eq!(s, 200, "{v}");
        assert_eq!(v["hits"][0]["tile_id"], id.as_str());
        assert_eq!(v["bytes_searched"].as_u64().unwrap(), full_bytes(&manifest));
    }
    eprintln!("32 concurrent lookups in {:.2} s", t.elapsed().as_secs_f64());

    let metrics = get_text(&base, "/metrics");
    let value = |prefix: &str| -> f64 {
        metrics
            .lines()
            .find(|l| l.starts_with(prefix))
            .unwrap_or_else(|| panic!("no {prefix} in\n{metrics}"))
            .rsplit(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    assert!(value("hevpr_http_requests_total{endpoint=\"/v1/locate\",status=\"200\"}") >= 41.0);
    assert_eq!(
        value("hevpr_http_requests_total{endpoint=\"/v1/locate\",status=\"413\"}"),
        3.0
    );
    assert_eq!(
        value("hevpr_http_requests_total{endpoint=\"/v1/locate\",status=\"400\"}"),
        5.0
    );
    assert_eq!(
        value("hevpr_http_requests_total{endpoint=\"other\",status=\"404\"}"),
        1.0
    );
    assert!(value("hevpr_locate_stage_seconds_count{stage=\"encode\"}") >= 41.0);
    assert!(value("hevpr_locate_stage_seconds_count{stage=\"place\"}") >= 41.0);
    assert!(value("hevpr_encoder_batch_size_sum") >= 41.0);
    let full = full_bytes(&manifest) as f64;
    assert_eq!(value("hevpr_cache_resident_bytes"), full);
    assert_eq!(value("hevpr_bytes_loaded_total"), full);
    assert_eq!(
        value("hevpr_bytes_searched_total"),
        (searched_before + 32 * full_bytes(&manifest)) as f64
    );
    assert!(metrics.trim_end().ends_with("# EOF"));

    let (status, _) = server.stop();
    assert!(status.success(), "{status}");
}

#[test]
fn switches_snapshot_under_load_and_stops_gracefully() {
    let tmp = tempfile::tempdir().unwrap();
    let (w, db, tiles, index) = database(tmp.path(), "max_height_m = 600");
    let before = hevpr::database::Manifest::load(&db).unwrap();
    let server = Server::start(&db, &w, &[]);
    let base = server.base.clone();
    let body = std::fs::read(tiles.join(&index[0].path)).unwrap();
    let want = index[0].tile_id.clone();

    // A steady stream of lookups while the database is rebuilt with one level fewer.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stream = {
        let (base, body, stop) = (base.clone(), body.clone(), stop.clone());
        std::thread::spawn(move || {
            let mut seen = Vec::new();
            while !stop.load(std::sync::atomic::Ordering::SeqCst) {
                // Unrefined: each lookup stays well under the 300 ms the switch is given.
                let (s, v) = post(&base, "?full=true&refine=0", &body);
                assert_eq!(s, 200, "{v}");
                seen.push((
                    v["levels_searched"].as_array().unwrap().len(),
                    v["hits"][0]["tile_id"].clone(),
                ));
            }
            seen
        })
    };
    let r2 = sample_recipe(
        tmp.path(),
        &w,
        &[
            ("min_height_m = 100", "min_height_m = 400"),
            ("max_height_m = 600", "max_height_m = 550"),
            ("samples_per_level = 20", "samples_per_level = 3"),
        ],
    );
    hevpr_ok(&[
        "build",
        r2.to_str().unwrap(),
        "--out",
        db.to_str().unwrap(),
        "--force",
        "-q",
    ]);
    let after = hevpr::database::Manifest::load(&db).unwrap();
    assert_eq!(after.levels.len() + 1, before.levels.len());
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let (_, info) = get(&base, "/v1/info");
        if info["levels"].as_array().unwrap().len() == after.levels.len() {
            break;
        }
        assert!(Instant::now() < deadline, "the server did not switch: {info}");
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(300));
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    let seen = stream.join().unwrap();
    assert!(seen.iter().all(|(_, id)| *id == want.as_str()), "{seen:?}");
    // Every answer searched one snapshot's levels whole: the old count or the new.
    assert!(
        seen.iter()
            .all(|(n, _)| *n == before.levels.len() || *n == after.levels.len()),
        "{seen:?}"
    );
    assert_eq!(seen.last().unwrap().0, after.levels.len());

    // SIGTERM while lookups of a large photo run: they finish, then the server exits cleanly.
    let big = png_bytes(&image::DynamicImage::ImageRgb8(image::RgbImage::from_fn(
        3000,
        3000,
        |x, y| image::Rgb([(x % 251) as u8, (y % 241) as u8, ((x + y) % 239) as u8]),
    )));
    let t = Instant::now();
    let running: Vec<_> = (0..8)
        .map(|_| {
            let (base, big) = (base.clone(), big.clone());
            std::thread::spawn(move || (post(&base, "", &big).0, t.elapsed()))
        })
        .collect();
    std::thread::sleep(Duration::from_millis(150));
    let signalled = t.elapsed();
    let (status, err) = server.stop();
    let mut after_signal = 0;
    for h in running {
        let (s, done) = h.join().unwrap();
        assert_eq!(s, 200);
        after_signal += (done > signalled) as usize;
    }
    assert!(after_signal > 0, "no lookup was still running at SIGTERM");
    assert!(status.success(), "{status}: {err}");
    assert!(err.contains("shutting down"), "{err}");
    assert!(
        ureq::get(format!("{base}/v1/health")).call().is_err(),
        "still listening after SIGTERM"
    );
}

/// One request through the router as a tower service: no socket.
fn call(app: &axum::Router, req: axum::http::Request<axum::body::Body>) -> (u16, serde_json::Value) {
    use tower::ServiceExt;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let res = app.clone().oneshot(req).await.unwrap();
        let status = res.status().as_u16();
        let body = axum::body::to_bytes(res.into_body(), 1 << 20).await.unwrap();
        (status, serde_json::from_slice(&body).unwrap())
    })
}

#[test]
fn the_router_answers_without_a_socket() {
    let tmp = tempfile::tempdir().unwrap();
    let (w, db, tiles, index) = database(tmp.path(), "max_height_m = 500");
    let locator = hevpr::search::Locator::open(&db, Some(&w), 1 << 30, hevpr::encoder::Precision::F32).unwrap();
    let opts = hevpr::serve::ServeOptions::default();
    let server = hevpr::serve::start(locator, &opts).unwrap();
    let app = hevpr::serve::app(server.state.clone());
    let get = |uri: &str| axum::http::Request::get(uri).body(axum::body::Body::empty()).unwrap();
    let (s, v) = call(&app, get("/v1/health"));
    assert_eq!((s, v["status"].as_str()), (200, Some("ok")), "{v}");
    // A tile of the database, looked up as a photo, comes back first, in the answer's full shape.
    let tile = &index[index.len() / 2];
    let body = std::fs::read(tiles.join(&tile.path)).unwrap();
    let post = axum::http::Request::post("/v1/locate?top=3&rotations=1")
        .body(axum::body::Body::from(body))
        .unwrap();
    let (s, v) = call(&app, post);
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["hits"][0]["tile_id"].as_str(), Some(tile.tile_id.as_str()), "{v}");
    for key in ["decode", "queue", "encode", "height", "place", "total"] {
        assert!(v["time_ms"][key].as_f64().is_some(), "time_ms.{key}: {v}");
    }
    assert!(v["snapshot"].as_u64().is_some() && v["epsg"].as_u64() == Some(32618) && v["batch"].as_u64() == Some(1));
    let (s, v) = call(&app, get("/v1/nowhere"));
    assert_eq!((s, v["error"]["status"].as_u64()), (404, Some(404)), "{v}");
    drop(app);
    drop(server.state);
    server.worker.join().unwrap();
}
