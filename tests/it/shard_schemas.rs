//! The published shard and manifest schemas (schemas/) agree with the code that writes them.

use arrow::datatypes::{DataType, SchemaRef};
use hevpr::shards::DescriptorDtype;
use hevpr::shards::{height_schema, place_schema};
use serde_json::Value;
use std::path::Path;

fn load(name: &str) -> Value {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("schemas").join(name);
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn check(published: &Value, schema: SchemaRef) {
    let cols = published["columns"].as_array().unwrap();
    assert_eq!(cols.len(), schema.fields().len());
    for (c, f) in cols.iter().zip(schema.fields()) {
        assert_eq!(c["name"], f.name().as_str());
        assert_eq!(c["nullable"], f.is_nullable(), "{}", f.name());
        let t = match f.data_type() {
            DataType::FixedSizeList(..) => "FixedSizeList<Float16|Float32>".to_string(),
            other => format!("{other:?}"),
        };
        assert_eq!(c["arrow_type"], t.as_str(), "{}", f.name());
    }
}

#[test]
fn shard_schemas_match_the_code() {
    for dtype in [DescriptorDtype::F16, DescriptorDtype::F32] {
        check(&load("place-shard.schema.json"), place_schema(dtype, 8448));
        check(&load("height-shard.schema.json"), height_schema(dtype, 128));
    }
}

/// Every key of a real manifest is in the JSON Schema and every required key is present.
pub fn manifest_agrees(manifest: &Value) {
    let schema = load("manifest.schema.json");
    fn walk(value: &Value, schema: &Value, at: &str) {
        if let (Some(obj), Some(props)) = (value.as_object(), schema.get("properties").and_then(|p| p.as_object())) {
            for k in obj.keys() {
                assert!(props.contains_key(k), "{at}.{k} is not in schemas/manifest.schema.json");
                walk(&obj[k], &props[k], &format!("{at}.{k}"));
            }
            for r in schema["required"].as_array().unwrap() {
                assert!(obj.contains_key(r.as_str().unwrap()), "{at}: required {r} missing");
            }
        } else if let (Some(arr), Some(items)) = (value.as_array(), schema.get("items")) {
            for v in arr {
                walk(v, items, &format!("{at}[]"));
            }
        }
    }
    walk(manifest, &schema, "manifest");
}

#[test]
fn manifest_schema_matches_a_built_manifest() {
    // A manifest as `Manifest` serialises it, from a minimal hand-made value.
    let m = hevpr::database::Manifest {
        format_version: 1,
        snapshot: 1,
        created_by: "hevpr".into(),
        area: "a".into(),
        epsg: 32618,
        recipe_sha256: "0".repeat(64),
        recipe: String::new(),
        recipe_path: Some("/r.toml".into()),
        weights_path: Some("/w.safetensors".into()),
        area_bounds_m: Some([0.0, 0.0, 1.0, 1.0]),
        camera: hevpr::camera::Camera::new(
            hevpr::units::Pixels(1.0),
            hevpr::units::Pixels(1.0),
            hevpr::units::Pixels(1.0),
        ),
        levels: vec![hevpr::database::LevelEntry {
            index: 0,
            centre_m: 1.0,
            min_m: 0.0,
            max_m: 2.0,
            footprint_m: 1.0,
            tiles: 1,
            dropped: 0,
        }],
        encoder: hevpr::database::EncoderEntry {
            architecture: "x".into(),
            weights_sha256: "0".repeat(64),
            source: String::new(),
            height_dims: 128,
            place_dims: 8448,
            dtype: DescriptorDtype::F16,
            precision: hevpr::encoder::Precision::Bf16,
        },
        shards: vec![hevpr::database::ShardEntry {
            kind: hevpr::database::ShardKind::Place,
            level: Some(0),
            path: "p".into(),
            rows: 1,
            bytes: 1,
            sha256: "0".repeat(64),
        }],
        map: Some(hevpr::database::MapEntry {
            path: "map/0000000000000000.tif".into(),
            bytes: 1,
            sha256: "0".repeat(64),
            grid: hevpr::imagery::MapGrid {
                epsg: hevpr::units::Epsg(32618),
                min_x_m: 0.0,
                max_y_m: 1.0,
                gsd_m: 1.0,
                width_px: 1,
                height_px: 1,
            },
            format: "COG, JPEG quality 85".into(),
        }),
        self_check: Some(hevpr::database::SelfCheckEntry {
            created_by: "hevpr".into(),
            photos: 10,
            seed: 0,
            realism: hevpr::render::RealismLevel::Mild,
            threshold_m: 100.0,
            height_level_near_at_1: 0.5,
            full_recall_at_1: 0.9,
            two_stage: vec![hevpr::database::TwoStageCheck {
                heights_top: 5,
                recall_at_1: 0.8,
                gap_bound_points: 11.0,
                memory_usage: 0.3,
            }],
            tolerance_points: 2.0,
            lookup: hevpr::database::LookupDefaults {
                heights_top: 5,
                full: true,
            },
            refined: 0.9,
            within_25_m: 0.9,
            calibration: Some(hevpr::localise::Calibration::shipped()),
            advice: Some("train".into()),
            seconds: 1.0,
        }),
        index: Some(hevpr::database::IndexEntry {
            kind: hevpr::quantise::IndexKind::IvfPq,
            bytes_per_tile: 256,
            lists: 16,
            seed: 0,
            created_by: "hevpr".into(),
            trained_rows: 100,
            trained_tiles: 100,
            trained_error: 0.2,
            since_tiles: 0,
            since_error: 0.0,
            codebook: hevpr::database::IndexFile {
                path: "index/codebook-0-0.parquet".into(),
                bytes: 1,
                sha256: "0".repeat(64),
            },
            codes: vec![hevpr::database::CodesEntry {
                level: 0,
                place: "place/centre_m=100/part-00000-0.parquet".into(),
                path: "index/centre_m=100/codes-0.parquet".into(),
                rows: 1,
                bytes: 1,
                sha256: "0".repeat(64),
            }],
        }),
    };
    manifest_agrees(&serde_json::to_value(&m).unwrap());
}
