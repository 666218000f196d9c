//! The condition adapter of the Q-conditioned actor (SPEC "The Q-conditioned actor"): an
//! embedding of the quality condition `c ∈ {bad, good, null}` passed through a zero-initialised
//! projection and added to the observation feature that joins the U-Net's global (FiLM)
//! condition. Because the projection starts at zero, the adapted network computes exactly what
//! the pretrained one did until fine-tuning moves it; the embedding itself is random so that the
//! projection receives a gradient from the first step.

use burn::module::Module;
use burn::nn::{Embedding, EmbeddingConfig, Initializer, Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

/// A chunk's quality condition `c_t`. On disk (`labels.json`) a condition is its code, the
/// embedding's row: 0 bad, 1 good, 2 null; any other code is an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "u8", into = "u8")]
pub enum Condition {
    Bad = 0,
    Good = 1,
    /// ∅: trains the unconditional branch.
    Null = 2,
}

impl Condition {
    pub fn index(self) -> i64 {
        self as i64
    }
}

impl From<Condition> for u8 {
    fn from(c: Condition) -> u8 {
        c as u8
    }
}

/// A condition code that names no [`Condition`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("unknown condition code {0} (0 bad, 1 good, 2 null)")]
pub struct UnknownCondition(pub u8);

impl TryFrom<u8> for Condition {
    type Error = UnknownCondition;
    fn try_from(code: u8) -> Result<Condition, UnknownCondition> {
        match code {
            0 => Ok(Condition::Bad),
            1 => Ok(Condition::Good),
            2 => Ok(Condition::Null),
            other => Err(UnknownCondition(other)),
        }
    }
}

#[derive(Module, Debug)]
pub struct ConditionAdapter {
    embedding: Embedding,
    projection: Linear,
}

impl ConditionAdapter {
    pub fn new(embed_dim: usize, feature_dim: usize, device: &Device) -> Self {
        Self {
            embedding: EmbeddingConfig::new(3, embed_dim).init(device),
            projection: LinearConfig::new(embed_dim, feature_dim).with_initializer(Initializer::Zeros).init(device),
        }
    }

    /// `feature + P · E[c]`: `[B, F]` with one condition per row.
    pub fn forward(&self, feature: Tensor<2>, conditions: &[Condition]) -> Tensor<2> {
        let device = feature.device();
        let ids = super::int_tensor(conditions.iter().map(|c| c.index()).collect(), &device);
        let n = conditions.len();
        let emb = self.embedding.forward(ids.reshape([n, 1])); // [B, 1, E]
        let [_, _, e] = emb.dims();
        feature + self.projection.forward(emb.reshape([n, e]))
    }
}
