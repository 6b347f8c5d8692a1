//! The alternative to a rotation search for photos of unknown heading: store every tile at R = 4
//! rotations (0, 90, 180, 270 degrees: exact pixel turns, so no corners to fill) and encode each query
//! once, as taken, scoring a tile by its best rotation. Prints place R@1 within 100 m with the stored
//! rotations and with the tiles as built, the storage, and the encoder time per query, for the same
//! queries that benches/heading.sh evaluates with rotation searches.
//!
//! Run: `cargo bench --bench rotated_tiles -- QUERIES.csv` after `bash scripts/sample.sh` (it reads
//! build/sample-db and recipes/sample.toml).

use hevpr::eval::queries::{self, Position, QueryFormat};
use hevpr::imagery::{GroundWindow, Mosaic};
use hevpr::recipe::Recipe;
use hevpr::search::Locator;
use hevpr::units::Metres;
use image::imageops;
use std::path::Path;
use std::time::Instant;

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let csv = std::env::args()
        .skip(1)
        .find(|a| a.ends_with(".csv"))
        .expect("give the queries CSV (hevpr synth-queries ... --out DIR: DIR/queries.csv)");
    let locator = Locator::open(
        &root.join("build/sample-db"),
        None,
        4 << 30,
        hevpr::encoder::Precision::F32,
    )
    .expect("bash scripts/sample.sh first");
    let (searcher, encoder) = (locator.searcher(), locator.encoder());
    let recipe = Recipe::load(&root.join("recipes/sample.toml")).unwrap();
    let mut mosaic = Mosaic::open(&recipe).unwrap();
    mosaic.resolve_stretches().unwrap();
    let mut reader = mosaic.reader().unwrap();
    let px = encoder.config.image_size;

    // Every tile as built (rotation 0, the stored descriptors) and turned by 90, 180 and 270 degrees.
    let mut tiles = Vec::new();
    let mut stored: Vec<Vec<f32>> = Vec::new();
    for l in searcher.existing_levels() {
        let (m, _) = searcher.level(l).unwrap();
        for (i, r) in m.rows.iter().enumerate() {
            tiles.push(r.clone());
            stored.push(m.descriptors.row_f32(i));
        }
    }
    let t = Instant::now();
    let mut turned: Vec<Vec<Vec<f32>>> = vec![Vec::new(); 3];
    for chunk in tiles.chunks(16) {
        let mut images = vec![Vec::new(); 3];
        for r in chunk {
            let h = r.footprint_m / 2.0;
            let w = GroundWindow {
                min_x: Metres(r.x - h),
                max_y: Metres(r.y + h),
                side: Metres(r.footprint_m),
                epsg: mosaic.epsg,
            };
            let img = reader.read(&w, px).unwrap().to_rgb32f();
            images[0].push(imageops::rotate90(&img));
            images[1].push(imageops::rotate180(&img));
            images[2].push(imageops::rotate270(&img));
        }
        for (k, imgs) in images.iter().enumerate() {
            let d = encoder.encode_images(imgs, imgs.len()).unwrap();
            turned[k].extend((0..imgs.len()).map(|i| d.place_row(i).to_vec()));
        }
    }
    let tiles_s = t.elapsed().as_secs_f64();

    let set = queries::read(Path::new(&csv), QueryFormat::Csv, None).unwrap();
    let t = Instant::now();
    let photos: Vec<_> = set
        .queries
        .iter()
        .map(|q| hevpr::encoder::preprocess::open(&q.image).unwrap())
        .collect();
    let q = encoder.encode_images(&photos, 16).unwrap();
    let encode_ms = t.elapsed().as_secs_f64() * 1e3 / photos.len() as f64;
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    let (mut positives, mut hit_stored, mut hit_built) = (0, 0, 0);
    let t = Instant::now();
    for (i, query) in set.queries.iter().enumerate() {
        let Position::Projected { x, y, .. } = query.position else {
            panic!("queries need x, y, epsg columns");
        };
        let dist = |r: &hevpr::shards::PlaceRecord| (r.x - x.0).hypot(r.y - y.0);
        if !tiles.iter().any(|r| dist(r) <= 100.0) {
            continue;
        }
        positives += 1;
        let p = q.place_row(i);
        let built: Vec<f32> = stored.iter().map(|s| dot(s, p)).collect();
        let best = |scores: &[f32]| {
            (0..scores.len())
                .max_by(|&a, &b| scores[a].total_cmp(&scores[b]))
                .unwrap()
        };
        let with_turns: Vec<f32> = (0..tiles.len())
            .map(|j| turned.iter().map(|t| dot(&t[j], p)).fold(built[j], f32::max))
            .collect();
        hit_built += (dist(&tiles[best(&built)]) <= 100.0) as usize;
        hit_stored += (dist(&tiles[best(&with_turns)]) <= 100.0) as usize;
    }
    let search_ms = t.elapsed().as_secs_f64() * 1e3 / set.queries.len() as f64;
    let bytes = tiles.len() as u64 * searcher.manifest.encoder.place_dims as u64 * 2;
    println!(
        "{} queries ({positives} with a tile within 100 m), {} tiles; tiles turned and encoded in {tiles_s:.0} s",
        set.queries.len(),
        tiles.len()
    );
    println!(
        "tiles as built: R@1 100 m {:.1}%, {} MiB of f16 place descriptors",
        100.0 * hit_built as f64 / positives as f64,
        bytes >> 20
    );
    println!(
        "tiles stored at 4 rotations: R@1 100 m {:.1}%, {} MiB (4x); encode {encode_ms:.0} ms per query (one pass), search {search_ms:.1} ms per query (this bench's plain loop)",
        100.0 * hit_stored as f64 / positives as f64,
        (4 * bytes) >> 20
    );
}
