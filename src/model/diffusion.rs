//! The denoising diffusion process of Diffusion Policy: the `squaredcos_cap_v2` noise schedule
//! (100 training steps), DDPM's forward noising and epsilon-prediction target, and DDIM sampling
//! (η = 0, clipped `x̂_0`, any number of steps, `leading` spacing, `set_alpha_to_one`), as in
//! diffusers' `DDPMScheduler` / `DDIMScheduler` that Chi et al. use.

use burn::tensor::{Device, Tensor};

/// The noise schedule: `β_t` and `ᾱ_t = Π_{s≤t} (1 − β_s)`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NoiseSchedule {
    pub betas: Vec<f64>,
    pub alphas_cumprod: Vec<f64>,
}

impl NoiseSchedule {
    /// `squaredcos_cap_v2` (Nichol & Dhariwal): `ᾱ(t) = cos²((t + 0.008)/1.008 · π/2)`,
    /// `β_i = min(1 − ᾱ((i+1)/T)/ᾱ(i/T), 0.999)`.
    pub fn squaredcos_cap_v2(train_steps: usize) -> Self {
        let alpha_bar = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
        let betas: Vec<f64> = (0..train_steps)
            .map(|i| {
                let (t1, t2) = (i as f64 / train_steps as f64, (i + 1) as f64 / train_steps as f64);
                (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(0.999)
            })
            .collect();
        let mut acc = 1.0;
        let alphas_cumprod = betas
            .iter()
            .map(|b| {
                acc *= 1.0 - b;
                acc
            })
            .collect();
        Self { betas, alphas_cumprod }
    }

    pub fn train_steps(&self) -> usize {
        self.betas.len()
    }

    /// Per-sample `(√ᾱ_t, √(1−ᾱ_t))` for DDPM noising.
    pub fn noising_coefficients(&self, timesteps: &[usize]) -> (Vec<f32>, Vec<f32>) {
        timesteps
            .iter()
            .map(|&t| {
                let a = self.alphas_cumprod[t];
                (a.sqrt() as f32, (1.0 - a).sqrt() as f32)
            })
            .unzip()
    }

    /// `x_t = √ᾱ_t x_0 + √(1−ᾱ_t) ε` for a batch `[B, T, D]` with one timestep per sample.
    pub fn add_noise(&self, x0: Tensor<3>, noise: Tensor<3>, timesteps: &[usize]) -> Tensor<3> {
        let device = x0.device();
        let b = timesteps.len();
        let (sa, sb) = self.noising_coefficients(timesteps);
        let sa = super::tensor_from_vec(sa, [b, 1, 1], &device);
        let sb = super::tensor_from_vec(sb, [b, 1, 1], &device);
        x0 * sa + noise * sb
    }

    /// DDIM timesteps for `n` inference steps, `leading` spacing: `[(n−1)·r, …, r, 0]`, `r = T / n`.
    pub fn ddim_timesteps(&self, n: usize) -> Vec<usize> {
        let t = self.train_steps();
        assert!(n >= 1 && n <= t, "DDIM steps must be in 1..={t}, got {n}");
        let ratio = t / n;
        (0..n).rev().map(|i| i * ratio).collect()
    }

    /// One deterministic DDIM step (η = 0) from `x_t` given the predicted noise; `x̂_0` is clipped
    /// to `[−1, 1]`. Returns `x_{t_prev}`.
    pub fn ddim_step(
        &self,
        sample: Tensor<3>,
        eps: Tensor<3>,
        t: usize,
        t_prev: Option<usize>,
        clip: bool,
    ) -> Tensor<3> {
        let a_t = self.alphas_cumprod[t];
        let a_prev = t_prev.map(|p| self.alphas_cumprod[p]).unwrap_or(1.0);
        let x0 = (sample - eps.clone().mul_scalar((1.0 - a_t).sqrt())).div_scalar(a_t.sqrt());
        let x0 = if clip { x0.clamp(-1.0, 1.0) } else { x0 };
        x0.mul_scalar(a_prev.sqrt()) + eps.mul_scalar((1.0 - a_prev).sqrt())
    }

    /// Runs DDIM from `noise` `[B, T, D]` with `predict_eps(x_t, t)`.
    pub fn ddim_sample(
        &self,
        noise: Tensor<3>,
        steps: usize,
        clip: bool,
        mut predict_eps: impl FnMut(Tensor<3>, usize) -> Tensor<3>,
    ) -> Tensor<3> {
        let ts = self.ddim_timesteps(steps);
        let mut x = noise;
        for (i, &t) in ts.iter().enumerate() {
            let eps = predict_eps(x.clone(), t);
            // `leading` spacing: the step after t is t − r; after the last one ᾱ_prev = 1.
            x = self.ddim_step(x, eps, t, ts.get(i + 1).copied(), clip);
        }
        x
    }
}

/// Denoising loss `E‖ε − ε_θ(x_t, t)‖²`, optionally masked per action `[B, T]`.
pub fn denoising_loss(pred: Tensor<3>, noise: Tensor<3>, mask: Option<Tensor<2>>) -> Tensor<1> {
    let denominator = denoising_denominator(pred.dims(), mask.as_ref());
    denoising_loss_part(pred, noise, mask, denominator)
}

/// The denoising loss split for data-parallel shards: the (masked) sum of squared errors of a
/// part of the batch, over the element count of the whole batch (`denoising_denominator`), so that
/// the shards' terms add up to [`denoising_loss`].
pub fn denoising_loss_part(pred: Tensor<3>, noise: Tensor<3>, mask: Option<Tensor<2>>, denominator: f64) -> Tensor<1> {
    let sq = (pred - noise).square(); // [B, T, D]
    let total = match mask {
        None => sq.sum(),
        Some(mask) => (sq * mask.unsqueeze_dim::<3>(2)).sum(),
    };
    total.div_scalar(denominator)
}

/// The element count [`denoising_loss`] divides by, for a batch of `[B, T, D]` chunks.
pub fn denoising_denominator(dims: [usize; 3], mask: Option<&Tensor<2>>) -> f64 {
    let [b, t, d] = dims;
    match mask {
        None => (b * t * d) as f64,
        Some(mask) => {
            let real: f64 = super::tensor_to_vec(mask.clone().sum())[0] as f64;
            (real * d as f64).max(1.0)
        }
    }
}

/// A device-side standard-normal tensor drawn from the seeded [`Rng`](super::rng::Rng).
pub fn normal_tensor(rng: &mut super::rng::Rng, shape: [usize; 3], device: &Device) -> Tensor<3> {
    super::tensor_from_vec(rng.normals(shape.iter().product()), shape, device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_matches_diffusers_values() {
        let s = NoiseSchedule::squaredcos_cap_v2(100);
        assert_eq!(s.train_steps(), 100);
        // β_0 = 1 − cos²(0.018/1.008 · π/2) / cos²(0.008/1.008 · π/2) ≈ 6.3128e-4
        assert!((s.betas[0] - 6.3128e-4).abs() < 1e-7, "{}", s.betas[0]);
        assert!((s.betas[99] - 0.999).abs() < 1e-12);
        assert!(s.alphas_cumprod.windows(2).all(|w| w[1] < w[0]));
    }

    #[test]
    fn ddim_timesteps_leading() {
        let s = NoiseSchedule::squaredcos_cap_v2(100);
        assert_eq!(s.ddim_timesteps(10), vec![90, 80, 70, 60, 50, 40, 30, 20, 10, 0]);
        assert_eq!(s.ddim_timesteps(100).len(), 100);
    }

    #[test]
    fn ddim_with_perfect_noise_prediction_recovers_x0() {
        // If ε_θ returns the true noise, one DDIM step from any t lands exactly on x_0.
        let device = Device::flex();
        let s = NoiseSchedule::squaredcos_cap_v2(100);
        let x0 = super::super::tensor_from_vec(vec![0.5, -0.25, 0.75, 0.0], [1, 2, 2], &device);
        let noise = super::super::tensor_from_vec(vec![1.0, -1.0, 0.3, 2.0], [1, 2, 2], &device);
        let xt = s.add_noise(x0.clone(), noise.clone(), &[60]);
        let back = s.ddim_step(xt, noise, 60, None, true);
        let diff = super::super::tensor_to_vec((back - x0).abs().max());
        assert!(diff[0] < 1e-5, "{diff:?}");
    }

    #[test]
    fn masked_loss_ignores_masked_actions() {
        let device = Device::flex();
        let pred = super::super::tensor_from_vec(vec![1.0, 100.0], [1, 2, 1], &device);
        let noise = Tensor::zeros([1, 2, 1], &device);
        let mask = super::super::tensor_from_vec(vec![1.0, 0.0], [1, 2], &device);
        let l = super::super::tensor_to_vec(denoising_loss(pred, noise, Some(mask)));
        assert!((l[0] - 1.0).abs() < 1e-6);
    }
}
