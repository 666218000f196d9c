//! Closed-loop rollouts of a chunk policy over many environments at once: the engine behind the
//! `deploy` and `evaluate` stages.
//!
//! Every live environment that needs a new chunk is served by ONE batched policy call
//! (`obs: [B, H_o, D_o] -> candidates: [B·N, H_a, D_a]`), the candidates are scored by the
//! critic in one call (`[B·N] scores`) and the best per environment is executed for `H_a`
//! steps; environment steps run in parallel with rayon. The sampling noise of each call is drawn
//! from a generator seeded by the episode's seed and the step, so an episode depends on its seed
//! only, not on how many environments run beside it.
//!
//! A policy that reads cameras gets their images of the same `H_o` frames beside the states
//! ([`ObsWindows`]): taken from the observations where the environment renders every step (a
//! deployment, which records them), else rendered on demand for only the frames a decision
//! reads (an evaluation, [`Environment::render`]). A low-dim policy renders nothing.
//!
//! Environments that run their own control loop (robots in `async` mode) are driven instead by
//! `run_realtime`: one thread per environment, a chunk decided whenever the robot's queue runs
//! low, the executed steps recorded as they come (LeRobot's asynchronous inference).

use std::collections::VecDeque;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;

use crate::dataset::{CameraFrames, push_channel_first};
use crate::episode::{
    EPISODE_SCHEMA_VERSION, Environment, EnvironmentEnd, Episode, EpisodeMeta, Fault, Image, Observation, Outcome,
    RobotEpisode, Source, Timing,
};

/// The observation windows of one batched decision: what [`ChunkPolicy`] and [`ChunkScorer`]
/// read.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ObsWindows {
    /// `[B, H_o, D_o]` raw (unnormalised) states, oldest frame first.
    pub states: Vec<f32>,
    /// One per camera of [`RolloutSpec::cameras`], in that order: the same frames' images,
    /// `[B·H_o, 3, H, W]` bytes, channel-first like the dataset's; empty for a low-dim policy.
    pub images: Vec<CameraFrames>,
}

/// Proposes action chunks for a batch of observation windows.
pub trait ChunkPolicy: Sync {
    /// Length of the predicted chunk `H_p` (the first `H_a` actions are executed).
    fn prediction_horizon(&self) -> usize;
    /// `obs`: `B` windows ([`ObsWindows`]); `noise`: `[B·N, H_p, D_a]` standard normal initial
    /// noise (candidates of one environment are consecutive).
    /// Returns `[B·N, H_p, D_a]` actions in the environment's action space.
    fn propose(&self, obs: &ObsWindows, batch: usize, candidates: usize, noise: &[f32]) -> Vec<f32>;
}

/// Scores candidate chunks (the critic's `min_j Q_j`).
pub trait ChunkScorer: Sync {
    /// `obs`: `B` windows; `chunks`: `[B·N, H_a, D_a]`. Returns `[B·N]` scores.
    fn score(&self, obs: &ObsWindows, batch: usize, candidates: usize, chunks: &[f32]) -> Vec<f32>;
}

/// How a decision picks among its `N` scored candidates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Choice {
    /// The highest score, the first one on ties ([`best_candidate`]).
    Best,
    /// One drawn from `softmax(score / temperature)` (DQL's run time), by the decision's own
    /// generator (seeded from the episode's seed and the decision's index, after its noise).
    Softmax { temperature: f32 },
}

/// What a rollout needs to know of the policy's interface.
#[derive(Debug, Clone)]
pub struct RolloutSpec {
    pub obs_keys: Vec<String>,
    /// Cameras the policy reads, in its encoder's order; empty for a low-dim policy.
    pub cameras: Vec<String>,
    pub obs_horizon: usize,
    pub action_horizon: usize,
    /// Index of the first executed action in the predicted sequence (Chi et al.: `H_o − 1`).
    pub action_offset: usize,
    /// `N`: candidates per decision; 1 means no critic.
    pub candidates: usize,
    /// How a decision picks among the scored candidates.
    pub choice: Choice,
    /// Recorded as the episodes' task (a simulated task's name, or a robot's own task).
    pub task: String,
    pub source: Source,
    /// Recorded as the episodes' producer (the checkpoint id).
    pub producer: String,
}

/// One environment slot of the engine.
struct Slot {
    env: Box<dyn Environment>,
    current: Option<Running>,
}

struct Running {
    index: usize,
    seed: u64,
    episode: Episode,
    /// The last `H_o` states, oldest first.
    history: VecDeque<Vec<f32>>,
    /// The images of `history`'s frames, one per camera of the spec; `None` for a frame that no
    /// decision reads (not rendered). Empty for a low-dim policy.
    frames: VecDeque<Option<Vec<Image>>>,
    observation: Observation,
    queue: VecDeque<Vec<f32>>,
    steps: usize,
    decisions: u64,
    /// Wall time of each decision that gave this episode a chunk (its batch's), ms.
    inference_ms: Vec<f64>,
    ended: bool,
    /// The environment's fault after the last step, if any.
    fault: Option<Fault>,
}

/// How many times one episode may be abandoned (a robot's watchdog) before the rollout fails.
pub const MAX_ABORTS: u32 = 3;

/// A rollout that could not finish: an environment failed, or an episode was abandoned
/// [`MAX_ABORTS`] times.
#[derive(Debug, thiserror::Error)]
#[error("{} of {total} episodes finished before the rollout stopped: {error}", finished.len())]
pub struct RolloutFailure {
    /// The episodes that had ended, in seed order.
    pub finished: Vec<Episode>,
    pub total: usize,
    #[source]
    pub error: Box<dyn std::error::Error + Send + Sync>,
}

/// The outcome of one decision, for analysis (the candidate-ranking figure).
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub episode: usize,
    pub step: usize,
    /// `[N, H_a, D_a]`.
    pub candidates: Vec<f32>,
    pub scores: Vec<f32>,
    pub chosen: usize,
}

/// Runs one episode per seed over the given environments (as many at once as there are
/// environments) and returns the episodes in seed order. `on_episode` is called as each episode
/// ends (for progress bars). If `record_first_decision` is set, the first decision of episode 0
/// is returned for the ranking figure.
///
/// An environment's [`Fault`] is looked at after every reset and step: an abandoned episode is
/// run again from its seed (at most [`MAX_ABORTS`] times), a failed environment stops the
/// rollout at once with the episodes that had ended.
pub fn run_episodes(
    envs: Vec<Box<dyn Environment>>,
    seeds: &[u64],
    policy: &dyn ChunkPolicy,
    scorer: Option<&dyn ChunkScorer>,
    spec: &RolloutSpec,
    on_episode: &(dyn Fn(&Episode) + Sync),
) -> Result<(Vec<Episode>, Option<Decision>), RolloutFailure> {
    let mut report = |episode: &Episode, _: Option<&Decision>| {
        on_episode(episode);
        Ok(())
    };
    run_remaining(envs, seeds, vec![None; seeds.len()], policy, scorer, spec, &mut report)
}

/// What [`run_remaining`] calls as each episode ends, with the first decision when the episode
/// is episode 0 (that decision's only record): keeping it (a stage's partial directory) may
/// fail, which stops the rollout.
pub type OnEpisode<'a> =
    dyn FnMut(&Episode, Option<&Decision>) -> Result<(), Box<dyn std::error::Error + Send + Sync>> + 'a;

/// [`run_episodes`] resuming an interrupted rollout: `done[i]` is episode `i` if an earlier
/// attempt finished it (kept as it ended), and only the others run. Episodes depend on their
/// seed only, so the result is the uninterrupted rollout's; the first decision is returned only
/// if episode 0 ran now. With nothing left to run, `envs` is not used (it may be empty).
pub fn run_remaining(
    envs: Vec<Box<dyn Environment>>,
    seeds: &[u64],
    done: Vec<Option<Episode>>,
    policy: &dyn ChunkPolicy,
    scorer: Option<&dyn ChunkScorer>,
    spec: &RolloutSpec,
    on_episode: &mut OnEpisode,
) -> Result<(Vec<Episode>, Option<Decision>), RolloutFailure> {
    assert_eq!(done.len(), seeds.len(), "one entry of `done` per seed");
    let mut pending: VecDeque<usize> = (0..seeds.len()).filter(|&i| done[i].is_none()).collect();
    let mut finished = done;
    if pending.is_empty() {
        return Ok((finished.into_iter().map(|e| e.expect("every seed ran")).collect(), None));
    }
    assert!(!envs.is_empty(), "run_episodes needs at least one environment");
    assert!(spec.candidates >= 1 && spec.action_horizon >= 1 && spec.obs_horizon >= 1);
    let candidates = if scorer.is_some() { spec.candidates } else { 1 };
    let mut slots: Vec<Slot> = envs.into_iter().map(|env| Slot { env, current: None }).collect();
    if slots.iter_mut().all(|s| s.env.realtime().is_some()) {
        return run_realtime(slots, seeds, pending, finished, policy, scorer, candidates, spec, on_episode);
    }
    let mut aborts = vec![0u32; seeds.len()];
    let mut first_decision = None;
    let fail = |finished: Vec<Option<Episode>>, error| RolloutFailure {
        finished: finished.into_iter().flatten().collect(),
        total: seeds.len(),
        error,
    };
    // An abandoned episode goes back to the queue, or fails the rollout after MAX_ABORTS.
    let requeue = |index: usize, reason: String, pending: &mut VecDeque<usize>, aborts: &mut [u32]| {
        aborts[index] += 1;
        tracing::warn!(episode = index, seed = seeds[index], reason, "episode abandoned");
        if aborts[index] >= MAX_ABORTS {
            return Err(format!(
                "episode {index} (seed {}) was abandoned {MAX_ABORTS} times, last: {reason}",
                seeds[index]
            ));
        }
        pending.push_front(index);
        Ok(())
    };
    loop {
        // Start episodes on idle slots.
        for slot in slots.iter_mut().filter(|s| s.current.is_none()) {
            let Some(index) = pending.pop_front() else { break };
            let observation = slot.env.reset(seeds[index]);
            match slot.env.take_fault() {
                None => slot.current = Some(start(slot.env.as_mut(), index, seeds[index], observation, spec)),
                Some(Fault::Failed(error)) => return Err(fail(finished, error)),
                Some(Fault::Aborted(reason)) => {
                    requeue(index, reason, &mut pending, &mut aborts).map_err(|e| fail(finished.clone(), e.into()))?
                }
            }
        }
        let live: Vec<usize> = (0..slots.len()).filter(|&i| slots[i].current.is_some()).collect();
        if live.is_empty() {
            if pending.is_empty() {
                break;
            }
            continue;
        }
        // One batched decision for every live slot whose chunk is used up.
        let needy: Vec<usize> =
            live.iter().copied().filter(|&i| slots[i].current.as_ref().unwrap().queue.is_empty()).collect();
        if !needy.is_empty() {
            let decisions = decide(&mut slots, &needy, policy, scorer, candidates, spec);
            if first_decision.is_none() {
                first_decision = decisions.into_iter().find(|d| d.episode == 0);
            }
        }
        // Step every live environment in parallel.
        slots.par_iter_mut().filter(|s| s.current.is_some()).for_each(|slot| {
            let run = slot.current.as_mut().unwrap();
            let action = run.queue.pop_front().expect("a chunk was just decided");
            run.episode.push(&run.observation, &action);
            let result = slot.env.step(&action);
            if let Some(fault) = slot.env.take_fault() {
                run.fault = Some(fault);
                run.ended = true;
                return;
            }
            run.steps += 1;
            if result.success {
                run.episode.outcome = Outcome::Success;
            }
            let done = result.done || result.success || run.steps >= slot.env.horizon();
            run.observation = result.observation;
            let state = run.observation.concat(&spec.obs_keys).expect("observation keys checked at start");
            run.history.pop_front();
            run.history.push_back(state);
            if !spec.cameras.is_empty() {
                // This frame is in the next decision's window iff fewer than H_o actions are left.
                let read = !done && run.queue.len() < spec.obs_horizon;
                let images = read.then(|| frame_images(slot.env.as_mut(), &run.observation, &spec.cameras));
                run.frames.pop_front();
                run.frames.push_back(images);
            }
            if done {
                run.ended = true;
                run.queue.clear();
            }
        });
        for slot in slots.iter_mut() {
            if !slot.current.as_ref().is_some_and(|r| r.ended) {
                continue;
            }
            let mut run = slot.current.take().unwrap();
            match run.fault.take() {
                None => {
                    if let Some(end) = slot.env.episode_end() {
                        let aborted = aborts[run.index];
                        record_robot_end(&mut run, end, aborted);
                    }
                    let decision = first_decision.as_ref().filter(|d: &&Decision| d.episode == run.index);
                    if let Err(error) = on_episode(&run.episode, decision) {
                        return Err(fail(finished, error));
                    }
                    finished[run.index] = Some(run.episode);
                }
                Some(Fault::Failed(error)) => return Err(fail(finished, error)),
                Some(Fault::Aborted(reason)) => requeue(run.index, reason, &mut pending, &mut aborts)
                    .map_err(|e| fail(finished.clone(), e.into()))?,
            }
        }
    }
    Ok((finished.into_iter().map(|e| e.expect("every seed ran")).collect(), first_decision))
}

/// What a worker of [`run_realtime`] reports.
enum Reported {
    Finished(Box<(Episode, Option<Decision>)>),
    Failed(Box<dyn std::error::Error + Send + Sync>),
}

/// [`run_remaining`] on environments that run their own control loop (robots in `async` mode):
/// one thread per environment runs its episodes one after another, each by
/// [`run_realtime_episode`]; an abandoned episode is run again on the same environment (at most
/// [`MAX_ABORTS`] times). Episodes are handed to `on_episode` on the calling thread, as they end.
#[allow(clippy::too_many_arguments, reason = "run_remaining's settings, passed on")]
fn run_realtime(
    slots: Vec<Slot>,
    seeds: &[u64],
    pending: VecDeque<usize>,
    mut finished: Vec<Option<Episode>>,
    policy: &dyn ChunkPolicy,
    scorer: Option<&dyn ChunkScorer>,
    candidates: usize,
    spec: &RolloutSpec,
    on_episode: &mut OnEpisode,
) -> Result<(Vec<Episode>, Option<Decision>), RolloutFailure> {
    let pending = std::sync::Mutex::new(pending);
    let stop = std::sync::atomic::AtomicBool::new(false);
    let (tx, rx) = std::sync::mpsc::channel::<Reported>();
    let mut first_decision = None;
    let mut error = None;
    std::thread::scope(|scope| {
        for mut slot in slots {
            let (pending, stop, tx) = (&pending, &stop, tx.clone());
            scope.spawn(move || {
                while !stop.load(std::sync::atomic::Ordering::SeqCst) {
                    let Some(index) = pending.lock().expect("lock").pop_front() else { return };
                    let mut aborted = 0;
                    let reported = loop {
                        match run_realtime_episode(&mut slot, index, seeds[index], policy, scorer, candidates, spec) {
                            Ok((mut run, decision)) => {
                                if let Some(end) = slot.env.episode_end() {
                                    record_robot_end(&mut run, end, aborted);
                                }
                                break Reported::Finished(Box::new((run.episode, decision)));
                            }
                            Err(Fault::Failed(error)) => break Reported::Failed(error),
                            Err(Fault::Aborted(reason)) => {
                                aborted += 1;
                                tracing::warn!(episode = index, seed = seeds[index], reason, "episode abandoned");
                                if aborted >= MAX_ABORTS {
                                    break Reported::Failed(
                                        format!(
                                            "episode {index} (seed {}) was abandoned {MAX_ABORTS} times, last: {reason}",
                                            seeds[index]
                                        )
                                        .into(),
                                    );
                                }
                            }
                        }
                    };
                    let failed = matches!(reported, Reported::Failed(_));
                    if tx.send(reported).is_err() || failed {
                        return;
                    }
                }
            });
        }
        drop(tx);
        for reported in rx {
            match reported {
                Reported::Finished(finished_episode) => {
                    let (episode, decision) = *finished_episode;
                    let index = episode.meta.episode_id as usize;
                    if index == 0 && decision.is_some() {
                        first_decision = decision;
                    }
                    if error.is_none()
                        && let Err(e) = on_episode(&episode, first_decision.as_ref().filter(|_| index == 0))
                    {
                        error = Some(e);
                        stop.store(true, std::sync::atomic::Ordering::SeqCst);
                    }
                    finished[index] = Some(episode);
                }
                Reported::Failed(e) => {
                    error.get_or_insert(e);
                    stop.store(true, std::sync::atomic::Ordering::SeqCst);
                }
            }
        }
    });
    if let Some(error) = error {
        return Err(RolloutFailure { finished: finished.into_iter().flatten().collect(), total: seeds.len(), error });
    }
    Ok((finished.into_iter().map(|e| e.expect("every seed ran")).collect(), first_decision))
}

/// One episode on an environment that runs its own control loop, with LeRobot's asynchronous
/// inference: a chunk is decided from the latest observation (the `N` candidates and the
/// critic's choice) and queued to start at that observation's step whenever at most
/// `queue_threshold · H_a` of the queued actions are left, while the robot goes on executing;
/// the steps it executed meanwhile (its queue's, or holds) are recorded as they come. Returns
/// the episode and its first decision.
fn run_realtime_episode(
    slot: &mut Slot,
    index: usize,
    seed: u64,
    policy: &dyn ChunkPolicy,
    scorer: Option<&dyn ChunkScorer>,
    candidates: usize,
    spec: &RolloutSpec,
) -> Result<(Running, Option<Decision>), Fault> {
    slot.current = None;
    let realtime = slot.env.realtime().expect("a real-time environment");
    let threshold = realtime.queue_threshold();
    let observation = realtime.start(seed)?;
    slot.current = Some(start(slot.env.as_mut(), index, seed, observation, spec));
    let horizon = slot.env.horizon();
    let (mut first_decision, mut chunks, mut queued_until, mut steps) = (None, 0u64, 0u64, 0u64);
    loop {
        let h_a = spec.action_horizon.min(policy.prediction_horizon()) as u64;
        if queued_until.saturating_sub(steps) as f64 <= threshold * h_a as f64 {
            let decision = decide(std::slice::from_mut(slot), &[0], policy, scorer, candidates, spec).pop();
            first_decision = first_decision.or(decision);
            let chunk: Vec<Vec<f32>> = slot.current.as_mut().expect("running").queue.drain(..).collect();
            queued_until = steps + chunk.len() as u64;
            slot.env.realtime().expect("real-time").queue_chunk(chunks, steps, &chunk)?;
            chunks += 1;
        }
        // Every step executed while the chunk was decided, waiting for one.
        let mut wait = true;
        while let Some(executed) = slot.env.realtime().expect("real-time").executed(wait)? {
            wait = false;
            let run = slot.current.as_mut().expect("running");
            run.episode.push(&run.observation, &executed.action);
            run.steps += 1;
            steps = executed.steps;
            if executed.success {
                run.episode.outcome = Outcome::Success;
            }
            run.observation = executed.observation;
            let state = run.observation.concat(&spec.obs_keys).expect("observation keys checked at start");
            run.history.pop_front();
            run.history.push_back(state);
            if !spec.cameras.is_empty() {
                // A decision may come at any step: every frame's images are kept (a robot sends
                // them with each observation).
                let images = frame_images(slot.env.as_mut(), &run.observation, &spec.cameras);
                run.frames.pop_front();
                run.frames.push_back(Some(images));
            }
            if executed.done || run.steps >= horizon {
                return Ok((slot.current.take().expect("running"), first_decision));
            }
        }
    }
}

/// Records a robot's account of the episode `run` that ended: its outcome (which overrides the
/// steps' success flags), who labelled it, the robot and the episode's timing.
fn record_robot_end(run: &mut Running, end: EnvironmentEnd, aborted_attempts: u32) {
    let period_ms = 1e3 / end.control_hz.max(1e-9);
    let jitter: Vec<f64> = end.control_periods_ms.iter().map(|p| (p - period_ms).abs()).collect();
    run.episode.outcome = end.outcome;
    run.episode.labelled_by = Some(end.labelled_by);
    run.episode.robot = Some(RobotEpisode {
        identity: end.identity,
        mode: end.mode.into(),
        reason: end.reason,
        aborted_attempts,
        inference_ms: Timing::of(&run.inference_ms),
        control_period_ms: Timing::of(&end.control_periods_ms),
        jitter_ms: Timing::of(&jitter),
        chunks_sent: end.chunks_sent,
        chunks_late: end.chunks_late,
        chunks_dropped: end.chunks_dropped,
        held_steps: end.held_steps,
    });
}

/// The images of `cameras` of the frame `observation` was made at: its own, where the
/// environment renders into every observation, else rendered now.
fn frame_images(env: &mut dyn Environment, observation: &Observation, cameras: &[String]) -> Vec<Image> {
    if cameras.iter().all(|c| observation.images.contains_key(c)) {
        return cameras.iter().map(|c| observation.images[c].clone()).collect();
    }
    let mut rendered = env.render();
    cameras
        .iter()
        .map(|c| {
            rendered.remove(c).unwrap_or_else(|| {
                panic!(
                    "the environment gives no image of camera `{c}` (its observation has {:?})",
                    observation.images.keys().collect::<Vec<_>>()
                )
            })
        })
        .collect()
}

fn start(env: &mut dyn Environment, index: usize, seed: u64, observation: Observation, spec: &RolloutSpec) -> Running {
    let state = observation.concat(&spec.obs_keys).unwrap_or_else(|| {
        panic!(
            "the environment's observation lacks one of {:?} (it has {:?})",
            spec.obs_keys,
            observation.low_dim.keys().collect::<Vec<_>>()
        )
    });
    let meta = EpisodeMeta {
        task: spec.task.clone(),
        source: spec.source,
        seed,
        episode_id: index as u64,
        control_hz: env.control_hz(),
        schema_version: EPISODE_SCHEMA_VERSION,
        producer: spec.producer.clone(),
    };
    let episode = Episode::new(meta, env.action_dim(), &observation);
    // The first decision reads the first frame `H_o` times (as training windows repeat it).
    let frames = match spec.cameras.is_empty() {
        true => VecDeque::new(),
        false => std::iter::repeat_n(Some(frame_images(env, &observation, &spec.cameras)), spec.obs_horizon).collect(),
    };
    Running {
        index,
        seed,
        episode,
        history: std::iter::repeat_n(state, spec.obs_horizon).collect(),
        frames,
        observation,
        queue: VecDeque::new(),
        steps: 0,
        decisions: 0,
        inference_ms: Vec::new(),
        ended: false,
        fault: None,
    }
}

fn decide(
    slots: &mut [Slot],
    needy: &[usize],
    policy: &dyn ChunkPolicy,
    scorer: Option<&dyn ChunkScorer>,
    candidates: usize,
    spec: &RolloutSpec,
) -> Vec<Decision> {
    let horizon = policy.prediction_horizon();
    let action_dim = slots[needy[0]].env.action_dim();
    let batch = needy.len();
    let mut obs = Vec::new();
    let mut images: Vec<CameraFrames> = spec
        .cameras
        .iter()
        .map(|camera| CameraFrames { camera: camera.clone(), height: 0, width: 0, pixels: Vec::new() })
        .collect();
    let mut noise = Vec::with_capacity(batch * candidates * horizon * action_dim);
    // A uniform draw per decision for a sampled choice, from the decision's own generator.
    let mut draws = Vec::with_capacity(batch);
    for &i in needy {
        let run = slots[i].current.as_mut().unwrap();
        for state in &run.history {
            obs.extend_from_slice(state);
        }
        for frame in &run.frames {
            let frame = frame.as_ref().expect("every frame a decision reads was rendered");
            for (out, image) in images.iter_mut().zip(frame) {
                let size = (image.height as usize, image.width as usize);
                if out.pixels.is_empty() {
                    (out.height, out.width) = size;
                }
                assert_eq!(size, (out.height, out.width), "camera `{}` changed its image size", out.camera);
                push_channel_first(image, &mut out.pixels);
            }
        }
        // The noise of a decision depends on the episode's seed and the decision's index only.
        let mut rng = ChaCha8Rng::seed_from_u64(run.seed ^ 0x9e37_79b9_7f4a_7c15u64.wrapping_mul(run.decisions + 1));
        run.decisions += 1;
        noise.extend((0..candidates * horizon * action_dim).map(|_| rng.sample::<f32, _>(StandardNormal)));
        draws.push(rng.random::<f32>());
    }
    let obs = ObsWindows { states: obs, images };
    let started = std::time::Instant::now();
    let proposed = policy.propose(&obs, batch, candidates, &noise);
    assert_eq!(proposed.len(), batch * candidates * horizon * action_dim, "policy output shape");
    // Keep the executed part of each chunk: [B·N, H_a, D_a].
    let offset = spec.action_offset.min(horizon - 1);
    let h_a = spec.action_horizon.min(horizon - offset);
    let executed: Vec<f32> = proposed
        .chunks_exact(horizon * action_dim)
        .flat_map(|c| c[offset * action_dim..(offset + h_a) * action_dim].iter().copied())
        .collect();
    let scores = match scorer {
        Some(s) if candidates > 1 => s.score(&obs, batch, candidates, &executed),
        _ => vec![0.0; batch * candidates],
    };
    // The batch's latency is each of its episodes' (they waited for all of it).
    let inference_ms = started.elapsed().as_secs_f64() * 1e3;
    let chunk_len = h_a * action_dim;
    let mut decisions = Vec::with_capacity(batch);
    for (b, &i) in needy.iter().enumerate() {
        let own = &scores[b * candidates..(b + 1) * candidates];
        let chosen = match spec.choice {
            Choice::Best => best_candidate(own),
            Choice::Softmax { temperature } => softmax_candidate(own, temperature, draws[b]),
        };
        let run = slots[i].current.as_mut().unwrap();
        run.inference_ms.push(inference_ms);
        let start = (b * candidates + chosen) * chunk_len;
        for action in executed[start..start + chunk_len].chunks_exact(action_dim) {
            run.queue.push_back(action.iter().map(|a| a.clamp(-1.0, 1.0)).collect());
        }
        decisions.push(Decision {
            episode: run.index,
            step: run.steps,
            candidates: executed[b * candidates * chunk_len..(b + 1) * candidates * chunk_len].to_vec(),
            scores: own.to_vec(),
            chosen,
        });
    }
    decisions
}

/// The candidate an environment executes: the index of its highest score (the critic's
/// `min_j Q_j`), the first one on ties. Without a critic, or with `N = 1`, every score is 0 and
/// the first candidate is executed.
fn best_candidate(scores: &[f32]) -> usize {
    scores.iter().enumerate().fold(0, |best, (k, &s)| if s > scores[best] { k } else { best })
}

/// The candidate whose cumulative probability under `softmax(scores / temperature)` first
/// exceeds `u ∈ [0, 1)` (inverse-CDF sampling, in candidate order; the last one if rounding
/// leaves `u` above every sum).
fn softmax_candidate(scores: &[f32], temperature: f32, u: f32) -> usize {
    let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let weights: Vec<f64> = scores.iter().map(|&s| (((s - max) / temperature) as f64).exp()).collect();
    let total: f64 = weights.iter().sum();
    let mut acc = 0.0;
    for (k, w) in weights.iter().enumerate() {
        acc += w;
        if u as f64 * total < acc {
            return k;
        }
    }
    scores.len() - 1
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::StepResult;

    /// A point on a line starting at a seed-dependent position; success when it reaches 1.0.
    struct Line {
        x: f32,
        steps: usize,
    }

    impl Line {
        fn obs(&self) -> Observation {
            let mut o = Observation::default();
            o.low_dim.insert("x".into(), vec![self.x]);
            o
        }
    }

    impl Environment for Line {
        fn action_dim(&self) -> usize {
            1
        }
        fn horizon(&self) -> usize {
            30
        }
        fn control_hz(&self) -> f64 {
            20.0
        }
        fn reset(&mut self, seed: u64) -> Observation {
            self.x = -((seed % 5) as f32) * 0.2;
            self.steps = 0;
            self.obs()
        }
        fn step(&mut self, action: &[f32]) -> StepResult {
            self.x += 0.1 * action[0];
            self.steps += 1;
            let success = self.x >= 0.999;
            StepResult { observation: self.obs(), success, done: success || self.steps >= 30 }
        }
    }

    /// Proposes a constant chunk whose value is the noise's sign: half the candidates push right.
    struct SignPolicy;
    impl ChunkPolicy for SignPolicy {
        fn prediction_horizon(&self) -> usize {
            4
        }
        fn propose(&self, obs: &ObsWindows, batch: usize, candidates: usize, noise: &[f32]) -> Vec<f32> {
            assert_eq!(obs.states.len(), batch * 2);
            assert!(obs.images.is_empty());
            noise.chunks(4).flat_map(|c| std::iter::repeat_n(c[0].signum(), 4)).take(batch * candidates * 4).collect()
        }
    }

    /// Scores a chunk by its first action: prefers moving right.
    struct RightScorer;
    impl ChunkScorer for RightScorer {
        fn score(&self, _obs: &ObsWindows, batch: usize, candidates: usize, chunks: &[f32]) -> Vec<f32> {
            assert_eq!(chunks.len(), batch * candidates * 2);
            chunks.chunks(2).map(|c| c[0]).collect()
        }
    }

    fn spec(candidates: usize) -> RolloutSpec {
        RolloutSpec {
            obs_keys: vec!["x".into()],
            cameras: Vec::new(),
            obs_horizon: 2,
            action_horizon: 2,
            action_offset: 1,
            candidates,
            choice: Choice::Best,
            task: "lift".into(),
            source: Source::Rollout,
            producer: "test".into(),
        }
    }

    fn envs(n: usize) -> Vec<Box<dyn Environment>> {
        (0..n).map(|_| Box::new(Line { x: 0.0, steps: 0 }) as Box<dyn Environment>).collect()
    }

    #[test]
    fn episodes_depend_on_their_seed_only() {
        let seeds: Vec<u64> = (100..110).collect();
        let (one, _) = run_episodes(envs(1), &seeds, &SignPolicy, None, &spec(1), &|_| {}).unwrap();
        let (four, _) = run_episodes(envs(4), &seeds, &SignPolicy, None, &spec(1), &|_| {}).unwrap();
        assert_eq!(one, four);
        assert_eq!(one.len(), 10);
        assert!(one.iter().zip(&seeds).all(|(e, &s)| e.meta.seed == s));
        assert!(one.iter().all(|e| e.len() <= 30 && e.meta.source == Source::Rollout));
    }

    #[test]
    fn critic_selection_picks_the_best_candidate() {
        let seeds: Vec<u64> = (0..8).collect();
        let (random, _) = run_episodes(envs(3), &seeds, &SignPolicy, None, &spec(1), &|_| {}).unwrap();
        let (picked, decision) =
            run_episodes(envs(3), &seeds, &SignPolicy, Some(&RightScorer), &spec(8), &|_| {}).unwrap();
        let rate = |eps: &[Episode]| eps.iter().filter(|e| e.outcome == Outcome::Success).count();
        // With 8 candidates at least one pushes right almost surely: every episode succeeds.
        assert_eq!(rate(&picked), 8);
        assert!(rate(&random) < 8, "a random sign policy should fail sometimes");
        let d = decision.unwrap();
        assert_eq!((d.episode, d.step, d.scores.len()), (0, 0, 8));
        assert_eq!(d.scores[d.chosen], d.scores.iter().cloned().fold(f32::MIN, f32::max));
        // Every executed action of the selected run moved right.
        assert!(picked.iter().all(|e| e.actions.iter().all(|&a| a == 1.0)));
    }

    #[test]
    fn best_candidate_is_the_highest_score_and_ties_keep_the_first() {
        assert_eq!(best_candidate(&[0.1, 0.5, 0.2]), 1);
        assert_eq!(best_candidate(&[3.0, -1.0, 2.0]), 0);
        assert_eq!(best_candidate(&[-2.0, -1.0, -3.0]), 1);
        assert_eq!(best_candidate(&[1.0, 1.0]), 0, "ties keep the first");
        assert_eq!(best_candidate(&[0.5, 2.0, 2.0]), 1, "ties keep the first");
        assert_eq!(best_candidate(&[0.7]), 0);
    }

    #[test]
    fn softmax_choice_follows_the_scores_and_the_draw() {
        // softmax([0, ln 3]) = [1/4, 3/4]: draws below 1/4 take the first.
        let scores = [0.0, 3f32.ln()];
        assert_eq!(softmax_candidate(&scores, 1.0, 0.2), 0);
        assert_eq!(softmax_candidate(&scores, 1.0, 0.3), 1);
        assert_eq!(softmax_candidate(&scores, 1.0, 0.999), 1);
        // A low temperature is the argmax, a high one near uniform.
        assert_eq!(softmax_candidate(&[0.1, 0.5, 0.2], 1e-3, 0.01), 1);
        assert_eq!(softmax_candidate(&[0.1, 0.5, 0.2], 1e3, 0.01), 0);
        let counts = (0..3000).fold([0usize; 3], |mut c, i| {
            c[softmax_candidate(&[1.0, 2.0, 0.0], 1.0, (i as f32 + 0.5) / 3000.0)] += 1;
            c
        });
        let e = [1f64.exp(), 2f64.exp(), 1.0];
        let z: f64 = e.iter().sum();
        for k in 0..3 {
            assert!((counts[k] as f64 / 3000.0 - e[k] / z).abs() < 0.01, "{counts:?}");
        }
    }

    #[test]
    fn a_sampled_choice_depends_on_the_episode_seed_only() {
        let seeds: Vec<u64> = (0..10).collect();
        let mut soft = spec(8);
        soft.choice = Choice::Softmax { temperature: 0.5 };
        let (one, d1) = run_episodes(envs(1), &seeds, &SignPolicy, Some(&RightScorer), &soft, &|_| {}).unwrap();
        let (four, d4) = run_episodes(envs(4), &seeds, &SignPolicy, Some(&RightScorer), &soft, &|_| {}).unwrap();
        assert_eq!(one, four);
        assert_eq!(d1, d4);
        // Sampled, not the argmax: some decision executes a chunk that moves left.
        let (best, _) = run_episodes(envs(4), &seeds, &SignPolicy, Some(&RightScorer), &spec(8), &|_| {}).unwrap();
        assert!(best.iter().all(|e| e.actions.iter().all(|&a| a == 1.0)));
        assert!(one.iter().any(|e| e.actions.contains(&-1.0)), "a softmax at temperature 0.5 sometimes goes left");
    }

    /// A critic that must not be asked.
    struct UnusedScorer;
    impl ChunkScorer for UnusedScorer {
        fn score(&self, _obs: &ObsWindows, _batch: usize, _candidates: usize, _chunks: &[f32]) -> Vec<f32> {
            panic!("N = 1 must not call the critic")
        }
    }

    #[test]
    fn one_candidate_skips_the_critic() {
        let seeds: Vec<u64> = (0..4).collect();
        let (without, _) = run_episodes(envs(2), &seeds, &SignPolicy, None, &spec(1), &|_| {}).unwrap();
        let (with, decision) =
            run_episodes(envs(2), &seeds, &SignPolicy, Some(&UnusedScorer), &spec(1), &|_| {}).unwrap();
        assert_eq!(with, without);
        let d = decision.unwrap();
        assert_eq!((d.chosen, d.scores.len(), d.candidates.len()), (0, 1, 2));
    }

    #[test]
    fn each_environment_executes_its_own_best_candidate() {
        // Scores prefer candidate b mod N for the environment in batch row b: rows choose
        // differently, so a mix-up of environment-major rows would execute another's chunk.
        struct RowScorer;
        impl ChunkScorer for RowScorer {
            fn score(&self, _obs: &ObsWindows, batch: usize, candidates: usize, _chunks: &[f32]) -> Vec<f32> {
                (0..batch * candidates)
                    .map(|r| if r % candidates == (r / candidates) % candidates { 1.0 } else { 0.0 })
                    .collect()
            }
        }
        let mut slots: Vec<Slot> = envs(3).into_iter().map(|env| Slot { env, current: None }).collect();
        for (i, slot) in slots.iter_mut().enumerate() {
            let observation = slot.env.reset(10 + i as u64);
            slot.current = Some(start(slot.env.as_mut(), i, 10 + i as u64, observation, &spec(4)));
        }
        let decisions = decide(&mut slots, &[0, 1, 2], &SignPolicy, Some(&RowScorer), 4, &spec(4));
        assert_eq!(decisions.iter().map(|d| d.chosen).collect::<Vec<_>>(), vec![0, 1, 2]);
        for (d, slot) in decisions.iter().zip(&slots) {
            // The queued actions are the chosen candidate's executed chunk ([N, H_a, D_a] = [4, 2, 1]).
            let queued: Vec<f32> = slot.current.as_ref().unwrap().queue.iter().flatten().copied().collect();
            assert_eq!(queued, d.candidates[d.chosen * 2..d.chosen * 2 + 2].to_vec());
            assert_eq!(d.scores[d.chosen], 1.0);
        }
    }

    #[test]
    fn recorded_episode_pairs_observations_with_actions() {
        let (eps, _) = run_episodes(envs(2), &[3], &SignPolicy, Some(&RightScorer), &spec(4), &|_| {}).unwrap();
        let ep = &eps[0];
        // Start at −0.6, +0.1 a step: 16 steps to reach 1.0.
        assert_eq!(ep.len(), 16);
        assert_eq!(ep.outcome, Outcome::Success);
        assert!((ep.obs("x", 0).unwrap()[0] + 0.6).abs() < 1e-6);
        assert!((ep.obs("x", 15).unwrap()[0] - 0.9).abs() < 1e-5);
    }

    /// A `Line` with camera `cam`, whose 1×1 image encodes the position (`10 x + 100`): rendered
    /// into every observation, or only when asked (counting the renders).
    struct Filmed {
        line: Line,
        every_step: bool,
        renders: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    }

    impl Filmed {
        fn image(&self) -> Image {
            Image { width: 1, height: 1, rgb: vec![(10.0 * self.line.x + 100.0).round() as u8, 1, 2] }
        }
        fn filmed(&self, mut obs: Observation) -> Observation {
            if self.every_step {
                obs.images.insert("cam".into(), self.image());
            }
            obs
        }
    }

    impl Environment for Filmed {
        fn action_dim(&self) -> usize {
            1
        }
        fn horizon(&self) -> usize {
            30
        }
        fn control_hz(&self) -> f64 {
            20.0
        }
        fn reset(&mut self, seed: u64) -> Observation {
            let obs = self.line.reset(seed);
            self.filmed(obs)
        }
        fn step(&mut self, action: &[f32]) -> StepResult {
            let mut result = self.line.step(action);
            result.observation = self.filmed(result.observation);
            result
        }
        fn render(&mut self) -> std::collections::BTreeMap<String, Image> {
            self.renders.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            [("cam".to_string(), self.image())].into()
        }
    }

    /// [`SignPolicy`] that checks each window's images against its states, frame by frame.
    struct WatchingPolicy;
    impl ChunkPolicy for WatchingPolicy {
        fn prediction_horizon(&self) -> usize {
            4
        }
        fn propose(&self, obs: &ObsWindows, batch: usize, candidates: usize, noise: &[f32]) -> Vec<f32> {
            assert_eq!(obs.images.len(), 1);
            let cam = &obs.images[0];
            assert_eq!((cam.camera.as_str(), cam.height, cam.width, cam.pixels.len()), ("cam", 1, 1, batch * 2 * 3));
            for (state, pixel) in obs.states.iter().zip(cam.pixels.chunks(3)) {
                assert_eq!(pixel, [(10.0 * state + 100.0).round() as u8, 1, 2], "the image of the state's frame");
            }
            SignPolicy.propose(&ObsWindows { states: obs.states.clone(), images: Vec::new() }, batch, candidates, noise)
        }
    }

    #[test]
    fn a_policy_that_reads_a_camera_gets_the_images_of_its_window_rendered_only_when_read() {
        use std::sync::Arc;
        use std::sync::atomic::{AtomicUsize, Ordering};
        // H_o = 2 and H_a = 3: of each chunk's three steps, the first one's frame is never read.
        let mut filmed = spec(1);
        (filmed.cameras, filmed.action_horizon) = (vec!["cam".into()], 3);
        let mut plain = spec(1);
        plain.action_horizon = 3;
        let seeds: Vec<u64> = (0..6).collect();
        let renders = Arc::new(AtomicUsize::new(0));
        let envs = |every_step: bool| -> Vec<Box<dyn Environment>> {
            (0..3)
                .map(|_| {
                    let line = Line { x: 0.0, steps: 0 };
                    Box::new(Filmed { line, every_step, renders: renders.clone() }) as Box<dyn Environment>
                })
                .collect()
        };
        let (expected, _) = run_episodes(self::envs(3), &seeds, &SignPolicy, None, &plain, &|_| {}).unwrap();
        let (on_demand, _) = run_episodes(envs(false), &seeds, &WatchingPolicy, None, &filmed, &|_| {}).unwrap();
        let rendered = renders.swap(0, Ordering::SeqCst);
        let (recorded, _) = run_episodes(envs(true), &seeds, &WatchingPolicy, None, &filmed, &|_| {}).unwrap();
        // The same actions whichever way the images come (the policy ignores them beyond checking).
        let actions = |eps: &[Episode]| eps.iter().map(|e| e.actions.clone()).collect::<Vec<_>>();
        assert_eq!(actions(&on_demand), actions(&expected));
        assert_eq!(actions(&recorded), actions(&expected));
        assert_eq!(renders.load(Ordering::SeqCst), 0, "observations that carry images are not rendered again");
        assert!(on_demand.iter().all(|e| e.images.is_empty()), "on-demand frames are not recorded");
        assert!(recorded.iter().all(|e| e.images["cam"].len() == e.len()), "recorded frames: every step");
        // Rendered: each episode's first frame, then 2 of every 3 steps (the last step's frame
        // ends the episode and is not read).
        let steps: usize = on_demand.iter().map(Episode::len).sum();
        assert!(rendered < steps, "{rendered} renders for {steps} steps");
        let decisions: usize = on_demand.iter().map(|e| e.len().div_ceil(3)).sum();
        assert!(rendered <= seeds.len() + 2 * decisions, "{rendered} renders for {decisions} decisions");
        assert!(rendered >= decisions, "every decision reads rendered frames");
    }

    /// A `Line` that abandons its episode at step 3 the first `aborts` times, and fails for
    /// good at the first step of seed `fail_seed`.
    struct Faulty {
        line: Line,
        seed: u64,
        aborts: usize,
        fail_seed: Option<u64>,
        fault: Option<Fault>,
    }

    impl Environment for Faulty {
        fn action_dim(&self) -> usize {
            1
        }
        fn horizon(&self) -> usize {
            30
        }
        fn control_hz(&self) -> f64 {
            20.0
        }
        fn reset(&mut self, seed: u64) -> Observation {
            self.seed = seed;
            self.line.reset(seed)
        }
        fn step(&mut self, action: &[f32]) -> StepResult {
            let result = self.line.step(action);
            if Some(self.seed) == self.fail_seed {
                self.fault = Some(Fault::Failed("the robot is gone".into()));
            } else if self.line.steps == 3 && self.aborts > 0 {
                self.aborts -= 1;
                self.fault = Some(Fault::Aborted("watchdog".into()));
            }
            result
        }
        fn take_fault(&mut self) -> Option<Fault> {
            self.fault.take()
        }
    }

    fn faulty(aborts: usize, fail_seed: Option<u64>) -> Vec<Box<dyn Environment>> {
        vec![Box::new(Faulty { line: Line { x: 0.0, steps: 0 }, seed: 0, aborts, fail_seed, fault: None })]
    }

    #[test]
    fn an_abandoned_episode_is_run_again_and_a_failure_stops_the_rollout() {
        let seeds: Vec<u64> = (0..4).collect();
        let (clean, _) = run_episodes(envs(1), &seeds, &SignPolicy, None, &spec(1), &|_| {}).unwrap();
        // Two abandoned attempts: the episodes are the same as without them.
        let (retried, _) = run_episodes(faulty(2, None), &seeds, &SignPolicy, None, &spec(1), &|_| {}).unwrap();
        assert_eq!(retried, clean);
        // Abandoned MAX_ABORTS times: the rollout fails, naming the episode.
        let err =
            run_episodes(faulty(MAX_ABORTS as usize, None), &seeds, &SignPolicy, None, &spec(1), &|_| {}).unwrap_err();
        assert!(err.to_string().contains("episode 0 (seed 0) was abandoned 3 times, last: watchdog"), "{err}");
        // A failure stops at once, with the episodes that had ended.
        let err = run_episodes(faulty(0, Some(2)), &seeds, &SignPolicy, None, &spec(1), &|_| {}).unwrap_err();
        assert_eq!(err.finished, clean[..2].to_vec());
        assert_eq!(err.to_string(), "2 of 4 episodes finished before the rollout stopped: the robot is gone");
    }

    #[test]
    fn a_rollout_resumed_from_its_kept_episodes_equals_an_uninterrupted_one() {
        let seeds: Vec<u64> = (0..4).collect();
        let (clean, _) = run_episodes(envs(1), &seeds, &SignPolicy, None, &spec(1), &|_| {}).unwrap();
        // The first attempt fails at seed 2, having kept the episodes before it as they ended.
        let mut kept: Vec<Option<Episode>> = vec![None; seeds.len()];
        {
            let mut keep = |e: &Episode, _: Option<&Decision>| {
                kept[e.meta.episode_id as usize] = Some(e.clone());
                Ok(())
            };
            let failed =
                run_remaining(faulty(0, Some(2)), &seeds, vec![None; 4], &SignPolicy, None, &spec(1), &mut keep);
            assert_eq!(failed.unwrap_err().finished.len(), 2);
        }
        assert_eq!(kept.iter().flatten().count(), 2);
        // The rerun runs only the episodes left, and ends where the uninterrupted run did.
        let mut ran = Vec::new();
        let mut record = |e: &Episode, _: Option<&Decision>| {
            ran.push(e.meta.episode_id);
            Ok(())
        };
        let (resumed, decision) =
            run_remaining(envs(1), &seeds, kept, &SignPolicy, None, &spec(1), &mut record).unwrap();
        assert_eq!(resumed, clean);
        assert_eq!(ran, [2, 3]);
        assert!(decision.is_none(), "episode 0 was decided by the first attempt");
        // Nothing left: no environment is needed.
        let all = clean.iter().cloned().map(Some).collect();
        let (again, _) =
            run_remaining(Vec::new(), &seeds, all, &SignPolicy, None, &spec(1), &mut |_, _| Ok(())).unwrap();
        assert_eq!(again, clean);
        // A keeper that cannot keep stops the rollout.
        let err = run_remaining(envs(1), &seeds, vec![None; 4], &SignPolicy, None, &spec(1), &mut |_, _| {
            Err("disk full".into())
        })
        .unwrap_err();
        assert!(err.to_string().ends_with("disk full"), "{err}");
    }
}
