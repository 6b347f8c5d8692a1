//! The HE-VPR network in candle: one frozen DINOv2 backbone pass, two bypass adapter branches (`he`,
//! `vpr`) reading every block's output, the GeM height head and the SALAD place head, exactly as
//! shared/MODEL-SPEC.md states. VarBuilder paths equal the project's checkpoint keys: `backbone.*` are
//! Meta's DINOv2 names, `branches.<he|vpr>.blocks.<i>.{norm_a,mona_adapter_ffn}.*` and
//! `branches.<he|vpr>.aggregator.*` the authors' names.

use super::pos_embed::interpolate_dinov2;
use super::Config;
use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{layer_norm, linear, Conv2d, Conv2dConfig, LayerNorm, LayerNormConfig, Linear, VarBuilder};

fn ln(dim: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    layer_norm(
        dim,
        LayerNormConfig {
            eps,
            remove_mean: true,
            affine: true,
        },
        vb,
    )
}

/// A 1x1 convolution stored as `[out, in, 1, 1]`, applied to channels-last tokens as a linear map.
fn conv1x1_as_linear(cin: usize, cout: usize, vb: VarBuilder) -> Result<Linear> {
    let w = vb.get((cout, cin, 1, 1), "weight")?.reshape((cout, cin))?;
    let b = vb.get(cout, "bias")?;
    Ok(Linear::new(w, Some(b)))
}

/// `x @ w.T + b` for `[B, N, in]` inputs: candle's Linear broadcasts the weight, which is slow for 3-D
/// inputs on CPU, so the batch and token axes are folded into one.
fn linear3(l: &Linear, x: &Tensor) -> Result<Tensor> {
    let (b, n, c) = x.dims3()?;
    let y = l.forward(&x.reshape((b * n, c))?)?;
    let out = y.dim(1)?;
    y.reshape((b, n, out))
}

struct Attention {
    qkv: Linear,
    proj: Linear,
    heads: usize,
    scale: f64,
}

impl Attention {
    fn new(dim: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Attention {
            qkv: linear(dim, dim * 3, vb.pp("qkv"))?,
            proj: linear(dim, dim, vb.pp("proj"))?,
            heads,
            scale: 1.0 / ((dim / heads) as f64).sqrt(),
        })
    }

    fn forward(&self, x: &Tensor, timer: &mut Timer) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let hd = c / self.heads;
        let qkv = linear3(&self.qkv, x)?;
        timer.lap("linear layers");
        let qkv = qkv.reshape((b, n, 3, self.heads, hd))?.permute((2, 0, 3, 1, 4))?;
        let q = (qkv.get(0)?.contiguous()? * self.scale)?;
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let attn = candle_nn::ops::softmax_last_dim(&q.matmul(&k.t()?)?)?;
        let out = attn.matmul(&v)?.transpose(1, 2)?.reshape((b, n, c))?;
        timer.lap("attention (QK^T, softmax, AV)");
        let out = linear3(&self.proj, &out)?;
        timer.lap("linear layers");
        Ok(out)
    }
}

struct Block {
    norm1: LayerNorm,
    attn: Attention,
    ls1: Tensor,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ls2: Tensor,
}

impl Block {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden;
        let hidden = d * cfg.mlp_ratio;
        Ok(Block {
            norm1: ln(d, cfg.ln_eps, vb.pp("norm1"))?,
            attn: Attention::new(d, cfg.heads, vb.pp("attn"))?,
            ls1: vb.get(d, "ls1.gamma")?,
            norm2: ln(d, cfg.ln_eps, vb.pp("norm2"))?,
            fc1: linear(d, hidden, vb.pp("mlp.fc1"))?,
            fc2: linear(hidden, d, vb.pp("mlp.fc2"))?,
            ls2: vb.get(d, "ls2.gamma")?,
        })
    }

    fn forward(&self, x: &Tensor, timer: &mut Timer) -> Result<Tensor> {
        timer.lap("other");
        let n1 = self.norm1.forward(x)?;
        timer.lap("layer norms");
        let a = self.attn.forward(&n1, timer)?.broadcast_mul(&self.ls1)?;
        let x = (x + a)?;
        timer.lap("other");
        let n2 = self.norm2.forward(&x)?;
        timer.lap("layer norms");
        let h = linear3(&self.fc1, &n2)?;
        timer.lap("linear layers");
        let h = h.gelu_erf()?;
        timer.lap("gelu");
        let m = linear3(&self.fc2, &h)?;
        timer.lap("linear layers");
        let out = (x + m.broadcast_mul(&self.ls2)?)?;
        timer.lap("other");
        Ok(out)
    }
}

/// The frozen DINOv2 ViT backbone.
struct Backbone {
    patch: Conv2d,
    cls_token: Tensor,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
}

impl Backbone {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden;
        let conv = Conv2dConfig {
            stride: cfg.patch,
            ..Default::default()
        };
        let w = vb.get((d, 3, cfg.patch, cfg.patch), "patch_embed.proj.weight")?;
        let b = vb.get(d, "patch_embed.proj.bias")?;
        let m = cfg.pos_grid;
        let table = vb.get((1, 1 + m * m, d), "pos_embed")?;
        let g = cfg.grid();
        let pos_embed = if g == m {
            table
        } else {
            let cls = table.narrow(1, 0, 1)?;
            let grid: Vec<f32> = table.narrow(1, 1, m * m)?.flatten_all()?.to_vec1()?;
            let interp = interpolate_dinov2(&grid, m, d, g);
            let interp = Tensor::from_vec(interp, (1, g * g, d), table.device())?;
            Tensor::cat(&[&cls, &interp], 1)?
        };
        Ok(Backbone {
            patch: Conv2d::new(w, Some(b), conv),
            cls_token: vb.get((1, 1, d), "cls_token")?,
            pos_embed,
            blocks: (0..cfg.depth)
                .map(|i| Block::new(cfg, vb.pp(format!("blocks.{i}"))))
                .collect::<Result<_>>()?,
            norm: ln(d, cfg.ln_eps, vb.pp("norm"))?,
        })
    }

    /// Every block's output, x_1 ..= x_depth.
    fn blocks(&self, images: &Tensor, timer: &mut Timer) -> Result<Vec<Tensor>> {
        let b = images.dim(0)?;
        let x = self.patch.forward(images)?.flatten_from(2)?.transpose(1, 2)?;
        let cls = self.cls_token.broadcast_as((b, 1, self.cls_token.dim(2)?))?;
        let mut x = Tensor::cat(&[&cls, &x], 1)?.broadcast_add(&self.pos_embed)?;
        let mut outs = Vec::with_capacity(self.blocks.len());
        timer.lap("patch embedding");
        for blk in &self.blocks {
            x = blk.forward(&x, timer)?;
            outs.push(x.clone());
        }
        Ok(outs)
    }
}

/// Mona, the multi-cognitive adapter of one block of one branch.
struct Mona {
    norm: LayerNorm,
    gamma: Tensor,
    gammax: Tensor,
    project1: Linear,
    /// Depth-wise 3x3 kernel as `[3, 3, A]` (tap-major, channels last) and its bias `[A]`.
    dw_weight: Tensor,
    dw_bias: Tensor,
    dilation: usize,
    projector: Linear,
    project2: Linear,
    centre_mask: bool,
    grid: usize,
}

impl Mona {
    fn new(cfg: &Config, centre_mask: bool, vb: VarBuilder) -> Result<Self> {
        let (d, a) = (cfg.hidden, cfg.adapter_dim);
        let cv = vb.pp("adapter_conv.conv");
        Ok(Mona {
            norm: ln(d, 1e-5, vb.pp("norm"))?,
            gamma: vb.get(d, "gamma")?,
            gammax: vb.get(d, "gammax")?,
            project1: linear(d, a, vb.pp("project1"))?,
            dw_weight: cv
                .get((a, 1, 3, 3), "weight")?
                .reshape((a, 9))?
                .t()?
                .reshape((3, 3, a))?
                .contiguous()?,
            dw_bias: cv.get(a, "bias")?,
            dilation: cfg.adapter_dilation,
            projector: conv1x1_as_linear(a, a, vb.pp("adapter_conv.projector"))?,
            project2: linear(a, d, vb.pp("project2"))?,
            centre_mask,
            grid: cfg.grid(),
        })
    }

    fn forward(&self, t: &Tensor) -> Result<Tensor> {
        let (b, n, _) = t.dims3()?;
        let g = self.grid;
        let c = t.narrow(1, 0, 1)?;
        let identity = t.narrow(1, 1, n - 1)?;
        let x = (self.norm.forward(&identity)?.broadcast_mul(&self.gamma)? + identity.broadcast_mul(&self.gammax)?)?;
        let p = linear3(&self.project1, &x)?;
        let a = p.dim(2)?;
        let p = p.reshape((b, g, g, a))?;
        let z = (self.depthwise(&p)? + &p)?.reshape((b, g * g, a))?;
        let zt = (linear3(&self.projector, &z)? + z)?;
        let zt = if self.centre_mask { centre_mask(&zt, g)? } else { zt };
        let out = linear3(&self.project2, &zt.gelu_erf()?)?;
        Tensor::cat(&[&c, &(identity + out)?], 1)
    }

    /// The dilated depth-wise 3x3 convolution (zero padding = dilation, so the grid keeps its size) on a
    /// channels-last `[B, g, g, A]` map, as nine shifted multiply-adds: candle's grouped conv2d runs one
    /// convolution per channel, which made this tiny layer a third of the branches' time.
    fn depthwise(&self, p: &Tensor) -> Result<Tensor> {
        let (_, g, _, _) = p.dims4()?;
        let d = self.dilation;
        let padded = p.pad_with_zeros(1, d, d)?.pad_with_zeros(2, d, d)?;
        let mut acc = p.zeros_like()?.broadcast_add(&self.dw_bias)?;
        for ky in 0..3 {
            for kx in 0..3 {
                let tap = padded.narrow(1, ky * d, g)?.narrow(2, kx * d, g)?;
                let w = self.dw_weight.get(ky)?.get(kx)?;
                acc = (acc + tap.broadcast_mul(&w)?)?;
            }
        }
        Ok(acc)
    }
}

/// Scales each channel's map by a Gaussian around grid cell (g/2, g/2) whose width shrinks as the
/// channel's spatial variance grows. `z` is channels-last `[B, g*g, C]`.
fn centre_mask(z: &Tensor, g: usize) -> Result<Tensor> {
    let mean = z.mean_keepdim(1)?;
    let var = z.broadcast_sub(&mean)?.sqr()?.mean_keepdim(1)?; // [B, 1, C]
    let centre = (g / 2) as f32;
    let denom = 2.0 * (g as f32 / 2.0).powi(2);
    let d2: Vec<f32> = (0..g * g)
        .map(|k| {
            let (i, j) = ((k / g) as f32, (k % g) as f32);
            ((i - centre).powi(2) + (j - centre).powi(2)) / denom
        })
        .collect();
    let d2 = Tensor::from_vec(d2, (1, g * g, 1), z.device())?;
    let mask = d2.broadcast_mul(&var)?.neg()?.exp()?;
    z * mask
}

/// One bypass branch: its running tensor starts at ones and takes each block's normalised output.
struct Branch {
    norm_a: Vec<LayerNorm>,
    mona: Vec<Mona>,
}

impl Branch {
    fn new(cfg: &Config, centre_mask: bool, vb: VarBuilder) -> Result<Self> {
        let mut norm_a = Vec::new();
        let mut mona = Vec::new();
        for i in 0..cfg.depth {
            let vb = vb.pp(format!("blocks.{i}"));
            norm_a.push(ln(cfg.hidden, cfg.ln_eps, vb.pp("norm_a"))?);
            mona.push(Mona::new(cfg, centre_mask, vb.pp("mona_adapter_ffn"))?);
        }
        Ok(Branch { norm_a, mona })
    }

    /// b_12 after the backbone's final norm.
    fn forward(&self, blocks: &[Tensor], final_norm: &LayerNorm) -> Result<Tensor> {
        let mut b = blocks[0].ones_like()?;
        for ((x, n), m) in blocks.iter().zip(&self.norm_a).zip(&self.mona) {
            b = m.forward(&(n.forward(x)? + b)?)?;
        }
        final_norm.forward(&b)
    }
}

fn l2_normalize(x: &Tensor, dim: usize) -> Result<Tensor> {
    let n = x.sqr()?.sum_keepdim(dim)?.sqrt()?.clamp(1e-12, f64::INFINITY)?;
    x.broadcast_div(&n)
}

/// GeM pooling of the patch tokens plus the class token, projected to the height descriptor.
struct Gem {
    p: f64,
    fc: Linear,
}

impl Gem {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let p = vb.get(1, "p")?.to_vec1::<f32>()?[0] as f64;
        Ok(Gem {
            p,
            fc: linear(cfg.hidden, cfg.height_dim, vb.pp("fc"))?,
        })
    }

    fn forward(&self, out: &Tensor) -> Result<Tensor> {
        let n = out.dim(1)?;
        let cls = out.narrow(1, 0, 1)?.squeeze(1)?;
        let patches = out.narrow(1, 1, n - 1)?;
        let pooled = patches
            .clamp(1e-6, f64::INFINITY)?
            .powf(self.p)?
            .mean(1)?
            .powf(1.0 / self.p)?;
        l2_normalize(&self.fc.forward(&(pooled + cls)?)?, 1)
    }
}

/// SALAD: optimal-transport assignment of patch features to clusters with a dustbin, plus a global token.
struct Salad {
    token1: Linear,
    token2: Linear,
    cluster1: Linear,
    cluster2: Linear,
    score1: Linear,
    score2: Linear,
    dust_bin: f64,
}

impl Salad {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let s = &cfg.salad;
        let d = cfg.hidden;
        Ok(Salad {
            token1: linear(d, s.hidden, vb.pp("token_features.0"))?,
            token2: linear(s.hidden, s.token_dim, vb.pp("token_features.2"))?,
            cluster1: conv1x1_as_linear(d, s.hidden, vb.pp("cluster_features.0"))?,
            cluster2: conv1x1_as_linear(s.hidden, s.cluster_dim, vb.pp("cluster_features.3"))?,
            score1: conv1x1_as_linear(d, s.hidden, vb.pp("score.0"))?,
            score2: conv1x1_as_linear(s.hidden, s.clusters, vb.pp("score.3"))?,
            dust_bin: vb.get((), "dust_bin")?.to_scalar::<f32>()? as f64,
        })
    }

    fn forward(&self, out: &Tensor) -> Result<Tensor> {
        let (b, n, _) = out.dims3()?;
        let cls = out.narrow(1, 0, 1)?.squeeze(1)?;
        let patches = out.narrow(1, 1, n - 1)?;
        let t = self.token2.forward(&self.token1.forward(&cls)?.relu()?)?;
        // Channels-last [B, T, C]; transposed to [B, C, T] to match the paper's conv layout.
        let f = linear3(&self.cluster2, &linear3(&self.cluster1, &patches)?.relu()?)?.transpose(1, 2)?;
        let s = linear3(&self.score2, &linear3(&self.score1, &patches)?.relu()?)?.transpose(1, 2)?;
        let (m, tokens) = (s.dim(1)?, s.dim(2)?);
        let dust = Tensor::full(self.dust_bin as f32, (b, 1, tokens), s.device())?;
        let scores = Tensor::cat(&[&s.contiguous()?, &dust], 1)?; // [B, m+1, T]
        let p = sinkhorn(&scores, m, tokens)?.narrow(1, 0, m)?; // [B, m, T]
        let v = f.contiguous()?.matmul(&p.t()?.contiguous()?)?; // [B, cluster_dim, m]
        let v = l2_normalize(&v, 1)?.flatten_from(1)?;
        let desc = Tensor::cat(&[&l2_normalize(&t, 1)?, &v], 1)?;
        l2_normalize(&desc, 1)
    }
}

/// Three log-domain Sinkhorn iterations (reg 1) with a dustbin row, as SALAD's `get_matching_probs`.
fn sinkhorn(scores: &Tensor, m: usize, n: usize) -> Result<Tensor> {
    let (b, rows, _) = scores.dims3()?;
    let norm = -((n + m) as f64).ln();
    let mut log_a = vec![norm as f32; rows];
    log_a[rows - 1] += ((n - m) as f64).ln() as f32;
    let dev = scores.device();
    let log_a = Tensor::from_vec(log_a, (1, rows), dev)?.broadcast_as((b, rows))?;
    let log_b = Tensor::full(norm as f32, (b, n), dev)?;
    let mut u = Tensor::zeros((b, rows), DType::F32, dev)?;
    let mut v = Tensor::zeros((b, n), DType::F32, dev)?;
    for _ in 0..3 {
        u = (&log_a - logsumexp(&scores.broadcast_add(&v.unsqueeze(1)?)?, 2)?)?;
        v = (&log_b - logsumexp(&scores.broadcast_add(&u.unsqueeze(2)?)?, 1)?)?;
    }
    let log_p = (scores
        .broadcast_add(&u.unsqueeze(2)?)?
        .broadcast_add(&v.unsqueeze(1)?)?
        - norm)?;
    log_p.exp()
}

fn logsumexp(x: &Tensor, dim: usize) -> Result<Tensor> {
    let max = x.max_keepdim(dim)?;
    let s = x.broadcast_sub(&max)?.exp()?.sum_keepdim(dim)?.log()?;
    (s + max)?.squeeze(dim)
}

/// Accumulates wall time per named part of a forward pass when on; free when off.
struct Timer {
    last: Option<std::time::Instant>,
    spans: Vec<(&'static str, std::time::Duration)>,
}

impl Timer {
    fn on() -> Self {
        Timer {
            last: Some(std::time::Instant::now()),
            spans: Vec::new(),
        }
    }

    fn off() -> Self {
        Timer {
            last: None,
            spans: Vec::new(),
        }
    }

    /// Adds the time since the previous lap to `part`.
    fn lap(&mut self, part: &'static str) {
        let Some(last) = self.last else { return };
        let now = std::time::Instant::now();
        match self.spans.iter_mut().find(|(p, _)| *p == part) {
            Some((_, d)) => *d += now - last,
            None => self.spans.push((part, now - last)),
        }
        self.last = Some(now);
    }
}

/// Everything one forward computes, for parity checks.
pub struct Trace {
    /// x_1 ..= x_depth of the backbone.
    pub blocks: Vec<Tensor>,
    /// The height branch's output after the final norm, `[B, 1 + g*g, D]`.
    pub he: Tensor,
    /// The place branch's output after the final norm.
    pub vpr: Tensor,
    /// `[B, height_dim]`, L2-normalised.
    pub height: Tensor,
    /// `[B, place_dim]`, L2-normalised.
    pub place: Tensor,
}

/// The whole HE-VPR encoder.
pub struct HeVpr {
    backbone: Backbone,
    he: Branch,
    vpr: Branch,
    gem: Gem,
    salad: Salad,
}

impl HeVpr {
    /// Builds the model; every tensor is read through `vb` under the project's checkpoint names.
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let br = vb.pp("branches");
        Ok(HeVpr {
            backbone: Backbone::new(cfg, vb.pp("backbone"))?,
            he: Branch::new(cfg, cfg.he_centre_mask, br.pp("he"))?,
            vpr: Branch::new(cfg, cfg.vpr_centre_mask, br.pp("vpr"))?,
            gem: Gem::new(cfg, br.pp("he.aggregator"))?,
            salad: Salad::new(cfg, br.pp("vpr.aggregator"))?,
        })
    }

    /// One backbone pass for `[B, 3, S, S]` normalised images; both branches read its block outputs.
    pub fn trace(&self, images: &Tensor) -> Result<Trace> {
        let blocks = self.backbone.blocks(images, &mut Timer::off())?;
        let he = self.he.forward(&blocks, &self.backbone.norm)?;
        let vpr = self.vpr.forward(&blocks, &self.backbone.norm)?;
        let height = self.gem.forward(&he)?;
        let place = self.salad.forward(&vpr)?;
        Ok(Trace {
            blocks,
            he,
            vpr,
            height,
            place,
        })
    }

    /// Wall time of each part of one forward pass: the backbone's layer norms, linear layers, attention
    /// and GELU, then each branch and head. CPU ops run synchronously, so laps time them.
    pub fn profile(&self, images: &Tensor) -> Result<Vec<(&'static str, std::time::Duration)>> {
        let mut timer = Timer::on();
        let blocks = self.backbone.blocks(images, &mut timer)?;
        let he = self.he.forward(&blocks, &self.backbone.norm)?;
        timer.lap("he branch");
        let vpr = self.vpr.forward(&blocks, &self.backbone.norm)?;
        timer.lap("vpr branch");
        self.gem.forward(&he)?;
        timer.lap("gem head");
        self.salad.forward(&vpr)?;
        timer.lap("salad head");
        Ok(timer.spans)
    }

    /// Height and place descriptors of `[B, 3, S, S]` normalised images.
    pub fn forward(&self, images: &Tensor) -> Result<(Tensor, Tensor)> {
        let t = self.trace(images)?;
        Ok((t.height, t.place))
    }
}
