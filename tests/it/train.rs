//! `hevpr train`: one step against PyTorch, the loss and miner against pytorch-metric-learning, training
//! that helps on held-out ground, kill and resume, and the refusals.

use crate::common::*;
use candle_core::{Device, Tensor, Var};
use hevpr::encoder::weights;
use hevpr::train::loss::{loss, mine, MultiSimilarity};
use hevpr::train::optim::AdamW;
use hevpr::train::{BranchChoice, Trainee};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> HashMap<String, Tensor> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/encoder")
        .join(name);
    candle_core::safetensors::load(&p, &Device::Cpu).unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

/// Max |a - b| over max(|b|, floor): a relative error that tolerates entries near zero.
fn rel_err(a: &Tensor, b: &Tensor, floor: f32) -> f32 {
    let (a, b) = (values(a), values(b));
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(floor, |m, v| m.max(v.abs()));
    a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max) / scale
}

fn labels(t: &Tensor) -> Vec<u64> {
    values(t).iter().map(|&v| v as u64).collect()
}

#[test]
fn loss_and_miner_agree_with_pytorch_metric_learning() {
    let f = fixture("ms_loss.safetensors");
    let lab = labels(&f["labels"]);
    let e = Var::from_tensor(&f["embeddings"]).unwrap();
    let cos: Vec<f32> = values(&e.as_tensor().matmul(&e.as_tensor().t().unwrap()).unwrap());
    let mined = mine(&cos, &lab, 0.1);
    let as_mask = |t: &Tensor| values(t).iter().map(|&v| v > 0.5).collect::<Vec<_>>();
    assert_eq!(mined.positive, as_mask(&f["positive"]));
    assert_eq!(mined.negative, as_mask(&f["negative"]));
    assert!(mined.positives() > 0 && mined.negatives() > 0);
    let (l, _) = loss(e.as_tensor(), &lab, &MultiSimilarity::default()).unwrap();
    assert!(rel_err(&l.reshape(1).unwrap(), &f["loss"], 1e-6) < 1e-5);
    let g = l.backward().unwrap();
    let err = rel_err(g.get(e.as_tensor()).unwrap(), &f["grad"], 1e-6);
    assert!(err < 1e-4, "gradient: relative error {err}");
}

#[test]
fn one_step_matches_pytorch() {
    let f = fixture("train_step.safetensors");
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/encoder/tiny.safetensors");
    let w = weights::load(&path, &Device::Cpu).unwrap();
    let t = Trainee::new(&w.config, &w.tensors, BranchChoice::Both).unwrap();
    let inputs: Vec<Tensor> = (0..w.config.depth).map(|i| f[&format!("input.{i}")].clone()).collect();
    let ms = MultiSimilarity::default();
    let place = t.branches.place(&inputs, None).unwrap();
    let height = t.branches.height(&inputs, None).unwrap();
    let (lp, _) = loss(&place, &labels(&f["place_labels"]), &ms).unwrap();
    let (lh, _) = loss(&height, &labels(&f["height_labels"]), &ms).unwrap();
    assert!(
        rel_err(&lp.reshape(1).unwrap(), &f["loss.place"], 1e-6) < 1e-4,
        "place loss"
    );
    assert!(
        rel_err(&lh.reshape(1).unwrap(), &f["loss.height"], 1e-6) < 1e-4,
        "height loss"
    );
    let grads = (lp + lh).unwrap().backward().unwrap();
    let trained: Vec<&String> = t.vars.iter().map(|(n, _)| n).collect();
    let expected: Vec<String> = f
        .keys()
        .filter_map(|k| k.strip_prefix("grad.").map(String::from))
        .collect();
    assert_eq!(trained.len(), expected.len(), "trained tensors: {trained:?}");
    for (name, v) in &t.vars {
        let g = grads
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        let e = rel_err(g, &f[&format!("grad.{name}")], 1e-4);
        assert!(e < 1e-3, "gradient of {name}: relative error {e}");
    }
    let lr = values(&f["lr"])[0] as f64;
    let wd = values(&f["weight_decay"])[0] as f64;
    let mut opt = AdamW::new(&t.vars, lr, wd).unwrap();
    opt.step(&t.vars, &grads).unwrap();
    // The first AdamW step moves each entry by about lr * g / (|g| + eps): where the gradient is at the
    // rounding level (SALAD's score biases barely matter to Sinkhorn's normalised assignment) its sign is
    // noise, so those entries may move either way by lr.
    let lr = lr as f32;
    for (name, v) in &t.vars {
        let (a, b) = (values(v.as_tensor()), values(&f[&format!("after.{name}")]));
        let g = values(&f[&format!("grad.{name}")]);
        for ((x, y), gi) in a.iter().zip(&b).zip(&g) {
            let tol = if gi.abs() > 1e-5 { 0.05 * lr } else { 2.01 * lr };
            assert!(
                (x - y).abs() <= tol,
                "{name} after the step: {x} against {y} (gradient {gi})"
            );
        }
    }
}

/// The sample's lower levels with the tiny encoder, for quick runs.
fn tiny_recipe(dir: &Path) -> PathBuf {
    let w = tiny_weights(dir);
    sample_recipe(
        dir,
        &w,
        &[
            ("max_height_m = 600", "max_height_m = 300"),
            ("samples_per_level = 20", "samples_per_level = 6"),
        ],
    )
}

/// `hevpr train` on a small, quick configuration; `extra` adds flags or replaces these.
fn train_args<'a>(recipe: &'a str, out: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut a = vec!["train", recipe, "--out", out, "-q", "--no-dropout"];
    for (flag, value) in [
        ("--places-per-batch", "6"),
        ("--places-per-level", "12"),
        ("--photos-per-place", "2"),
        ("--val-places-per-level", "6"),
        ("--eval-queries", "0"),
    ] {
        if !extra.contains(&flag) {
            a.extend_from_slice(&[flag, value]);
        }
    }
    a.extend_from_slice(extra);
    a
}

fn training_json(out: &Path) -> serde_json::Value {
    let p = hevpr::train::report_dir(out).join("training.json");
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

#[test]
fn training_lowers_the_loss_and_raises_held_out_recall() {
    let dir = tempfile::tempdir().unwrap();
    let recipe = tiny_recipe(dir.path());
    let out = dir.path().join("w.safetensors");
    let (r, o) = (recipe.to_str().unwrap(), out.to_str().unwrap());
    hevpr_ok(&train_args(
        r,
        o,
        &[
            "--steps",
            "60",
            "--lr",
            "1e-3",
            "--seed",
            "1",
            "--places-per-batch",
            "8",
            "--places-per-level",
            "24",
            "--val-places-per-level",
            "12",
            "--val-every",
            "20",
            "--eval-queries",
            "12",
        ],
    ));
    let j = training_json(&out);
    let hist = j["history"].as_array().unwrap();
    let mean =
        |s: &[serde_json::Value], k: &str| s.iter().map(|l| l[k].as_f64().unwrap()).sum::<f64>() / s.len() as f64;
    for k in ["place_loss", "height_loss"] {
        let (first, last) = (mean(&hist[..8], k), mean(&hist[hist.len() - 8..], k));
        assert!(last < first, "{k}: first steps {first:.4}, last {last:.4}");
    }
    let val = j["validation"].as_array().unwrap();
    let (v0, v1) = (&val[0], val.last().unwrap());
    // Place recall rises on held-out ground; height recall of this tiny random backbone moves by a few
    // photos either way in 60 steps, so it is held to the mean of both.
    let r1 = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap();
    let mean = |v: &serde_json::Value| (r1(v, "place_r1_100m") + r1(v, "height_r1_level")) / 2.0;
    assert!(
        r1(v1, "place_r1_100m") > r1(v0, "place_r1_100m"),
        "held-out place R@1: before {v0}, after {v1}"
    );
    assert!(mean(v1) > mean(v0), "held-out mean R@1: before {v0}, after {v1}");
    // An ordinary weights file with its provenance, and the report beside it.
    let w = weights::load(&out, &Device::Cpu).unwrap();
    let t = w.identity.training.expect("training provenance");
    assert_eq!((t.holdout.as_str(), t.steps, t.seed), ("east", 60, 1));
    assert!(t.final_place_loss.is_some() && t.final_height_loss.is_some());
    let report = hevpr::train::report_dir(&out);
    for f in [
        "curves.png",
        "val-queries/queries.csv",
        "untrained/report.md",
        "trained/report.md",
        "training.json",
    ] {
        assert!(report.join(f).exists(), "{f}");
    }
    let inspect = hevpr_ok(&["weights", "inspect", o]);
    assert!(inspect.contains("hevpr train"), "{inspect}");
}

#[test]
fn height_branch_alone_leaves_the_place_branch_as_it_started() {
    // Stage 2 of scripts/train-default.sh: `--branch he` from trained weights.
    let dir = tempfile::tempdir().unwrap();
    let recipe = tiny_recipe(dir.path());
    let start = tiny_weights(dir.path());
    let out = dir.path().join("he.safetensors");
    let (r, o) = (recipe.to_str().unwrap(), out.to_str().unwrap());
    hevpr_ok(&train_args(
        r,
        o,
        &[
            "--init",
            start.to_str().unwrap(),
            "--branch",
            "he",
            "--steps",
            "6",
            "--lr",
            "1e-3",
            "--val-every",
            "3",
        ],
    ));
    let (a, b) = (
        weights::load(&start, &Device::Cpu).unwrap(),
        weights::load(&out, &Device::Cpu).unwrap(),
    );
    let (mut he_changed, mut vpr) = (0, 0);
    for (name, t) in &a.tensors {
        let same = values(t) == values(&b.tensors[name]);
        if name.starts_with("branches.vpr.") || name.starts_with("backbone.") {
            assert!(same, "{name} changed");
            vpr += name.starts_with("branches.vpr.") as usize;
        } else if name.starts_with("branches.he.") && !name.contains("norm_a") && !same {
            he_changed += 1;
        }
    }
    assert!(
        vpr > 0 && he_changed > 0,
        "{vpr} place tensors, {he_changed} height tensors changed"
    );
    let t = b.identity.training.expect("training provenance");
    assert!(t.final_place_loss.is_none() && t.final_height_loss.is_some());
    // The place branch is not validated, rather than validated at zero.
    let j = training_json(&out);
    for v in j["validation"].as_array().unwrap() {
        assert!(v["place_r1_100m"].is_null() && v["height_r1_level"].is_f64(), "{v}");
    }
}

#[test]
fn resume_after_kill_equals_an_uninterrupted_run() {
    let dir = tempfile::tempdir().unwrap();
    let recipe = tiny_recipe(dir.path());
    let (a, b) = (dir.path().join("a.safetensors"), dir.path().join("b.safetensors"));
    let r = recipe.to_str().unwrap();
    // With dropout on: its masks come from the seed and the step, so a resumed run replays them.
    let args = |out: &Path| -> Vec<String> {
        let mut v: Vec<String> = train_args(
            r,
            out.to_str().unwrap(),
            &["--steps", "24", "--checkpoint-every", "4", "--val-every", "8"],
        )
        .into_iter()
        .map(String::from)
        .collect();
        v.retain(|a| a != "--no-dropout");
        v
    };
    let a_args = args(&a);
    hevpr_ok(&a_args.iter().map(String::as_str).collect::<Vec<_>>());
    let b_args = args(&b);
    let ckpt = hevpr::train::work_dir(&b).join("checkpoint.safetensors");
    let mut child = std::process::Command::new(bin()).args(&b_args).spawn().unwrap();
    let start = std::time::Instant::now();
    while !ckpt.exists() && start.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(ckpt.exists(), "no checkpoint before the kill");
    assert!(!b.exists(), "killed before the end");
    let mut resumed: Vec<&str> = b_args.iter().map(String::as_str).collect();
    resumed.push("--resume");
    hevpr_ok(&resumed);
    let (wa, wb) = (
        weights::load(&a, &Device::Cpu).unwrap(),
        weights::load(&b, &Device::Cpu).unwrap(),
    );
    for (name, t) in &wa.tensors {
        assert_eq!(values(t), values(&wb.tensors[name]), "{name} differs after the resume");
    }
}

#[test]
fn bad_training_runs_are_refused_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let recipe = tiny_recipe(dir.path());
    let out = dir.path().join("w.safetensors");
    let (r, o) = (recipe.to_str().unwrap(), out.to_str().unwrap());
    // A holdout over the whole area leaves nothing to train on.
    let e = hevpr_err(&train_args(r, o, &["--holdout=-1e9,-1e9,1e9,1e9"]));
    assert!(e.contains("leaves no training ground"), "{e}");
    // More places per batch than the ground holds.
    let e = hevpr_err(&train_args(r, o, &["--places-per-batch", "5000"]));
    assert!(
        e.contains("fewer than the 5000 places per batch") && e.ends_with("--places-per-batch sets it\n"),
        "{e}"
    );
    // A learning rate that diverges stops with the last good checkpoint kept.
    let e = hevpr_err(&train_args(
        r,
        o,
        &["--lr", "1e30", "--steps", "20", "--checkpoint-every", "1"],
    ));
    assert!(e.contains("diverged at step") && e.contains("checkpoint"), "{e}");
    assert!(!out.exists(), "no weights from a diverged run");
    // A full disk while caching.
    let work = dir.path().join("full");
    std::fs::create_dir_all(work.join("cache")).unwrap();
    std::os::unix::fs::symlink("/dev/full", work.join("cache/train.f16")).unwrap();
    let e = hevpr_err(&train_args(r, o, &["--work", work.to_str().unwrap()]));
    assert!(e.contains("train.f16") && e.contains("No space left"), "{e}");
    // Start weights that are not an HE-VPR weights file.
    let hf = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/encoder/tiny_hf.safetensors");
    let e = hevpr_err(&train_args(r, o, &["--init", hf.to_str().unwrap()]));
    assert!(
        e.contains("tiny_hf.safetensors") && e.contains("not an hevpr weights file"),
        "{e}"
    );
    // Resuming a checkpoint with start weights of another architecture (the fixture's heads are smaller).
    hevpr_ok(&train_args(r, o, &["--steps", "2"]));
    let other = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/encoder/tiny.safetensors");
    let e = hevpr_err(&train_args(
        r,
        o,
        &["--steps", "4", "--resume", "--init", other.to_str().unwrap()],
    ));
    assert!(
        e.contains("checkpoint.safetensors") && e.contains("another architecture"),
        "{e}"
    );
}
