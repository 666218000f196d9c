//! Min–max normalisation of each dimension to `[−1, 1]` (Chi et al.'s `LinearNormalizer` in
//! `limits` mode), fitted on the training data and stored with the weights. A dimension whose
//! range is below `1e-4` is only shifted (it maps to 0), so constant dimensions don't explode.

use burn::tensor::{Device, Tensor};

const RANGE_EPS: f32 = 1e-4;

/// Per-dimension affine map `y = scale · x + offset`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MinMaxNormalizer {
    pub scale: Vec<f32>,
    pub offset: Vec<f32>,
}

impl MinMaxNormalizer {
    /// Fits on rows of width `dim` (`data.len()` a multiple of `dim`).
    pub fn fit(data: &[f32], dim: usize) -> Self {
        assert!(
            dim > 0 && data.len().is_multiple_of(dim) && !data.is_empty(),
            "normaliser fit needs whole, non-empty rows"
        );
        let mut lo = vec![f32::INFINITY; dim];
        let mut hi = vec![f32::NEG_INFINITY; dim];
        for row in data.chunks_exact(dim) {
            for (j, &v) in row.iter().enumerate() {
                lo[j] = lo[j].min(v);
                hi[j] = hi[j].max(v);
            }
        }
        let (mut scale, mut offset) = (vec![0.0; dim], vec![0.0; dim]);
        for j in 0..dim {
            let range = hi[j] - lo[j];
            if range < RANGE_EPS {
                scale[j] = 1.0;
                offset[j] = -lo[j];
            } else {
                scale[j] = 2.0 / range;
                offset[j] = -1.0 - scale[j] * lo[j];
            }
        }
        Self { scale, offset }
    }

    /// The identity map of width `dim`.
    pub fn identity(dim: usize) -> Self {
        Self { scale: vec![1.0; dim], offset: vec![0.0; dim] }
    }

    pub fn dim(&self) -> usize {
        self.scale.len()
    }

    pub fn normalize(&self, data: &[f32]) -> Vec<f32> {
        let d = self.dim();
        data.iter().enumerate().map(|(i, &v)| v * self.scale[i % d] + self.offset[i % d]).collect()
    }

    pub fn unnormalize(&self, data: &[f32]) -> Vec<f32> {
        let d = self.dim();
        data.iter().enumerate().map(|(i, &v)| (v - self.offset[i % d]) / self.scale[i % d]).collect()
    }

    fn coefficients<const D: usize>(&self, device: &Device) -> (Tensor<D>, Tensor<D>) {
        let mut shape = [1usize; D];
        shape[D - 1] = self.dim();
        (
            super::tensor_from_vec(self.scale.clone(), shape, device),
            super::tensor_from_vec(self.offset.clone(), shape, device),
        )
    }

    /// Normalises a tensor whose last axis is the normalised dimension.
    pub fn normalize_tensor<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let (s, o) = self.coefficients::<D>(&x.device());
        x * s + o
    }

    pub fn unnormalize_tensor<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let (s, o) = self.coefficients::<D>(&x.device());
        (x - o) / s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_range_to_unit_interval_and_back() {
        let data = [0.0, 5.0, 10.0, 5.0, 4.0, 5.0];
        let n = MinMaxNormalizer::fit(&data, 2);
        let y = n.normalize(&data);
        let want = [-1.0, 0.0, 1.0, 0.0, -0.2, 0.0]; // the constant second dimension maps to 0
        for (a, b) in y.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{y:?}");
        }
        let back = n.unnormalize(&y);
        for (a, b) in back.iter().zip(data) {
            assert!((a - b).abs() < 1e-5);
        }
        let device = Device::flex();
        let t = super::super::tensor_from_vec(data.to_vec(), [3, 2], &device);
        assert_eq!(super::super::tensor_to_vec(n.normalize_tensor(t)), y);
    }
}
