//! The ConditionalUnet1D of Chi et al. (Diffusion Policy): Conv1d residual blocks with GroupNorm
//! and Mish, FiLM scale and bias from the global condition, a sinusoidal diffusion-step embedding
//! through an MLP, stride-2 downsampling and transposed-convolution upsampling.
//!
//! Layer for layer it follows `diffusion_policy/model/diffusion/conditional_unet1d.py` with
//! `cond_predict_scale=True`, including its quirk that the skip connection of the first level is
//! stored but never consumed.

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor, activation};

use super::layers::{Conv1dCl, Downsample1dCl, GroupNormCl, Upsample1dCl};

/// Options of the U-Net (plain struct: the experiment schema maps onto it).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct UnetOptions {
    pub action_dim: usize,
    /// Width of the global condition (observation feature, plus adapter if any), not counting
    /// the step embedding.
    pub global_cond_dim: usize,
    pub down_dims: Vec<usize>,
    pub kernel_size: usize,
    pub n_groups: usize,
    pub step_embed_dim: usize,
}

impl UnetOptions {
    /// Chi et al.'s defaults for a given action and condition width.
    pub fn chi(action_dim: usize, global_cond_dim: usize) -> Self {
        Self {
            action_dim,
            global_cond_dim,
            down_dims: vec![256, 512, 1024],
            kernel_size: 5,
            n_groups: 8,
            step_embed_dim: 256,
        }
    }
}

/// Mish, `x · tanh(softplus(x))`, written with one `exp`: with `e = eˣ`,
/// `tanh(ln(1 + e)) = (e² + 2e) / (e² + 2e + 2)`. (burn's `softplus` goes through `log1p` and
/// `expm1`, scalar libm calls that showed up in the profile.) `x` is capped at 20 inside the
/// exponential, where the ratio is 1 in f32 anyway.
pub fn mish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let e = x.clone().clamp_max(20.0).exp();
    let n = e.clone() * e.add_scalar(2.0);
    x * n.clone() / n.add_scalar(2.0)
}

/// burn's reference Mish (used by the tests).
pub fn mish_reference<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    activation::mish(x)
}

/// Conv1d → GroupNorm → Mish (channels-last: `[B, T, C]`).
#[derive(Module, Debug)]
pub struct Conv1dBlock {
    conv: Conv1dCl,
    norm: GroupNormCl,
}

impl Conv1dBlock {
    pub fn new(c_in: usize, c_out: usize, kernel: usize, n_groups: usize, device: &Device) -> Self {
        Self { conv: Conv1dCl::new(c_in, c_out, kernel, device), norm: GroupNormCl::new(n_groups, c_out, device) }
    }

    // [B, T, C_in] -> [B, T, C_out]
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        mish(self.norm.forward(self.conv.forward(x)))
    }
}

/// Two Conv1d blocks with FiLM (per-channel scale and bias predicted from the condition) between
/// them and a 1×1 residual projection when the width changes.
#[derive(Module, Debug)]
pub struct ConditionalResidualBlock1d {
    block0: Conv1dBlock,
    block1: Conv1dBlock,
    cond_encoder: Linear,
    residual: Option<Conv1dCl>,
    out_channels: usize,
}

impl ConditionalResidualBlock1d {
    pub fn new(c_in: usize, c_out: usize, cond_dim: usize, kernel: usize, n_groups: usize, device: &Device) -> Self {
        Self {
            block0: Conv1dBlock::new(c_in, c_out, kernel, n_groups, device),
            block1: Conv1dBlock::new(c_out, c_out, kernel, n_groups, device),
            cond_encoder: LinearConfig::new(cond_dim, 2 * c_out).init(device),
            residual: (c_in != c_out).then(|| Conv1dCl::new(c_in, c_out, 1, device)),
            out_channels: c_out,
        }
    }

    /// `x`: `[B, T, C_in]`, `cond_activated`: `mish(cond)`, `[B, cond_dim]` (Chi's cond encoder is
    /// Mish → Linear; the Mish is shared by all blocks, so the caller applies it once).
    /// Returns `[B, T, C_out]`.
    pub fn forward(&self, x: Tensor<3>, cond_activated: Tensor<2>) -> Tensor<3> {
        let out = self.block0.forward(x.clone());
        let embed = self.cond_encoder.forward(cond_activated).unsqueeze_dim::<3>(1); // [B, 1, 2·C_out]
        let scale = embed.clone().narrow(2, 0, self.out_channels);
        let bias = embed.narrow(2, self.out_channels, self.out_channels);
        let out = self.block1.forward(out * scale + bias);
        let skip = match &self.residual {
            Some(conv) => conv.forward(x),
            None => x,
        };
        out + skip
    }
}

/// Sinusoidal embedding of the diffusion step: `[sin(t ω_i), cos(t ω_i)]`, `ω_i = 10000^{-i/(d/2-1)}`.
pub fn sinusoidal_embedding(timesteps: &[f32], dim: usize, device: &Device) -> Tensor<2> {
    let half = dim / 2;
    let scale = (10000f64).ln() / (half as f64 - 1.0);
    let mut data = Vec::with_capacity(timesteps.len() * dim);
    for &t in timesteps {
        for i in 0..half {
            data.push((t as f64 * (-(i as f64) * scale).exp()).sin() as f32);
        }
        for i in 0..half {
            data.push((t as f64 * (-(i as f64) * scale).exp()).cos() as f32);
        }
    }
    super::tensor_from_vec(data, [timesteps.len(), dim], device)
}

#[derive(Module, Debug)]
struct DownLevel {
    res0: ConditionalResidualBlock1d,
    res1: ConditionalResidualBlock1d,
    downsample: Option<Downsample1dCl>,
}

#[derive(Module, Debug)]
struct UpLevel {
    res0: ConditionalResidualBlock1d,
    res1: ConditionalResidualBlock1d,
    upsample: Upsample1dCl,
}

/// The conditional 1-D U-Net: predicts the noise of a noisy action chunk.
#[derive(Module, Debug)]
pub struct ConditionalUnet1d {
    step_fc0: Linear,
    step_fc1: Linear,
    down: Vec<DownLevel>,
    mid: Vec<ConditionalResidualBlock1d>,
    up: Vec<UpLevel>,
    final_block: Conv1dBlock,
    final_conv: Conv1dCl,
    step_embed_dim: usize,
}

impl ConditionalUnet1d {
    pub fn new(opts: &UnetOptions, device: &Device) -> Self {
        let dsed = opts.step_embed_dim;
        let cond_dim = dsed + opts.global_cond_dim;
        let (k, g) = (opts.kernel_size, opts.n_groups);
        let mut all_dims = vec![opts.action_dim];
        all_dims.extend(&opts.down_dims);
        let in_out: Vec<(usize, usize)> = all_dims.windows(2).map(|w| (w[0], w[1])).collect();
        let n_levels = in_out.len();
        let down = in_out
            .iter()
            .enumerate()
            .map(|(i, &(c_in, c_out))| DownLevel {
                res0: ConditionalResidualBlock1d::new(c_in, c_out, cond_dim, k, g, device),
                res1: ConditionalResidualBlock1d::new(c_out, c_out, cond_dim, k, g, device),
                downsample: (i + 1 < n_levels).then(|| Downsample1dCl::new(c_out, c_out, device)),
            })
            .collect();
        let mid_dim = *opts.down_dims.last().expect("down_dims must not be empty");
        let mid = (0..2).map(|_| ConditionalResidualBlock1d::new(mid_dim, mid_dim, cond_dim, k, g, device)).collect();
        let up = in_out[1..]
            .iter()
            .rev()
            .map(|&(c_in, c_out)| UpLevel {
                res0: ConditionalResidualBlock1d::new(2 * c_out, c_in, cond_dim, k, g, device),
                res1: ConditionalResidualBlock1d::new(c_in, c_in, cond_dim, k, g, device),
                upsample: Upsample1dCl::new(c_in, c_in, device),
            })
            .collect();
        let start = opts.down_dims[0];
        Self {
            step_fc0: LinearConfig::new(dsed, dsed * 4).init(device),
            step_fc1: LinearConfig::new(dsed * 4, dsed).init(device),
            down,
            mid,
            up,
            final_block: Conv1dBlock::new(start, start, k, g, device),
            final_conv: Conv1dCl::new(start, opts.action_dim, 1, device),
            step_embed_dim: dsed,
        }
    }

    /// Predicts the noise.
    ///
    /// `sample`: `[B, T, D_a]`, `timesteps`: one diffusion step per sample, `global_cond`:
    /// `[B, global_cond_dim]`; returns `[B, T, D_a]`.
    pub fn forward(&self, sample: Tensor<3>, timesteps: &[f32], global_cond: Tensor<2>) -> Tensor<3> {
        let device = sample.device();
        let step = sinusoidal_embedding(timesteps, self.step_embed_dim, &device);
        let step = self.step_fc1.forward(mish(self.step_fc0.forward(step))); // [B, dsed]
        // [B, dsed + global_cond_dim], activated once for every block's Mish → Linear.
        let cond = mish(Tensor::cat(vec![step, global_cond], 1));

        // Channels-last throughout: [B, T, C] (see `layers`).
        let mut x = sample;
        let mut skips = Vec::with_capacity(self.down.len());
        for level in &self.down {
            x = level.res0.forward(x, cond.clone());
            x = level.res1.forward(x, cond.clone());
            skips.push(x.clone());
            if let Some(ds) = &level.downsample {
                x = ds.forward(x);
            }
        }
        for block in &self.mid {
            x = block.forward(x, cond.clone());
        }
        for level in &self.up {
            let skip = skips.pop().expect("one skip per up level");
            x = Tensor::cat(vec![x, skip], 2);
            x = level.res0.forward(x, cond.clone());
            x = level.res1.forward(x, cond.clone());
            x = level.upsample.forward(x);
        }
        self.final_conv.forward(self.final_block.forward(x)) // [B, T, D_a]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unet_keeps_the_chunk_shape() {
        let device = Device::flex();
        let opts = UnetOptions {
            action_dim: 3,
            global_cond_dim: 5,
            down_dims: vec![8, 16],
            kernel_size: 5,
            n_groups: 4,
            step_embed_dim: 8,
        };
        let unet = ConditionalUnet1d::new(&opts, &device);
        let out = unet.forward(Tensor::zeros([2, 8, 3], &device), &[1.0, 50.0], Tensor::ones([2, 5], &device));
        assert_eq!(out.dims(), [2, 8, 3]);
    }

    #[test]
    fn mish_matches_burn() {
        let device = Device::flex();
        let x = super::super::tensor_from_vec((0..81).map(|i| (i as f32 - 40.0) * 0.75).collect(), [81], &device);
        let a = super::super::tensor_to_vec(mish(x.clone()));
        let b = super::super::tensor_to_vec(mish_reference(x));
        for (p, q) in a.iter().zip(&b) {
            assert!((p - q).abs() <= 1e-5 * q.abs().max(1.0), "{p} vs {q}");
        }
    }

    #[test]
    fn sinusoidal_embedding_matches_formula() {
        let device = Device::flex();
        let e = super::super::tensor_to_vec(sinusoidal_embedding(&[3.0], 8, &device));
        let scale = (10000f64).ln() / 3.0;
        for i in 0..4 {
            let w = (-(i as f64) * scale).exp();
            assert!((e[i] as f64 - (3.0 * w).sin()).abs() < 1e-6);
            assert!((e[4 + i] as f64 - (3.0 * w).cos()).abs() < 1e-6);
        }
    }
}
