//! `pacl label`: an operator's outcome goes into the labels manifest beside the episode files,
//! which stay as they were; a bad episode id is invalid input naming the ids there are.

use super::{pacl, scratch};

#[test]
fn pacl_label_writes_the_manifest_beside_the_files_and_rewrites_none() {
    let dir = scratch("label");
    let out = dir.join("demos");
    let status = pacl()
        .args(["demos", "--task", "lift", "--episodes", "2", "--out", out.to_str().unwrap(), "-q"])
        .status()
        .unwrap();
    assert!(status.success());
    let files = |dir: &std::path::Path| -> Vec<(String, Vec<u8>)> {
        let mut f: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
            .map(|p| (p.display().to_string(), std::fs::read(&p).unwrap()))
            .collect();
        f.sort();
        f
    };
    let before = files(&out);
    assert_eq!(before.len(), 2);
    let output =
        pacl().args(["label", out.to_str().unwrap(), "--episode", "1", "--outcome", "failure"]).output().unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(stdout.contains("episode 1 of") && stdout.contains(": failure (was "), "{stdout}");
    assert_eq!(files(&out), before, "no episode file is rewritten");
    let manifest = pacl::episode_file::LabelManifest::read(&out).unwrap().expect("a manifest");
    let label = &manifest.labels[&1];
    assert_eq!(
        (label.outcome, label.labelled_by),
        (pacl::episode::Outcome::Failure, pacl::episode::Labeller::Operator)
    );
    let episodes = pacl::episode_file::read_dir_labelled(&out).unwrap();
    assert_eq!(episodes[1].outcome, pacl::episode::Outcome::Failure);
    assert_eq!(episodes[1].meta.seed, label.seed);

    let bad = pacl().args(["label", out.to_str().unwrap(), "--episode", "7", "--outcome", "success"]).output().unwrap();
    assert_eq!(bad.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(stderr.contains("has no episode 7 (it has: 0, 1)"), "{stderr}");
}
