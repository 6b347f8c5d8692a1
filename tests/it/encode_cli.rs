//! `hevpr weights import`, `hevpr weights inspect` and `hevpr encode` as a user runs them.

use crate::common::*;
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/encoder")
        .join(name)
}

#[test]
fn import_inspect_and_encode() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("w.safetensors");
    let o = out.to_str().unwrap();
    let pth = fixture("tiny_meta.pth");
    let err = hevpr_err(&["weights", "import", "--backbone", pth.to_str().unwrap(), "--out", o]);
    assert!(err.contains("backbone width 48 matches no preset"), "{err}");
    let args = import_tiny(&["--image-size", "112", "--seed", "3", "--out", o]);
    hevpr_ok(&args);
    let first = std::fs::read(&out).unwrap();
    hevpr_ok(&args);
    assert_eq!(
        std::fs::read(&out).unwrap(),
        first,
        "the same inputs give byte-identical files"
    );
    let side: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("w.safetensors.json")).unwrap()).unwrap();
    assert_eq!(side["seed"], 3);
    assert!(side["source"].as_str().unwrap().contains("tiny_meta.pth (sha256 "));

    let inspect: serde_json::Value = serde_json::from_str(&hevpr_ok(&["weights", "inspect", o, "--json"])).unwrap();
    assert_eq!(inspect["problems"], 0);
    assert_eq!(inspect["config"]["architecture"], "custom");

    // A Lightning checkpoint's branch replaces the initialised one and turns its centre mask on.
    let ck = tmp.path().join("ck.safetensors");
    hevpr_ok(&[
        "weights",
        "import",
        "--backbone",
        fixture("tiny.safetensors").to_str().unwrap(),
        "--he-ckpt",
        fixture("tiny_he.ckpt").to_str().unwrap(),
        "--image-size",
        "112",
        "--out",
        ck.to_str().unwrap(),
    ]);
    let v: serde_json::Value =
        serde_json::from_str(&hevpr_ok(&["weights", "inspect", ck.to_str().unwrap(), "--json"])).unwrap();
    assert_eq!(v["config"]["he_centre_mask"], true);

    let img = fixture("preprocess_input.png");
    let json: serde_json::Value = serde_json::from_str(&hevpr_ok(&[
        "encode",
        "--weights",
        o,
        img.to_str().unwrap(),
        img.to_str().unwrap(),
        "--json",
    ]))
    .unwrap();
    let rows = json["descriptors"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    let place: Vec<f64> = rows[0]["place"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(place.len(), 8448);
    assert!((place.iter().map(|x| x * x).sum::<f64>() - 1.0).abs() < 1e-4);
    assert_eq!(rows[0]["place"], rows[1]["place"]);
    let pq = tmp.path().join("d.parquet");
    hevpr_ok(&[
        "encode",
        "--weights",
        o,
        img.to_str().unwrap(),
        "--out",
        pq.to_str().unwrap(),
    ]);
    let file = std::fs::File::open(&pq).unwrap();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap();
    let schema = reader.schema().clone();
    assert!(matches!(
        schema.field_with_name("place").unwrap().data_type(),
        arrow::datatypes::DataType::FixedSizeList(_, 8448)
    ));

    let bad = tmp.path().join("bad.safetensors");
    std::fs::write(&bad, &first[..first.len() / 2]).unwrap();
    let err = hevpr_err(&[
        "encode",
        "--weights",
        bad.to_str().unwrap(),
        img.to_str().unwrap(),
        "--json",
    ]);
    assert!(err.contains("bad.safetensors"), "{err}");
    let err = hevpr_err(&["encode", "--weights", o, "/nonexistent.png", "--json"]);
    assert!(err.contains("/nonexistent.png"), "{err}");
}
