//! Backend choice at run time: burn-flex (pure Rust, the default) or LibTorch through burn-tch
//! (cargo feature `tch`, CPU or CUDA). `cuda` (burn-cuda) is reserved: it reports that it is not
//! compiled in.

use super::ModelError;
use burn::tensor::Device;

/// Training shards on a CPU backend. On the 2-core machine 4 shards train as fast as 2 (two
/// run at a time, see docs/models.md); more cores than shards still share the shards' GEMMs.
pub const CPU_TRAIN_SHARDS: usize = 4;

/// Which burn backend runs the models.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BackendKind {
    #[default]
    Flex,
    Tch,
    TchCuda,
    Cuda,
}

impl BackendKind {
    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Flex => "flex",
            BackendKind::Tch => "tch",
            BackendKind::TchCuda => "tch-cuda",
            BackendKind::Cuda => "cuda",
        }
    }

    /// Data-parallel shards of a training batch on this backend (`TrainOptions::shards`):
    /// [`CPU_TRAIN_SHARDS`] on the CPU backends, where one pass leaves cores idle; the whole batch
    /// on a GPU, which has no idle cores to fill. A constant per backend, never the machine's or
    /// the worker pool's width: the shard count changes the order of float additions, and a
    /// stage's output must not depend on `--jobs` or on the number of cores.
    pub fn train_shards(self) -> usize {
        match self {
            BackendKind::Flex | BackendKind::Tch => CPU_TRAIN_SHARDS,
            BackendKind::TchCuda | BackendKind::Cuda => 1,
        }
    }

    /// The inference device of this backend (no autodiff). Use `.autodiff()` for training.
    #[allow(deprecated, unreachable_code)]
    pub fn device(self) -> Result<Device, ModelError> {
        match self {
            BackendKind::Flex => Ok(Device::flex()),
            BackendKind::Tch => {
                #[cfg(feature = "tch")]
                {
                    size_libtorch_threads();
                    return Ok(Device::libtorch());
                }
                Err(ModelError::BackendUnavailable("tch".into()))
            }
            BackendKind::TchCuda => {
                #[cfg(feature = "tch")]
                return Ok(Device::libtorch_cuda(0));
                Err(ModelError::BackendUnavailable("tch".into()))
            }
            // burn-cuda does not build here: its cubecl-cuda 0.11 pulls cubecl-llvm, whose build
            // script downloads LLVM (docs/models.md).
            BackendKind::Cuda => Err(ModelError::BackendUnavailable("cuda".into())),
        }
    }
}

/// libtorch's intra-op pool for a data-parallel training step. The step's shards run on rayon's
/// workers (one shard each, see `DiffusionPolicy::backward_sharded`); with libtorch's default
/// every worker would also open an OpenMP team as wide as the machine, so two shards on two
/// cores would run four threads. Each worker gets one intra-op thread instead, and the thread
/// that makes the device keeps a pool of rayon's width for the work that is not sharded
/// (sampling, the critic). OpenMP's thread count is per calling thread and libtorch sets it on
/// a thread's first parallel call from its global value, so each thread is initialised (read)
/// before it is set. Runs once per process.
#[cfg(feature = "tch")]
fn size_libtorch_threads() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let width = rayon::current_num_threads().max(1) as i32;
        if width > 1 {
            rayon::broadcast(|_| {
                let _ = tch::get_num_threads();
                tch::set_num_threads(1);
            });
        }
        let _ = tch::get_num_threads();
        tch::set_num_threads(width);
    });
}
