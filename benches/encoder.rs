//! Encoder throughput: images per second for ViT-S/14 and ViT-B/14 at batch 1 and 16 in f32 and, where
//! bf16 kernels load, bf16 (`$HEVPR_BF16_KERNELS` picks them; weights of the right shapes; speed does not depend on their values), the machine's
//! f32 and bf16 matmul rates through the same paths, the fraction of them the encoder reaches, the rate
//! of each of a block's linear layers at batch 1 and 16 (candle's f32 product, hevpr's f32 layer where
//! the CPU has AVX-512, its bf16 layer), and where the time goes. Run with `cargo bench
//! --bench encoder`; benches/encoder.sh runs the PyTorch peer and MKL's sgemm in the same run.

use candle_core::{Device, Tensor};
use hevpr::encoder::cpu::{bf16, packed::PackedLinear};
use hevpr::encoder::weights::{expected_tensors, Identity, Weights};
use hevpr::encoder::{Bf16Hardware, Config, Encoder, Precision};
use std::collections::HashMap;
use std::time::Instant;

fn model(cfg: &Config, precision: Precision) -> Encoder {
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
        precision,
    )
    .unwrap()
}

/// The products of one backbone block's linear layers at `batch` images: name, rows, outputs, inputs
/// (benches/mkl_sgemm.py times MKL's on the same shapes at batch 16).
fn linear_shapes(cfg: &Config, batch: usize) -> [(&'static str, usize, usize, usize); 4] {
    let m = batch * (cfg.grid() * cfg.grid() + 1);
    let (d, mlp) = (cfg.hidden, cfg.hidden * cfg.mlp_ratio);
    [
        ("qkv", m, 3 * d, d),
        ("proj", m, d, d),
        ("fc1", m, mlp, d),
        ("fc2", m, d, mlp),
    ]
}

/// The median, as Python's `statistics.median` takes it (the mean of the middle two of an even count).
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let h = v.len() / 2;
    if v.len().is_multiple_of(2) {
        (v[h - 1] + v[h]) / 2.0
    } else {
        v[h]
    }
}

fn seconds(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    median(
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

/// 12 independent chains of 512-bit f32 multiply-adds (a register block's accumulators), `iters` steps
/// each, nothing loaded or stored.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn multiply_adds(iters: usize) -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_setzero_ps(); 12];
    let (a, b) = (_mm512_set1_ps(1.000_000_1), _mm512_set1_ps(0.999_999_9));
    for _ in 0..iters {
        for x in acc.iter_mut() {
            *x = _mm512_fmadd_ps(*x, a, b);
        }
    }
    acc.iter().map(|&x| _mm512_reduce_add_ps(x)).sum()
}

/// The f32 multiply-add peak (GFLOP/s) on one thread and on `threads` at once, measured now: on a
/// shared host the second core gives anything from a tenth of a core to a whole one within a minute
/// (benches/README.md), which moves every ratio taken against a peer that scales otherwise.
fn fma_peak(threads: usize) -> Option<(f64, f64)> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        let iters = 20_000_000;
        let rate = |threads: usize| {
            let t = Instant::now();
            std::thread::scope(|s| {
                for _ in 0..threads {
                    // SAFETY: the CPU has AVX-512F, checked above.
                    s.spawn(|| std::hint::black_box(unsafe { multiply_adds(iters) }));
                }
            });
            (threads * iters * 12 * 32) as f64 / t.elapsed().as_secs_f64() / 1e9
        };
        return Some((rate(1), rate(threads)));
    }
    None
}

fn main() {
    let threads = rayon::current_num_threads();
    match fma_peak(threads) {
        Some((one, all)) => println!(
            "machine f32 FMA peak: 1 thread {one:.1} GFLOP/s, {threads} threads {all:.1} GFLOP/s ({:.2}x)",
            all / one
        ),
        None => println!("machine f32 FMA peak skipped: no AVX-512"),
    }
    // `cargo bench --bench encoder -- peak` measures only that, for benches/paired.sh.
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    if args.first().is_some_and(|a| a == "peak") {
        return;
    }
    let dev = Device::Cpu;
    // Not 2048: rows 4 KiB apart alias in the cache, which understated hevpr's kernels.
    let n = 2000;
    let flops = 2.0 * (n as f64).powi(3);
    let a = Tensor::randn(0f32, 1.0, (n, n), &dev).unwrap();
    let b = Tensor::randn(0f32, 1.0, (n, n), &dev).unwrap();
    let f32_rate = flops / seconds(5, || drop(a.matmul(&b).unwrap())) / 1e9;
    println!("candle matmul f32 {n}x{n}x{n}: {f32_rate:.1} GFLOP/s");
    let hw = Bf16Hardware::detect();
    let mut precisions = vec![(Precision::F32, f32_rate)];
    match bf16::kernels() {
        Ok(k) => {
            let w: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
            let op = PackedLinear::bf16(k, &w, None, n, n);
            let rate = flops / seconds(5, || drop(a.apply_op1_no_bwd(&op).unwrap())) / 1e9;
            println!(
                "bf16 matmul {n}x{n}x{n}: {rate:.1} GFLOP/s (AMX {}, AVX512-BF16 {}; {k})",
                hw.amx, hw.avx512_bf16
            );
            precisions.push((Precision::Bf16, rate));
        }
        Err(e) => println!("bf16 skipped: {e}"),
    }
    // `cargo bench --bench encoder -- vits14` measures one architecture (cargo passes `--bench` too);
    // `-- vits14 16` only its encodes at batch 16 (no layer rates, no profile), for benches/paired.sh.
    let only = args.first();
    let one_batch: Option<usize> = args.get(1).map(|b| b.parse().expect("a batch size"));
    for cfg in [Config::vits14(), Config::vitb14()] {
        if only.is_some_and(|o| *o != cfg.architecture) {
            continue;
        }
        let batches = one_batch.map_or(vec![1, 16], |b| vec![b]);
        let layer_batches: &[usize] = if one_batch.is_some() { &[] } else { &[1, 16] };
        for &batch in layer_batches {
            for (name, m, n, k) in linear_shapes(&cfg, batch) {
                let a = Tensor::randn(0f32, 1.0, (m, k), &dev).unwrap();
                let w = Tensor::randn(0f32, 1.0, (n, k), &dev).unwrap();
                let flop = 2.0 * (m * n * k) as f64;
                let wt = w.t().unwrap();
                let mut rates = vec![format!(
                    "candle {:.1}",
                    flop / seconds(5, || drop(a.matmul(&wt).unwrap())) / 1e9
                )];
                let wv: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
                let mut layers = vec![("hevpr f32", PackedLinear::f32(&wv, None, n, k))];
                if let Ok(kernels) = bf16::kernels() {
                    layers.push(("hevpr bf16", Some(PackedLinear::bf16(kernels, &wv, None, n, k))));
                }
                for (what, layer) in layers {
                    if let Some(op) = layer {
                        let s = seconds(5, || drop(a.apply_op1_no_bwd(&op).unwrap()));
                        rates.push(format!("{what} {:.1}", flop / s / 1e9));
                    }
                }
                println!(
                    "linear {} batch={batch} {name} {m}x{n}x{k} GFLOP/s: {}",
                    cfg.architecture,
                    rates.join(", ")
                );
            }
        }
        for &(precision, rate) in &precisions {
            let enc = model(&cfg, precision);
            for &batch in &batches {
                let x = Tensor::randn(0f32, 1.0, (batch, 3, 224, 224), &dev).unwrap();
                let reps = if batch == 1 { 5 } else { 2 };
                let s = seconds(reps, || drop(enc.encode_tensor(&x).unwrap()));
                let ips = batch as f64 / s;
                let achieved = cfg.flops_per_image() * ips / 1e9;
                println!(
                    "candle {} {precision} batch={batch} seconds={s:.3} images_per_s={ips:.2} GFLOP/s={achieved:.1} ({:.0}% of its matmul rate)",
                    cfg.architecture,
                    100.0 * achieved / rate
                );
            }
            if one_batch.is_some() {
                continue;
            }
            for (batch, reps) in [(1usize, 8usize), (16, 1)] {
                let x = Tensor::randn(0f32, 1.0, (batch, 3, 224, 224), &dev).unwrap();
                let mut prof = enc.model().profile(&x).unwrap();
                for _ in 1..reps {
                    for ((_, sum), (_, d)) in prof.iter_mut().zip(enc.model().profile(&x).unwrap()) {
                        *sum += d;
                    }
                }
                let total: f64 = prof.iter().map(|(_, d)| d.as_secs_f64()).sum();
                let parts: Vec<String> = prof
                    .iter()
                    .map(|(n, d)| format!("{n} {:.0}%", 100.0 * d.as_secs_f64() / total))
                    .collect();
                println!(
                    "candle {} {precision} batch={batch} profile ({:.1} ms per pass): {}",
                    cfg.architecture,
                    1e3 * total / reps as f64,
                    parts.join(", ")
                );
            }
        }
    }
}
