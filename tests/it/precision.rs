//! The bf16 encoder against f32: its descriptors of real tiles and photos, the two bf16 kernels against
//! each other, the precision a database records, and the refusals around it. The kernels are hevpr's
//! AVX512-BF16 one where the CPU has it without AMX, else Intel MKL's bf16 products (PyPI's `mkl` wheel,
//! which scripts/setup.sh installs and `HEVPR_MKL` names).

use crate::common::{bin, default_model, hevpr_err, hevpr_ok, sample, tiny_weights, upper_levels_recipe};
use hevpr::encoder::cpu::{bf16, mkl};
use hevpr::encoder::{preprocess, Encoder, Precision};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The bf16 kernels as the tests find them; a missing MKL, where it is needed, fails the test, naming
/// the fix.
fn require_bf16() {
    if let Err(e) = bf16::kernels() {
        panic!(
            "{e} (scripts/test.sh exports {}=build/venv-mkl/lib/libmkl_rt.so.3)",
            mkl::ENV
        );
    }
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| (*x as f64) * (*y as f64)).sum();
    let na: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    dot / (na * nb)
}

/// The tile images of `recipe`, cut by `hevpr tiles` into `dir/tiles`, in the tile index's order.
fn cut_tiles(dir: &Path, recipe: &Path) -> Vec<PathBuf> {
    let out = dir.join("tiles");
    hevpr_ok(&["tiles", recipe.to_str().unwrap(), "--out", out.to_str().unwrap(), "-q"]);
    let (index, _) = hevpr::tiles::read_tile_index(&out.join(hevpr::tiles::TILE_INDEX_FILE)).unwrap();
    index.into_iter().map(|t| out.join(t.path)).collect()
}

#[test]
fn bf16_descriptors_stay_within_cosine_0_999_of_f32_on_tiles_and_photos() {
    let Some(model) = default_model() else {
        return;
    };
    require_bf16();
    let tmp = tempfile::tempdir().unwrap();
    let tiles = cut_tiles(tmp.path(), &upper_levels_recipe(tmp.path(), &model));
    assert!(tiles.len() >= 16, "{} tiles", tiles.len());
    let step = tiles.len() / 16;
    let tiles: Vec<PathBuf> = tiles.into_iter().step_by(step).take(16).collect();
    let mut photos: Vec<PathBuf> = std::fs::read_dir(sample("queries"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "jpg"))
        .collect();
    photos.sort();
    assert!(photos.len() >= 16);
    let f32 = Encoder::load_with(&model, Precision::F32).unwrap();
    let bf16 = Encoder::load_with(&model, Precision::Bf16).unwrap();
    for (what, paths) in [("tiles", &tiles), ("photos", &photos)] {
        let images: Vec<_> = preprocess::open_each(paths).into_iter().map(|r| r.unwrap()).collect();
        let a = f32.encode_images(&images, 8).unwrap();
        let b = bf16.encode_images(&images, 8).unwrap();
        let mut differs = false;
        for (i, path) in paths.iter().enumerate() {
            for (kind, x, y) in [
                ("height", a.height_row(i), b.height_row(i)),
                ("place", a.place_row(i), b.place_row(i)),
            ] {
                let c = cosine(x, y);
                assert!(c >= 0.999, "{what} {}: {kind} cosine {c}", path.display());
                differs |= x != y;
            }
        }
        assert!(
            differs,
            "{what}: bf16 gave exactly the f32 descriptors, so it did not run"
        );
    }
}

fn manifest(db: &Path) -> serde_json::Value {
    serde_json::from_str(&hevpr_ok(&["info", db.to_str().unwrap(), "--json"])).unwrap()
}

#[test]
fn a_database_records_its_precision_and_refuses_another_without_a_rebuild() {
    require_bf16();
    let tmp = tempfile::tempdir().unwrap();
    let weights = tiny_weights(tmp.path());
    let r = upper_levels_recipe(tmp.path(), &weights);
    let (r, db) = (r.to_str().unwrap(), tmp.path().join("db"));
    let d = db.to_str().unwrap();
    hevpr_ok(&["build", r, "--out", d, "-q", "--precision", "bf16"]);
    assert_eq!(manifest(&db)["encoder"]["precision"], "bf16");
    // Same recipe and weights in another precision: other descriptors, so only --force rebuilds.
    let err = hevpr_err(&["build", r, "--out", d, "-q", "--precision", "f32"]);
    assert!(err.contains("--force"), "{err}");
    let err = hevpr_err(&[
        "update",
        d,
        "--imagery",
        sample("haiti_rgbn_5m_suba.tif").to_str().unwrap(),
        "--precision",
        "f32",
    ]);
    assert!(err.contains("built with precision bf16"), "{err}");
    assert_eq!(
        manifest(&db)["snapshot"],
        1,
        "a refused update leaves the database as it was"
    );
    // A rerun in the recorded precision adopts every shard.
    let again: serde_json::Value =
        serde_json::from_str(&hevpr_ok(&["build", r, "--out", d, "--json", "--precision", "bf16"])).unwrap();
    assert_eq!(again["summary"]["shards_written"], 0, "{again}");
    hevpr_ok(&["build", r, "--out", d, "-q", "--precision", "f32", "--force"]);
    assert_eq!(manifest(&db)["encoder"]["precision"], "f32");
}

#[test]
fn queries_in_either_precision_search_a_bf16_database_alike() {
    require_bf16();
    let tmp = tempfile::tempdir().unwrap();
    let weights = tiny_weights(tmp.path());
    let r = upper_levels_recipe(tmp.path(), &weights);
    let tiles = cut_tiles(tmp.path(), &r);
    let db = tmp.path().join("db");
    hevpr_ok(&[
        "build",
        r.to_str().unwrap(),
        "--out",
        db.to_str().unwrap(),
        "-q",
        "--precision",
        "bf16",
    ]);
    let picks: Vec<String> = tiles
        .iter()
        .step_by(7)
        .take(5)
        .map(|p| p.display().to_string())
        .collect();
    let run = |precision: &str| -> serde_json::Value {
        let mut args = vec![
            "query",
            db.to_str().unwrap(),
            "--full",
            "--json",
            "--precision",
            precision,
        ];
        args.extend(picks.iter().map(String::as_str));
        serde_json::from_str(&hevpr_ok(&args)).unwrap()
    };
    let (same, mixed) = (run("bf16"), run("f32"));
    for (s, m) in same["answers"]
        .as_array()
        .unwrap()
        .iter()
        .zip(mixed["answers"].as_array().unwrap())
    {
        assert_eq!(s["hits"][0]["tile_id"], m["hits"][0]["tile_id"]);
        let (a, b) = (
            s["hits"][0]["score"].as_f64().unwrap(),
            m["hits"][0]["score"].as_f64().unwrap(),
        );
        assert!((a - b).abs() < 0.01, "top scores {a} and {b}");
    }
}

#[test]
fn bf16_without_mkl_is_a_clear_error_and_auto_falls_back_to_f32() {
    let tmp = tempfile::tempdir().unwrap();
    let weights = tiny_weights(tmp.path());
    let photo = sample("queries/q0000.jpg");
    let no_mkl = [(mkl::ENV, "/nonexistent/libmkl_rt.so.3"), (bf16::ENV, "mkl")];
    let run = |precision: &str| encode_json(&no_mkl, &weights, precision, std::slice::from_ref(&photo));
    let bad = run("bf16");
    let err = String::from_utf8_lossy(&bad.stderr);
    assert_eq!(bad.status.code(), Some(2), "{err}");
    assert!(
        err.starts_with("hevpr: bf16 precision: ")
            && err.contains("--precision f32 (or auto) runs without it")
            && !err.contains("panicked"),
        "{err}"
    );
    assert!(
        err.contains("/nonexistent/libmkl_rt.so.3") && err.contains(mkl::ENV),
        "{err}"
    );
    let auto = run("auto");
    assert!(auto.status.success(), "{}", String::from_utf8_lossy(&auto.stderr));
    let v: serde_json::Value = serde_json::from_slice(&auto.stdout).unwrap();
    assert_eq!(v["precision"], "f32");
}

/// `hevpr encode --json --precision <precision>` of `photos`, with `env` set.
fn encode_json(env: &[(&str, &str)], weights: &Path, precision: &str, photos: &[PathBuf]) -> Output {
    Command::new(bin())
        .envs(env.iter().copied())
        .args([
            "encode",
            "--weights",
            weights.to_str().unwrap(),
            "--json",
            "--precision",
            precision,
        ])
        .args(photos)
        .output()
        .unwrap()
}

/// `hevpr encode --json` of `photos` in bf16 through the kernels `kernels` names: (height, place) rows.
fn encode_bf16_through(kernels: &str, weights: &Path, photos: &[PathBuf]) -> Vec<(Vec<f32>, Vec<f32>)> {
    let out = encode_json(&[(bf16::ENV, kernels)], weights, "bf16", photos);
    assert!(
        out.status.success(),
        "{kernels}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["precision"], "bf16");
    let floats = |x: &serde_json::Value| -> Vec<f32> {
        x.as_array()
            .unwrap()
            .iter()
            .map(|f| f.as_f64().unwrap() as f32)
            .collect()
    };
    v["descriptors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| (floats(&d["height"]), floats(&d["place"])))
        .collect()
}

#[test]
fn both_bf16_kernels_give_the_same_descriptors_and_need_no_mkl_on_avx512_bf16() {
    if !std::arch::is_x86_feature_detected!("avx512bf16") {
        eprintln!("skipped: this CPU has no AVX512-BF16, so only MKL runs bf16 here");
        return;
    }
    let Some(model) = default_model() else {
        return;
    };
    let photos: Vec<PathBuf> = (0..4).map(|i| sample(&format!("queries/q000{i}.jpg"))).collect();
    let own = encode_bf16_through("avx512bf16", &model, &photos);
    assert_eq!(own.len(), photos.len());
    // Without MKL (a missing library named), hevpr's kernel still runs bf16.
    let no_mkl = [(mkl::ENV, "/nonexistent/libmkl_rt.so.3"), (bf16::ENV, "avx512bf16")];
    let out = encode_json(&no_mkl, &model, "bf16", &photos[..1]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    require_bf16();
    if mkl::mkl().is_err() {
        return;
    }
    let theirs = encode_bf16_through("mkl", &model, &photos);
    for (i, ((h1, p1), (h2, p2))) in own.iter().zip(&theirs).enumerate() {
        let (ch, cp) = (cosine(h1, h2), cosine(p1, p2));
        assert!(
            ch >= 0.9999 && cp >= 0.9999,
            "photo {i}: height cosine {ch}, place {cp}"
        );
    }
}

#[test]
fn mkl_is_found_in_the_checkout_without_the_variable() {
    // scripts/setup.sh installs MKL into the checkout's build/venv-mkl; hevpr looks there as it looks for
    // the default weights, so a command run by hand after the scripts needs no variable.
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("build/venv-mkl/lib/libmkl_rt.so.3");
    assert!(venv.exists(), "{}: absent; run scripts/setup.sh", venv.display());
    let tmp = tempfile::tempdir().unwrap();
    let weights = tiny_weights(tmp.path());
    let photo = sample("queries/q0000.jpg");
    let out = Command::new(bin())
        .env_remove(mkl::ENV)
        .env(bf16::ENV, "mkl")
        .args([
            "encode",
            "--weights",
            weights.to_str().unwrap(),
            "--json",
            "--precision",
            "bf16",
        ])
        .arg(&photo)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["precision"], "bf16", "{v}");
}
