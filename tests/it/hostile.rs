//! Hostile and careless input, next to the refusal tests of tests/build.rs: every case is a clear error
//! naming what is wrong (exit 2, no panic) or a documented partial result, and leaves nothing
//! half-written.

use crate::common::*;
use gdal::raster::Buffer;
use gdal::{Dataset, DriverManager};
use hevpr::database::{Manifest, ShardKind};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// A small database of the tiny encoder over the sample's 500-600 m levels: (db, recipe, weights).
fn tiny_db(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let w = tiny_weights(dir);
    let (db, r) = upper_levels_db(dir, &w);
    (db, r, w)
}

/// The recipe with its imagery path replaced by `raster`.
fn point_at(recipe: &Path, raster: &Path) {
    let text: String = std::fs::read_to_string(recipe)
        .unwrap()
        .lines()
        .map(|l| {
            if l.starts_with("path = ") && l.contains("haiti_rgbn_5m.tif") {
                format!("path = \"{}\"\n", raster.display())
            } else {
                format!("{l}\n")
            }
        })
        .collect();
    std::fs::write(recipe, text).unwrap();
}

/// The sample raster's georeferencing over all-zero pixels declared nodata.
fn all_nodata(path: &Path) {
    let src = Dataset::open(sample("haiti_rgbn_5m.tif")).unwrap();
    let (w, h) = src.raster_size();
    let drv = DriverManager::get_driver_by_name("GTiff").unwrap();
    let mut ds = drv.create_with_band_type::<u8, _>(path, w, h, 3).unwrap();
    ds.set_geo_transform(&src.geo_transform().unwrap()).unwrap();
    ds.set_projection(&src.projection()).unwrap();
    for b in 1..=3 {
        let mut band = ds.rasterband(b).unwrap();
        band.set_no_data_value(Some(0.0)).unwrap();
        let mut buf = Buffer::new((w, h), vec![0u8; w * h]);
        band.write((0, 0), (w, h), &mut buf).unwrap();
    }
}

/// A VRT of `size` x `size` pixels of `data_type` over the sample's bands, in `srs` at the north-up
/// geotransform `[west, pixel width, north, pixel height]`.
fn sample_vrt(path: &Path, size: usize, data_type: &str, srs: &str, [x, dx, y, dy]: [f64; 4]) {
    let band = |b: u32| {
        format!(
            r#"<VRTRasterBand dataType="{data_type}" band="{b}"><SimpleSource><SourceFilename relativeToVRT="0">{}</SourceFilename><SourceBand>{b}</SourceBand></SimpleSource></VRTRasterBand>"#,
            sample("haiti_rgbn_5m.tif").display()
        )
    };
    std::fs::write(
        path,
        format!(
            r#"<VRTDataset rasterXSize="{size}" rasterYSize="{size}"><SRS>{srs}</SRS><GeoTransform>{x}, {dx}, 0, {y}, 0, {dy}</GeoTransform>{}{}{}</VRTDataset>"#,
            band(1),
            band(2),
            band(3)
        ),
    )
    .unwrap();
}

/// A tile image of the sample's 525 m level, for queries, and its centre (lon, lat).
fn a_tile_at(dir: &Path, r: &Path) -> (PathBuf, f64, f64) {
    let tiles = dir.join("tiles");
    hevpr_ok(&[
        "tiles",
        r.to_str().unwrap(),
        "--out",
        tiles.to_str().unwrap(),
        "-q",
        "--levels",
        "525",
    ]);
    let index = hevpr::tiles::read_tile_index(&tiles.join(hevpr::tiles::TILE_INDEX_FILE))
        .unwrap()
        .0;
    (tiles.join(&index[0].path), index[0].lon.0, index[0].lat.0)
}

fn a_tile(dir: &Path, r: &Path) -> PathBuf {
    a_tile_at(dir, r).0
}

#[test]
fn an_all_nodata_raster_publishes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let w = tiny_weights(d);
    let blank = d.join("blank.tif");
    all_nodata(&blank);
    let r = sample_recipe(d, &w, &[("min_height_m = 100", "min_height_m = 500")]);
    point_at(&r, &blank);
    let db = d.join("empty-db");
    let err = hevpr_err(&["build", r.to_str().unwrap(), "--out", db.to_str().unwrap(), "-q"]);
    assert!(
        err.contains("no tile of any level has at least 0.9 valid pixels"),
        "{err}"
    );
    assert!(err.contains("nothing was published"), "{err}");
    assert!(!db.exists(), "a refused first build leaves no folder");
}

#[test]
fn an_empty_database_answers_with_no_hits() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let (db, r, w) = tiny_db(d);
    let img = a_tile(d, &r);
    // What an older hevpr published for an all-nodata raster: levels without tiles, an empty height shard.
    let mut m = Manifest::load(&db).unwrap();
    let h = m.height_shard().unwrap().clone();
    let kv = hevpr::shards::shard_metadata(
        "height",
        &serde_json::to_string(&hevpr::encoder::Encoder::load(&w).unwrap().identity).unwrap(),
        m.epsg,
        m.encoder.height_dims,
    );
    let info = hevpr::shards::write_height_shard(
        &db.join("height"),
        "empty",
        &[],
        &[],
        m.encoder.height_dims,
        m.encoder.dtype,
        kv,
    )
    .unwrap();
    m.shards = vec![hevpr::database::ShardEntry {
        path: format!("height/{}", info.path),
        rows: 0,
        bytes: info.bytes,
        sha256: info.sha256,
        ..h
    }];
    for l in &mut m.levels {
        l.tiles = 0;
    }
    m.store(&db).unwrap();
    let out = hevpr_ok(&["query", db.to_str().unwrap(), img.to_str().unwrap(), "--json"]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["answers"][0]["hits"].as_array().unwrap().len(), 0, "{v}");
    assert_eq!(v["answers"][0]["levels_searched"].as_array().unwrap().len(), 0, "{v}");
    let out = hevpr_ok(&["query", db.to_str().unwrap(), img.to_str().unwrap(), "--full", "--json"]);
    assert!(out.contains("\"hits\": []"), "{out}");
    let csv = write_recipe(
        d,
        "q.csv",
        &format!("image,lat,lon,height_m\n{},18.5,-72.3,525\n", img.display()),
    );
    let err = hevpr_err(&[
        "eval",
        db.to_str().unwrap(),
        csv.to_str().unwrap(),
        "--out",
        d.join("rep").to_str().unwrap(),
        "-q",
    ]);
    assert!(err.contains("holds no tiles"), "{err}");
    assert!(!d.join("rep").exists() && !d.join(".rep.partial").exists());
}

#[test]
fn damaged_databases_are_refused_on_open() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let (db, r, _) = tiny_db(d);
    let img = a_tile(d, &r);
    let (dbs, imgs) = (db.to_str().unwrap(), img.to_str().unwrap());
    let good = std::fs::read_to_string(db.join("manifest.json")).unwrap();
    let m = Manifest::load(&db).unwrap();

    // place_dims that disagree with the shards and the encoder.
    let dims = m.encoder.place_dims;
    std::fs::write(
        db.join("manifest.json"),
        good.replace(
            &format!("\"place_dims\": {dims}"),
            &format!("\"place_dims\": {}", dims - 1),
        ),
    )
    .unwrap();
    let err = hevpr_err(&["query", dbs, imgs]);
    assert!(
        err.contains(&format!("holds ({}, {})-D", m.encoder.height_dims, dims - 1)),
        "{err}"
    );
    assert!(err.contains("--weights"), "the CLI names the flag: {err}");
    std::fs::write(
        db.join("manifest.json"),
        good.replace("\"place_dims\": ", "\"place_dims\": 0, \"x\": "),
    )
    .unwrap();
    assert!(hevpr_err(&["info", dbs]).contains("not a valid manifest"));
    // Heights, footprints and the camera that lookups and evaluations would report as they are.
    let value: serde_json::Value = serde_json::from_str(&good).unwrap();
    let last = m.levels.len() - 1;
    for (edit, to, says) in [
        ("/levels/1/centre_m", 1000.0, "levels[1]: centre_m 1000 lies outside"),
        ("/levels/0/min_m", 1000.0, "levels[0]: min_m 1000 and max_m"),
        ("/levels/1/footprint_m", -1.0, "levels[1]: footprint_m is -1"),
        ("/levels/1/footprint_m", 1e300, "levels[1]: footprint_m is 1000000000"),
        (&format!("/levels/{last}/max_m"), 1e300, "max_m 1000000000"),
        ("/area_bounds_m/2", 1e300, "area_bounds_m [7"),
        ("/camera/focal_px", -1.0, "camera.focal_px is -1"),
    ] {
        let mut m = value.clone();
        *m.pointer_mut(edit).unwrap() = to.into();
        std::fs::write(db.join("manifest.json"), m.to_string()).unwrap();
        for args in [&["info", dbs][..], &["query", dbs, imgs]] {
            let err = hevpr_err(args);
            assert!(err.contains("manifest.json") && err.contains(says), "{edit}: {err}");
        }
    }
    std::fs::write(db.join("manifest.json"), &good).unwrap();

    // One level's shard copied over another's: served without complaint before, refused now.
    let place: Vec<_> = m.shards.iter().filter(|s| s.kind == ShardKind::Place).collect();
    let (a, b) = (place.first().unwrap(), place.last().unwrap());
    assert_ne!(a.level, b.level);
    let saved = std::fs::read(db.join(&b.path)).unwrap();
    std::fs::copy(db.join(&a.path), db.join(&b.path)).unwrap();
    let err = hevpr_err(&["query", dbs, imgs, "--full", "--top", "1000"]);
    assert!(
        err.contains(&b.path) && err.contains("the database is damaged"),
        "{err}"
    );
    std::fs::write(db.join(&b.path), saved).unwrap();

    // A shard of another encoder with the same sizes is refused by its provenance.
    let other_dir = d.join("other").tap_mkdir();
    let other = tiny_weights_seeded(&other_dir, 1);
    let (db2, _) = upper_levels_db(&other_dir, &other);
    let m2 = Manifest::load(&db2).unwrap();
    let a2 = m2.place_shards(a.level.unwrap()).next().unwrap();
    assert_eq!(a2.rows, a.rows);
    std::fs::copy(db2.join(&a2.path), db.join(&a.path)).unwrap();
    let err = hevpr_err(&["query", dbs, imgs, "--full"]);
    assert!(err.contains(&a.path) && err.contains("was written by encoder"), "{err}");
    assert!(hevpr_err(&["info", dbs, "--verify"]).contains(&a.path));
}

/// Makes the folder and returns it.
trait TapMkdir {
    fn tap_mkdir(self) -> PathBuf;
}

impl TapMkdir for PathBuf {
    fn tap_mkdir(self) -> PathBuf {
        std::fs::create_dir_all(&self).unwrap();
        self
    }
}

#[test]
fn recipe_sizes_are_checked_before_anything_is_allocated() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let w = tiny_weights(d);
    let levels = sample_recipe(
        d,
        &w,
        &[
            ("max_height_m = 600", "max_height_m = 1000100"),
            ("interval_m = 50", "interval_m = 0.05"),
        ],
    );
    let err = hevpr_err(&["plan", levels.to_str().unwrap()]);
    assert!(
        err.contains("levels.interval_m") && err.contains("more than the 1000"),
        "{err}"
    );

    let stride = sample_recipe(d, &w, &[("stride_fraction = 1.0", "stride_m = 0.001")]);
    for cmd in ["plan", "build"] {
        let t = std::time::Instant::now();
        let err = hevpr_err(
            &[cmd, stride.to_str().unwrap(), "--out", d.join("x").to_str().unwrap()]
                [..if cmd == "plan" { 2 } else { 4 }],
        );
        assert!(err.contains("over the limit of 1000000 per level"), "{err}");
        assert!(err.contains("--max-tiles N raises the limit"), "{err}");
        assert!(t.elapsed().as_secs() < 30, "refused before planning");
    }
    assert!(!d.join("x").exists());
    // The limit is the user's to raise.
    let coarse = sample_recipe(d, &w, &[("stride_fraction = 1.0", "stride_m = 20")]);
    let err = hevpr_err(&["plan", coarse.to_str().unwrap(), "--max-tiles", "10"]);
    assert!(err.contains("over the limit of 10 per level"), "{err}");
    hevpr_ok(&["plan", coarse.to_str().unwrap(), "--max-tiles", "100000"]);

    // A VRT that declares 10^6 x 10^6 pixels over the sample.
    let src = Dataset::open(sample("haiti_rgbn_5m.tif")).unwrap();
    let gt = src.geo_transform().unwrap();
    let vrt = d.join("huge.vrt");
    sample_vrt(&vrt, 1_000_000, "UInt16", "EPSG:32618", [gt[0], gt[1], gt[3], gt[5]]);
    let huge = sample_recipe(d, &w, &[]);
    point_at(&huge, &vrt);
    let t = std::time::Instant::now();
    let err = hevpr_err(&["plan", huge.to_str().unwrap()]);
    assert!(err.contains("over the limit of 1000000 per level"), "{err}");
    let err = hevpr_err(&[
        "build",
        huge.to_str().unwrap(),
        "--out",
        d.join("h").to_str().unwrap(),
        "-q",
    ]);
    assert!(err.contains("over the limit"), "{err}");
    assert!(t.elapsed().as_secs() < 30, "refused from metadata");
    // Over a small area of it the build goes through: the 16-bit percentile stretch reads a bounded
    // sample of the 10^12-pixel raster, never the raster.
    let (w, h) = src.raster_size();
    let bbox = [gt[0], gt[3] + gt[5] * h as f64, gt[0] + gt[1] * w as f64, gt[3]];
    let text = std::fs::read_to_string(&huge)
        .unwrap()
        .replace(
            "crs = \"auto\"",
            &format!(
                "crs = \"EPSG:32618\"\nbbox = [{}, {}, {}, {}]",
                bbox[0], bbox[1], bbox[2], bbox[3]
            ),
        )
        .replace("min_height_m = 100", "min_height_m = 500");
    std::fs::write(&huge, text).unwrap();
    let t = std::time::Instant::now();
    hevpr_ok(&[
        "build",
        huge.to_str().unwrap(),
        "--out",
        d.join("h").to_str().unwrap(),
        "-q",
    ]);
    assert!(t.elapsed().as_secs() < 120, "built in {:?}", t.elapsed());
}

/// Heights, fields of view and georeferencing that put tiles beyond the Earth: the polygon operations of
/// planning panicked on such coordinates.
#[test]
fn sizes_beyond_the_earth_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let w = tiny_weights(d);
    for (edits, says) in [
        (
            &[
                ("max_height_m = 600", "max_height_m = 1e200"),
                ("interval_m = 50", "interval_m = 1e199"),
            ][..],
            "levels.max_height_m: the levels reach 1",
        ),
        (
            &[("hfov_deg = 70", "focal_px = 0.001")],
            "camera.focal_px: tiles at 575 m would be 1725000000 m across",
        ),
    ] {
        let r = sample_recipe(d, &w, edits);
        let err = hevpr_err(&["plan", r.to_str().unwrap()]);
        assert!(err.contains("sample.toml") && err.contains(says), "{err}");
    }

    // Georeferencing that puts the sample's pixels 10^197 m across, 0 m across, or over the whole globe
    // in longitude and latitude, which folds over itself in any UTM zone, the planning CRS `auto` picks.
    for (name, srs, transform, crs, says) in [
        (
            "far.vrt",
            "EPSG:32618",
            [0.0, 1e197, 0.0, -1e197],
            "EPSG:32618",
            &["its footprint reaches 5.15e199 m in EPSG:32618"][..],
        ),
        (
            "point.vrt",
            "EPSG:32618",
            [792988.0, 0.0, 2050382.0, 0.0],
            "EPSG:32618",
            &["its pixels are 0 m across in EPSG:32618"],
        ),
        (
            "globe.vrt",
            "EPSG:4326",
            [-180.0, 360.0 / 515.0, 90.0, -180.0 / 515.0],
            "auto",
            &["its footprint in EPSG:326", "not a valid polygon"],
        ),
    ] {
        let vrt = d.join(name);
        sample_vrt(&vrt, 515, "Byte", srs, transform);
        let r = sample_recipe(d, &w, &[("crs = \"auto\"", &format!("crs = \"{crs}\""))]);
        point_at(&r, &vrt);
        let err = hevpr_err(&["plan", r.to_str().unwrap()]);
        assert!(err.contains(&format!("{name}: georeferencing: {}", says[0])), "{err}");
        assert!(says.iter().all(|s| err.contains(s)), "{err}");
    }
}

#[test]
fn weights_resolve_from_any_directory() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let (db, r, w) = tiny_db(d);
    let img = a_tile(d, &r);
    let elsewhere = d.join("elsewhere").tap_mkdir();
    let run = |envs: &[(&str, &Path)]| {
        let mut c = Command::new(bin());
        c.args(["query", db.to_str().unwrap(), img.to_str().unwrap(), "--json"])
            .current_dir(&elsewhere)
            .env_remove("HEVPR_DEFAULT_WEIGHTS")
            .env("HOME", &elsewhere)
            .env_remove("XDG_DATA_HOME");
        for (k, v) in envs {
            c.env(k, v);
        }
        c.output().unwrap()
    };
    // The manifest remembers the weights file.
    let m = Manifest::load(&db).unwrap();
    assert_eq!(
        m.weights_path.as_deref(),
        Some(std::fs::canonicalize(&w).unwrap().to_str().unwrap())
    );
    let out = run(&[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // Moved away: the error says where it looked and how to point at the file.
    let moved = d.join("moved.safetensors");
    std::fs::rename(&w, &moved).unwrap();
    let out = run(&[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("(recorded in its manifest, absent)") && err.contains("give it with --weights"),
        "{err}"
    );
    assert!(
        err.contains("hevpr/default.safetensors"),
        "the per-user folder is searched: {err}"
    );
    // $HEVPR_DEFAULT_WEIGHTS is honoured by lookups too, and the per-user data folder.
    assert!(run(&[("HEVPR_DEFAULT_WEIGHTS", &moved)]).status.success());
    let user = elsewhere.join(".local/share/hevpr").tap_mkdir();
    std::fs::copy(&moved, user.join("default.safetensors")).unwrap();
    assert!(run(&[]).status.success());
}

/// `weights` with its header's `config.<field>` (a dotted path) set to `value`, written to `out`.
fn with_config_field(weights: &Path, field: &str, value: serde_json::Value, out: &Path) {
    let bytes = std::fs::read(weights).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let mut json: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let text = json["__metadata__"]["hevpr"].as_str().unwrap();
    let mut header: serde_json::Value = serde_json::from_str(text).unwrap();
    let mut at = &mut header["config"];
    for key in field.split('.') {
        at = &mut at[key];
    }
    *at = value;
    json["__metadata__"]["hevpr"] = header.to_string().into();
    let mut head = json.to_string().into_bytes();
    head.resize(head.len().div_ceil(8) * 8, b' ');
    let mut file = (head.len() as u64).to_le_bytes().to_vec();
    file.extend(head);
    file.extend(&bytes[8 + n..]);
    std::fs::write(out, file).unwrap();
}

#[test]
fn weights_headers_that_make_no_network_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let w = tiny_weights(d);
    let img = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/encoder/preprocess_input.png");
    let bad = d.join("bad.safetensors");
    let (bads, imgs) = (bad.to_str().unwrap(), img.to_str().unwrap());
    // The unchanged header encodes; each change below once panicked, aborted on a huge allocation or
    // wrote NaN place descriptors (more clusters than tokens).
    with_config_field(&w, "heads", 4.into(), &bad);
    hevpr_ok(&["encode", "--weights", bads, imgs, "--json"]);
    for (field, value, says) in [
        ("heads", 0.into(), "`heads` is 0; it must be 1 to"),
        ("heads", 5.into(), "`heads` is 5, which does not divide `hidden` (48)"),
        ("depth", 0.into(), "`depth` is 0"),
        (
            "image_size",
            56.into(),
            "`salad.clusters` is 64, more than the 16 patch tokens",
        ),
        (
            "image_size",
            100.into(),
            "`image_size` is 100 px, not a multiple of `patch` (14 px)",
        ),
        ("image_size", 100_002.into(), "`image_size` is 100002; it must be 1 to"),
        ("image_size", 1_400.into(), "a 100-patch grid side"),
        ("salad.clusters", 65.into(), "`salad.clusters` is 65"),
        ("ln_eps", (-1.0).into(), "`ln_eps` is -1"),
        ("adapter_dilation", 0.into(), "`adapter_dilation` is 0"),
    ] {
        with_config_field(&w, field, value, &bad);
        for args in [
            &["encode", "--weights", bads, imgs, "--json"][..],
            &["weights", "inspect", bads],
        ] {
            let err = hevpr_err(args);
            assert!(
                err.contains("bad.safetensors: header `hevpr`: config field") && err.contains(says),
                "{field}: {err}"
            );
        }
    }
    // An import that would write such a header is refused, naming its flags.
    let out = d.join("odd.safetensors");
    let err = hevpr_err(&import_tiny(&["--image-size", "100", "--out", out.to_str().unwrap()]));
    assert!(
        err.contains("not a multiple of `patch`") && err.contains("--image-size"),
        "{err}"
    );
    assert!(!out.exists());
}

#[test]
fn a_closed_pipe_ends_quietly() {
    let tmp = tempfile::tempdir().unwrap();
    let (db, _, _) = tiny_db(tmp.path());
    let mut child = Command::new(bin())
        .args(["info", db.to_str().unwrap(), "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert_ne!(out.status.code(), Some(101), "no panic exit: {err}");
}

#[test]
fn one_bad_image_in_a_batch_is_reported_and_the_rest_go_on() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let (db, r, w) = tiny_db(d);
    let img = a_tile(d, &r);
    let bad = write_recipe(d, "bad.png", "not a picture");
    let (dbs, imgs, bads) = (db.to_str().unwrap(), img.to_str().unwrap(), bad.to_str().unwrap());

    let out = hevpr(&["query", dbs, imgs, bads, imgs, "--json"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains(&format!("hevpr: {bads}: not a readable image")), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["answers"].as_array().unwrap().len(), 2);
    assert_eq!(v["failed"][0]["image"], bads);
    let err = hevpr_err(&["query", dbs, imgs, bads, "--fail-fast"]);
    assert!(err.contains(bads), "{err}");

    let out = hevpr(&["encode", "--weights", w.to_str().unwrap(), bads, imgs, "--json"]);
    assert_eq!(out.status.code(), Some(1));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["descriptors"].as_array().unwrap().len(), 1);
    let err = hevpr_err(&[
        "encode",
        "--weights",
        w.to_str().unwrap(),
        bads,
        imgs,
        "--json",
        "--fail-fast",
    ]);
    assert!(err.contains(bads), "{err}");

    let (_, lon, lat) = a_tile_at(d, &r);
    let csv = write_recipe(
        d,
        "q.csv",
        &format!("image,lat,lon,height_m\n{imgs},{lat},{lon},525\n{bads},{lat},{lon},525\n"),
    );
    let rep = d.join("rep");
    let out = hevpr(&[
        "eval",
        dbs,
        csv.to_str().unwrap(),
        "--out",
        rep.to_str().unwrap(),
        "-q",
        "--recipe",
        r.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains(bads), "{err}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rep.join("report.json")).unwrap()).unwrap();
    assert_eq!(v["queries"]["count"], 1);
    assert_eq!(v["skipped"][0]["image"], bads);
    // The example grid is captioned: dark text pixels in the band under the first row.
    let grid = image::open(rep.join("examples.png")).unwrap().to_rgb8();
    let band_rows = 8 + 128 + 10 + 4..8 + 128 + 10 + 44;
    let dark = band_rows
        .flat_map(|y| (0..grid.width()).map(move |x| (x, y)))
        .filter(|&(x, y)| grid.get_pixel(x, y).0.iter().all(|&c| c < 80))
        .count();
    assert!(dark > 50, "captions drawn under the first row: {dark} dark pixels");
    let err = hevpr_err(&[
        "eval",
        dbs,
        csv.to_str().unwrap(),
        "--out",
        d.join("rep2").to_str().unwrap(),
        "-q",
        "--fail-fast",
    ]);
    assert!(err.contains(bads), "{err}");
    assert!(
        !d.join("rep2").exists() && !d.join(".rep2.partial").exists(),
        "a failed eval leaves nothing"
    );
}
