//! `pacl bench model`: times the fixed benchmark network (Chi et al.'s U-Net at down dims
//! (64, 128, 256) over a 40-D state MLP, 16 × 7 action chunks, 5,527,367 parameters) on the
//! chosen backend, so that it can be compared with `benches/dp_bench.py` (the same network in
//! PyTorch eager) on the same threads.
//!
//! Figures: `train_step_b256` (forward, MSE, backward, AdamW step at batch 256),
//! `sample_n12_ddim10` and `sample_n12_ddim100` (12 candidates for one observation), and
//! `critic_score_n12` (min of twin Q over 12 candidate chunks). Median of `--iters` runs after
//! `--warmup` runs.
//!
//! With `--images` (or when `--only` names them), the visuomotor figures of the same U-Net
//! conditioned on two cameras, each through its own ResNet-18 encoder (GroupNorm, spatial
//! softmax; [`ImageBench`]: 84×84 images cropped to 76×76, first stage 64 wide, by default) and
//! on 9-D proprioception, at `H_o = 2`: `train_step_img_b64` (random crops, batch 64) and
//! `sample_img_n12_ddim10` (centre crops, one observation's 12 candidates).

use std::time::Instant;

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::backend::BackendKind;
use super::critic::{Critic, CriticOptions, CriticVariant};
use super::diffusion::{NoiseSchedule, normal_tensor};
use super::encoder::{CameraOptions, EncoderOptions, ObsInput};
use super::init::seeded_init;
use super::policy::{DiffusionPolicy, PolicyBatch, PolicyOptions};
use super::rng::Rng;
use super::trainer::adamw;
use super::{tensor_from_vec, tensor_to_vec};

/// Parameters of the benchmark network; PyTorch's count of the same network.
pub const BENCH_PARAMS: usize = 5_527_367;

/// What `pacl bench model` measures, and how.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    pub backend: BackendKind,
    /// Worker threads of the CPU backend (0: the machine's default).
    pub threads: usize,
    /// Timed runs per figure (the median is reported).
    pub iters: usize,
    /// Untimed runs before timing.
    pub warmup: usize,
    /// Data-parallel shards of the training step's batch (0: the backend's fixed count, as
    /// `pacl run` trains, 4 on a CPU and 1 on a GPU; 1: the whole batch in one pass).
    pub shards: usize,
    /// Only the figures of these names; every low-dim figure when empty (and every image figure
    /// too with `images`).
    pub only: Vec<String>,
    /// The image figures' network, measured when `images` is set or `only` names them.
    pub image: ImageBench,
    pub images: bool,
}

/// The image figures' network: two cameras of `image_size` pixels square, random crops of
/// `crop` (centre crops when sampling), ResNet stages `encoder_width` wide at first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct ImageBench {
    pub image_size: usize,
    pub crop: usize,
    pub encoder_width: usize,
}

impl Default for ImageBench {
    /// Robomimic's image size with Diffusion Policy's crop (76 of 84) and ResNet-18's width.
    fn default() -> Self {
        ImageBench { image_size: 84, crop: 76, encoder_width: 64 }
    }
}

/// The names of the image figures.
pub const IMAGE_FIGURES: [&str; 2] = ["train_step_img_b64", "sample_img_n12_ddim10"];

/// The benchmark U-Net over two cameras and proprioception (`image`'s sizes).
pub fn bench_image_policy_options(image: &ImageBench) -> PolicyOptions {
    let camera = CameraOptions {
        channels: 3,
        height: image.image_size,
        width: image.image_size,
        crop: [image.crop, image.crop],
        base_width: image.encoder_width,
        keypoints: 32,
        feature_dim: 64,
    };
    let mut encoder = EncoderOptions::lowdim(2, 9, 256, 64);
    encoder.cameras = vec![camera.clone(), camera];
    let mut o = PolicyOptions::chi(encoder, 7);
    o.down_dims = vec![64, 128, 256];
    o
}

/// The fixed benchmark network's options.
pub fn bench_policy_options() -> PolicyOptions {
    let mut o = PolicyOptions::chi(EncoderOptions::lowdim(1, 40, 256, 64), 7);
    o.down_dims = vec![64, 128, 256];
    o
}

/// The benchmark critic: the same state MLP, latent 64, hidden 256, Q over 8 × 7 actions.
pub fn bench_critic_options() -> CriticOptions {
    let mut o = CriticOptions::new(CriticVariant::Pacl, EncoderOptions::lowdim(1, 40, 256, 64), 7, 8);
    o.latent_dim = 64;
    o.hidden_dim = 256;
    o
}

/// One measured figure.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Figure {
    pub name: String,
    pub ms: f64,
    pub params: usize,
    pub backend: String,
    pub threads: usize,
    /// Data-parallel shards of the training step (training figures only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shards: Option<usize>,
    /// The image figures' image size, crop and encoder width.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub image: Option<ImageBench>,
}

fn median_ms(warmup: usize, iters: usize, device: &Device, mut f: impl FnMut()) -> f64 {
    for _ in 0..warmup {
        f();
    }
    let mut times: Vec<f64> = (0..iters.max(1))
        .map(|_| {
            let start = Instant::now();
            f();
            device.sync().expect("device sync");
            start.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(|a, b| a.total_cmp(b));
    let n = times.len();
    if n % 2 == 1 { times[n / 2] } else { (times[n / 2 - 1] + times[n / 2]) / 2.0 }
}

/// Whether `args` asks for the figure `name`: every low-dim figure unless `only` names some,
/// the image figures only with `images` (and no `only`) or when named.
fn wants(args: &BenchOptions, name: &str) -> bool {
    let named = args.only.iter().any(|x| x == name);
    if IMAGE_FIGURES.contains(&name) {
        named || (args.images && args.only.is_empty())
    } else {
        named || args.only.is_empty()
    }
}

/// Runs the benchmark and returns the figures.
pub fn measure(args: &BenchOptions) -> anyhow::Result<Vec<Figure>> {
    if args.threads > 0 {
        // The flex backend runs on rayon's global pool; it may already exist (tests).
        let _ = rayon::ThreadPoolBuilder::new().num_threads(args.threads).build_global();
    }
    let kind = args.backend;
    let device = kind.device()?;
    let wanted = |name: &str| wants(args, name);
    // Seeded under the generator's lock (`seeded_init`), so that no other thread (a test beside
    // this one) draws in between.
    let opts = bench_policy_options();
    let ad = device.clone().autodiff();
    let mut model = seeded_init(&device, 0, || DiffusionPolicy::new(&opts, &ad));
    let params = model.num_params();
    anyhow::ensure!(params == BENCH_PARAMS, "benchmark network has {params} parameters, expected {BENCH_PARAMS}");
    let schedule = NoiseSchedule::squaredcos_cap_v2(100);
    let mut rng = Rng::new(0);
    let mut figures = Vec::new();
    let mut push = |name: &str, ms: f64, params: usize, shards: Option<usize>| {
        figures.push(Figure {
            name: name.into(),
            ms,
            params,
            backend: kind.name().into(),
            threads: args.threads,
            shards,
            image: IMAGE_FIGURES.contains(&name).then_some(args.image),
        })
    };
    // 0: the backend's fixed count, as `pacl run` uses it.
    let shards = if args.shards == 0 { kind.train_shards() } else { args.shards };

    if wanted("train_step_b256") {
        let b = 256;
        let obs = tensor_from_vec(rng.normals(b * 40), [b, 1, 40], &ad);
        let actions =
            tensor_from_vec(rng.normals(b * 16 * 7).iter().map(|v| v.clamp(-1.0, 1.0)).collect(), [b, 16, 7], &ad);
        let batch = PolicyBatch { obs: ObsInput::lowdim(obs), actions, conditions: None, action_mask: None };
        let mut optim = adamw(1e-6);
        let ms = median_ms(args.warmup, args.iters, &device, || {
            let (_, grads) = model.grads(&batch, &schedule, &mut rng, shards);
            model = optim.step(1e-4, model.clone(), grads);
        });
        push("train_step_b256", ms, params, Some(shards));
    }

    let eval = model.valid();
    let obs1 = ObsInput::lowdim(tensor_from_vec(rng.normals(40), [1, 1, 40], &device));
    for steps in [10usize, 100] {
        let name = format!("sample_n12_ddim{steps}");
        if wanted(&name) {
            let ms = median_ms(args.warmup.min(2), args.iters, &device, || {
                let noise = normal_tensor(&mut rng, [12, 16, 7], &device);
                let out = eval.sample_from_noise(&obs1, noise, steps, &schedule, None);
                let _ = tensor_to_vec(out);
            });
            push(&name, ms, params, None);
        }
    }

    if wanted("critic_score_n12") {
        let copts = bench_critic_options();
        let critic = seeded_init(&device, 1, || Critic::new(&copts, &device));
        let cparams = critic.num_params();
        let obs12 = obs1.repeat_interleave(12);
        let chunks: Tensor<3> = tensor_from_vec(rng.normals(12 * 8 * 7), [12, 8, 7], &device);
        let ms = median_ms(args.warmup, args.iters, &device, || {
            let _ = tensor_to_vec(critic.score(&obs12, chunks.clone(), None, copts.action_slots()));
        });
        push("critic_score_n12", ms, cparams, None);
    }

    if IMAGE_FIGURES.iter().any(|name| wanted(name)) {
        let image = &args.image;
        anyhow::ensure!(
            image.crop >= 8 && image.crop <= image.image_size,
            "the crop ({}) must be at least 8 pixels and at most the image size ({})",
            image.crop,
            image.image_size
        );
        let iopts = bench_image_policy_options(image);
        let mut model = seeded_init(&device, 2, || DiffusionPolicy::new(&iopts, &ad));
        let iparams = model.num_params();
        let size = image.image_size;
        let obs_of = |b: usize, rng: &mut Rng, device: &Device| {
            let pixels = |rng: &mut Rng| -> Tensor<5> {
                let values = (0..b * 2 * 3 * size * size).map(|_| rng.uniform()).collect();
                tensor_from_vec(values, [b, 2, 3, size, size], device)
            };
            let lowdim = tensor_from_vec(rng.normals(b * 2 * 9), [b, 2, 9], device);
            ObsInput { lowdim: Some(lowdim), images: vec![pixels(rng), pixels(rng)] }
        };
        if wanted("train_step_img_b64") {
            let b = 64;
            let obs = obs_of(b, &mut rng, &ad);
            let actions =
                tensor_from_vec(rng.normals(b * 16 * 7).iter().map(|v| v.clamp(-1.0, 1.0)).collect(), [b, 16, 7], &ad);
            let batch = PolicyBatch { obs, actions, conditions: None, action_mask: None };
            let mut optim = adamw(1e-6);
            let ms = median_ms(args.warmup, args.iters, &device, || {
                let (_, grads) = model.grads(&batch, &schedule, &mut rng, shards);
                model = optim.step(1e-4, model.clone(), grads);
            });
            push("train_step_img_b64", ms, iparams, Some(shards));
        }
        if wanted("sample_img_n12_ddim10") {
            let eval = model.valid();
            let obs1 = obs_of(1, &mut rng, &device);
            let ms = median_ms(args.warmup.min(2), args.iters, &device, || {
                let noise = normal_tensor(&mut rng, [12, 16, 7], &device);
                let out = eval.sample_from_noise(&obs1, noise, 10, &schedule, None);
                let _ = tensor_to_vec(out);
            });
            push("sample_img_n12_ddim10", ms, iparams, None);
        }
    }
    Ok(figures)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn benchmark_network_has_the_reference_parameter_count() {
        let device = Device::flex();
        let model = seeded_init(&device, 0, || DiffusionPolicy::new(&bench_policy_options(), &device));
        assert_eq!(model.num_params(), BENCH_PARAMS);
    }

    /// The image figures are measured only when asked for, at the sizes asked for.
    #[test]
    fn image_figures_run_when_asked_at_their_sizes() {
        let image = ImageBench { image_size: 16, crop: 12, encoder_width: 4 };
        let options = |only: &[&str], images| BenchOptions {
            backend: BackendKind::Flex,
            threads: 0,
            iters: 1,
            warmup: 0,
            shards: 1,
            only: only.iter().map(|s| s.to_string()).collect(),
            image,
            images,
        };
        let figures = measure(&options(&["train_step_img_b64", "sample_img_n12_ddim10"], false)).unwrap();
        let names: Vec<&str> = figures.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, IMAGE_FIGURES);
        assert!(figures.iter().all(|f| f.image == Some(image) && f.ms > 0.0));
        // The benchmark U-Net with two encoders and a wider condition: more than the low-dim one.
        assert!(figures[0].params > BENCH_PARAMS, "{}", figures[0].params);
        // The image figures are not among the defaults unless `images` is set.
        let default = options(&[], false);
        assert!(wants(&default, "train_step_b256") && !wants(&default, "train_step_img_b64"));
        let with_images = options(&[], true);
        assert!(wants(&with_images, "train_step_b256") && wants(&with_images, "sample_img_n12_ddim10"));
        let only_one = options(&["sample_img_n12_ddim10"], true);
        assert!(!wants(&only_one, "train_step_b256") && !wants(&only_one, "train_step_img_b64"));
    }
}
