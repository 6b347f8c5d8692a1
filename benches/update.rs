//! `hevpr update` against a clean build, in the same run: the sample database (recipes/sample.toml with
//! the default model), then a copy of its imagery with a block covering about 10% of the area inverted,
//! then an update to that copy and a clean build from it. Run with `cargo bench --bench update`
//! (HEVPR_BENCH_WEIGHTS picks other weights; the default is models/default.safetensors).

use gdal::raster::Buffer;
use hevpr::encoder::Encoder;
use hevpr::indexer::{build, update, BuildOptions, ChangePolicy};
use hevpr::recipe::Recipe;
use std::path::Path;
use std::time::Instant;

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let weights = std::env::var("HEVPR_BENCH_WEIGHTS").unwrap_or_else(|_| "models/default.safetensors".into());
    let encoder = Encoder::load(&root.join(&weights)).expect("weights (bash scripts/default-model.sh)");
    let work = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(root.join("recipes/sample.toml"))
        .unwrap()
        .replace("../samples/", &format!("{}/samples/", root.display()))
        .replace(
            "weights = \"default\"",
            &format!("weights = \"{}\"", root.join(&weights).display()),
        );
    let recipe = Recipe::parse(&work.path().join("sample.toml"), &text).unwrap();
    let opts = |out: &str| BuildOptions::new(&work.path().join(out));
    let t = Instant::now();
    let (m0, _) = build(&recipe, &encoder, &opts("db")).unwrap();
    let first_s = t.elapsed().as_secs_f64();

    // Invert a block of about 10% of the pixels, away from the edges.
    let src = gdal::Dataset::open(root.join("samples/haiti_rgbn_5m.tif")).unwrap();
    let (w, h) = src.raster_size();
    let (bw, bh) = ((w as f64 * 0.316) as usize, (h as f64 * 0.316) as usize);
    let (c0, r0) = (w / 3, h / 3);
    let new = work.path().join("haiti_rgbn_5m_2024.tif");
    let driver = gdal::DriverManager::get_driver_by_name("GTiff").unwrap();
    let ds = src
        .create_copy(&driver, &new, &gdal::cpl::CslStringList::new())
        .unwrap();
    for b in 1..=ds.raster_count() {
        let mut band = ds.rasterband(b).unwrap();
        let buf: Buffer<u8> = band
            .read_as((c0 as isize, r0 as isize), (bw, bh), (bw, bh), None)
            .unwrap();
        let mut data = buf.data().to_vec();
        data.iter_mut().for_each(|v| *v = 255 - *v);
        band.write((c0 as isize, r0 as isize), (bw, bh), &mut Buffer::new((bw, bh), data))
            .unwrap();
    }
    drop(ds);
    let share = (bw * bh) as f64 / (w * h) as f64;
    let new_text = text.replace(
        &format!("{}/samples/haiti_rgbn_5m.tif", root.display()),
        &new.display().to_string(),
    );
    let new_recipe = Recipe::parse(&work.path().join("sample-2024.toml"), &new_text).unwrap();

    let t = Instant::now();
    let (m1, s) = update(&new_recipe, &encoder, &opts("db"), ChangePolicy::default()).unwrap();
    let update_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let (m2, _) = build(&new_recipe, &encoder, &opts("clean")).unwrap();
    let clean_s = t.elapsed().as_secs_f64();
    assert_eq!(m1.levels, m2.levels);

    let tiles: usize = m0.levels.iter().map(|l| l.tiles).sum();
    let changed: usize = s.levels.iter().map(|l| l.changed).sum();
    println!("encoder {weights}; {tiles} tiles, {} height samples", m0.shards[0].rows);
    println!("first build {first_s:.1} s");
    println!(
        "change: {:.1}% of the pixels; {changed} tiles ({:.1}%) and {} height samples changed",
        100.0 * share,
        100.0 * changed as f64 / tiles as f64,
        s.height_samples_changed
    );
    println!(
        "update {update_s:.1} s ({} images encoded, {} kept; {} shards written, {} kept, {} bytes written)",
        s.encoded, s.reused, s.shards_written, s.shards_kept, s.bytes_written
    );
    println!(
        "clean build of the new imagery {clean_s:.1} s: update / clean = {:.3} ({:.1}x faster)",
        update_s / clean_s,
        clean_s / update_s
    );
}
