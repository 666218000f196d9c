//! Every shipped experiment is valid, at paper scale and with its profiles, and mirrors its table.

use pacl::config::{self, Overrides};

use crate::experiment_files;

#[test]
fn all_seven_experiments_ship() {
    let names: Vec<String> =
        experiment_files().iter().map(|p| p.file_stem().unwrap().to_string_lossy().into_owned()).collect();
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

#[test]
fn every_experiment_and_profile_passes_check() {
    for file in experiment_files() {
        let expanded = config::load(&file, &Overrides::default())
            .unwrap_or_else(|e| panic!("{} is invalid:\n{}", file.display(), e.rendered));
        assert!(!expanded.runs.is_empty());
        assert!(expanded.profiles.iter().any(|p| p == "smoke"), "{} has no smoke profile", file.display());
        for profile in &expanded.profiles {
            let overrides = Overrides { profile: Some(profile.clone()), ..Default::default() };
            config::load(&file, &overrides)
                .unwrap_or_else(|e| panic!("{} --profile {profile} is invalid:\n{}", file.display(), e.rendered));
        }
    }
}

#[test]
fn experiments_have_the_papers_run_counts() {
    let count = |name: &str, profile: Option<&str>| {
        let overrides = Overrides { profile: profile.map(str::to_string), ..Default::default() };
        config::load(&crate::root().join("experiments").join(format!("{name}.toml")), &overrides).unwrap().runs.len()
    };
    assert_eq!(count("square_ablation", None), 16);
    assert_eq!(count("critic_ablation", None), 16);
    assert_eq!(count("conditioning_ablation", None), 4);
    assert_eq!(count("component_ablation", None), 9);
    assert_eq!(count("component_ablation", Some("can")), 3);
    assert_eq!(count("main_results", None), 24);
    assert_eq!(count("main_results", Some("can")), 8);
    assert_eq!(count("data_composition", None), 12);
    assert_eq!(count("quickstart", None), 2);
}

#[test]
fn cli_check_accepts_every_experiment() {
    let out = crate::pacl().arg("check").args(experiment_files()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(stdout.lines().filter(|l| l.starts_with("ok: ")).count(), experiment_files().len());
}
