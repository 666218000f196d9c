//! `backend = "robosuite"` with robomimic files (feature `hdf5`): pacl's scripted demonstrations
//! replayed in robosuite by the bridge's own tool (`python -m pacl_robosuite.replay`), then a
//! policy evaluated from the resulting dataset's recorded starts (`eval.starts = "dataset"`).
//! Needs the bridge's venv (`bridges/robosuite/setup.sh`; `.ci/run` makes it).

#[cfg(feature = "hdf5")]
#[test]
fn an_evaluation_from_recorded_starts_begins_where_the_dataset_does() {
    use pacl::formats::{self, DatasetSource};

    use crate::{pacl, robosuite_installed, root, scratch};

    if !robosuite_installed() {
        return;
    }
    let dir = scratch("robosuite-recorded-starts");
    let run = |cmd: &mut std::process::Command| {
        let out = cmd.output().unwrap();
        assert!(out.status.success(), "{cmd:?}:\n{}", String::from_utf8_lossy(&out.stderr));
    };
    run(pacl()
        .args(["demos", "--task", "lift", "--episodes", "3", "--seed", "5", "--jobs", "1", "--out"])
        .arg(dir.join("demos")));
    run(pacl()
        .arg("export")
        .arg(dir.join("demos"))
        .args(["--format", "robomimic", "--out"])
        .arg(dir.join("native.hdf5")));
    let replayed = dir.join("robosuite.hdf5");
    run(std::process::Command::new(root().join(pacl::config::DEFAULT_ROBOSUITE_PYTHON))
        .args(["-m", "pacl_robosuite.replay"])
        .arg(dir.join("native.hdf5"))
        .arg(&replayed)
        .env("MUJOCO_GL", "disable"));

    // pacl's own export cannot be restored by robosuite: refused by name.
    let file = dir.join("t.toml");
    let experiment = |source: &Path| {
        format!(
            "name = \"t\"\ntask = \"lift\"\nbackend = \"robosuite\"\nmax_steps = 8\n\
             [data]\nhuman = 2\nsource = \"{}\"\n\
             [policy]\ndiffusion_steps = 4\ndown_dims = [16, 32]\ndiffusion_step_embed_dim = 16\n\
             [pretrain]\nepochs = 1\nbatch_size = 16\n[actor]\nmethod = \"dp\"\n[inference]\ncandidates = 1\nddim_steps = 2\n\
             [eval]\nepisodes = 3\nstarts = \"dataset\"\n[robosuite]\nworkers = 1\n",
            source.display()
        )
    };
    std::fs::write(&file, experiment(&dir.join("native.hdf5"))).unwrap();
    let refused = pacl().arg("check").arg(&file).output().unwrap();
    assert_eq!(refused.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&refused.stderr).contains("pacl's own simulator's (`pacl_states`"));

    std::fs::write(&file, experiment(&replayed)).unwrap();
    run(pacl().arg("run").arg(&file).arg("-q").arg("--out").arg(dir.join("out")));
    let stage =
        std::fs::read_dir(dir.join("out/stages/evaluate")).unwrap().map(|e| e.unwrap().path()).find(|p| p.is_dir());
    let mut evaluated = pacl::episode_file::read_dir(&stage.unwrap().join("episodes")).unwrap();
    evaluated.sort_by_key(|e| e.meta.episode_id);
    let recorded = formats::read_source(&DatasetSource::parse(replayed.to_str().unwrap())).unwrap();
    assert_eq!(evaluated.len(), 3);
    let first = |e: &pacl::episode::Episode, key: &str| e.low_dim[key][..e.obs_dims[key]].to_vec();
    for (i, (e, demo)) in evaluated.iter().zip(&recorded).enumerate() {
        for key in ["robot0_eef_pos", "object"] {
            let (got, want) = (first(e, key), first(demo, key));
            let gap = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(gap < 1e-3, "episode {i}: {key} starts {gap} from demo {i}'s: {got:?} vs {want:?}");
        }
        assert_eq!(e.robot.as_ref().unwrap().identity, "robosuite:lift");
    }
    assert_ne!(first(&evaluated[0], "object"), first(&evaluated[1], "object"), "each from its own demo");
}

#[cfg(feature = "hdf5")]
use std::path::Path;

/// `pacl bench backends` runs the same evaluation rollouts on each backend an experiment sweeps,
/// against the native simulator's: on the quickstart (the simulator only) one figure at ratio 1; on
/// `robosuite_lift` (where the bridge's venv is) the simulator's and robosuite's, the bridges
/// started and stopped by the benchmark.
#[test]
fn bench_backends_times_each_backend_on_the_same_rollouts() {
    use crate::{pacl, robosuite_installed, root};

    let bench = |file: &str| -> serde_json::Value {
        let out = pacl()
            .args(["bench", "backends"])
            .arg(root().join(file))
            .args(["--profile", "smoke", "--episodes", "2", "--repeats", "1", "--threads", "1", "--json"])
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let check = |r: &serde_json::Value, backends: &[&str]| {
        let got: Vec<&str> = r["backends"].as_array().unwrap().iter().map(|b| b["backend"].as_str().unwrap()).collect();
        assert_eq!(got, backends);
        assert_eq!((r["episodes"].as_u64(), r["threads"].as_u64()), (Some(2), Some(1)));
        for b in r["backends"].as_array().unwrap() {
            // Two episodes of the smoke profile's 50-step horizon; the noise policy rarely lifts.
            let steps = b["steps"].as_u64().unwrap();
            assert!((2..=100).contains(&steps), "{b}");
            let (rollouts, per_step) = (b["rollouts_s"].as_f64().unwrap(), b["ms_per_step"].as_f64().unwrap());
            assert!(rollouts > 0.0 && (per_step - 1000.0 * rollouts / steps as f64).abs() < 1e-9, "{b}");
        }
    };
    let r = bench("experiments/quickstart.toml");
    check(&r, &["sim"]);
    assert_eq!(r["backends"][0]["ratio"].as_f64(), Some(1.0));
    if robosuite_installed() {
        let r = bench("experiments/robosuite_lift.toml");
        check(&r, &["robosuite", "sim"]);
        let (rs, sim) = (&r["backends"][0], &r["backends"][1]);
        assert_eq!(sim["ratio"].as_f64(), Some(1.0));
        let ratio = rs["ms_per_step"].as_f64().unwrap() / sim["ms_per_step"].as_f64().unwrap();
        assert!((rs["ratio"].as_f64().unwrap() - ratio).abs() < 1e-9, "{r}");
        // A bridge is a Python process that imports robosuite: it starts far slower than an
        // in-process simulator is made.
        assert!(rs["startup_s"].as_f64().unwrap() > sim["startup_s"].as_f64().unwrap(), "{r}");
    }
}
