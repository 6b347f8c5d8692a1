//! Encoder throughput: images per second for ViT-S/14 and ViT-B/14 at batch 1 and 16 (weights of the
//! right shapes; speed does not depend on their values), the machine's f32 matmul rate through the same
//! candle path, the fraction of it the encoder reaches, and where the time goes. Run with
//! `cargo bench --bench encoder`; benches/encoder.sh runs the PyTorch peer in the same run.

use candle_core::{DType, Device, Tensor};
use hevpr::encoder::weights::{expected_tensors, Identity, Weights};
use hevpr::encoder::{Config, Encoder};
use std::collections::HashMap;
use std::time::Instant;

fn model(cfg: &Config) -> Encoder {
    let mut tensors = HashMap::new();
    for (name, shape) in expected_tensors(cfg) {
        let v = if name.ends_with(".p") { 3.0 } else { 0.01 };
        tensors.insert(name, Tensor::full(v as f32, shape.as_slice(), &Device::Cpu).unwrap());
    }
    let identity = Identity {
        architecture: cfg.architecture.clone(),
        source: "bench".into(),
        seed: None,
        weights_sha256: String::new(),
        training: None,
    };
    Encoder::from_weights(
        Weights {
            config: cfg.clone(),
            identity,
            tensors,
        },
        Device::Cpu,
    )
    .unwrap()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let dev = Device::Cpu;
    let n = 2048;
    let a = Tensor::randn(0f32, 1.0, (n, n), &dev).unwrap();
    let b = Tensor::randn(0f32, 1.0, (n, n), &dev).unwrap();
    a.matmul(&b).unwrap();
    let runs: Vec<f64> = (0..5)
        .map(|_| {
            let t = Instant::now();
            a.matmul(&b).unwrap();
            t.elapsed().as_secs_f64()
        })
        .collect();
    let gflops = 2.0 * (n as f64).powi(3) / median(runs) / 1e9;
    println!("candle matmul f32 {n}x{n}x{n}: {gflops:.1} GFLOP/s");
    for cfg in [Config::vits14(), Config::vitb14()] {
        let enc = model(&cfg);
        for batch in [1usize, 16] {
            let x = Tensor::randn(0f32, 1.0, (batch, 3, 224, 224), &dev)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap();
            enc.encode_tensor(&x).unwrap();
            let reps = if batch == 1 { 5 } else { 2 };
            let times: Vec<f64> = (0..reps)
                .map(|_| {
                    let t = Instant::now();
                    enc.encode_tensor(&x).unwrap();
                    t.elapsed().as_secs_f64()
                })
                .collect();
            let s = median(times);
            let ips = batch as f64 / s;
            let achieved = cfg.flops_per_image() * ips / 1e9;
            println!(
                "candle {} batch={batch} seconds={s:.3} images_per_s={ips:.2} GFLOP/s={achieved:.1} ({:.0}% of matmul rate)",
                cfg.architecture,
                100.0 * achieved / gflops
            );
        }
        let x = Tensor::randn(0f32, 1.0, (16, 3, 224, 224), &dev).unwrap();
        let prof = enc.model().profile(&x).unwrap();
        let total: f64 = prof.iter().map(|(_, d)| d.as_secs_f64()).sum();
        let parts: Vec<String> = prof
            .iter()
            .map(|(n, d)| format!("{n} {:.0}%", 100.0 * d.as_secs_f64() / total))
            .collect();
        println!("candle {} batch=16 profile: {}", cfg.architecture, parts.join(", "));
    }
}
