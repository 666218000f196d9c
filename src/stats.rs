//! Small statistics used by evaluation and reports: the Wilson score interval for a success
//! rate, and Pearson's correlation coefficient (the paper's V-against-Q analysis).

use serde::{Deserialize, Serialize};

/// A success rate with its two-sided Wilson score interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RateInterval {
    pub successes: u64,
    pub trials: u64,
    pub rate: f64,
    pub low: f64,
    pub high: f64,
}

/// `z` of the two-sided 95% normal interval.
pub const Z_95: f64 = 1.959_963_984_540_054;

/// The Wilson score interval (Wilson 1927) for `successes` out of `trials` at normal quantile `z`:
/// centre `(p + z²/2n) / (1 + z²/n)`, half-width `z √(p(1−p)/n + z²/4n²) / (1 + z²/n)`.
/// Unlike the Wald interval it stays inside `[0, 1]` and is not empty at `p = 0` or `p = 1`.
/// With no trials the rate is undefined: the interval is the whole `[0, 1]` and the rate 0.
pub fn wilson_interval(successes: u64, trials: u64, z: f64) -> RateInterval {
    assert!(successes <= trials, "{successes} successes out of {trials} trials");
    if trials == 0 {
        return RateInterval { successes, trials, rate: 0.0, low: 0.0, high: 1.0 };
    }
    let n = trials as f64;
    let p = successes as f64 / n;
    let z2 = z * z;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denom;
    RateInterval {
        successes,
        trials,
        rate: p,
        // At p = 0 (p = 1) the bound is exactly 0 (1); say so rather than trust rounding.
        low: if successes == 0 { 0.0 } else { (centre - half).max(0.0) },
        high: if successes == trials { 1.0 } else { (centre + half).min(1.0) },
    }
}

/// Pearson's correlation coefficient of two equally long samples; `None` when fewer than two
/// points or either sample has zero variance (the coefficient is undefined).
pub fn pearson(x: &[f64], y: &[f64]) -> Option<f64> {
    assert_eq!(x.len(), y.len(), "pearson: samples of different lengths");
    let n = x.len();
    if n < 2 {
        return None;
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / n as f64;
    let (mx, my) = (mean(x), mean(y));
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        let (dx, dy) = (a - mx, b - my);
        sxy += dx * dy;
        sxx += dx * dx;
        syy += dy * dy;
    }
    if sxx == 0.0 || syy == 0.0 {
        return None;
    }
    Some(sxy / (sxx * syy).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_matches_reference_values() {
        // Reference values computed independently (Python, closed form): 81/100 -> [0.722212, 0.874852].
        let r = wilson_interval(81, 100, Z_95);
        assert!((r.rate - 0.81).abs() < 1e-12);
        assert!((r.low - 0.722_212).abs() < 1e-5, "{r:?}");
        assert!((r.high - 0.874_852).abs() < 1e-5, "{r:?}");
        // 0/10 -> [0, 0.2775]; 10/10 -> [0.7225, 1].
        let zero = wilson_interval(0, 10, Z_95);
        assert_eq!(zero.low, 0.0);
        assert!((zero.high - 0.277_533).abs() < 1e-5, "{zero:?}");
        let all = wilson_interval(10, 10, Z_95);
        assert!((all.low - 0.722_467).abs() < 1e-5, "{all:?}");
        assert_eq!(all.high, 1.0);
    }

    #[test]
    fn wilson_contains_rate_and_narrows_with_trials() {
        for (s, n) in [(1, 3), (5, 7), (50, 70), (500, 700)] {
            let r = wilson_interval(s, n, Z_95);
            assert!(r.low <= r.rate && r.rate <= r.high, "{r:?}");
        }
        let small = wilson_interval(5, 7, Z_95);
        let large = wilson_interval(500, 700, Z_95);
        assert!(large.high - large.low < small.high - small.low);
        assert_eq!(wilson_interval(0, 0, Z_95).high, 1.0);
    }

    #[test]
    fn pearson_of_linear_and_degenerate_samples() {
        let x = [1.0, 2.0, 3.0, 4.0];
        let up: Vec<f64> = x.iter().map(|v| 2.0 * v + 1.0).collect();
        let down: Vec<f64> = x.iter().map(|v| -v).collect();
        assert!((pearson(&x, &up).unwrap() - 1.0).abs() < 1e-12);
        assert!((pearson(&x, &down).unwrap() + 1.0).abs() < 1e-12);
        assert_eq!(pearson(&x, &[3.0; 4]), None);
        assert_eq!(pearson(&[1.0], &[2.0]), None);
        let r = pearson(&[1.0, 2.0, 3.0], &[1.0, 3.0, 2.0]).unwrap();
        assert!((r - 0.5).abs() < 1e-12);
    }
}
