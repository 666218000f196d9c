//! Camera observations through the whole pipeline (`--features render`): the quickstart's
//! `smoke_images` profile, both Lift cameras, through every stage.

use std::path::{Path, PathBuf};

use pacl::model::Device;
use pacl::model::checkpoint::{load_critic, load_policy};

use crate::{pacl, root, scratch};

/// The one output directory of `stage` in the store under `out`.
fn stage_dir(out: &Path, stage: &str) -> PathBuf {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(out.join("stages").join(stage))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir() && !p.file_name().unwrap().to_string_lossy().starts_with('.'))
        .collect();
    assert_eq!(dirs.len(), 1, "one {stage} output: {dirs:?}");
    dirs.pop().unwrap()
}

/// DP and PACL with two cameras end to end: demonstrations and rollouts record both cameras on
/// every step, the policy and the critic read both through image encoders beside
/// proprioception only (no object state: `obs_keys` is not written), and both runs are evaluated.
#[test]
fn the_image_smoke_profile_runs_every_stage_with_cameras() {
    let out = scratch("cameras-smoke");
    let file = root().join("experiments/quickstart.toml");
    let run = pacl()
        .args(["-q", "run", file.to_str().unwrap(), "--profile", "smoke_images", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let report = pacl()
        .args(["report", out.join("quickstart").to_str().unwrap(), "--format", "json", "--no-figures"])
        .output()
        .unwrap();
    assert!(report.status.success(), "{}", String::from_utf8_lossy(&report.stderr));
    let report: serde_json::Value = serde_json::from_slice(&report.stdout).unwrap();
    let evaluated = report["runs"].as_array().unwrap().iter().filter(|r| r["run_id"].is_string()).count();
    assert_eq!(evaluated, 2, "dp and pacl are evaluated");

    let cameras = ["agentview", "robot0_eye_in_hand"];
    for stage in ["demos", "deploy"] {
        let dir = stage_dir(&out, stage).join("episodes");
        let files: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
            .collect();
        assert_eq!(files.len(), 2, "{stage}: {files:?}");
        for path in files {
            let episode = pacl::episode_file::read_episode(&path).unwrap();
            assert_eq!(episode.images.keys().map(String::as_str).collect::<Vec<_>>(), cameras, "{}", path.display());
            for frames in episode.images.values() {
                assert_eq!(frames.len(), episode.len(), "{}: an image on every step", path.display());
                assert!(frames.iter().all(|f| (f.width, f.height) == (24, 24)));
            }
        }
    }

    // Proprioception is 3 + 4 + 2 values a frame; Lift's object state would add 10.
    let device = Device::flex();
    let policy = load_policy(&stage_dir(&out, "pretrain").join("policy"), &device, None).unwrap();
    let encoder = &policy.trainer.opts.encoder;
    assert_eq!(encoder.lowdim_dim, 9, "the policy sees no object state");
    assert_eq!(encoder.cameras.len(), 2);
    assert!(encoder.cameras.iter().all(|c| (c.height, c.crop, c.base_width) == (24, [22, 22], 8)), "{encoder:?}");
    let critic = load_critic(&stage_dir(&out, "critic").join("critic"), &device, None).unwrap();
    let encoder = &critic.trainer.opts.encoder;
    assert_eq!((encoder.lowdim_dim, encoder.cameras.len()), (9, 2), "the critic sees no object state");
}

/// `pacl bench stages` times a deployment's and an evaluation's rollouts with both cameras and
/// without, over the same trajectories: the episode files with frames are larger, and the
/// figures are the ones it says.
#[test]
fn bench_stages_times_the_rollouts_with_and_without_cameras() {
    let file = root().join("experiments/quickstart.toml");
    let out = pacl()
        .args([
            "bench",
            "stages",
            file.to_str().unwrap(),
            "--profile",
            "smoke",
            "--cameras",
            "agentview,robot0_eye_in_hand",
            "--image-size",
            "16",
            "--episodes",
            "2",
            "--repeats",
            "1",
            "--threads",
            "2",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["cameras"], serde_json::json!(["agentview", "robot0_eye_in_hand"]));
    assert_eq!((r["image_size"].as_u64(), r["episodes"].as_u64()), (Some(16), Some(2)));
    // The smoke profile's horizon is 50 steps; the noise policy rarely lifts the cube.
    let steps = r["steps"].as_u64().unwrap();
    assert!((2..=100).contains(&steps), "{steps}");
    for stage in ["deploy", "evaluate"] {
        let t = &r[stage];
        let (low, cam, ratio) =
            (t["lowdim_s"].as_f64().unwrap(), t["cameras_s"].as_f64().unwrap(), t["ratio"].as_f64().unwrap());
        assert!(low > 0.0 && cam > 0.0 && (ratio - cam / low).abs() < 1e-9, "{t}");
    }
    // Two 16×16 PNG frames a step: more bytes than the low-dim files.
    assert!(r["deploy_bytes_cameras"].as_u64() > r["deploy_bytes_lowdim"].as_u64(), "{r}");
}
