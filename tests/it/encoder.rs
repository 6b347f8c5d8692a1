//! The Rust encoder against the independent PyTorch reference (tests/fixtures/encoder/gen_fixtures.py):
//! every block output, both branch outputs and both descriptors; each weights importer on a file in its
//! real container format; position-embedding interpolation; preprocessing; malformed weights.

use crate::common::default_model;
use candle_core::{Device, Tensor};
use hevpr::encoder::weights::onnx;
use hevpr::encoder::weights::{self, import_ckpt, import_hf, import_meta_pth, Weights};
use hevpr::encoder::{preprocess, Config, Encoder};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/encoder")
        .join(name)
}

fn expected(name: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture(name), &Device::Cpu).unwrap()
}

/// ||a - b|| / ||b||.
fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims());
    let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
    let num: f64 = a
        .iter()
        .zip(&b)
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum::<f64>().sqrt();
    num / den
}

fn check_trace(enc: &Encoder, exp: &HashMap<String, Tensor>, tol: f64) {
    let t = enc.model().trace(&exp["input"]).unwrap();
    for (i, b) in t.blocks.iter().enumerate() {
        let e = rel_err(b, &exp[&format!("blocks.{i}")]);
        assert!(e <= tol, "block {i}: relative error {e}");
    }
    for (name, got) in [
        ("he", &t.he),
        ("vpr", &t.vpr),
        ("height", &t.height),
        ("place", &t.place),
    ] {
        let e = rel_err(got, &exp[name]);
        assert!(e <= tol, "{name}: relative error {e}");
    }
}

#[test]
fn tiny_model_matches_pytorch() {
    let enc = Encoder::load(&fixture("tiny.safetensors")).unwrap();
    assert_eq!(enc.config, Config::tiny());
    check_trace(&enc, &expected("tiny_expected.safetensors"), 1e-4);
}

#[test]
fn default_model_matches_pytorch() {
    // The ViT-S default model (scripts/default-model.sh); CI makes it, elsewhere the test says so and ends.
    let Some(model) = default_model() else {
        return;
    };
    let enc = Encoder::load(&model).unwrap();
    assert_eq!(enc.config.architecture, "vits14");
    check_trace(&enc, &expected("vits_expected.safetensors"), 1e-4);
}

fn native() -> Weights {
    weights::load(&fixture("tiny.safetensors"), &Device::Cpu).unwrap()
}

/// Descriptors of the tiny input with `tensors` in place of the native file's.
fn descriptors_with(replace: HashMap<String, Tensor>, cfg: Config) -> (Tensor, Tensor) {
    let mut w = native();
    w.config = cfg;
    for (k, v) in replace {
        w.tensors.insert(k, v);
    }
    let path = Path::new("test");
    w.tensors = weights::check(path, &w.config, w.tensors).unwrap();
    let enc = Encoder::from_weights(w, Device::Cpu, hevpr::encoder::Precision::F32).unwrap();
    enc.model()
        .forward(&expected("tiny_expected.safetensors")["input"])
        .unwrap()
}

fn assert_same_descriptors(got: (Tensor, Tensor), what: &str) {
    let exp = expected("tiny_expected.safetensors");
    assert!(rel_err(&got.0, &exp["height"]) <= 1e-4, "{what}: height");
    assert!(rel_err(&got.1, &exp["place"]) <= 1e-4, "{what}: place");
}

#[test]
fn meta_pth_importer() {
    let t = import_meta_pth(&fixture("tiny_meta.pth")).unwrap();
    assert!(t.contains_key("backbone.blocks.1.attn.qkv.weight"));
    let err = weights::infer_config(&fixture("tiny_meta.pth"), &t, None)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("backbone width 48 matches no preset"), "{err}");
    let cfg = weights::infer_config(&fixture("tiny_meta.pth"), &t, Some(4)).unwrap();
    assert_eq!(
        (cfg.hidden, cfg.depth, cfg.heads, cfg.pos_grid, cfg.mlp_ratio),
        (48, 2, 4, 5, 4)
    );
    assert_same_descriptors(descriptors_with(t, Config::tiny()), "pth");
}

#[test]
fn hf_safetensors_importer() {
    let t = import_hf(&fixture("tiny_hf.safetensors")).unwrap();
    assert_eq!(t.keys().filter(|k| k.starts_with("backbone.")).count(), 4 + 2 + 2 * 14);
    assert_same_descriptors(descriptors_with(t, Config::tiny()), "hf");
}

#[test]
fn onnx_importer() {
    let t = onnx::import_onnx(&fixture("tiny.onnx")).unwrap();
    assert_eq!(t["backbone.pos_embed"].dims(), &[1, 26, 48]);
    assert_same_descriptors(descriptors_with(t, Config::tiny()), "onnx");
}

#[test]
fn lightning_ckpt_importer() {
    let mut t = import_ckpt(&fixture("tiny_he.ckpt"), "he").unwrap();
    assert!(
        t.contains_key("branches.he.aggregator.fc.weight"),
        "the older `classfier.` prefix maps to the head"
    );
    assert!(!t.keys().any(|k| k.contains("mona_adapter_attn") || k.contains("ls_a")));
    t.extend(import_ckpt(&fixture("tiny_vpr.ckpt"), "vpr").unwrap());
    // Replace every branch and head tensor of the native file with the imported ones.
    let w = native();
    let n_branch = w.tensors.keys().filter(|k| k.starts_with("branches.")).count();
    assert_eq!(t.keys().filter(|k| k.starts_with("branches.")).count(), n_branch);
    assert_same_descriptors(descriptors_with(t, Config::tiny()), "ckpt");
}

#[test]
fn native_file_round_trips_byte_for_byte() {
    let tmp = tempfile::tempdir().unwrap();
    let w = native();
    let (a, b) = (tmp.path().join("a.safetensors"), tmp.path().join("b.safetensors"));
    let sha_a = weights::save(&a, &w).unwrap();
    let sha_b = weights::save(&b, &w).unwrap();
    assert_eq!(sha_a, sha_b);
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let side: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(weights::sidecar_path(&a)).unwrap()).unwrap();
    assert_eq!(side["sha256"], sha_a);
    assert_eq!(side["architecture"], "tiny");
    let back = Encoder::load(&a).unwrap();
    check_trace(&back, &expected("tiny_expected.safetensors"), 1e-4);
    assert_eq!(back.identity.weights_sha256, sha_a);
}

#[test]
fn position_embedding_interpolation_matches_pytorch() {
    let f = expected("pos_embed_37_to_16.safetensors");
    let table: Vec<f32> = f["table"].flatten_all().unwrap().to_vec1().unwrap();
    let out = hevpr::encoder::pos_embed::interpolate_dinov2(&table, 37, 4, 16);
    let got = Tensor::from_vec(out, (1, 16, 16, 4), &Device::Cpu).unwrap();
    let e = rel_err(&got, &f["out"]);
    assert!(e < 1e-5, "relative error {e}");
}

#[test]
fn preprocessing_agrees_with_torchvision() {
    let img = preprocess::open(&fixture("preprocess_input.png")).unwrap();
    let t = preprocess::batch(&[img], 224, &Device::Cpu)
        .unwrap()
        .squeeze(0)
        .unwrap();
    let exp = &expected("preprocess_expected.safetensors")["out"];
    let a: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = exp.flatten_all().unwrap().to_vec1().unwrap();
    let mean_abs = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum::<f32>() / a.len() as f32;
    // One 8-bit step is 1 / 255 / 0.225 = 0.017 in normalised units.
    assert!(mean_abs < 0.02, "mean absolute difference {mean_abs}");
    assert!(rel_err(&t, exp) < 0.02, "relative error {}", rel_err(&t, exp));
}

#[test]
fn malformed_weights_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let good = std::fs::read(fixture("tiny.safetensors")).unwrap();
    let truncated = tmp.path().join("truncated.safetensors");
    std::fs::write(&truncated, &good[..good.len() / 2]).unwrap();
    let msg = Encoder::load(&truncated).err().unwrap().to_string();
    assert!(msg.contains("truncated.safetensors"), "{msg}");

    let w = native();
    let mut missing = w.tensors.clone();
    missing.remove("branches.vpr.aggregator.dust_bin");
    let msg = weights::check(Path::new("m.safetensors"), &w.config, missing)
        .err()
        .unwrap()
        .to_string();
    assert_eq!(
        msg,
        "m.safetensors: missing tensor branches.vpr.aggregator.dust_bin (expected shape [])"
    );

    let mut shaped = w.tensors.clone();
    shaped.insert(
        "backbone.blocks.0.attn.qkv.weight".into(),
        Tensor::zeros((10, 48), candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    let msg = weights::check(Path::new("s.safetensors"), &w.config, shaped)
        .err()
        .unwrap()
        .to_string();
    assert_eq!(
        msg,
        "s.safetensors: tensor backbone.blocks.0.attn.qkv.weight has shape [10, 48] where [144, 48] is expected"
    );

    let mut typed = w.tensors.clone();
    typed.insert(
        "backbone.norm.bias".into(),
        Tensor::zeros(48, candle_core::DType::I64, &Device::Cpu).unwrap(),
    );
    let msg = weights::check(Path::new("d.safetensors"), &w.config, typed)
        .err()
        .unwrap()
        .to_string();
    assert!(
        msg.contains("d.safetensors: tensor backbone.norm.bias has dtype I64"),
        "{msg}"
    );

    let garbage = tmp.path().join("garbage.pth");
    std::fs::write(&garbage, b"not a zip").unwrap();
    let msg = import_meta_pth(&garbage).err().unwrap().to_string();
    assert!(msg.contains("garbage.pth: not a readable PyTorch checkpoint"), "{msg}");
    let msg = onnx::import_onnx(&fixture("tiny.safetensors"))
        .err()
        .unwrap()
        .to_string();
    assert!(msg.contains("tiny.safetensors"), "{msg}");
    let msg = import_ckpt(&fixture("tiny_meta.pth"), "he").err().unwrap().to_string();
    assert!(msg.contains("tiny_meta.pth"), "{msg}");
}

#[test]
fn reads_jpeg_png_and_tiff_in_8_and_16_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let src = image::open(fixture("preprocess_input.png")).unwrap().to_rgb8();
    let wide: image::ImageBuffer<image::Rgb<u16>, Vec<u16>> =
        image::ImageBuffer::from_fn(src.width(), src.height(), |x, y| {
            image::Rgb(src.get_pixel(x, y).0.map(|v| v as u16 * 257))
        });
    let paths = [
        tmp.path().join("a.tif"),
        tmp.path().join("b16.tif"),
        tmp.path().join("c.jpg"),
        tmp.path().join("d.png"),
    ];
    src.save(&paths[0]).unwrap();
    wide.save(&paths[1]).unwrap();
    src.save(&paths[2]).unwrap();
    image::DynamicImage::ImageRgb8(src.clone())
        .to_luma16()
        .save(&paths[3])
        .unwrap();
    let base = preprocess::open(&fixture("preprocess_input.png")).unwrap();
    for (p, tol) in [(&paths[0], 1e-6), (&paths[1], 1e-6), (&paths[2], 0.05)] {
        let img = preprocess::open(p).unwrap();
        assert_eq!(img.dimensions(), base.dimensions());
        let diff = img
            .as_raw()
            .iter()
            .zip(base.as_raw())
            .map(|(a, b)| (a - b).abs())
            .sum::<f32>()
            / img.as_raw().len() as f32;
        assert!(diff <= tol, "{}: mean difference {diff}", p.display());
    }
    let grey = preprocess::open(&paths[3]).unwrap();
    assert!(
        grey.pixels().all(|p| p.0[0] == p.0[1] && p.0[1] == p.0[2]),
        "16-bit grey becomes grey RGB"
    );
    let err = preprocess::open(&fixture("gen_fixtures.py")).err().unwrap();
    assert!(!err.is_empty());
}
