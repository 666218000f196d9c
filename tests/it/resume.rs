//! Nothing finished is lost: a rollout stage keeps each episode in its partial directory as it
//! ends, and a rerun after a crash resumes at the next episode; the output it renames into place
//! is the uninterrupted run's, byte for byte.

use std::path::{Path, PathBuf};

use super::{pacl, scratch};

fn smoke(out: &Path) -> Vec<String> {
    let mut args: Vec<String> =
        ["run", "experiments/quickstart.toml", "--profile", "smoke", "-q", "--out"].map(String::from).to_vec();
    args.push(out.to_str().unwrap().to_string());
    args
}

/// The one finished output of `stage` under `out` (hidden partial and temporary entries aside).
fn output_of(out: &Path, stage: &str) -> PathBuf {
    let dir = out.join("stages").join(stage);
    let mut found: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| !p.file_name().unwrap().to_string_lossy().starts_with('.'))
        .collect();
    assert_eq!(found.len(), 1, "{found:?}");
    found.pop().unwrap()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let path = entry.unwrap().path();
        let target = to.join(path.file_name().unwrap());
        if path.is_dir() {
            copy_dir(&path, &target);
        } else {
            std::fs::copy(&path, &target).unwrap();
        }
    }
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap()))
        .collect();
    out.sort();
    out
}

#[test]
fn a_deploy_stage_resumed_from_its_kept_episodes_writes_the_uninterrupted_output() {
    let clean = scratch("resume-clean");
    let status = pacl().args(smoke(&clean)).status().unwrap();
    assert!(status.success());
    let deploy = output_of(&clean, "deploy");
    let key = deploy.file_name().unwrap().to_string_lossy().into_owned();
    let partial = |out: &Path| out.join("stages").join("deploy").join(format!(".partial-{key}"));
    assert!(!partial(&clean).exists(), "the partial directory goes once the output is in place");

    // A run killed after three deployment episodes: its demos and pretrain outputs, and the
    // three episodes the deploy stage had kept.
    let resumed = scratch("resume-resumed");
    for stage in ["demos", "pretrain"] {
        let done = output_of(&clean, stage);
        copy_dir(&done, &resumed.join("stages").join(stage).join(done.file_name().unwrap()));
    }
    let episodes = files(&deploy.join("episodes"));
    assert_eq!(episodes.len(), 6);
    let kept = partial(&resumed).join("episodes");
    std::fs::create_dir_all(&kept).unwrap();
    for (name, bytes) in &episodes[..3] {
        std::fs::write(kept.join(name), bytes).unwrap();
    }

    let output = pacl().args(smoke(&resumed)).output().unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let log = std::fs::read_to_string(resumed.join("quickstart").join("pacl.log")).unwrap();
    assert!(log.contains("resuming") && log.contains("kept=3"), "{log}");
    assert!(!partial(&resumed).exists());
    let again = output_of(&resumed, "deploy");
    assert_eq!(files(&again.join("episodes")), episodes, "the episode files, byte for byte");
    assert_eq!(std::fs::read(again.join("summary.json")).unwrap(), std::fs::read(deploy.join("summary.json")).unwrap());
    // And what follows from them: the same evaluations.
    let metrics = |out: &Path| -> Vec<serde_json::Value> {
        let dir = out.join("stages").join("evaluate");
        let mut all: Vec<serde_json::Value> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.is_dir() && !p.file_name().unwrap().to_string_lossy().starts_with('.'))
            .map(|p| {
                let mut v: serde_json::Value =
                    serde_json::from_str(&std::fs::read_to_string(p.join("metrics.json")).unwrap()).unwrap();
                v.as_object_mut().unwrap().remove("seconds");
                v
            })
            .collect();
        all.sort_by_key(|v| v.to_string());
        all
    };
    assert_eq!(metrics(&resumed), metrics(&clean));
}
