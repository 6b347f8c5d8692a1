//! The authors' initialisation of the branch and head tensors a file lacks.

use super::expected_tensors;
use crate::encoder::Config;
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;

/// The authors' initialisation of whatever `tensors` lack among the branch and head tensors: trunc-normal
/// (std 0.02) linear weights with zero bias, PyTorch-default convolutions, LayerNorms at (1, 0), Mona's
/// gamma 1e-6 and gammax 1, GeM p = 3, SALAD's dust_bin = 1. Draws come from ChaCha8 seeded with `seed`,
/// tensor by tensor in name order, so the same seed gives the same values.
pub fn init_missing(cfg: &Config, tensors: &mut HashMap<String, Tensor>, seed: u64) -> candle_core::Result<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut made = 0;
    let expected = expected_tensors(cfg);
    for (name, shape) in &expected {
        if tensors.contains_key(name) || name.starts_with("backbone.") {
            continue;
        }
        let n: usize = shape.iter().product();
        let leaf = name.rsplit('.').next().unwrap_or("");
        let is_conv = shape.len() == 4
            || (leaf == "bias"
                && expected
                    .get(&name.replace(".bias", ".weight"))
                    .is_some_and(|s| s.len() == 4));
        let norm_like = name.contains("norm") || leaf == "gammax";
        let values: Vec<f32> = if leaf == "p" {
            vec![3.0]
        } else if leaf == "dust_bin" {
            vec![1.0]
        } else if leaf == "gamma" {
            vec![1e-6; n]
        } else if norm_like {
            vec![if leaf == "bias" { 0.0 } else { 1.0 }; n]
        } else if is_conv {
            let wshape = &expected[&name.replace(".bias", ".weight")];
            let groups_in = wshape[1] * wshape[2] * wshape[3];
            let bound = 1.0 / (groups_in as f64).sqrt();
            (0..n).map(|_| rng.random_range(-bound..bound) as f32).collect()
        } else if leaf == "bias" {
            vec![0.0; n]
        } else {
            (0..n).map(|_| trunc_normal(&mut rng, 0.02)).collect()
        };
        tensors.insert(name.clone(), Tensor::from_vec(values, shape.as_slice(), &Device::Cpu)?);
        made += 1;
    }
    Ok(made)
}

/// timm's trunc_normal_(std, a=-2, b=2): a normal draw, redrawn outside [-2, 2].
fn trunc_normal(rng: &mut ChaCha8Rng, std: f64) -> f32 {
    loop {
        let z: f64 = rng.sample(rand_distr::StandardNormal);
        let v = z * std;
        if (-2.0..=2.0).contains(&v) {
            return v as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_is_deterministic_and_follows_the_authors() {
        let cfg = Config::tiny();
        let mut a = HashMap::new();
        let mut b = HashMap::new();
        init_missing(&cfg, &mut a, 7).unwrap();
        init_missing(&cfg, &mut b, 7).unwrap();
        let v = |m: &HashMap<String, Tensor>, k: &str| m[k].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let k = "branches.vpr.blocks.1.mona_adapter_ffn.project1.weight";
        assert_eq!(v(&a, k), v(&b, k));
        let w = v(&a, k);
        let std = (w.iter().map(|x| x * x).sum::<f32>() / w.len() as f32).sqrt();
        assert!((0.012..0.028).contains(&std), "{std}");
        assert!(v(&a, "branches.he.blocks.0.mona_adapter_ffn.gamma")
            .iter()
            .all(|&x| x == 1e-6));
        assert!(v(&a, "branches.he.blocks.0.mona_adapter_ffn.gammax")
            .iter()
            .all(|&x| x == 1.0));
        assert!(v(&a, "branches.he.blocks.0.mona_adapter_ffn.project1.bias")
            .iter()
            .all(|&x| x == 0.0));
        assert_eq!(v(&a, "branches.he.aggregator.p"), vec![3.0]);
        let conv = v(&a, "branches.he.blocks.0.mona_adapter_ffn.adapter_conv.conv.weight");
        assert!(conv.iter().all(|x| x.abs() <= 1.0 / 3.0) && conv.iter().any(|x| x.abs() > 0.1));
        let mut c = HashMap::new();
        init_missing(&cfg, &mut c, 8).unwrap();
        assert_ne!(v(&a, k), v(&c, k));
    }
}
