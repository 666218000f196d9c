//! The layers the networks are built from. Channels-last 1-D layers for the U-Net, written as
//! large matrix products so that the CPU backend runs them as a single GEMM over `batch × time`
//! rows instead of one small convolution per sample (profiling burn-flex showed its conv1d
//! spending most of the step in 1-row GEMM micro-kernels at these short horizons); and the Mish
//! MLP of the critic's heads.
//!
//! Activations of the 1-D layers are `[B, T, C]`. Parameters keep PyTorch's shapes and
//! initialisation (`Conv1d.weight: [C_out, C_in, k]`, `ConvTranspose1d.weight: [C_in, C_out, k]`,
//! uniform `±1/√fan_in`), so the parameter count equals the PyTorch network's.

use burn::module::{Module, Param};
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use super::unet::mish;

fn uniform_init<const D: usize>(shape: [usize; D], fan_in: usize, fan_out: usize, device: &Device) -> Param<Tensor<D>> {
    Initializer::KaimingUniform { gain: 1.0 / 3f64.sqrt(), fan_out_only: false }.init_with(
        shape,
        Some(fan_in),
        Some(fan_out),
        device,
    )
}

/// A `[1, rows·taps, T]` 0/1 matrix that gathers time steps: row `r·taps + j` selects input step
/// `source(r, j)`, or is zero where that is `None` (zero padding). Multiplied with `[B, T, C]` it
/// gives `[B, rows·taps, C]`, which reads as `[B, rows, taps·C]` without a copy: the unfolding of
/// a 1-D convolution as one matrix product, whose backward is one more product (slices joined
/// by `cat` would instead write a zero-filled padded copy per tap in the backward and add them).
fn gather_matrix(
    t: usize,
    rows: usize,
    taps: usize,
    source: impl Fn(usize, usize) -> Option<usize>,
    device: &Device,
) -> Tensor<3> {
    let mut data = vec![0f32; rows * taps * t];
    for r in 0..rows {
        for j in 0..taps {
            if let Some(src) = source(r, j).filter(|&s| s < t) {
                data[(r * taps + j) * t + src] = 1.0;
            }
        }
    }
    super::tensor_from_vec(data, [1, rows * taps, t], device)
}

/// `[B, T, C]` → `[B, rows, taps·C]` through [`gather_matrix`].
fn gather_time(x: Tensor<3>, rows: usize, taps: usize, source: impl Fn(usize, usize) -> Option<usize>) -> Tensor<3> {
    let [b, t, c] = x.dims();
    let device = x.device();
    gather_matrix(t, rows, taps, source, &device).matmul(x).reshape([b, rows, taps * c])
}

/// `[B, T, F] @ [F, C_out] + bias` as one GEMM over `B·T` rows.
fn rows_matmul(x: Tensor<3>, w: Tensor<2>, bias: Option<Tensor<1>>) -> Tensor<3> {
    let [b, t, f] = x.dims();
    let c_out = w.dims()[1];
    let y = x.reshape([b * t, f]).matmul(w);
    let y = match bias {
        Some(bias) => y + bias.unsqueeze_dim::<2>(0),
        None => y,
    };
    y.reshape([b, t, c_out])
}

/// Stride-1 Conv1d with `k/2` zero padding on each side (odd `k`).
#[derive(Module, Debug)]
pub struct Conv1dCl {
    /// `[k·C_in, C_out]`: row `j·C_in + c` holds PyTorch's `weight[:, c, j]`, so the forward pass
    /// needs no per-call transpose.
    pub weight: Param<Tensor<2>>,
    pub bias: Param<Tensor<1>>,
    kernel: usize,
}

impl Conv1dCl {
    pub fn new(c_in: usize, c_out: usize, kernel: usize, device: &Device) -> Self {
        Self {
            weight: uniform_init([kernel * c_in, c_out], c_in * kernel, c_out * kernel, device),
            bias: uniform_init([c_out], c_in * kernel, c_out * kernel, device),
            kernel,
        }
    }

    // [B, T, C_in] -> [B, T, C_out]
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let k = self.kernel;
        let [_, t, _] = x.dims();
        let unfolded = if k == 1 {
            x
        } else {
            // Output step t reads input steps t − k/2 ..= t + k/2.
            gather_time(x, t, k, |r, j| (r + j).checked_sub(k / 2)) // [B, T, k·C_in]
        };
        rows_matmul(unfolded, self.weight.val(), Some(self.bias.val()))
    }
}

/// Conv1d(k = 3, stride 2, padding 1): `[B, T, C]` → `[B, T/2, C_out]` (even `T`).
#[derive(Module, Debug)]
pub struct Downsample1dCl {
    /// `[3·C_in, C_out]`, laid out as in [`Conv1dCl`].
    pub weight: Param<Tensor<2>>,
    pub bias: Param<Tensor<1>>,
}

impl Downsample1dCl {
    pub fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        Self {
            weight: uniform_init([3 * c_in, c_out], c_in * 3, c_out * 3, device),
            bias: uniform_init([c_out], c_in * 3, c_out * 3, device),
        }
    }

    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [_, t, _] = x.dims();
        assert!(t % 2 == 0, "stride-2 downsampling needs an even horizon, got {t}");
        // Output m reads input steps 2m − 1, 2m, 2m + 1.
        let taps = gather_time(x, t / 2, 3, |m, j| (2 * m + j).checked_sub(1)); // [B, T/2, 3C]
        rows_matmul(taps, self.weight.val(), Some(self.bias.val()))
    }
}

/// ConvTranspose1d(k = 4, stride 2, padding 1): `[B, T, C_in]` → `[B, 2T, C_out]`.
///
/// Output `2m` is `x[m−1]·W₃ + x[m]·W₁`, output `2m+1` is `x[m]·W₂ + x[m+1]·W₀` (`W_j` =
/// PyTorch's `weight[:, :, j]`): two GEMMs over neighbouring rows.
#[derive(Module, Debug)]
pub struct Upsample1dCl {
    /// `[4·C_in, C_out]`: the taps in the order `W₃, W₁, W₂, W₀`, so that the even and the odd
    /// outputs each use one contiguous half.
    pub weight: Param<Tensor<2>>,
    pub bias: Param<Tensor<1>>,
}

impl Upsample1dCl {
    pub fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        // PyTorch computes the transposed conv's fan-in from weight.size(1) · k = C_out · k.
        Self {
            weight: uniform_init([4 * c_in, c_out], c_out * 4, c_in * 4, device),
            bias: uniform_init([c_out], c_out * 4, c_in * 4, device),
        }
    }

    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, t, c_in] = x.dims();
        let w = self.weight.val();
        let c_out = w.dims()[1];
        let bias = self.bias.val();
        // Even outputs read x[m − 1], x[m]; odd outputs x[m], x[m + 1].
        let even = rows_matmul(
            gather_time(x.clone(), t, 2, |m, j| (m + j).checked_sub(1)),
            w.clone().narrow(0, 0, 2 * c_in),
            Some(bias.clone()),
        );
        let odd = rows_matmul(gather_time(x, t, 2, |m, j| Some(m + j)), w.narrow(0, 2 * c_in, 2 * c_in), Some(bias));
        // [B, T, 2, C_out] → [B, 2T, C_out]: row 2m even, 2m+1 odd.
        Tensor::cat(vec![even.unsqueeze_dim::<4>(2), odd.unsqueeze_dim::<4>(2)], 2).reshape([b, 2 * t, c_out])
    }
}

/// GroupNorm over channels-last input `[B, T, C]`: statistics per sample and group over time and
/// the group's channels, then a per-channel affine map.
#[derive(Module, Debug)]
pub struct GroupNormCl {
    pub gamma: Param<Tensor<1>>,
    pub beta: Param<Tensor<1>>,
    groups: usize,
}

impl GroupNormCl {
    pub fn new(groups: usize, channels: usize, device: &Device) -> Self {
        assert!(channels.is_multiple_of(groups), "{channels} channels do not split into {groups} groups");
        Self {
            gamma: Initializer::Ones.init_with([channels], None, None, device),
            beta: Initializer::Zeros.init_with([channels], None, None, device),
            groups,
        }
    }

    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let [b, t, c] = x.dims();
        let g = self.groups;
        // Statistics over time and the group's channels without moving the data: [B, T, G, C/G].
        let xg = x.reshape([b, t, g, c / g]);
        let mean = xg.clone().mean_dim(3).mean_dim(1); // [B, 1, G, 1]
        let centered = xg - mean;
        let var = centered.clone().square().mean_dim(3).mean_dim(1);
        let normed = (centered / var.add_scalar(1e-5).sqrt()).reshape([b, t, c]);
        normed * self.gamma.val().reshape([1, 1, c]) + self.beta.val().reshape([1, 1, c])
    }
}

/// Linear → Mish → … → Linear over `[B, C]` rows: the critic's value, Q and dynamics heads.
#[derive(Module, Debug)]
pub struct Mlp {
    pub(crate) layers: Vec<Linear>,
}

impl Mlp {
    /// One linear layer per consecutive pair of `dims` (`[in, hidden…, out]`).
    pub fn new(dims: &[usize], device: &Device) -> Self {
        Self { layers: dims.windows(2).map(|w| LinearConfig::new(w[0], w[1]).init(device)).collect() }
    }

    pub fn forward(&self, mut x: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(x);
            if i < last {
                x = mish(x);
            }
        }
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{tensor_from_vec, tensor_to_vec};
    use burn::nn::conv::{Conv1dConfig, ConvTranspose1dConfig};
    use burn::nn::{GroupNormConfig, PaddingConfig1d};

    fn close(a: &[f32], b: &[f32]) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-4, "{x} vs {y}");
        }
    }

    fn input(b: usize, c: usize, t: usize, device: &Device) -> Tensor<3> {
        // [B, C, T]
        tensor_from_vec((0..b * c * t).map(|i| ((i * 37 % 23) as f32 / 11.0) - 1.0).collect(), [b, c, t], device)
    }

    #[test]
    fn channels_last_layers_match_burn_reference_layers() {
        let device = Device::flex();
        device.seed(3);
        let x = input(2, 3, 8, &device); // [B, C, T]
        let xl = x.clone().swap_dims(1, 2); // [B, T, C]

        // [k·C_in, C_out] → PyTorch's [C_out, C_in, k]
        let torch_layout = |w: Tensor<2>, k: usize, c_in: usize| w.reshape([k, c_in, 4]).permute([2, 1, 0]);
        let mine = Conv1dCl::new(3, 4, 5, &device);
        let mut reference = Conv1dConfig::new(3, 4, 5).with_padding(PaddingConfig1d::Explicit(2, 2)).init(&device);
        reference.weight = Param::from_tensor(torch_layout(mine.weight.val(), 5, 3));
        reference.bias = Some(Param::from_tensor(mine.bias.val()));
        close(&tensor_to_vec(mine.forward(xl.clone())), &tensor_to_vec(reference.forward(x.clone()).swap_dims(1, 2)));

        let mine = Downsample1dCl::new(3, 4, &device);
        let mut reference =
            Conv1dConfig::new(3, 4, 3).with_stride(2).with_padding(PaddingConfig1d::Explicit(1, 1)).init(&device);
        reference.weight = Param::from_tensor(torch_layout(mine.weight.val(), 3, 3));
        reference.bias = Some(Param::from_tensor(mine.bias.val()));
        close(&tensor_to_vec(mine.forward(xl.clone())), &tensor_to_vec(reference.forward(x.clone()).swap_dims(1, 2)));

        let mine = Upsample1dCl::new(3, 4, &device);
        let mut reference = ConvTranspose1dConfig::new([3, 4], 4).with_stride(2).with_padding(1).init(&device);
        // Stored order W₃, W₁, W₂, W₀ → [C_in, C_out, 4] with tap j at index j.
        let tap = |pos: usize| mine.weight.val().narrow(0, pos * 3, 3).unsqueeze_dim::<3>(2); // [C_in, C_out, 1]
        reference.weight = Param::from_tensor(Tensor::cat(vec![tap(3), tap(1), tap(2), tap(0)], 2));
        reference.bias = Some(Param::from_tensor(mine.bias.val()));
        close(&tensor_to_vec(mine.forward(xl.clone())), &tensor_to_vec(reference.forward(x.clone()).swap_dims(1, 2)));

        let x6 = input(2, 6, 5, &device);
        let mine = GroupNormCl::new(3, 6, &device);
        let reference = GroupNormConfig::new(3, 6).init(&device);
        close(
            &tensor_to_vec(mine.forward(x6.clone().swap_dims(1, 2))),
            &tensor_to_vec(reference.forward(x6).swap_dims(1, 2)),
        );
    }

    #[test]
    fn mlp_is_linear_mish_linear_without_a_final_activation() {
        let device = Device::flex();
        device.seed(6);
        let mlp = Mlp::new(&[3, 5, 2], &device);
        assert_eq!(mlp.layers.len(), 2);
        let x = tensor_from_vec(vec![0.5, -1.0, 2.0, 0.0, 0.3, -0.7], [2, 3], &device);
        let out = mlp.forward(x.clone());
        assert_eq!(out.dims(), [2, 2]);
        let by_hand = mlp.layers[1].forward(mish(mlp.layers[0].forward(x)));
        close(&tensor_to_vec(out), &tensor_to_vec(by_hand));
    }
}
