//! Every shipped experiment: it mirrors its table of the paper, `check` and `run --dry-run` accept
//! it, the profiles that ask for what is not built are refused by name, and its `smoke` profile
//! runs end to end with every run evaluated.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use pacl::config::{self, ExperimentFile, Overrides};

use crate::{experiment_files, pacl, robosuite_installed, root, scratch};

const WAIT_CAMERAS: &str = "camera observations need pacl built with `--features render`";
/// A sweep over tasks with one `cameras` list: Transport's runs need its own cameras (the default
/// `obs_keys` observe both of its arms).
const TRANSPORT_CAMERA: &str = "task `transport` has no camera `agentview`";
const TOOL_HANG_CAMERA: &str = "task `tool_hang` has no camera `agentview`";
const WAIT_ROBOSUITE: &str = "cannot run the robosuite bridge's Python `bridges/robosuite/.venv/bin/python`";

/// The shipped experiments `check` refuses even by default, for want of something installed
/// (not built): every profile of each is refused naming it.
fn refused_by_default() -> BTreeMap<&'static str, &'static str> {
    let mut out = BTreeMap::new();
    if !robosuite_installed() {
        out.insert("robosuite_lift", WAIT_ROBOSUITE);
    }
    out
}

/// The profiles of the shipped experiments that ask for something this build does not have, and
/// what `check` must name for each. Every other profile must be accepted. A build with `render`
/// runs cameras: a profile refused only for them is accepted there.
fn refused() -> BTreeMap<(&'static str, &'static str), Vec<&'static str>> {
    let mut out = refused_without_render();
    if pacl::sim::RENDER_BUILT {
        for wanted in out.values_mut() {
            wanted.retain(|m| *m != WAIT_CAMERAS);
        }
        out.retain(|_, wanted| !wanted.is_empty());
    }
    out
}

fn refused_without_render() -> BTreeMap<(&'static str, &'static str), Vec<&'static str>> {
    let mut out = BTreeMap::new();
    for (name, wanted) in refused_by_default() {
        out.insert((name, "smoke"), vec![wanted]);
    }
    out.insert(("quickstart", "smoke_images"), vec![WAIT_CAMERAS]);
    out.insert(("quickstart", "images"), vec![WAIT_CAMERAS]);
    let all = |extra: &[&'static str]| {
        let mut v = vec![WAIT_CAMERAS];
        v.extend_from_slice(extra);
        v
    };
    for name in ["main_results", "component_ablation"] {
        out.insert((name, "visual"), vec![WAIT_CAMERAS]);
    }
    out.insert(("main_results", "full"), all(&[TRANSPORT_CAMERA, TOOL_HANG_CAMERA]));
    out.insert(("main_results", "full-can"), all(&[]));
    out.insert(("component_ablation", "full"), all(&[TRANSPORT_CAMERA, TOOL_HANG_CAMERA]));
    out.insert(("component_ablation", "full-can"), all(&[]));
    for name in ["critic_ablation", "data_composition"] {
        out.insert((name, "visual"), vec![WAIT_CAMERAS]);
    }
    out.insert(("critic_ablation", "full"), all(&[]));
    out.insert(("data_composition", "full"), all(&[TRANSPORT_CAMERA]));
    for name in ["conditioning_ablation", "square_ablation"] {
        out.insert((name, "visual"), vec![WAIT_CAMERAS]);
        out.insert((name, "full"), all(&[]));
    }
    out
}

fn stem(path: &Path) -> String {
    path.file_stem().unwrap().to_string_lossy().into_owned()
}

fn experiment(name: &str) -> PathBuf {
    root().join("experiments").join(format!("{name}.toml"))
}

fn relative(path: &Path) -> String {
    path.strip_prefix(root()).unwrap().display().to_string()
}

fn profile(name: &str) -> Overrides {
    Overrides { profile: Some(name.to_string()), ..Default::default() }
}

#[test]
fn all_seven_experiments_ship() {
    let names: Vec<String> = experiment_files().iter().map(|p| stem(p)).collect();
    for expected in [
        "component_ablation",
        "conditioning_ablation",
        "critic_ablation",
        "data_composition",
        "main_results",
        "quickstart",
        "square_ablation",
    ] {
        assert!(names.iter().any(|n| n == expected), "experiments/{expected}.toml is missing");
    }
}

/// By default every shipped experiment asks only for what is built; each profile is either
/// accepted or listed in [`refused`] (so a new profile must be one or the other).
#[test]
fn every_experiment_and_every_profile_not_refused_passes_check() {
    let refused = refused();
    for file in experiment_files() {
        let name = stem(&file);
        if let Some(wanted) = refused_by_default().get(name.as_str()) {
            let e = config::load(&file, &Overrides::default()).expect_err("refused by default");
            assert!(e.rendered.contains(wanted), "{name} does not say {wanted:?}:\n{}", e.rendered);
            continue;
        }
        let expanded = config::load(&file, &Overrides::default())
            .unwrap_or_else(|e| panic!("{} is invalid:\n{}", file.display(), e.rendered));
        assert!(!expanded.runs.is_empty());
        assert!(expanded.profiles.iter().any(|p| p == "smoke"), "{} has no smoke profile", file.display());
        for profile_name in &expanded.profiles {
            let result = config::load(&file, &profile(profile_name));
            match refused.get(&(name.as_str(), profile_name.as_str())) {
                None => {
                    result.unwrap_or_else(|e| {
                        panic!("{} --profile {profile_name} is invalid:\n{}", file.display(), e.rendered)
                    });
                }
                Some(_) => assert!(result.is_err(), "{} --profile {profile_name} is accepted", file.display()),
            }
        }
    }
    for (name, profile_name) in refused.keys().filter(|(name, _)| !refused_by_default().contains_key(name)) {
        let expanded = config::load(&experiment(name), &Overrides::default()).unwrap();
        assert!(expanded.profiles.iter().any(|p| p == profile_name), "{name} has no profile {profile_name}");
    }
}

/// `pacl check` refuses each profile that waits for something, with exit status 2, naming every
/// missing thing at its place in the file.
#[test]
fn cli_check_refuses_what_is_not_built_by_name() {
    for ((name, profile_name), wanted) in refused() {
        let file = relative(&experiment(name));
        let out = pacl().args(["check", &file, "--profile", profile_name]).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{name} --profile {profile_name}:\n{stderr}");
        for message in &wanted {
            assert!(stderr.contains(message), "{name} --profile {profile_name} does not say {message:?}:\n{stderr}");
        }
        let errors = stderr.lines().filter(|l| l.starts_with("error: ")).count();
        assert_eq!(errors, wanted.len(), "{name} --profile {profile_name}: one error per missing thing:\n{stderr}");
        assert!(stderr.contains(&format!("{file}:")), "{name} --profile {profile_name}: not located:\n{stderr}");
    }
    // `run` loads the same way: it refuses before writing anything.
    let out_dir = scratch("experiments-refused-run");
    let out = pacl()
        .args(["run", "experiments/main_results.toml", "--profile", "full", "--dry-run", "--out"])
        .arg(relative(&out_dir))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains(TRANSPORT_CAMERA));
    assert_eq!(std::fs::read_dir(&out_dir).unwrap().count(), 0, "nothing is written");
}

/// The number of runs a profile's sweep makes, counted from the file (a refused profile does not
/// load): seeds × the product of the grid axes × the zip length, the profile's axes replacing the
/// file's of the same name.
fn paper_runs(name: &str, profile_name: &str) -> usize {
    let file: ExperimentFile = toml::from_str(&std::fs::read_to_string(experiment(name)).unwrap()).unwrap();
    let profile = &file.profiles[profile_name];
    let (mut grid, mut zip) = (file.sweep.grid.clone(), file.sweep.zip.clone());
    if let Some(sweep) = &profile.sweep {
        grid.extend(sweep.grid.clone());
        zip.extend(sweep.zip.clone());
    }
    let seeds = profile.seeds.as_ref().unwrap_or(&file.seeds).len();
    seeds * grid.values().map(Vec::len).product::<usize>() * zip.values().map(Vec::len).max().unwrap_or(1)
}

#[test]
fn experiments_have_the_papers_run_counts() {
    let count = |name: &str, profile_name: Option<&str>| {
        let overrides = profile_name.map_or_else(Overrides::default, profile);
        config::load(&experiment(name), &overrides).unwrap().runs.len()
    };
    // The paper's tables, with what is not built yet.
    assert_eq!(paper_runs("square_ablation", "full"), 16);
    assert_eq!(paper_runs("critic_ablation", "full"), 16);
    assert_eq!(paper_runs("conditioning_ablation", "full"), 4);
    assert_eq!(paper_runs("component_ablation", "full"), 9);
    assert_eq!(paper_runs("component_ablation", "full-can"), 3);
    assert_eq!(paper_runs("main_results", "full"), 24);
    assert_eq!(paper_runs("main_results", "full-can"), 8);
    assert_eq!(paper_runs("data_composition", "full"), 12);
    // What this build runs of them.
    assert_eq!(count("square_ablation", None), 16);
    assert_eq!(count("critic_ablation", None), 16);
    assert_eq!(count("conditioning_ablation", None), 4);
    assert_eq!(count("component_ablation", None), 3);
    assert_eq!(count("component_ablation", Some("can")), 3);
    assert_eq!(count("main_results", None), 8);
    assert_eq!(count("main_results", Some("can")), 8);
    assert_eq!(count("data_composition", None), 6);
    assert_eq!(count("quickstart", None), 2);
}

#[test]
fn cli_check_and_dry_run_accept_every_experiment() {
    let files = accepted_experiment_files();
    let out = pacl().arg("check").args(&files).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(stdout.lines().filter(|l| l.starts_with("ok: ")).count(), files.len());
    let out_dir = relative(&scratch("experiments-dry-run"));
    for file in files {
        let out = pacl().args(["run", &relative(&file), "--dry-run", "--out", &out_dir]).output().unwrap();
        assert!(out.status.success(), "{} --dry-run:\n{}", file.display(), String::from_utf8_lossy(&out.stderr));
    }
}

/// The `smoke` profile of every shipped experiment, end to end: status 0 and every run evaluated.
/// One output root for all of them, so that the stages they share (Square's demonstrations, the
/// pretrained policy, its rollouts) run once.
#[test]
fn every_smoke_profile_runs_end_to_end() {
    let out_dir = relative(&scratch("experiments-smoke"));
    let started = Instant::now();
    for file in accepted_experiment_files() {
        let name = stem(&file);
        let runs = config::load(&file, &profile("smoke")).unwrap().runs.len();
        let t = Instant::now();
        let out = pacl().args(["run", &relative(&file), "--profile", "smoke", "--out", &out_dir]).output().unwrap();
        assert!(out.status.success(), "{name} --profile smoke:\n{}", String::from_utf8_lossy(&out.stderr));
        let report =
            pacl().args(["report", &format!("{out_dir}/{name}"), "--format", "json", "--no-figures"]).output().unwrap();
        assert!(report.status.success(), "report {name}:\n{}", String::from_utf8_lossy(&report.stderr));
        let report: serde_json::Value = serde_json::from_slice(&report.stdout).unwrap();
        let evaluated = report["runs"].as_array().unwrap().iter().filter(|r| r["run_id"].is_string()).count();
        assert_eq!(evaluated, runs, "{name}: every smoke run is evaluated");
        // One seed per configuration in every smoke profile: as many pooled rows as runs.
        assert_eq!(report["configurations"].as_array().unwrap().len(), runs, "{name}");
        eprintln!("{name} --profile smoke: {runs} runs in {:.1} s", t.elapsed().as_secs_f64());
        if name == "robosuite_lift" {
            robosuite_ran(&root().join(&out_dir));
        }
    }
    eprintln!("every smoke profile: {:.1} s", started.elapsed().as_secs_f64());
}

/// The shipped experiments less those refused by default ([`refused_by_default`]).
fn accepted_experiment_files() -> Vec<PathBuf> {
    let refused = refused_by_default();
    experiment_files().into_iter().filter(|f| !refused.contains_key(stem(f).as_str())).collect()
}

/// What `robosuite_lift`'s smoke runs left: its robosuite evaluations' episodes were run by
/// robosuite's bridge (its identity, robosuite's verdicts), its simulator runs' by the native
/// simulator (no episode files), and no bridge process outlived the run.
fn robosuite_ran(out: &Path) {
    let mut robosuite_episodes = 0;
    for entry in std::fs::read_dir(out.join("stages").join("evaluate")).unwrap() {
        let episodes = entry.unwrap().path().join("episodes");
        if !episodes.is_dir() {
            continue;
        }
        for e in pacl::episode_file::read_dir(&episodes).unwrap() {
            let robot = e.robot.as_ref().expect("a bridge's episode has its robot record");
            assert_eq!(robot.identity, "robosuite:lift");
            assert_eq!(robot.mode, "sync");
            assert!(e.outcome.name() == "success" || e.outcome.name() == "failure", "robosuite's check decides");
            robosuite_episodes += 1;
        }
    }
    assert_eq!(robosuite_episodes, 8, "two robosuite evaluations of 4 episodes");
    let bridges: Vec<String> = std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(|p| std::fs::read(p.ok()?.path().join("cmdline")).ok())
        .map(|c| String::from_utf8_lossy(&c).replace('\0', " "))
        .filter(|c| c.contains("pacl_robosuite") && c.contains("--exit-with-parent"))
        .collect();
    assert!(bridges.is_empty(), "bridges left running: {bridges:?}");
}

/// A tiny Transport run, end to end on 14-D actions and both arms' observations: scripted
/// two-arm demonstrations, pretraining, the critic, post-training and evaluation (seconds).
#[test]
fn a_tiny_transport_run_goes_end_to_end() {
    let dir = scratch("transport-tiny");
    let file = dir.join("transport_tiny.toml");
    std::fs::write(
        &file,
        "name = \"transport_tiny\"\ntask = \"transport\"\nmax_steps = 30\n\
         [data]\nhuman = 2\nrollouts = 2\n\
         [policy]\ndiffusion_steps = 10\ndown_dims = [16, 32]\ndiffusion_step_embed_dim = 16\n\
         obs_keys = [\"robot0_eef_pos\", \"robot0_eef_quat\", \"robot0_gripper_qpos\", \
         \"robot1_eef_pos\", \"robot1_eef_quat\", \"robot1_gripper_qpos\", \"object\"]\n\
         [pretrain]\nepochs = 1\nbatch_size = 16\n[critic]\nepochs = 1\nbatch_size = 16\n\
         [actor]\nmethod = \"pacl\"\nepochs = 1\nbatch_size = 16\n\
         [inference]\ncandidates = 2\nddim_steps = 4\n[eval]\nepisodes = 2\n",
    )
    .unwrap();
    let out = dir.join("out");
    let run = pacl().args(["run", file.to_str().unwrap(), "-q", "--out", out.to_str().unwrap()]).output().unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let report = pacl()
        .args(["report", out.join("transport_tiny").to_str().unwrap(), "--format", "json", "--no-figures"])
        .output()
        .unwrap();
    assert!(report.status.success(), "{}", String::from_utf8_lossy(&report.stderr));
    let report: serde_json::Value = serde_json::from_slice(&report.stdout).unwrap();
    let runs = report["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 1);
    assert_eq!((runs[0]["task"].as_str(), runs[0]["episodes"].as_u64()), (Some("transport"), Some(2)));
    // The demonstrations and the pretrained policy's rollouts act for both arms.
    for stage in ["demos", "deploy"] {
        let episodes: Vec<_> = crate::determinism::files(&out.join("stages").join(stage))
            .into_values()
            .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
            .collect();
        assert!(!episodes.is_empty(), "no {stage} episodes");
        let episode = pacl::episode_file::read_episode(&episodes[0]).unwrap();
        assert_eq!(episode.action_dim, 14, "{stage}");
        assert!(episode.obs_dims.contains_key("robot1_eef_pos"), "{stage}: {:?}", episode.obs_dims);
    }
}
