//! Loading one level's descriptors into a search matrix: hevpr's page-copy path against arrow's list
//! decoding of the same file, for a 2,600-tile level of 8448-D descriptors in f16 and f32, and the bytes
//! per tile on disk. Run with `cargo bench --bench shards`.

use hevpr::shards::{read_descriptors, read_descriptors_arrow, shard_metadata, write_place_shard, PlaceRecord};
use hevpr::shards::{DescriptorColumn, DescriptorDtype};
use std::time::Instant;

fn main() {
    let dir = tempfile::tempdir().unwrap();
    let (rows, dims) = (2600usize, 8448usize);
    let records: Vec<PlaceRecord> = (0..rows)
        .map(|i| PlaceRecord {
            tile_id: format!("h0125-r{:04}-c{:04}", i / 50, i % 50),
            level: 0,
            height_m: 125.0,
            footprint_m: 131.3,
            x: 793000.0 + (i % 50) as f64 * 65.0,
            y: 2050000.0 - (i / 50) as f64 * 65.0,
            lon: -72.2,
            lat: 18.5,
            source: "haiti".into(),
            source_date: None,
            source_fingerprint: "0".repeat(32),
        })
        .collect();
    let mut state = 1u64;
    let desc: Vec<f32> = (0..rows * dims)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) / 46.0
        })
        .collect();
    let projjson = r#"{"type":"ProjectedCRS","name":"WGS 84 / UTM zone 18N","id":{"authority":"EPSG","code":32618}}"#;
    for dtype in [DescriptorDtype::F16, DescriptorDtype::F32] {
        let kv = shard_metadata("place", "{}", 32618, dims);
        let t = Instant::now();
        let info = write_place_shard(
            dir.path(),
            &format!("part-{dtype:?}"),
            &records,
            DescriptorColumn {
                values: &desc,
                dims,
                dtype,
            },
            kv,
            projjson,
        )
        .unwrap();
        let write_s = t.elapsed().as_secs_f64();
        let path = dir.path().join(&info.path);
        let time = |f: &dyn Fn()| {
            f();
            let mut v: Vec<f64> = (0..5)
                .map(|_| {
                    let t = Instant::now();
                    f();
                    t.elapsed().as_secs_f64()
                })
                .collect();
            v.sort_by(f64::total_cmp);
            v[2]
        };
        let fast = time(&|| assert_eq!(read_descriptors(&path).unwrap().rows(), rows));
        let arrow = time(&|| assert_eq!(read_descriptors_arrow(&path).unwrap().rows(), rows));
        assert_eq!(read_descriptors(&path).unwrap(), read_descriptors_arrow(&path).unwrap());
        println!(
            "{dtype:?}: {rows} x {dims} level, {:.1} MB, {:.0} bytes/tile; write {write_s:.2} s; load page-copy {:.3} s, arrow list decoding {:.3} s ({:.1}x)",
            info.bytes as f64 / 1e6,
            info.bytes as f64 / rows as f64,
            fast,
            arrow,
            arrow / fast
        );
    }
}
