//! Quality conditions `c_t` for post-training (SPEC "Quality conditions", paper §III-C): the
//! critic's `q_t = min_j Q_j(z_t, A_t)` of every chunk, thresholds `δ_l, δ_u` at the 40th and
//! 60th percentiles of `q` over the deployment chunks only, and the condition each strategy
//! assigns. Pure functions over plain numbers.
//!
//! Ties and degenerate distributions: a chunk is good when `q ≥ δ_u` and `q > δ_l`, bad when
//! `q ≤ δ_l` and `q < δ_u`, else null. With `δ_l < δ_u` this is exactly SPEC's rule; when the
//! thresholds coincide (many ties, or all values equal) a chunk at the shared threshold is null,
//! so an uninformative critic labels every deployment chunk null instead of calling all of them
//! good.

use super::adapter::Condition;

/// Where a chunk comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ChunkSource {
    /// `D_h`.
    Human,
    /// `D_s`.
    DeploySuccess,
    /// `D_f`.
    DeployFailure,
}

/// `actor.conditioning`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Conditioning {
    None,
    Source,
    Outcome,
    QMinusV,
    Q,
}

/// The critic's view of one chunk.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChunkScore {
    pub source: ChunkSource,
    /// `min_j Q_j(z_t, A_t)`.
    pub q: f32,
    /// `V(z_t)`.
    pub v: f32,
}

/// The `p`-th percentile (0–100) with linear interpolation between order statistics (numpy's
/// default). `None` for no values.
pub fn percentile(values: &[f32], p: f64) -> Option<f32> {
    if values.is_empty() {
        return None;
    }
    let mut v: Vec<f32> = values.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let rank = (p / 100.0).clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (lo, hi) = (rank.floor() as usize, rank.ceil() as usize);
    let frac = (rank - lo as f64) as f32;
    Some(v[lo] + (v[hi] - v[lo]) * frac)
}

/// The condition of a value against the thresholds (see the module doc for ties).
pub fn threshold_condition(value: f32, lower: f32, upper: f32) -> Condition {
    if value >= upper && value > lower {
        Condition::Good
    } else if value <= lower && value < upper {
        Condition::Bad
    } else {
        Condition::Null
    }
}

/// The thresholds `(δ_l, δ_u)` used, for reports.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Thresholds {
    pub lower: f32,
    pub upper: f32,
}

/// Labels every chunk for a strategy; `None` for `none` (plain fine-tuning, no adapter).
/// `percentiles` is `actor.percentiles` (SPEC default `(40, 60)`).
pub fn quality_conditions(
    strategy: Conditioning,
    chunks: &[ChunkScore],
    percentiles: (f64, f64),
) -> Option<(Vec<Condition>, Option<Thresholds>)> {
    use ChunkSource::*;
    let deploy = |c: &ChunkScore| c.source != Human;
    match strategy {
        Conditioning::None => None,
        Conditioning::Source => {
            Some((chunks.iter().map(|c| if deploy(c) { Condition::Bad } else { Condition::Good }).collect(), None))
        }
        Conditioning::Outcome => Some((
            chunks.iter().map(|c| if c.source == DeployFailure { Condition::Bad } else { Condition::Good }).collect(),
            None,
        )),
        Conditioning::Q | Conditioning::QMinusV => {
            let score = |c: &ChunkScore| {
                if strategy == Conditioning::Q { c.q } else { c.q - c.v }
            };
            let deployed: Vec<f32> = chunks.iter().filter(|c| deploy(c)).map(score).collect();
            let thresholds = percentile(&deployed, percentiles.0)
                .zip(percentile(&deployed, percentiles.1))
                .map(|(lower, upper)| Thresholds { lower, upper });
            let labels = chunks
                .iter()
                .map(|c| match (c.source, thresholds) {
                    (Human, _) => Condition::Good,
                    (_, Some(t)) => threshold_condition(score(c), t.lower, t.upper),
                    (_, None) => Condition::Null,
                })
                .collect();
            Some((labels, thresholds))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ChunkSource::*;

    #[test]
    fn percentile_interpolates_like_numpy() {
        let v = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(percentile(&v, 40.0), Some(2.6));
        assert_eq!(percentile(&v, 60.0), Some(3.4));
        assert_eq!(percentile(&[7.0], 40.0), Some(7.0));
        assert_eq!(percentile(&[], 40.0), None);
        assert_eq!(percentile(&[5.0, 1.0, 3.0], 50.0), Some(3.0));
    }

    fn chunk(source: ChunkSource, q: f32, v: f32) -> ChunkScore {
        ChunkScore { source, q, v }
    }

    #[test]
    fn q_labels_use_deployment_percentiles_only() {
        // Deployment q: 0..=9 → δ_l = 3.6, δ_u = 5.4; the human chunk's huge q must not move them.
        let mut chunks: Vec<ChunkScore> =
            (0..10).map(|i| chunk(if i % 2 == 0 { DeploySuccess } else { DeployFailure }, i as f32, 0.0)).collect();
        chunks.push(chunk(Human, -100.0, 0.0));
        let (labels, t) = quality_conditions(Conditioning::Q, &chunks, (40.0, 60.0)).unwrap();
        let t = t.unwrap();
        assert!((t.lower - 3.6).abs() < 1e-6 && (t.upper - 5.4).abs() < 1e-6);
        let expect: Vec<Condition> = (0..10)
            .map(|i| {
                if i <= 3 {
                    Condition::Bad
                } else if i >= 6 {
                    Condition::Good
                } else {
                    Condition::Null
                }
            })
            .collect();
        assert_eq!(&labels[..10], &expect[..]);
        assert_eq!(labels[10], Condition::Good, "every D_h chunk is good");
    }

    #[test]
    fn q_minus_v_uses_the_advantage() {
        let chunks =
            vec![chunk(DeployFailure, 5.0, 5.0), chunk(DeployFailure, 1.0, 0.0), chunk(DeploySuccess, 3.0, 4.0)];
        // advantages 0, 1, −1 → δ_l = −0.2, δ_u = 0.2
        let (labels, _) = quality_conditions(Conditioning::QMinusV, &chunks, (40.0, 60.0)).unwrap();
        assert_eq!(labels, vec![Condition::Null, Condition::Good, Condition::Bad]);
    }

    #[test]
    fn ties_and_degenerate_distributions() {
        let all_equal: Vec<ChunkScore> = (0..6).map(|_| chunk(DeploySuccess, 0.5, 0.0)).collect();
        let (labels, _) = quality_conditions(Conditioning::Q, &all_equal, (40.0, 60.0)).unwrap();
        assert!(labels.iter().all(|c| *c == Condition::Null), "{labels:?}");
        // Heavy ties at the threshold: values above are good, below bad, at it null.
        let tied: Vec<ChunkScore> =
            [0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 2.0].iter().map(|&q| chunk(DeployFailure, q, 0.0)).collect();
        let (labels, t) = quality_conditions(Conditioning::Q, &tied, (40.0, 60.0)).unwrap();
        assert_eq!((t.unwrap().lower, t.unwrap().upper), (1.0, 1.0));
        assert_eq!(labels[0], Condition::Bad);
        assert_eq!(labels[3], Condition::Null);
        assert_eq!(labels[6], Condition::Good);
        // Distinct thresholds, a value exactly at each: δ_u is good, δ_l is bad.
        assert_eq!(threshold_condition(2.0, 1.0, 2.0), Condition::Good);
        assert_eq!(threshold_condition(1.0, 1.0, 2.0), Condition::Bad);
        // No deployment chunks: human chunks good, nothing else to label.
        let (labels, t) = quality_conditions(Conditioning::Q, &[chunk(Human, 1.0, 0.0)], (40.0, 60.0)).unwrap();
        assert_eq!((labels, t), (vec![Condition::Good], None));
    }

    #[test]
    fn source_and_outcome_strategies() {
        let chunks = vec![chunk(Human, 0.0, 0.0), chunk(DeploySuccess, 0.0, 0.0), chunk(DeployFailure, 0.0, 0.0)];
        let (s, _) = quality_conditions(Conditioning::Source, &chunks, (40.0, 60.0)).unwrap();
        assert_eq!(s, vec![Condition::Good, Condition::Bad, Condition::Bad]);
        let (o, _) = quality_conditions(Conditioning::Outcome, &chunks, (40.0, 60.0)).unwrap();
        assert_eq!(o, vec![Condition::Good, Condition::Good, Condition::Bad]);
        assert!(quality_conditions(Conditioning::None, &chunks, (40.0, 60.0)).is_none());
    }
}
