//! Datasets in other formats through the command line: `pacl export` of real simulated episodes
//! comes back through `data.source`'s readers with every value, and `pacl check` refuses a
//! dataset that does not fit the experiment, on `data.source`.

use std::path::Path;

use pacl::formats::{self, DatasetSource};

use crate::{pacl, root, scratch};

/// Scripted Lift demonstrations written by `pacl demos` into `dir`.
fn demos(dir: &Path, episodes: &str) -> Vec<pacl::episode::Episode> {
    let out = pacl()
        .args(["demos", "--task", "lift", "--episodes", episodes, "--seed", "7", "--jobs", "1", "--out"])
        .arg(dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    formats::read_source(&DatasetSource::EpisodeDir(dir.to_path_buf())).unwrap()
}

fn export(dir: &Path, format: &str, out: &Path) -> std::process::Output {
    pacl().arg("export").arg(dir).args(["--format", format, "--out"]).arg(out).output().unwrap()
}

#[test]
fn lerobot_export_reads_back_as_the_episodes() {
    let dir = scratch("formats-lerobot-export");
    let episodes = demos(&dir.join("demos"), "2");
    let out = dir.join("lift_lerobot");
    let run = export(&dir.join("demos"), "lerobot", &out);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    assert!(String::from_utf8_lossy(&run.stdout).starts_with("wrote 2 episodes"));
    assert_eq!(DatasetSource::parse(out.to_str().unwrap()), DatasetSource::LeRobot(out.clone()));
    assert_eq!(formats::read_source(&DatasetSource::LeRobot(out.clone())).unwrap(), episodes);
    // A second export does not write over the first.
    let again = export(&dir.join("demos"), "lerobot", &out);
    assert_eq!(again.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&again.stderr).contains("already exists"));
}

/// Camera images through `pacl export --format lerobot`: real demonstrations given synthetic
/// frames (recording rendered ones needs the `render` feature), written as episode files, come
/// back from the LeRobot export byte for byte, with every low-dim value.
#[test]
fn lerobot_export_carries_camera_images() {
    use pacl::episode::Image;
    use pacl::episode_file;
    let dir = scratch("formats-lerobot-images");
    let mut episodes = demos(&dir.join("demos"), "2");
    let recorded = dir.join("with_images");
    std::fs::create_dir_all(&recorded).unwrap();
    for (i, e) in episodes.iter_mut().enumerate() {
        let frame = |t: usize| Image {
            width: 6,
            height: 4,
            rgb: (0..72usize).map(|k| (k * 29 + t * 13 + i * 7) as u8).collect(),
        };
        e.images.insert("agentview".into(), (0..e.len()).map(frame).collect());
        episode_file::write_episode(&recorded.join(episode_file::episode_file_name(e)), e).unwrap();
    }
    let out = dir.join("lerobot");
    let run = export(&recorded, "lerobot", &out);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    assert_eq!(formats::read_source(&DatasetSource::LeRobot(out.clone())).unwrap(), episodes);
    let info = std::fs::read_to_string(out.join("meta/info.json")).unwrap();
    assert!(info.contains("\"observation.images.agentview\""), "{info}");
}

#[cfg(feature = "hdf5")]
#[test]
fn robomimic_export_reads_back_with_the_simulators_states() {
    let dir = scratch("formats-robomimic-export");
    let episodes = demos(&dir.join("demos"), "2");
    let out = dir.join("lift.hdf5");
    let run = export(&dir.join("demos"), "robomimic", &out);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let source = DatasetSource::parse(out.to_str().unwrap());
    assert_eq!(formats::read_source(&source).unwrap(), episodes);
    let summary = formats::inspect(&source).unwrap().unwrap();
    assert_eq!(summary.task_name.as_deref(), Some("Lift"));
}

#[cfg(not(feature = "hdf5"))]
#[test]
fn robomimic_needs_the_hdf5_feature_by_name() {
    let dir = scratch("formats-robomimic-not-built");
    demos(&dir.join("demos"), "1");
    let run = export(&dir.join("demos"), "robomimic", &dir.join("lift.hdf5"));
    assert_eq!(run.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&run.stderr).contains("cargo feature `hdf5`"));
    assert!(!dir.join("lift.hdf5").exists());
}

/// `pacl check` of the quickstart with `data.source` and more overrides.
fn check(source: &str, sets: &[&str]) -> (Option<i32>, String) {
    let mut cmd = pacl();
    cmd.args(["check", "experiments/quickstart.toml", "--set", &format!("data.source=\"{source}\"")]);
    for set in sets {
        cmd.args(["--set", set]);
    }
    let out = cmd.output().unwrap();
    (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn check_refuses_a_dataset_that_does_not_fit_on_data_source() {
    let fixture = "tests/fixtures/formats/lift_lerobot";
    assert!(root().join(fixture).is_dir());
    let (status, stderr) = check(fixture, &["data.human=4"]);
    assert_eq!(status, Some(0), "{stderr}");
    let (status, stderr) = check(fixture, &["data.human=4", "task=\"can\""]);
    assert_eq!(status, Some(2));
    assert!(stderr.contains("data.source") && stderr.contains("records `lift`, not task `can`"), "{stderr}");
    let (status, stderr) =
        check(fixture, &["data.human=4", "policy.obs_keys=[\"robot0_eef_pos\", \"robot0_joint_pos\"]"]);
    assert_eq!(status, Some(2));
    assert!(stderr.contains("has no observation `robot0_joint_pos`"), "{stderr}");
    let (status, stderr) = check(fixture, &["data.human=20"]);
    assert_eq!(status, Some(2));
    assert!(stderr.contains("holds 4 episodes, `data.human` asks for 20"), "{stderr}");
    let hdf5 = "tests/fixtures/formats/lift_robomimic.hdf5";
    let (status, stderr) = check(&format!("{hdf5}#better"), &["data.human=2"]);
    if formats::HDF5_BUILT {
        assert_eq!(status, Some(0), "{stderr}");
        let (status, stderr) = check(&format!("{hdf5}#better"), &["data.human=3"]);
        assert_eq!(status, Some(2));
        assert!(stderr.contains("holds 2 episodes"), "{stderr}");
    } else {
        assert_eq!(status, Some(2));
        assert!(stderr.contains("--features hdf5"), "{stderr}");
    }
}

/// The demos stage's key holds a digest of the dataset: an edited file is a new key.
#[test]
fn an_edited_dataset_changes_the_demos_key() {
    let dir = scratch("formats-digest");
    let data = dir.join("ds");
    let status = std::process::Command::new("cp")
        .arg("-r")
        .arg(root().join("tests/fixtures/formats/lift_lerobot"))
        .arg(&data)
        .status();
    assert!(status.unwrap().success());
    let key = || {
        let text = format!("name = \"t\"\ntask = \"lift\"\n[data]\nsource = \"{}\"", data.display());
        let file: pacl::config::ExperimentFile = toml::from_str(&text).unwrap();
        let exp = pacl::config::Experiment::resolve(&file, 0);
        pacl::runner::stages_of(&exp).into_iter().find(|s| s.kind == pacl::runner::StageKind::Demos).unwrap().key
    };
    let before = key();
    assert_eq!(key(), before);
    let stats = data.join("meta/stats.json");
    let text = std::fs::read_to_string(&stats).unwrap();
    std::fs::write(&stats, text.replace("-1.0", "-2.0")).unwrap();
    assert_ne!(key(), before);
}
