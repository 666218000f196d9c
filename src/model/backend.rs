//! Backend choice at run time: burn-flex (pure Rust, the default) or LibTorch through burn-tch
//! (cargo feature `tch`). `cuda` is reserved: it reports that it is not compiled in.

use super::ModelError;
use burn::tensor::Device;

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

    pub fn parse(name: &str) -> Result<Self, ModelError> {
        match name {
            "flex" => Ok(BackendKind::Flex),
            "tch" => Ok(BackendKind::Tch),
            "tch-cuda" => Ok(BackendKind::TchCuda),
            "cuda" => Ok(BackendKind::Cuda),
            other => Err(ModelError::Option(format!(
                "unknown backend `{other}`, expected one of flex, tch, tch-cuda, cuda"
            ))),
        }
    }

    /// The inference device of this backend (no autodiff). Use `.autodiff()` for training.
    #[allow(deprecated, unreachable_code)]
    pub fn device(self) -> Result<Device, ModelError> {
        match self {
            BackendKind::Flex => Ok(Device::flex()),
            BackendKind::Tch => {
                #[cfg(feature = "tch")]
                return Ok(Device::libtorch());
                Err(ModelError::BackendUnavailable("tch".into()))
            }
            BackendKind::TchCuda => {
                #[cfg(feature = "tch")]
                return Ok(Device::libtorch_cuda(0));
                Err(ModelError::BackendUnavailable("tch".into()))
            }
            // burn-cuda is not wired in yet (no CUDA toolkit on the build machine to test it).
            BackendKind::Cuda => Err(ModelError::BackendUnavailable("cuda".into())),
        }
    }
}
