//! Training throughput: one step of each branch on cached adapter inputs (random values of the right
//! shapes), forward alone and forward + backward + AdamW, for ViT-S/14 at the paper's 32 x 2 batch; and
//! what a step would cost without the cache, when every view first runs the backbone. Run with
//! `cargo bench --bench train`; benches/train.sh runs the PyTorch peer in the same run.

use candle_core::{Device, Tensor};
use hevpr::encoder::weights::{expected_tensors, init_missing, Identity, Weights};
use hevpr::encoder::{Config, Encoder};
use hevpr::train::loss::{loss, MultiSimilarity};
use hevpr::train::optim::AdamW;
use hevpr::train::{BranchChoice, Trainee};
use std::collections::HashMap;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let cfg = Config::vits14();
    let mut tensors = HashMap::new();
    for (name, shape) in expected_tensors(&cfg) {
        if name.starts_with("backbone.") {
            tensors.insert(
                name,
                Tensor::ones(shape.as_slice(), candle_core::DType::F32, &Device::Cpu).unwrap(),
            );
        }
    }
    init_missing(&cfg, &mut tensors, 0).unwrap();
    let t = Trainee::new(&cfg, &tensors, BranchChoice::Both).unwrap();
    let mut opt = AdamW::new(&t.vars, 1e-4, 0.01).unwrap();
    let batch = 64;
    let tokens = cfg.grid() * cfg.grid() + 1;
    let inputs: Vec<Tensor> = (0..cfg.depth)
        .map(|_| Tensor::randn(0f32, 1.0, (batch, tokens, cfg.hidden), &Device::Cpu).unwrap())
        .collect();
    let labels: Vec<u64> = (0..batch as u64).map(|i| i / 2).collect();
    let ms = MultiSimilarity::default();
    let reps = 3;
    let encoder = Encoder::from_weights(
        Weights {
            config: cfg.clone(),
            identity: Identity {
                architecture: cfg.architecture.clone(),
                source: "bench".into(),
                seed: None,
                weights_sha256: String::new(),
                training: None,
            },
            tensors: tensors.clone(),
        },
        Device::Cpu,
        hevpr::encoder::Precision::F32,
    )
    .unwrap();
    let images = Tensor::randn(0f32, 1.0, (16, 3, cfg.image_size, cfg.image_size), &Device::Cpu).unwrap();
    let backbone: Vec<f64> = (0..reps)
        .map(|_| {
            let s = Instant::now();
            for _ in 0..batch / 16 {
                let blocks = encoder.model().blocks(&images).unwrap();
                encoder.model().branches().vpr_inputs(&blocks).unwrap();
            }
            s.elapsed().as_secs_f64()
        })
        .collect();
    let backbone = median(backbone);
    println!(
        "backbone to the adapter inputs, {batch} views in batches of 16: {backbone:.2} s ({:.1} views/s)",
        batch as f64 / backbone
    );
    for (name, place) in [("place (vpr + SALAD)", true), ("height (he + GeM)", false)] {
        let fwd = |x: &[Tensor]| {
            if place {
                t.branches.place(x, None)
            } else {
                t.branches.height(x, None)
            }
        };
        let forward: Vec<f64> = (0..reps)
            .map(|_| {
                let s = Instant::now();
                fwd(&inputs).unwrap();
                s.elapsed().as_secs_f64()
            })
            .collect();
        let step: Vec<f64> = (0..reps)
            .map(|_| {
                let s = Instant::now();
                let (l, _) = loss(&fwd(&inputs).unwrap(), &labels, &ms).unwrap();
                let g = l.backward().unwrap();
                opt.step(&t.vars, &g).unwrap();
                s.elapsed().as_secs_f64()
            })
            .collect();
        let (f, s) = (median(forward), median(step));
        println!(
            "{name}, batch {batch}: forward {:.2} s ({:.1} views/s), step {:.2} s ({:.1} views/s); without the cache {:.1} views/s",
            f,
            batch as f64 / f,
            s,
            batch as f64 / s,
            batch as f64 / (s + backbone)
        );
    }
}
