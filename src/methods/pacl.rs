//! `pacl` (paper §III-C): the Q-conditioned actor. The critic stage trains the predictive
//! action-chunk critic on `D` (the `[critic]` table); the label stage turns its values into one
//! discrete condition per chunk (`actor.conditioning`: `q` by default, `q-minus-v`, or the
//! critic-free `source` / `outcome`, with `actor.percentiles`); post-training fine-tunes `π_θ0` on
//! all of `D` with the denoising loss *conditioned* on each chunk's label through a freshly
//! initialised condition adapter. Run time: the policy conditioned on `Good` (SPEC: `c = 1`)
//! proposes `N` chunks and the critic's `min_j Q_j` picks the best.

use std::collections::BTreeMap;
use std::path::Path;

use super::{PostTraining, Posttrain, Supervision, TrainingData, fine_tune};
use crate::config::validate::Problem;
use crate::config::{Conditioning, Experiment, Method};
use crate::dataset::{ChunkDataset, StepRef};
use crate::episode::Source;
use crate::model::adapter::Condition;
use crate::pipeline::outputs::{self, EpisodeLabels, Labels};
use crate::runner::{StageError, StageKind};

pub struct Pacl;

impl PostTraining for Pacl {
    fn method(&self) -> Method {
        Method::Pacl
    }

    fn data(&self) -> Option<TrainingData> {
        Some(TrainingData::All)
    }

    fn problems(&self, exp: &Experiment) -> Vec<Problem> {
        if exp.actor.conditioning != Conditioning::None {
            return Vec::new();
        }
        vec![Problem {
            path: "actor.conditioning",
            message: "method `pacl` needs a conditioning, but `conditioning = \"none\"`".into(),
            note: Some("PACL without quality conditions is the `sub` baseline: use `method = \"sub\"`".into()),
        }]
    }

    fn posttrain(&self, p: &Posttrain<'_>) -> Result<(), StageError> {
        let dir = p.input(StageKind::Label)?;
        let labels = Labels::read(dir)?;
        let lookup = |data: &ChunkDataset, refs: &[StepRef]| step_conditions(&labels, dir, data, refs);
        fine_tune(p, Supervision { conditions: Some(&lookup), weights: None })
    }
}

fn fail(message: String) -> StageError {
    StageError::Failed(message)
}

/// The condition of every step in `refs`, looked up in the label stage's output (read from
/// `dir`) by episode identity. An episode or step the labels lack is an error naming the
/// episode and the file: it would otherwise train, silently, as the null condition.
fn step_conditions(
    labels: &Labels,
    dir: &Path,
    data: &ChunkDataset,
    refs: &[StepRef],
) -> Result<Vec<Condition>, StageError> {
    let by_episode: BTreeMap<(bool, u64, u64), &EpisodeLabels> =
        labels.episodes.iter().map(|l| ((l.source == Source::Human, l.seed, l.episode_id), l)).collect();
    let file = || dir.join(outputs::LABELS_FILE).display().to_string();
    refs.iter()
        .map(|r| {
            let span = &data.episodes[r.episode as usize];
            let source = match span.source {
                Source::Human => "human",
                Source::Rollout => "rollout",
            };
            let which = || format!("{source} episode {} (seed {})", span.episode_id, span.seed);
            let episode = by_episode
                .get(&(span.source == Source::Human, span.seed, span.episode_id))
                .ok_or_else(|| fail(format!("{} has no labels for {}", file(), which())))?;
            episode.condition.get(r.t as usize).copied().ok_or_else(|| {
                fail(format!(
                    "{} labels {} steps of {}, post-training needs step {}",
                    file(),
                    episode.condition.len(),
                    which(),
                    r.t
                ))
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::EpisodeSpan;
    use crate::episode::Outcome;

    fn labels_for(episodes: Vec<EpisodeLabels>) -> Labels {
        Labels { strategy: "q".into(), lower: None, upper: None, counts: BTreeMap::new(), episodes }
    }

    fn episode_labels(source: Source, seed: u64, episode_id: u64, condition: Vec<Condition>) -> EpisodeLabels {
        EpisodeLabels { source, outcome: Outcome::Success, seed, episode_id, q: Vec::new(), v: Vec::new(), condition }
    }

    /// A dataset of a 2-step demonstration (seed 4, id 0) and a 3-step rollout (seed 7, id 3).
    fn two_episodes() -> ChunkDataset {
        let span = |start, len, source, seed, episode_id| EpisodeSpan {
            start,
            len,
            source,
            outcome: Outcome::Success,
            terminal_reward: 1.0,
            seed,
            episode_id,
        };
        ChunkDataset {
            obs_keys: Vec::new(),
            state_dim: 1,
            action_dim: 1,
            states: vec![0.0; 5],
            actions: vec![0.0; 5],
            episodes: vec![span(0, 2, Source::Human, 4, 0), span(2, 3, Source::Rollout, 7, 3)],
            cameras: Vec::new(),
        }
    }

    #[test]
    fn a_step_without_a_label_is_an_error_naming_the_episode_and_the_file() {
        use Condition::{Bad, Good, Null};
        let data = two_episodes();
        let refs = data.step_refs(|_| true);
        let dir = Path::new("/store/label/abcd");
        let human = episode_labels(Source::Human, 4, 0, vec![Good, Good]);
        let full = labels_for(vec![human.clone(), episode_labels(Source::Rollout, 7, 3, vec![Bad, Null, Good])]);
        assert_eq!(step_conditions(&full, dir, &data, &refs).unwrap(), [Good, Good, Bad, Null, Good]);

        let missing = labels_for(vec![human.clone()]);
        let err = step_conditions(&missing, dir, &data, &refs).unwrap_err().to_string();
        assert!(err.contains("rollout episode 3 (seed 7)"), "{err}");
        assert!(err.contains("/store/label/abcd/labels.json"), "{err}");

        // The same seed and id under another source is another episode.
        let other_source = labels_for(vec![human.clone(), episode_labels(Source::Human, 7, 3, vec![Bad, Null, Good])]);
        assert!(step_conditions(&other_source, dir, &data, &refs).is_err());

        let short = labels_for(vec![human, episode_labels(Source::Rollout, 7, 3, vec![Bad, Null])]);
        let err = step_conditions(&short, dir, &data, &refs).unwrap_err().to_string();
        assert!(err.contains("labels 2 steps of rollout episode 3 (seed 7)") && err.contains("step 2"), "{err}");
        assert!(err.contains("labels.json"), "{err}");
    }
}
