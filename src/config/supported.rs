//! What this build can run. A configuration can be meaningful (`config::validate` accepts it) and
//! still ask for something that is not built: a task with no simulated scene, camera
//! observations in a build without the `render` feature, a camera or an observation key the
//! task lacks, an arm of the task that no observation key
//! covers, a `data.source` dataset this build cannot read or that does not fit the run (every
//! robot mode is built, and every post-training method is built: `methods::of` is an exhaustive
//! match). Each is refused here, by name, so that `pacl check` (and `pacl run`, which loads the
//! same way) never accepts a run that would fail at one of its stages for a reason known before it starts.
//! `docs/methods.md` ("What check refuses") lists the refusals and why.
//!
//! Each fact is an exhaustive `match`, so that a new enum value forces a decision here; the parts
//! of the crate that would fail agree with these lists (`sim::TaskId::try_from` is tested against
//! [`simulated`]).

use super::experiment::Experiment;
use super::sections::{Backend, Task};
use super::validate::Problem;

/// Whether `task` has a simulated scene in this build (`sim::TaskId::try_from` succeeds exactly
/// for these). A robot's own task never has.
pub fn simulated(task: &Task) -> bool {
    match task {
        Task::Lift | Task::Can | Task::Square | Task::Transport | Task::ToolHang => true,
        Task::Robot(_) => false,
    }
}

/// Whether pacl has a scripted operator for `task` in this build, the source of `D_h` when no
/// `data.source` is set (`sim::TaskId::has_operator` agrees): every simulated task has one, so
/// no simulated task needs a dataset.
pub fn operated(task: &Task) -> bool {
    match task {
        Task::Lift | Task::Can | Task::Square | Task::Transport | Task::ToolHang => true,
        Task::Robot(_) => false,
    }
}

/// The experiment-file names of every value of the enum field `field` that passes `keep`,
/// comma-separated, in the schema's order (read off the schema, so no value is forgotten).
fn names<T: serde::de::DeserializeOwned>(field: &str, keep: impl Fn(T) -> bool) -> String {
    let allowed = &super::fields::get(field).expect("an enum field of the schema").allowed;
    allowed
        .iter()
        .filter(|name| {
            keep(serde_json::from_value(serde_json::Value::String(name.to_string())).expect("an allowed value"))
        })
        .map(String::as_str)
        .collect::<Vec<_>>()
        .join(", ")
}

/// Everything `exp` asks for that this build cannot run, each blamed on the field that asks.
pub fn check(exp: &Experiment) -> Vec<Problem> {
    let mut out = Vec::new();
    // A robot serves whatever task it is set up for (its capabilities name it; the client
    // refuses a robot set up for another); the simulator only its own.
    if exp.backend == Backend::Sim && !simulated(&exp.task) {
        let simulated_tasks: Vec<Task> = Task::ROBOMIMIC.into_iter().filter(simulated).collect();
        let simulated_names: Vec<&str> = simulated_tasks.iter().map(Task::name).collect();
        let note = match &exp.task {
            Task::Robot(name) => match super::diagnostic::closest(name, simulated_names.iter().copied()) {
                Some(best) => {
                    format!("did you mean `{best}`? (a task of your own runs with `backend = \"robot\"`)")
                }
                None => "a task of your own runs with `backend = \"robot\"` against a robot set up for it".into(),
            },
            _ => format!("not built yet: {}", names("task", |t: Task| !simulated(&t))),
        };
        out.push(Problem {
            path: "task",
            message: format!(
                "task `{}` is not simulated in this build (simulated: {})",
                exp.task,
                simulated_names.join(", ")
            ),
            note: Some(note),
        });
    }
    if exp.backend == Backend::Robosuite {
        out.extend(robosuite_problems(exp));
    }
    if !exp.policy.cameras.is_empty() && !crate::sim::RENDER_BUILT && exp.backend != Backend::Robosuite {
        out.push(Problem {
            path: "policy.cameras",
            message: format!(
                "camera observations need pacl built with `--features {}` (`cameras = {:?}`)",
                crate::sim::RENDER_FEATURE,
                exp.policy.cameras
            ),
            note: Some(format!(
                "cargo build --features {} (MuJoCo's offscreen rendering over EGL: Debian's libegl1 and \
                 libegl-mesa0 for software rendering; docs/sim.md), or `cameras = []`",
                crate::sim::RENDER_FEATURE
            )),
        });
    }
    // The observation keys the simulated task has (a typo would fail the pretrain stage); the
    // robosuite bridge serves the same keys (robosuite's names).
    if matches!(exp.backend, Backend::Sim | Backend::Robosuite)
        && let Ok(task) = crate::sim::TaskId::try_from(exp.task.clone())
    {
        let known = task.low_dim_keys();
        for key in exp.policy.obs_keys().iter().filter(|k| !known.contains(k)) {
            out.push(Problem {
                path: "policy.obs_keys",
                message: format!("task `{}` has no observation `{key}`", task.name()),
                note: Some(format!("its observations: {}", known.join(", "))),
            });
        }
        // The policy acts for every arm of the task: one it does not observe (a two-arm task
        // with a one-arm `obs_keys` written) would train blind to half its action.
        for arm in known.iter().filter_map(|k| k.strip_suffix("eef_pos")) {
            if !exp.policy.obs_keys().iter().any(|k| k.starts_with(arm)) {
                let keys: Vec<&str> = known.iter().filter(|k| k.starts_with(arm)).map(String::as_str).collect();
                out.push(Problem {
                    path: "policy.obs_keys",
                    message: format!(
                        "task `{}` has arm `{}` but `obs_keys` observes none of its keys",
                        task.name(),
                        arm.trim_end_matches('_')
                    ),
                    note: Some(format!("the policy acts for every arm; add {}", keys.join(", "))),
                });
            }
        }
        // A camera the task does not have (robomimic's cameras of the task), in any build.
        for camera in exp.policy.cameras.iter().filter(|c| !task.cameras().contains(&c.as_str())) {
            out.push(Problem {
                path: "policy.cameras",
                message: format!("task `{}` has no camera `{camera}`", task.name()),
                note: Some(format!("its cameras: {}", task.cameras().join(", "))),
            });
        }
    }
    let source = source_problems(exp);
    if source.is_empty() {
        out.extend(start_problems(exp));
    }
    out.extend(source);
    out
}

/// `eval.starts = "dataset"`: `data.source`'s demos must record robosuite starts, at least one
/// per evaluation episode (the file itself is `source_problems`' to judge first).
fn start_problems(exp: &Experiment) -> Vec<Problem> {
    use crate::formats::{self, DatasetSource};
    let source = exp.data.source.as_deref().unwrap_or_default();
    let dataset = DatasetSource::parse(source);
    if exp.eval.starts != super::sections::EvalStarts::Dataset
        || !matches!(dataset, DatasetSource::Robomimic { .. })
        || !formats::HDF5_BUILT
    {
        return vec![];
    }
    let problem = |message: String| Problem { path: "eval.starts", message, note: None };
    match formats::recorded_starts(&dataset) {
        Err(e) => vec![problem(format!("the recorded starts of `data.source`: {e}"))],
        Ok(starts) if starts.len() < exp.eval.episodes.get() as usize => vec![problem(format!(
            "`{source}` records {} starts, `eval.episodes` asks for {}",
            starts.len(),
            exp.eval.episodes
        ))],
        Ok(_) => vec![],
    }
}

/// What `backend = "robosuite"` cannot run: a task robosuite's bridge does not serve, camera
/// observations (the bridge renders only with an offscreen GL, untested), and a
/// `robosuite.python` without the bridge (`robot::robosuite::probe` imports it once).
fn robosuite_problems(exp: &Experiment) -> Vec<Problem> {
    let mut out = Vec::new();
    let served =
        names("task", |t: Task| matches!(t, Task::Lift | Task::Can | Task::Square | Task::Transport | Task::ToolHang));
    if let Task::Robot(name) = &exp.task {
        out.push(Problem {
            path: "task",
            message: format!("the robosuite backend serves robomimic's tasks ({served}), not `{name}`"),
            note: Some("a task of your own runs with `backend = \"robot\"`".into()),
        });
    }
    if !exp.policy.cameras.is_empty() {
        out.push(Problem {
            path: "policy.cameras",
            message: format!(
                "camera observations are not served by `backend = \"robosuite\"` in this build (`cameras = {:?}`)",
                exp.policy.cameras
            ),
            note: Some(
                "the bridge renders only through an offscreen GL (MUJOCO_GL=egl or osmesa), untested here; \
                 a low-dim policy (`cameras = []`) runs, or image policies on `backend = \"sim\"`"
                    .into(),
            ),
        });
    }
    let python = exp.robosuite.as_ref().map_or(super::sections::DEFAULT_ROBOSUITE_PYTHON, |r| r.python.as_str());
    if let Err(message) = crate::robot::robosuite::probe(python) {
        out.push(Problem {
            path: "robosuite.python",
            message,
            note: Some(format!(
                "make the bridge's virtual environment with `bridges/robosuite/setup.sh` (robosuite 1.5.2 from \
                 PyPI; it makes {}), or point robosuite.python at a Python that has it",
                super::sections::DEFAULT_ROBOSUITE_PYTHON
            )),
        });
    }
    out
}

/// What is wrong with the dataset `data.source` names, read from the dataset itself: a format
/// this build cannot read, a file that cannot be opened, another task, observation keys it lacks,
/// fewer episodes than `data.human` asks for (`docs/formats.md`).
fn source_problems(exp: &Experiment) -> Vec<Problem> {
    use crate::formats::{self, DatasetSource};
    let Some(source) = exp.data.source.as_deref().filter(|s| !s.trim().is_empty()) else { return vec![] };
    let problem = |message: String, note: Option<String>| Problem { path: "data.source", message, note };
    let dataset = DatasetSource::parse(source);
    if matches!(dataset, DatasetSource::Robomimic { .. }) && !formats::HDF5_BUILT {
        return vec![problem(
            format!("`{source}` is a robomimic HDF5 file; this build reads none"),
            Some(format!(
                "build with `--features {}` (HDF5 from source, needs cmake >= 3.26; docs/formats.md)",
                formats::HDF5_FEATURE
            )),
        )];
    }
    let summary = match formats::inspect(&dataset) {
        Ok(Some(summary)) => summary,
        Ok(None) => return vec![],
        Err(e) => return vec![problem(e.to_string(), None)],
    };
    let mut out = Vec::new();
    if summary.task.as_ref() != Some(&exp.task) {
        out.push(problem(
            format!(
                "`{source}` records {}, not task `{}`",
                summary.task_name.map_or("no task".to_string(), |n| format!("`{n}`")),
                exp.task
            ),
            formats::robosuite_env(&exp.task).map(|env| format!("robomimic's env_name for it is `{env}`")),
        ));
    }
    for key in exp.policy.obs_keys().iter().filter(|k| !summary.obs_keys.contains(k)) {
        out.push(problem(
            format!("`{source}` has no observation `{key}`, which `policy.obs_keys` reads"),
            Some(format!("its observations: {}", summary.obs_keys.join(", "))),
        ));
    }
    if summary.episodes < exp.data.human.get() as usize {
        out.push(problem(
            format!("`{source}` holds {} episodes, `data.human` asks for {}", summary.episodes, exp.data.human),
            None,
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::raw::ExperimentFile;

    /// Transport's observation keys, both arms and the object (robomimic's low-dim keys).
    const TRANSPORT_KEYS: &str = "[\"robot0_eef_pos\", \"robot0_eef_quat\", \"robot0_gripper_qpos\", \
        \"robot1_eef_pos\", \"robot1_eef_quat\", \"robot1_gripper_qpos\", \"object\"]";

    fn paths(toml: &str) -> Vec<&'static str> {
        let file: ExperimentFile = toml::from_str(&format!("name = \"t\"\n{toml}")).unwrap();
        check(&Experiment::resolve(&file, 0)).into_iter().map(|p| p.path).collect()
    }

    #[test]
    fn robosuite_refuses_what_its_bridge_cannot_serve_and_a_python_without_it() {
        // `/bin/true` answers the bridge's import probe as a Python that has it would.
        let run = |task: &str, extra: &str, python: &str| {
            paths(&format!("task = \"{task}\"\nbackend = \"robosuite\"\n{extra}\n[robosuite]\npython = \"{python}\""))
        };
        let (ok, missing) = ("/bin/true", "/nonexistent/bin/python");
        for task in ["lift", "can", "square", "transport", "tool_hang"] {
            assert_eq!(run(task, "", ok), Vec::<&str>::new(), "{task}");
        }
        assert_eq!(run("lift", "", missing), ["robosuite.python"]);
        assert_eq!(run("pick_cup", "max_steps = 100", ok), ["task"]);
        assert_eq!(
            run("lift", "[policy]\ncameras = [\"agentview\"]", ok),
            ["policy.cameras"],
            "images are not served, whatever the build"
        );
        assert_eq!(run("lift", "[policy]\nobs_keys = [\"robot0_eef_pos\", \"cube_pos\"]", ok), ["policy.obs_keys"]);
        let file: ExperimentFile = toml::from_str(&format!(
            "name = \"t\"\ntask = \"lift\"\nbackend = \"robosuite\"\n[robosuite]\npython = \"{missing}\""
        ))
        .unwrap();
        let problem = check(&Experiment::resolve(&file, 0)).remove(0);
        assert!(
            problem.message.starts_with("cannot run the robosuite bridge's Python `/nonexistent/bin/python`"),
            "{}",
            problem.message
        );
        assert!(problem.note.unwrap().contains("bridges/robosuite/setup.sh"));
    }

    #[test]
    fn the_built_configurations_pass() {
        for task in ["lift", "can", "square", "tool_hang"] {
            assert_eq!(paths(&format!("task = \"{task}\"")), Vec::<&str>::new());
        }
        assert_eq!(paths(&format!("task = \"transport\"\n[policy]\nobs_keys = {TRANSPORT_KEYS}")), Vec::<&str>::new());
        for method in ["dp", "dp-posttrain", "sub", "self-imitation", "ssdf", "dql", "idql", "rise", "pacl"] {
            assert_eq!(paths(&format!("task = \"lift\"\n[actor]\nmethod = \"{method}\"")), Vec::<&str>::new());
        }
    }

    #[test]
    fn each_refusal_blames_its_field() {
        assert_eq!(paths("task = \"pick_cup\"\nmax_steps = 100"), ["task"]);
        let robot =
            "task = \"lift\"\nbackend = \"robot\"\n[robot]\naddress = \"10.0.0.2:5000\"\nidentity = \"sim:lift\"";
        assert_eq!(paths(robot), Vec::<&str>::new(), "sync mode runs");
        assert_eq!(paths(&format!("{robot}\nmode = \"async\"")), Vec::<&str>::new(), "async mode runs");
        let cameras = "task = \"lift\"\n[policy]\ncameras = [\"agentview\"]";
        let refused: &[&str] = if crate::sim::RENDER_BUILT { &[] } else { &["policy.cameras"] };
        assert_eq!(paths(cameras), refused, "cameras run in a build that renders");
    }

    #[test]
    fn cameras_without_the_render_feature_are_refused_naming_it() {
        let file: ExperimentFile =
            toml::from_str("name = \"t\"\ntask = \"lift\"\n[policy]\ncameras = [\"agentview\"]").unwrap();
        let problems = check(&Experiment::resolve(&file, 0));
        if crate::sim::RENDER_BUILT {
            assert!(problems.is_empty(), "{problems:?}");
        } else {
            assert_eq!(problems.len(), 1, "{problems:?}");
            assert_eq!(
                problems[0].message,
                "camera observations need pacl built with `--features render` (`cameras = [\"agentview\"]`)"
            );
        }
    }

    /// The simulator runs its own tasks only; a robot whatever it is set up for (its client
    /// checks the robot's task at connect).
    #[test]
    fn a_robots_own_task_runs_on_a_robot_only() {
        let robot = "backend = \"robot\"\nmax_steps = 300\n[robot]\naddress = \"10.0.0.2:5000\"\nidentity = \"fr3-1\"";
        assert_eq!(paths(&format!("task = \"pick_cup\"\n{robot}")), Vec::<&str>::new());
        assert_eq!(paths(&format!("task = \"tool_hang\"\n{robot}")), Vec::<&str>::new(), "a robot may serve it");
        let file: ExperimentFile = toml::from_str("name = \"t\"\ntask = \"squre\"\nmax_steps = 300").unwrap();
        let problems = check(&Experiment::resolve(&file, 0));
        assert_eq!(problems.iter().map(|p| p.path).collect::<Vec<_>>(), ["task"]);
        assert_eq!(
            problems[0].message,
            "task `squre` is not simulated in this build (simulated: lift, can, square, transport, tool_hang)"
        );
        assert_eq!(
            problems[0].note.as_deref(),
            Some("did you mean `square`? (a task of your own runs with `backend = \"robot\"`)")
        );
    }

    #[test]
    fn a_camera_the_task_lacks_is_refused_by_name() {
        let file: ExperimentFile =
            toml::from_str("name = \"t\"\ntask = \"lift\"\n[policy]\ncameras = [\"agentview\", \"shouldercamera0\"]")
                .unwrap();
        let problems = check(&Experiment::resolve(&file, 0));
        // Without `render`, the build's refusal comes first; the task's stays in any build.
        let lacking = problems.last().unwrap();
        assert_eq!(problems.len(), if crate::sim::RENDER_BUILT { 1 } else { 2 }, "{problems:?}");
        assert!(problems.iter().all(|p| p.path == "policy.cameras"));
        assert_eq!(lacking.message, "task `lift` has no camera `shouldercamera0`");
        assert_eq!(lacking.note.as_deref(), Some("its cameras: agentview, robot0_eye_in_hand"));
    }

    #[test]
    fn an_observation_key_the_task_lacks_is_refused_by_name() {
        assert_eq!(
            paths("task = \"lift\"\n[policy]\nobs_keys = [\"robot0_eef_pos\", \"objekt\"]"),
            ["policy.obs_keys"]
        );
        let file: ExperimentFile =
            toml::from_str("name = \"t\"\ntask = \"can\"\n[policy]\nobs_keys = [\"robot1_eef_pos\"]").unwrap();
        let problems = check(&Experiment::resolve(&file, 0));
        assert_eq!(problems[0].message, "task `can` has no observation `robot1_eef_pos`");
        assert_eq!(
            problems[0].note.as_deref(),
            Some("its observations: robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos, object")
        );
    }

    #[test]
    fn an_arm_the_policy_does_not_observe_is_refused() {
        // The default observes every arm, with and without cameras (which drop `object`).
        let file: ExperimentFile = toml::from_str("name = \"t\"\ntask = \"transport\"").unwrap();
        let exp = Experiment::resolve(&file, 0);
        assert!(check(&exp).is_empty(), "{:?}", check(&exp));
        let both = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
            .into_iter()
            .chain(["robot1_eef_pos", "robot1_eef_quat", "robot1_gripper_qpos"])
            .map(String::from)
            .collect::<Vec<_>>();
        assert_eq!(exp.policy.obs_keys()[..6], both[..]);
        assert_eq!(exp.policy.obs_keys()[6..], ["object".to_string()]);
        let file: ExperimentFile =
            toml::from_str("name = \"t\"\ntask = \"transport\"\n[policy]\ncameras = [\"shouldercamera0\"]").unwrap();
        assert_eq!(Experiment::resolve(&file, 0).policy.obs_keys(), both);
        // A one-arm `obs_keys`, written, is refused.
        let file: ExperimentFile = toml::from_str(
            "name = \"t\"\ntask = \"transport\"\n[policy]\nobs_keys = [\"robot0_eef_pos\", \"robot0_eef_quat\", \"robot0_gripper_qpos\", \"object\"]",
        )
        .unwrap();
        let problems = check(&Experiment::resolve(&file, 0));
        assert_eq!(problems.len(), 1, "{problems:?}");
        assert_eq!(problems[0].path, "policy.obs_keys");
        assert_eq!(problems[0].message, "task `transport` has arm `robot1` but `obs_keys` observes none of its keys");
        assert_eq!(
            problems[0].note.as_deref(),
            Some("the policy acts for every arm; add robot1_eef_pos, robot1_eef_quat, robot1_gripper_qpos")
        );
        // One key of the arm is enough to see it (a choice of the experiment's).
        let one = "task = \"transport\"\n[policy]\nobs_keys = [\"robot0_eef_pos\", \"robot1_eef_pos\", \"object\"]";
        assert_eq!(paths(one), Vec::<&str>::new());
    }
}
