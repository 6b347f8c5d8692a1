//! The authors' metric-learning objective, as pytorch-metric-learning computes it: the multi-similarity
//! miner (epsilon 0.1, cosine similarity) picks the informative pairs of a batch, and the multi-similarity
//! loss (alpha 1, beta 50, base 0, dot-product similarity) scores them.

use candle_core::{Result, Tensor, D};

/// Multi-similarity loss and miner parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MultiSimilarity {
    pub alpha: f64,
    pub beta: f64,
    pub base: f64,
    /// The miner's margin.
    pub epsilon: f32,
}

impl Default for MultiSimilarity {
    /// The authors' values.
    fn default() -> Self {
        MultiSimilarity {
            alpha: 1.0,
            beta: 50.0,
            base: 0.0,
            epsilon: 0.1,
        }
    }
}

/// The pairs the miner keeps, as row-major `n x n` 0/1 masks over (anchor, other).
#[derive(Debug, Clone, PartialEq)]
pub struct Mined {
    pub n: usize,
    pub positive: Vec<bool>,
    pub negative: Vec<bool>,
}

impl Mined {
    /// Positive pairs kept.
    pub fn positives(&self) -> usize {
        self.positive.iter().filter(|&&b| b).count()
    }

    /// Negative pairs kept.
    pub fn negatives(&self) -> usize {
        self.negative.iter().filter(|&&b| b).count()
    }
}

/// The multi-similarity miner on a row-major `n x n` cosine-similarity matrix: for anchor i, a positive p
/// is kept when `S_ip - eps < max_n S_in`, a negative n when `S_in + eps > min_p S_ip` (pairs of equal
/// labels are positives, the diagonal excluded). An anchor with no positive or no negative keeps nothing.
pub fn mine(sim: &[f32], labels: &[u64], epsilon: f32) -> Mined {
    let n = labels.len();
    let mut positive = vec![false; n * n];
    let mut negative = vec![false; n * n];
    for i in 0..n {
        let row = &sim[i * n..(i + 1) * n];
        let mut max_neg = f32::NEG_INFINITY;
        let mut min_pos = f32::INFINITY;
        for j in 0..n {
            if j == i {
                continue;
            }
            if labels[j] == labels[i] {
                min_pos = min_pos.min(row[j]);
            } else {
                max_neg = max_neg.max(row[j]);
            }
        }
        for j in 0..n {
            if j == i {
                continue;
            }
            if labels[j] == labels[i] {
                positive[i * n + j] = row[j] - epsilon < max_neg;
            } else {
                negative[i * n + j] = row[j] + epsilon > min_pos;
            }
        }
    }
    Mined { n, positive, negative }
}

/// `log(1 + sum_{j in mask} exp(x_ij))` per row (0 for an empty row), stable, with gradients.
fn log1p_sum_exp(x: &Tensor, mask: &[bool]) -> Result<Tensor> {
    let (n, m) = x.dims2()?;
    let keep = Tensor::from_vec(mask.iter().map(|&b| b as u8).collect::<Vec<u8>>(), (n, m), x.device())?;
    let ninf = Tensor::full(f32::NEG_INFINITY, (n, m), x.device())?;
    let masked = keep.where_cond(x, &ninf)?;
    let with_one = Tensor::cat(&[&masked, &Tensor::zeros((n, 1), x.dtype(), x.device())?], 1)?;
    let max = with_one.max_keepdim(D::Minus1)?.detach();
    with_one
        .broadcast_sub(&max)?
        .exp()?
        .sum_keepdim(D::Minus1)?
        .log()?
        .broadcast_add(&max)?
        .squeeze(1)
}

/// The multi-similarity loss of `[n, d]` embeddings over the mined pairs, averaged over all n anchors
/// (pytorch-metric-learning's MeanReducer), with the similarity matrix it used.
pub fn loss(embeddings: &Tensor, labels: &[u64], ms: &MultiSimilarity) -> Result<(Tensor, Mined)> {
    // pytorch-metric-learning normalises embeddings before either similarity, so the dot product is the
    // cosine too, and the miner reads the same matrix without its gradient.
    let norms = embeddings.sqr()?.sum_keepdim(1)?.sqrt()?.clamp(1e-12, f64::INFINITY)?;
    let unit = embeddings.broadcast_div(&norms)?;
    let sim = unit.matmul(&unit.t()?)?;
    let cos: Vec<f32> = sim.detach().flatten_all()?.to_vec1()?;
    let mined = mine(&cos, labels, ms.epsilon);
    let pos = (log1p_sum_exp(&((&sim - ms.base)? * -ms.alpha)?, &mined.positive)? / ms.alpha)?;
    let neg = (log1p_sum_exp(&((&sim - ms.base)? * ms.beta)?, &mined.negative)? / ms.beta)?;
    Ok(((pos + neg)?.mean_all()?, mined))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn the_miner_keeps_only_pairs_inside_the_margin() {
        // Anchor 0: positive 1 at 0.9, negative 2 at 0.2: the positive is easy (0.9 - 0.1 > 0.2) and the
        // negative too (0.2 + 0.1 < 0.9): nothing kept. Anchor 3 of label 2 has no positive.
        let sim = [
            1.0, 0.9, 0.2, 0.0, //
            0.9, 1.0, 0.85, 0.0, //
            0.2, 0.85, 1.0, 0.0, //
            0.0, 0.0, 0.0, 1.0,
        ];
        let m = mine(&sim, &[0, 0, 1, 2], 0.1);
        assert!(!m.positive[1] && !m.negative[2]);
        // Anchor 1: its negative 2 at 0.85 is harder than positive 0 at 0.9 minus the margin.
        assert!(m.positive[4] && m.negative[4 + 2]);
        assert!(!m.negative[3 * 4] && !m.negative[3 * 4 + 1]);
    }

    #[test]
    fn the_loss_has_gradients_and_is_zero_without_mined_pairs() {
        let dev = Device::Cpu;
        let far = Tensor::new(&[[1f32, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 1.0]], &dev).unwrap();
        let (l, m) = loss(&far, &[0, 0, 1, 1], &MultiSimilarity::default()).unwrap();
        assert_eq!((m.positives(), m.negatives()), (0, 0));
        assert_eq!(l.to_scalar::<f32>().unwrap(), 0.0);
        let v = candle_core::Var::new(&[[1f32, 0.0], [0.8, 0.6], [0.6, 0.8], [0.0, 1.0]], &dev).unwrap();
        let (l, m) = loss(v.as_tensor(), &[0, 0, 1, 1], &MultiSimilarity::default()).unwrap();
        assert!(m.positives() > 0 && m.negatives() > 0);
        let g = l.backward().unwrap();
        let grad: Vec<f32> = g.get(&v).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert!(grad.iter().any(|x| x.abs() > 1e-3));
    }
}
