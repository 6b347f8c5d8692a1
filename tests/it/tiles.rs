//! The tile cutter end to end on real GeoTIFFs: pixels against independent GDAL reads, reprojection of a
//! lat/lon raster, nodata, mosaics, the mission area, and bad input.

use crate::common::*;
use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
use gdal::Dataset;
use hevpr::tiles::{read_tile_index, TILE_INDEX_FILE};
use std::path::Path;
use std::process::Command;

fn index(dir: &Path) -> Vec<hevpr::tiles::TileRecord> {
    read_tile_index(&dir.join(TILE_INDEX_FILE)).unwrap().0
}

/// gdalwarp (the GDAL command-line program) of one ground window into a GeoTIFF; returns bands 1..=3.
fn gdalwarp_window(
    src: &Path,
    epsg: u32,
    rec: &hevpr::tiles::TileRecord,
    px: usize,
    alg: &str,
    out: &Path,
) -> Vec<Vec<u8>> {
    let h = rec.footprint_m.0 / 2.0;
    let (x, y) = (rec.x.0, rec.y.0);
    let status = Command::new("gdalwarp")
        .args([
            "-q",
            "-overwrite",
            "-t_srs",
            &format!("EPSG:{epsg}"),
            "-r",
            alg,
            "-et",
            "0",
            "-wt",
            "Float32",
        ])
        .args([
            "-te",
            &(x - h).to_string(),
            &(y - h).to_string(),
            &(x + h).to_string(),
            &(y + h).to_string(),
        ])
        .args(["-ts", &px.to_string(), &px.to_string()])
        .arg(src)
        .arg(out)
        .status()
        .expect("gdalwarp (package gdal-bin) must be installed");
    assert!(status.success());
    let ds = Dataset::open(out).unwrap();
    let count = ds.raster_count();
    (1..=count.min(3))
        .map(|b| {
            ds.rasterband(b)
                .unwrap()
                .read_as::<u8>((0, 0), (px, px), (px, px), None)
                .unwrap()
                .into_shape_and_vec()
                .1
        })
        .collect()
}

fn max_diff(rgb: &[u8], bands: &[Vec<u8>]) -> (u8, usize) {
    let mut worst = 0u8;
    let mut off = 0usize;
    for (i, px) in rgb.chunks(3).enumerate() {
        for (c, &v) in px.iter().enumerate() {
            let b = if bands.len() == 1 { 0 } else { c };
            let d = v.abs_diff(bands[b][i]);
            worst = worst.max(d);
            if d > 1 {
                off += 1;
            }
        }
    }
    (worst, off)
}

#[test]
fn tile_pixels_equal_gdalwarp_of_the_same_window() {
    let tmp = tempfile::tempdir().unwrap();
    // 125 m tiles from 5 m pixels are enlarged (bilinear); 575 m tiles at 64 px are shrunk (average).
    for (levels, input_px, alg) in [
        ((100.0, 150.0, 50.0), 224, "bilinear"),
        ((550.0, 600.0, 50.0), 64, "average"),
    ] {
        let text = recipe_text(
            &sample("haiti_rgbn_5m.tif"),
            levels,
            &format!("stride_fraction = 1.0\ninput_px = {input_px}"),
        );
        let recipe = write_recipe(tmp.path(), "r.toml", &text);
        let out = tmp.path().join(format!("tiles-{input_px}"));
        hevpr_ok(&["tiles", recipe.to_str().unwrap(), "--out", out.to_str().unwrap(), "-q"]);
        let rows = index(&out);
        assert!(rows.len() > 3);
        for rec in [&rows[0], &rows[rows.len() / 2], &rows[rows.len() - 1]] {
            let (w, rgb) = png_rgb(&out.join(&rec.path));
            assert_eq!(w as usize, input_px);
            let bands = gdalwarp_window(
                &sample("haiti_rgbn_5m.tif"),
                32618,
                rec,
                input_px,
                alg,
                &tmp.path().join("ref.tif"),
            );
            let (worst, off) = max_diff(&rgb, &bands);
            assert!(
                worst <= 1,
                "{} differs from gdalwarp by up to {worst} ({off} values off by > 1)",
                rec.tile_id
            );
        }
    }
}

#[test]
fn pixel_aligned_tile_equals_rasterio_average() {
    // 1000 m tiles on the 5 m grid start at the raster's corner; at 100 px each output pixel averages
    // exactly 2 x 2 source pixels, which GDAL's RasterIO computes independently of the warper.
    let tmp = tempfile::tempdir().unwrap();
    let text = recipe_text(
        &sample("haiti_rgbn_5m.tif"),
        (950.0, 1050.0, 100.0),
        "stride_m = 500\ninput_px = 100",
    );
    let recipe = write_recipe(tmp.path(), "r.toml", &text);
    let out = tmp.path().join("tiles");
    hevpr_ok(&["tiles", recipe.to_str().unwrap(), "--out", out.to_str().unwrap(), "-q"]);
    let rows = index(&out);
    let first = rows.iter().find(|r| r.tile_id.ends_with("r0000-c0000")).unwrap();
    let ds = Dataset::open(sample("haiti_rgbn_5m.tif")).unwrap();
    let gt = ds.geo_transform().unwrap();
    let col0 = ((first.x.0 - 500.0 - gt[0]) / gt[1]).round() as isize;
    let row0 = ((first.y.0 + 500.0 - gt[3]) / gt[5]).round() as isize;
    assert_eq!((col0, row0), (0, 0), "the first tile starts at the raster corner");
    let bands: Vec<Vec<u8>> = (1..=3)
        .map(|b| {
            ds.rasterband(b)
                .unwrap()
                .read_as::<u8>(
                    (col0, row0),
                    (200, 200),
                    (100, 100),
                    Some(gdal::raster::ResampleAlg::Average),
                )
                .unwrap()
                .into_shape_and_vec()
                .1
        })
        .collect();
    let (_, rgb) = png_rgb(&out.join(&first.path));
    let (worst, _) = max_diff(&rgb, &bands);
    assert!(worst <= 1, "differs from RasterIO average by {worst}");
}

#[test]
fn latlon_raster_is_reprojected_to_metres() {
    let tmp = tempfile::tempdir().unwrap();
    let src = sample("vegas_pan_0p3m_epsg4326.tif");
    let text = recipe_text(
        &src,
        (100.0, 150.0, 50.0),
        "stride_fraction = 1.0\nmin_valid_fraction = 0.99",
    );
    let recipe = write_recipe(tmp.path(), "r.toml", &text);
    let out = tmp.path().join("tiles");
    hevpr_ok(&["tiles", recipe.to_str().unwrap(), "--out", out.to_str().unwrap(), "-q"]);
    let rows = index(&out);
    assert!(!rows.is_empty());
    let r = &rows[0];
    assert_eq!(r.epsg.0, 32611, "auto picks the UTM zone of Las Vegas");
    assert_eq!(r.footprint_m.0, 125.0);

    // The tile's corners, taken to lon/lat by GDAL/PROJ, are 125 m apart on the ellipsoid (to within the
    // UTM scale factor), and span unequal degrees of longitude and latitude.
    let mut utm = SpatialRef::from_epsg(32611).unwrap();
    utm.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    let mut wgs = SpatialRef::from_epsg(4326).unwrap();
    wgs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    let ct = CoordTransform::new(&utm, &wgs).unwrap();
    let h = r.footprint_m.0 / 2.0;
    let mut xs = [r.x.0 - h, r.x.0 + h, r.x.0 - h];
    let mut ys = [r.y.0 + h, r.y.0 + h, r.y.0 - h];
    ct.transform_coords(&mut xs, &mut ys, &mut []).unwrap();
    use geo::{Distance, Geodesic, Point};
    let nw = Point::new(xs[0], ys[0]);
    let width = Geodesic.distance(nw, Point::new(xs[1], ys[1]));
    let height = Geodesic.distance(nw, Point::new(xs[2], ys[2]));
    for d in [width, height] {
        assert!((d - 125.0).abs() < 125.0 * 0.0015, "corner distance {d} m, not 125 m");
    }
    let dlon = (xs[1] - xs[0]).abs();
    let dlat = (ys[0] - ys[2]).abs();
    let expected = 1.0 / ys[0].to_radians().cos();
    assert!(
        (dlon / dlat / expected - 1.0).abs() < 0.01,
        "lon/lat spans {dlon} / {dlat}"
    );
    assert!(
        (r.lat.0 - 36.1).abs() < 0.2 && (r.lon.0 + 115.2).abs() < 0.3,
        "centre {} {}",
        r.lon.0,
        r.lat.0
    );

    // Its pixels are an independent gdalwarp of the same window (0.27 m pixels shrunk to 0.56 m: average),
    // through the recorded 16-bit stretch.
    let (_, meta) = read_tile_index(&out.join(TILE_INDEX_FILE)).unwrap();
    let sources: serde_json::Value = serde_json::from_str(&meta["hevpr.sources"]).unwrap();
    let stretch = &sources[0]["stretch"];
    assert_eq!(stretch["method"], "linear");
    let (lo, hi) = (
        stretch["low"][0].as_f64().unwrap(),
        stretch["high"][0].as_f64().unwrap(),
    );
    assert!(lo >= 1.0 && hi <= 2047.0 && lo < hi, "stretch {lo}..{hi}");
    let refp = tmp.path().join("ref.tif");
    let status = Command::new("gdalwarp")
        .args([
            "-q",
            "-t_srs",
            "EPSG:32611",
            "-r",
            "average",
            "-et",
            "0",
            "-ot",
            "Float32",
            "-wt",
            "Float32",
        ])
        .args([
            "-te",
            &(r.x.0 - h).to_string(),
            &(r.y.0 - h).to_string(),
            &(r.x.0 + h).to_string(),
            &(r.y.0 + h).to_string(),
        ])
        .args(["-ts", "224", "224"])
        .arg(&src)
        .arg(&refp)
        .status()
        .unwrap();
    assert!(status.success());
    let v = Dataset::open(&refp)
        .unwrap()
        .rasterband(1)
        .unwrap()
        .read_as::<f32>((0, 0), (224, 224), (224, 224), None)
        .unwrap();
    let grey: Vec<u8> = v
        .data()
        .iter()
        .map(|&x| (((x as f64 - lo) / (hi - lo) * 255.0).clamp(0.0, 255.0)).round() as u8)
        .collect();
    let (_, rgb) = png_rgb(&out.join(&r.path));
    let (worst, _) = max_diff(&rgb, &[grey]);
    assert!(worst <= 1, "vegas tile differs from gdalwarp by {worst}");
}

#[test]
fn nodata_drops_tiles_by_min_valid_fraction() {
    let tmp = tempfile::tempdir().unwrap();
    let src = sample("osbs_rgb_0p1m_nodata.tif");
    let run = |min_valid: f64, name: &str| {
        let text = recipe_text(
            &src,
            (10.0, 20.0, 10.0),
            &format!("stride_fraction = 0.5\nmin_valid_fraction = {min_valid}"),
        );
        let recipe = write_recipe(tmp.path(), &format!("{name}.toml"), &text);
        let out = tmp.path().join(name);
        hevpr_ok(&["tiles", recipe.to_str().unwrap(), "--out", out.to_str().unwrap(), "-q"]);
        index(&out)
    };
    let all = run(0.0, "all");
    assert_eq!(all.len(), 25, "15 m tiles at 7.5 m stride over 40 m: 5 x 5");
    let mut fractions: Vec<f64> = all.iter().map(|r| r.valid_fraction).collect();
    fractions.sort_by(f64::total_cmp);
    let (lo, hi) = (fractions[0], fractions[fractions.len() - 1]);
    assert!(
        lo < hi && hi <= 1.0 && lo > 0.5,
        "nodata (255) lowers some tiles' valid fraction: {lo}..{hi}"
    );
    let threshold = fractions[fractions.len() / 2];
    let kept = run(threshold, "some");
    let expected = all.iter().filter(|r| r.valid_fraction >= threshold).count();
    assert_eq!(kept.len(), expected);
    assert!(kept.len() < all.len());
    assert!(kept.iter().all(|r| r.valid_fraction >= threshold));
}

#[test]
fn mosaic_puts_later_imagery_on_top() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (sample("haiti_rgbn_5m_suba.tif"), sample("haiti_rgbn_5m_subb.tif"));
    let text = format!(
        r#"[area]
name = "mosaic"
[[imagery]]
path = "{}"
name = "suba"
date = "2020-01-01"
[[imagery]]
path = "{}"
name = "subb"
date = "2021-06-30"
[camera]
width_px = 1000
height_px = 1000
focal_px = 1000
[levels]
min_height_m = 200
max_height_m = 250
[tiles]
stride_m = 100
min_valid_fraction = 0.5
input_px = 64
"#,
        a.display(),
        b.display()
    );
    let recipe = write_recipe(tmp.path(), "r.toml", &text);
    let out = tmp.path().join("tiles");
    hevpr_ok(&["tiles", recipe.to_str().unwrap(), "--out", out.to_str().unwrap(), "-q"]);
    let rows = index(&out);
    let names: std::collections::HashSet<&str> = rows.iter().map(|r| r.source.as_str()).collect();
    assert!(
        names.contains("suba") && names.contains("subb") && names.contains("suba;subb"),
        "{names:?}"
    );
    // A tile inside both rasters has subb's pixels: compare with gdalwarp of subb alone.
    let (bx0, by0, bx1, by1): (f64, f64, f64, f64) = (793700.0, 2048701.0, 795170.0, 2049796.0);
    let (ax1, ay1): (f64, f64) = (794308.0, 2050112.0);
    let both = rows
        .iter()
        .find(|r| {
            let h = r.footprint_m.0 / 2.0;
            r.source == "suba;subb"
                && r.x.0 - h > bx0 + 20.0
                && r.x.0 + h < ax1.min(bx1) - 20.0
                && r.y.0 - h > by0 + 20.0
                && r.y.0 + h < by1.min(ay1) - 20.0
        })
        .expect("a tile inside the overlap");
    let (_, rgb) = png_rgb(&out.join(&both.path));
    // 225 m at 64 px is 3.5 m per pixel, finer than the 5 m source: enlarged, so bilinear.
    let bands = gdalwarp_window(&b, 32618, both, 64, "bilinear", &tmp.path().join("ref.tif"));
    let (worst, _) = max_diff(&rgb, &bands);
    assert!(worst <= 1, "overlap tile should show subb, differs by {worst}");
    // A tile at suba's nodata edge or outside both is partly invalid.
    assert!(rows.iter().any(|r| r.valid_fraction < 0.999));
}

#[test]
fn polygon_area_skips_tiles_outside_it() {
    let tmp = tempfile::tempdir().unwrap();
    // A triangle over the western part of the Haiti sample, in lon/lat.
    let geojson = r#"{"type":"FeatureCollection","features":[{"type":"Feature","properties":{},
      "geometry":{"type":"Polygon","coordinates":[[[-72.2249,18.5237],[-72.2130,18.5237],[-72.2249,18.5120],[-72.2249,18.5237]]]}}]}"#;
    std::fs::write(tmp.path().join("area.geojson"), geojson).unwrap();
    let full = recipe_text(
        &sample("haiti_rgbn_5m.tif"),
        (300.0, 350.0, 50.0),
        "stride_fraction = 0.5",
    );
    let poly = full.replace("name = \"t\"", "name = \"t\"\npolygon = \"area.geojson\"");
    let r_full = write_recipe(tmp.path(), "full.toml", &full);
    let r_poly = write_recipe(tmp.path(), "poly.toml", &poly);
    let count = |r: &Path| -> usize {
        let v: serde_json::Value = serde_json::from_str(&hevpr_ok(&["plan", r.to_str().unwrap(), "--json"])).unwrap();
        v["levels"][0]["grid_tiles"].as_u64().unwrap() as usize
    };
    let (n_full, n_poly) = (count(&r_full), count(&r_poly));
    assert!(n_poly > 0 && n_poly < n_full / 2, "polygon keeps {n_poly} of {n_full}");
}

#[test]
fn plan_json_has_levels_footprints_and_storage() {
    let out = hevpr_ok(&["plan", sample("../recipes/sample.toml").to_str().unwrap(), "--json"]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let levels = v["levels"].as_array().unwrap();
    assert_eq!(levels.len(), 10);
    // 4000 x 3000 px at 70 degrees: focal = 2000 / tan(35 deg); side = h * 3000 / focal.
    let focal = 2000.0 / 35f64.to_radians().tan();
    for l in levels {
        let h = l["centre_m"].as_f64().unwrap();
        assert!((l["footprint_m"].as_f64().unwrap() - h * 3000.0 / focal).abs() < 1e-9);
        assert!((l["footprint_source_px"].as_f64().unwrap() - h * 3000.0 / focal / 5.0).abs() < 1e-6);
        let kept = l["kept_estimate"].as_u64().unwrap();
        assert_eq!(l["place_bytes_f16"].as_u64().unwrap(), kept * 8448 * 2);
        assert_eq!(l["height_bytes_f32"].as_u64().unwrap(), 60 * 128 * 4);
        // The shipped grid: a tile every 125 m, so no photo centre lies over 88.4 m from a tile centre.
        assert_eq!(l["stride_m"].as_f64().unwrap(), 125.0);
        assert!((l["reach_m"].as_f64().unwrap() - 125.0 / 2f64.sqrt()).abs() < 1e-9);
    }
    assert_eq!(v["epsg"], 32618);
    let text = hevpr_ok(&["plan", sample("../recipes/sample.toml").to_str().unwrap()]);
    assert!(!text.contains("note:"), "{text}");
}

#[test]
fn plan_names_levels_whose_grid_is_coarser_than_the_place_threshold() {
    // Tiles a side apart: from the 175 m level (side 184 m) on, a photo can lie over 100 m from every tile.
    let tmp = tempfile::tempdir().unwrap();
    let r = sample_recipe(tmp.path(), Path::new("absent.safetensors"), &[]);
    let v: serde_json::Value = serde_json::from_str(&hevpr_ok(&["plan", r.to_str().unwrap(), "--json"])).unwrap();
    for l in v["levels"].as_array().unwrap() {
        let side = l["footprint_m"].as_f64().unwrap();
        assert_eq!(l["stride_m"].as_f64().unwrap(), side);
        assert!((l["reach_m"].as_f64().unwrap() - side / 2f64.sqrt()).abs() < 1e-9);
    }
    let text = hevpr_ok(&["plan", r.to_str().unwrap()]);
    let note = text.lines().find(|l| l.starts_with("note:")).expect(&text);
    assert!(note.contains("175 m, 225 m") && note.contains("575 m"), "{note}");
    assert!(!note.contains("125 m,"), "{note}");
    assert!(note.contains("tiles.stride_m = 141 or less"), "{note}");
}

#[test]
fn same_recipe_gives_same_tiles() {
    let tmp = tempfile::tempdir().unwrap();
    let text = recipe_text(
        &sample("haiti_rgbn_5m.tif"),
        (400.0, 500.0, 50.0),
        "stride_fraction = 0.5\ninput_px = 32",
    );
    let recipe = write_recipe(tmp.path(), "r.toml", &text);
    let out = tmp.path().join("tiles");
    hevpr_ok(&["tiles", recipe.to_str().unwrap(), "--out", out.to_str().unwrap(), "-q"]);
    let first = index(&out);
    let first_png = std::fs::read(out.join(&first[7].path)).unwrap();
    hevpr_ok(&["tiles", recipe.to_str().unwrap(), "--out", out.to_str().unwrap(), "-q"]);
    assert_eq!(index(&out), first);
    assert_eq!(std::fs::read(out.join(&first[7].path)).unwrap(), first_png);
    let only = hevpr_ok(&[
        "tiles",
        recipe.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "-q",
        "--levels",
        "475",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&only).unwrap();
    assert_eq!(v["levels"].as_array().unwrap().len(), 1);
    assert!(index(&out).iter().all(|r| r.tile_id.starts_with("h0475-")));
    let err = hevpr_err(&[
        "tiles",
        recipe.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--levels",
        "450",
    ]);
    assert!(
        err.contains("--levels: 450 is not a level centre height; the levels are 425, 475"),
        "{err}"
    );
}

#[test]
fn killed_run_leaves_previous_tile_set_intact() {
    let tmp = tempfile::tempdir().unwrap();
    let text = recipe_text(
        &sample("haiti_rgbn_5m.tif"),
        (100.0, 600.0, 50.0),
        "stride_fraction = 0.25",
    );
    let recipe = write_recipe(tmp.path(), "r.toml", &text);
    let out = tmp.path().join("tiles");
    let (r, o) = (recipe.to_str().unwrap(), out.to_str().unwrap());
    hevpr_ok(&["tiles", r, "--out", o, "-q", "--levels", "575"]);
    let before = index(&out);
    for delay_ms in [50, 400, 1200] {
        let mut child = Command::new(bin())
            .args(["tiles", r, "--out", o, "-q"])
            .spawn()
            .unwrap();
        std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        child.kill().unwrap();
        child.wait().unwrap();
        assert_eq!(index(&out), before, "killed after {delay_ms} ms");
        let pngs = walk(&out);
        assert_eq!(pngs, before.len(), "no stray files in the tile set");
    }
    hevpr_ok(&["tiles", r, "--out", o, "-q"]);
    assert!(index(&out).len() > before.len());
    assert_eq!(partials(tmp.path()), Vec::<String>::new(), "no leftovers");
}

fn walk(dir: &Path) -> usize {
    let mut n = 0;
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            n += walk(&p);
        } else if p.extension().is_some_and(|x| x == "png") {
            n += 1;
        }
    }
    n
}

#[test]
fn bad_inputs_fail_cleanly() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let haiti = sample("haiti_rgbn_5m.tif");
    let good = recipe_text(&haiti, (100.0, 200.0, 50.0), "stride_fraction = 1.0");

    let full = std::fs::read(&haiti).unwrap();
    std::fs::write(d.join("truncated.tif"), &full[..full.len() / 3]).unwrap();
    let mut corrupt = full.clone();
    for b in corrupt.iter_mut().skip(8).take(4096) {
        *b = 0xA5;
    }
    std::fs::write(d.join("corrupt.tif"), &corrupt).unwrap();
    std::fs::write(d.join("garbage.tif"), b"this is not a TIFF at all").unwrap();
    image::RgbImage::new(64, 64).save(d.join("plain.png")).unwrap();

    let cases: Vec<(String, String, &str)> = vec![
        (
            good.replace(haiti.to_str().unwrap(), "missing.tif"),
            "missing.tif: cannot open as a raster: no such file".into(),
            "missing",
        ),
        (
            good.replace(haiti.to_str().unwrap(), "truncated.tif"),
            "truncated.tif".into(),
            "truncated",
        ),
        (
            good.replace(haiti.to_str().unwrap(), "corrupt.tif"),
            "corrupt.tif".into(),
            "corrupt",
        ),
        (
            good.replace(haiti.to_str().unwrap(), "garbage.tif"),
            "garbage.tif: cannot open as a raster".into(),
            "garbage",
        ),
        (
            good.replace(haiti.to_str().unwrap(), "plain.png"),
            "plain.png: has no georeferencing".into(),
            "nogeo",
        ),
        (
            good.replace("[tiles]", "[tiles]\nstrid_m = 3"),
            "unknown field `strid_m`".into(),
            "misspelt",
        ),
        (
            good.replace("max_height_m = 200", "max_height_m = 90"),
            "levels.max_height_m: 90 must be above levels.min_height_m (100)".into(),
            "order",
        ),
        (
            good.replace("name = \"t\"", "name = \"t\"\nbbox = [0, 0, 1000, 1000]"),
            "area: the mission area (x 0.0..1000.0 m, y 0.0..1000.0 m) lies outside the imagery".into(),
            "outside",
        ),
        (
            good.replace("[[imagery]]", "[[imagery]]\nbands = [1, 2, 9]"),
            "imagery[0].bands: band 9 is out of range".into(),
            "bands",
        ),
        (
            good.replace("name = \"t\"", "name = \"t\"\ncrs = \"EPSG:4326\""),
            "area.crs: EPSG:4326 is not a projected CRS in metres".into(),
            "crs",
        ),
    ];
    for (text, want, name) in cases {
        let recipe = write_recipe(d, &format!("{name}.toml"), &text);
        let out = d.join(format!("{name}-out"));
        let plan = hevpr(&["plan", recipe.to_str().unwrap()]);
        let err = hevpr_err(&["tiles", recipe.to_str().unwrap(), "--out", out.to_str().unwrap(), "-q"]);
        assert!(err.contains(&want), "{name}: wanted {want:?} in {err:?}");
        assert_eq!(err.trim_end().lines().count(), 1, "{name}: one error line: {err}");
        assert!(!out.exists(), "{name}: no output left behind");
        if !matches!(name, "truncated" | "corrupt") {
            assert_eq!(plan.status.code(), Some(2), "{name}: plan fails too");
        }
    }
    let err = hevpr_err(&["plan", d.join("nope.toml").to_str().unwrap()]);
    assert!(err.contains("nope.toml: No such file"), "{err}");
    std::fs::create_dir_all(d.join("notatileset")).unwrap();
    std::fs::write(d.join("notatileset/keep.txt"), "mine").unwrap();
    let recipe = write_recipe(d, "good.toml", &good);
    let err = hevpr_err(&[
        "tiles",
        recipe.to_str().unwrap(),
        "--out",
        d.join("notatileset").to_str().unwrap(),
    ]);
    assert!(err.contains("exists and is not a tile set"), "{err}");
    assert!(d.join("notatileset/keep.txt").exists());
}
