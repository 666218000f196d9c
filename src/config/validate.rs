//! Semantic checks of one resolved run: the rules that relate fields to each other or bound a
//! number beyond its type (percentile order, `ddim_steps ≤ diffusion_steps`, the data
//! composition against what is collected and against what the method trains on, a method against
//! its conditioning, the robot section). What is meaningful but not built is `config::supported`'s.
//! Each problem names the field to blame; `config::load` turns that into a file location.

use super::experiment::Experiment;
use super::sections::{Backend, Conditioning, Count, Method};

/// One semantic problem, blamed on a dotted field path.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    pub path: &'static str,
    pub message: String,
    pub note: Option<String>,
}

fn problem(path: &'static str, message: impl Into<String>) -> Problem {
    Problem { path, message: message.into(), note: None }
}

/// Every problem of `exp`, in field order.
pub fn check(exp: &Experiment) -> Vec<Problem> {
    let mut out = Vec::new();
    let mut push = |p: Problem| out.push(p);

    // Identity: the name is a directory under runs/.
    let name_ok = !exp.name.is_empty()
        && !exp.name.starts_with('.')
        && exp.name.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'));
    if !name_ok {
        push(problem(
            "name",
            format!("`name = {:?}` must be a non-empty file name of letters, digits, `_`, `-` and `.`", exp.name),
        ));
    } else if exp.name == crate::runner::STAGES_DIR {
        push(problem("name", format!("`name = \"{}\"` is reserved for the stage cache", exp.name)));
    }

    // Backend.
    match (&exp.backend, &exp.robot) {
        (Backend::Robot, None) => push(Problem {
            path: "backend",
            message: "`backend = \"robot\"` needs a [robot] section".into(),
            note: Some("add [robot] with `address = \"host:port\"` and the robot's `identity`".into()),
        }),
        (Backend::Robot, Some(robot)) => {
            let addresses = robot.address.list();
            if addresses.is_empty() || addresses.iter().any(|a| a.trim().is_empty()) {
                push(problem("robot.address", "`robot.address` is required when `backend = \"robot\"`"));
            } else if let Some(bad) =
                addresses.iter().find(|a| a.rsplit_once(':').is_none_or(|(_, p)| p.parse::<u16>().is_err()))
            {
                push(problem("robot.address", format!("`{bad}` is not `host:port`")));
            }
            if robot.identity.trim().is_empty() {
                push(Problem {
                    path: "robot.identity",
                    message: "`robot.identity` is required when `backend = \"robot\"`".into(),
                    note: Some("the identity the robot reports (`sim:lift` for `pacl serve sim --task lift`); stage keys record it instead of the address".into()),
                });
            }
            positive(&mut push, "robot.grace_s", robot.grace_s);
            if !(0.0..=1.0).contains(&robot.queue_threshold) {
                push(problem(
                    "robot.queue_threshold",
                    format!(
                        "`robot.queue_threshold` is a fraction of a chunk in [0, 1], not {}",
                        robot.queue_threshold
                    ),
                ));
            }
            if robot.watchdog_ms == 0 {
                push(problem("robot.watchdog_ms", "`robot.watchdog_ms` must be positive"));
            }
            positive(&mut push, "robot.control_rate_hz", robot.control_rate_hz);
            positive(&mut push, "robot.max_linear_speed", robot.max_linear_speed);
            positive(&mut push, "robot.max_angular_speed", robot.max_angular_speed);
            match (robot.workspace_min, robot.workspace_max) {
                (Some(lo), Some(hi)) => {
                    if lo.iter().chain(&hi).any(|v| !v.is_finite()) || lo.iter().zip(&hi).any(|(l, h)| l >= h) {
                        push(problem(
                            "robot.workspace_max",
                            format!("the workspace box is empty: min {lo:?} must be below max {hi:?} on every axis"),
                        ));
                    }
                }
                (None, None) => {}
                (Some(_), None) => {
                    push(problem("robot.workspace_min", "`workspace_min` is given without `workspace_max`"))
                }
                (None, Some(_)) => {
                    push(problem("robot.workspace_max", "`workspace_max` is given without `workspace_min`"))
                }
            }
        }
        (Backend::Sim | Backend::Robosuite, _) => {}
    }
    if exp.eval.starts == super::sections::EvalStarts::Dataset {
        if exp.backend != Backend::Robosuite {
            push(Problem {
                path: "eval.starts",
                message: "`eval.starts = \"dataset\"` restores robosuite states: it needs `backend = \"robosuite\"`"
                    .into(),
                note: Some(
                    "pacl's native simulator and a robot start episodes from seeds; `starts = \"seeds\"` there".into(),
                ),
            });
        }
        let source = exp.data.source.as_deref().unwrap_or("");
        if !matches!(crate::formats::DatasetSource::parse(source), crate::formats::DatasetSource::Robomimic { .. }) {
            push(Problem {
                path: "eval.starts",
                message: "`eval.starts = \"dataset\"` reads the recorded starts of `data.source`, which names no robomimic HDF5 file".into(),
                note: Some("set data.source = \"FILE.hdf5\" (or \"FILE.hdf5#filter\")".into()),
            });
        }
    }
    if let Some(rs) = &exp.robosuite {
        if rs.python.trim().is_empty() {
            push(problem("robosuite.python", "`robosuite.python` is empty: the bridge's Python is needed"));
        }
        positive(&mut push, "robosuite.startup_s", rs.startup_s);
        if rs.watchdog_ms == 0 {
            push(problem("robosuite.watchdog_ms", "`robosuite.watchdog_ms` must be positive"));
        }
    }

    // A robot's own task has no default horizon (`Experiment::resolve` leaves 0; with the
    // simulator, `config::supported` refuses the task itself).
    if exp.max_steps == 0 && exp.backend == Backend::Robot {
        push(Problem {
            path: "task",
            message: format!("task `{}` is a robot's own task: it has no default episode horizon", exp.task),
            note: Some("set `max_steps`, the episode's length in control steps (400 at 20 Hz is 20 s)".into()),
        });
    }

    // Data composition against what is collected.
    let data = &exp.data;
    if let Count::Exactly(n) = data.use_human
        && n > data.human.get()
    {
        push(Problem {
            path: "data.use_human",
            message: format!("`use_human = {n}` exceeds the {} demonstrations collected (`data.human`)", data.human),
            note: Some("use at most `data.human`, or \"all\"".into()),
        });
    }
    for (path, count) in [("data.use_success", data.use_success), ("data.use_failure", data.use_failure)] {
        if let Count::Exactly(n) = count
            && n > data.rollouts.get()
        {
            push(Problem {
                path,
                message: format!(
                    "`{} = {n}` exceeds the {} rollouts collected (`data.rollouts`)",
                    &path[5..],
                    data.rollouts
                ),
                note: Some("use at most `data.rollouts`, or \"all\"".into()),
            });
        }
    }
    if let (Count::Exactly(s), Count::Exactly(f)) = (data.use_success, data.use_failure) {
        if s <= data.rollouts.get() && f <= data.rollouts.get() && s + f > data.rollouts.get() {
            push(problem(
                "data.use_failure",
                format!("`use_success + use_failure = {}` exceeds the {} rollouts collected", s + f, data.rollouts),
            ));
        }
        let none_human = data.use_human == Count::Exactly(0);
        if crate::methods::posttrain_uses_rollouts(exp) && none_human && s == 0 && f == 0 {
            push(problem(
                "data.use_human",
                "post-training would see no data: `use_human`, `use_success` and `use_failure` are all 0",
            ));
        }
    }
    if data.source.as_deref().is_some_and(|s| s.trim().is_empty()) {
        push(problem("data.source", "`data.source` is empty; remove it to use the scripted demonstrator"));
    }

    // Policy.
    let policy = &exp.policy;
    let needed = policy.obs_horizon.get() - 1 + policy.action_horizon.get();
    if needed > policy.prediction_horizon.get() {
        push(Problem {
            path: "policy.action_horizon",
            message: format!(
                "`action_horizon = {}` does not fit in `prediction_horizon = {}` with `obs_horizon = {}`",
                policy.action_horizon, policy.prediction_horizon, policy.obs_horizon
            ),
            note: Some("the executed chunk starts at the current frame: obs_horizon - 1 + action_horizon <= prediction_horizon".into()),
        });
    }
    if policy.down_dims.is_empty() {
        push(problem("policy.down_dims", "`down_dims` is empty: the U-Net needs at least one level"));
    }
    if let Some(d) = policy.down_dims.iter().find(|d| d.get() % policy.n_groups.get() != 0) {
        push(problem(
            "policy.n_groups",
            format!("`n_groups = {}` does not divide the U-Net width {d} (GroupNorm)", policy.n_groups),
        ));
    }
    if policy.crop() > policy.image_size() {
        push(problem(
            "policy.crop_size",
            format!("`crop_size = {}` exceeds `image_size = {}`", policy.crop(), policy.image_size()),
        ));
    }
    if let Some(w) = policy.image_encoder_width.filter(|w| w.get() != 8 && w.get() % 16 != 0) {
        push(problem(
            "policy.image_encoder_width",
            format!("`image_encoder_width = {w}` is neither 8 nor a multiple of 16 (GroupNorm groups of 16 channels)"),
        ));
    }
    if policy.obs_keys().is_empty() {
        push(problem("policy.obs_keys", "`obs_keys` is empty: the policy would observe nothing"));
    }
    for (path, list) in [("policy.obs_keys", policy.obs_keys()), ("policy.cameras", &policy.cameras[..])] {
        if let Some((_, dup)) = list.iter().enumerate().find(|&(i, k)| list[..i].contains(k)) {
            push(problem(path, format!("`{dup}` is listed twice in `{}`", &path[7..])));
        }
    }
    if exp.inference.ddim_steps > policy.diffusion_steps {
        push(Problem {
            path: "inference.ddim_steps",
            message: format!(
                "`ddim_steps = {}` exceeds `policy.diffusion_steps = {}`",
                exp.inference.ddim_steps, policy.diffusion_steps
            ),
            note: Some("DDIM samples a subsequence of the training noise schedule".into()),
        });
    }

    // Optimisers.
    positive(&mut push, "pretrain.learning_rate", exp.pretrain.learning_rate);
    non_negative(&mut push, "pretrain.weight_decay", exp.pretrain.weight_decay);
    positive(&mut push, "critic.learning_rate", exp.critic.learning_rate);
    positive(&mut push, "actor.learning_rate", exp.actor.learning_rate);
    positive(&mut push, "actor.encoder_learning_rate", exp.actor.encoder_learning_rate);

    // Critic.
    let critic = &exp.critic;
    if !(critic.expectile > 0.0 && critic.expectile < 1.0) {
        push(problem(
            "critic.expectile",
            format!("`expectile = {}` must lie strictly between 0 and 1", critic.expectile),
        ));
    }
    if !(critic.gamma > 0.0 && critic.gamma <= 1.0) {
        push(problem("critic.gamma", format!("`gamma = {}` must lie in (0, 1]", critic.gamma)));
    }
    if !(critic.target_ema > 0.0 && critic.target_ema <= 1.0) {
        push(problem("critic.target_ema", format!("`target_ema = {}` must lie in (0, 1]", critic.target_ema)));
    }
    non_negative(&mut push, "critic.lambda_v", critic.lambda_v);
    non_negative(&mut push, "critic.lambda_dyn", critic.lambda_dyn);

    // Actor: percentiles and the method's conditioning.
    let [lower, upper] = exp.actor.percentiles;
    if !(lower.is_finite() && upper.is_finite() && 0.0 < lower && lower <= upper && upper < 100.0) {
        push(Problem {
            path: "actor.percentiles",
            message: format!("`percentiles = [{lower}, {upper}]` must satisfy 0 < lower <= upper < 100"),
            note: Some("the paper uses [40, 60]".into()),
        });
    }
    let method = exp.actor.method;
    let conditioning = exp.actor.conditioning;
    if method != Method::Pacl && conditioning != Conditioning::None {
        push(Problem {
            path: "actor.conditioning",
            message: format!(
                "method `{}` takes no conditioning, but `conditioning = \"{}\"`",
                enum_name(&method),
                enum_name(&conditioning)
            ),
            note: Some(
                "quality conditioning is PACL's actor: use `method = \"pacl\"`, or remove `conditioning`".into(),
            ),
        });
    }
    // The method's own rules (its data, its settings, its candidates).
    out.extend(crate::methods::of(method).problems(exp));
    out
}

fn positive(push: &mut impl FnMut(Problem), path: &'static str, value: f64) {
    if !(value.is_finite() && value > 0.0) {
        push(problem(path, format!("`{}` must be a positive number, got {value}", last(path))));
    }
}

fn non_negative(push: &mut impl FnMut(Problem), path: &'static str, value: f64) {
    if !(value.is_finite() && value >= 0.0) {
        push(problem(path, format!("`{}` must be a non-negative number, got {value}", last(path))));
    }
}

fn last(path: &str) -> &str {
    path.rsplit('.').next().unwrap_or(path)
}

pub(super) fn enum_name(value: &impl serde::Serialize) -> String {
    serde_json::to_value(value).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::raw::ExperimentFile;

    fn experiment(extra: &str) -> Experiment {
        let file: ExperimentFile = toml::from_str(&format!("name = \"t\"\ntask = \"square\"\n{extra}")).unwrap();
        Experiment::resolve(&file, 0)
    }

    fn paths(extra: &str) -> Vec<&'static str> {
        check(&experiment(extra)).into_iter().map(|p| p.path).collect()
    }

    #[test]
    fn paper_defaults_are_valid() {
        assert_eq!(check(&experiment("")), vec![]);
    }

    #[test]
    fn each_rule_blames_its_field() {
        assert_eq!(paths("[actor]\npercentiles = [60, 40]"), ["actor.percentiles"]);
        assert_eq!(paths("[actor]\npercentiles = [0, 40]"), ["actor.percentiles"]);
        assert_eq!(paths("[actor]\npercentiles = [50, 50]"), Vec::<&str>::new());
        assert_eq!(paths("[inference]\nddim_steps = 101"), ["inference.ddim_steps"]);
        assert_eq!(paths("[policy]\naction_horizon = 16"), ["policy.action_horizon"]);
        assert_eq!(paths("[policy]\naction_horizon = 15"), Vec::<&str>::new());
        assert_eq!(paths("[data]\nhuman = 10\nuse_human = 11"), ["data.use_human"]);
        assert_eq!(paths("[data]\nrollouts = 10\nuse_success = 6\nuse_failure = 5"), ["data.use_failure"]);
        assert_eq!(paths("[actor]\nmethod = \"dp\"\nconditioning = \"q\""), ["actor.conditioning"]);
        assert_eq!(paths("[actor]\nmethod = \"dp\""), Vec::<&str>::new());
        assert_eq!(paths("[actor]\nconditioning = \"none\""), ["actor.conditioning"]);
        assert_eq!(paths("backend = \"robot\""), ["backend"]);
        assert_eq!(paths("backend = \"robot\"\n[robot]\naddress = \"10.0.0.2:5000\""), ["robot.identity"]);
        assert_eq!(
            paths("backend = \"robot\"\n[robot]\naddress = \"10.0.0.2:5000\"\nidentity = \"fr3-1\""),
            Vec::<&str>::new()
        );
        assert_eq!(
            paths("backend = \"robot\"\n[robot]\naddress = [\"10.0.0.2:5000\", \"h:1\"]\nidentity = \"i\""),
            Vec::<&str>::new()
        );
        assert_eq!(paths("backend = \"robot\"\n[robot]\naddress = \"10.0.0.2\"\nidentity = \"i\""), ["robot.address"]);
        assert_eq!(paths("backend = \"robot\"\n[robot]\naddress = []\nidentity = \"i\""), ["robot.address"]);
        // robosuite's bridges and recorded starts.
        assert_eq!(paths("backend = \"robosuite\""), Vec::<&str>::new());
        assert_eq!(paths("backend = \"robosuite\"\n[robosuite]\nstartup_s = 0"), ["robosuite.startup_s"]);
        assert_eq!(paths("backend = \"robosuite\"\n[robosuite]\nwatchdog_ms = 0"), ["robosuite.watchdog_ms"]);
        assert_eq!(paths("backend = \"robosuite\"\n[robosuite]\npython = \"\""), ["robosuite.python"]);
        let starts = "[data]\nsource = \"demos.hdf5#train\"\n[eval]\nstarts = \"dataset\"";
        assert_eq!(paths(&format!("backend = \"robosuite\"\n{starts}")), Vec::<&str>::new());
        assert_eq!(paths(starts), ["eval.starts"], "the native simulator cannot restore robosuite states");
        assert_eq!(
            paths("backend = \"robosuite\"\n[data]\nsource = \"demos/\"\n[eval]\nstarts = \"dataset\""),
            ["eval.starts"],
            "episode files record no robosuite states"
        );
        assert_eq!(paths("backend = \"robosuite\"\n[eval]\nstarts = \"dataset\""), ["eval.starts"]);
        assert_eq!(paths("[critic]\nexpectile = 1.0"), ["critic.expectile"]);
        assert_eq!(paths("[policy]\nn_groups = 7"), ["policy.n_groups"]);
        assert_eq!(paths("[actor]\nmethod = \"idql\"\n[inference]\ncandidates = 1"), ["inference.candidates"]);
        assert_eq!(paths("[actor]\nmethod = \"dp-posttrain\"\n[data]\nuse_human = 0"), ["data.use_human"]);
        assert_eq!(
            paths("[actor]\nmethod = \"dp-posttrain\"\n[data]\nuse_success = 0\nuse_failure = 0"),
            Vec::<&str>::new()
        );
        assert_eq!(
            paths("[actor]\nmethod = \"self-imitation\"\n[data]\nuse_human = 0\nuse_success = 0"),
            ["data.use_success"]
        );
        assert_eq!(
            paths("[actor]\nmethod = \"self-imitation\"\n[data]\nuse_human = 0\nuse_failure = 0"),
            Vec::<&str>::new()
        );
    }

    /// A robot's own task: any lower-case name; its horizon is the file's `max_steps`, and
    /// without one the task is blamed (nothing would know how long an episode lasts).
    #[test]
    fn a_robots_own_task_needs_max_steps() {
        let robot = "backend = \"robot\"\n[robot]\naddress = \"10.0.0.2:5000\"\nidentity = \"fr3-1\"";
        let file = |extra: &str| -> ExperimentFile {
            toml::from_str(&format!("name = \"t\"\ntask = \"pick_cup\"\n{extra}\n{robot}")).unwrap()
        };
        let with = Experiment::resolve(&file("max_steps = 300"), 0);
        assert_eq!((with.task.name(), with.max_steps), ("pick_cup", 300));
        assert_eq!(check(&with), vec![]);
        let without = check(&Experiment::resolve(&file(""), 0));
        assert_eq!(without.iter().map(|p| p.path).collect::<Vec<_>>(), ["task"]);
        assert_eq!(without[0].message, "task `pick_cup` is a robot's own task: it has no default episode horizon");
        let err = toml::from_str::<ExperimentFile>("name = \"t\"\ntask = \"Pick Cup\"").unwrap_err().to_string();
        assert!(err.contains("`Pick Cup` is not a task name"), "{err}");
        // Serialised as its name, like the robomimic tasks (whose stage keys did not move).
        assert_eq!(serde_json::to_value(&with.task).unwrap(), "pick_cup");
        assert_eq!(serde_json::to_value(crate::config::Task::ToolHang).unwrap(), "tool_hang");
    }
}
