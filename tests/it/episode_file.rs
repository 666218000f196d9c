//! Episode files: MCAP round trip of real simulated episodes, atomic writes, clear errors.

use pacl::episode_file::{EpisodeFileError, read_dir, read_episode, write_episode};
use pacl::sim::{self, Profile, TaskId};

fn tempdir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("pacl-it-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn episodes_round_trip_through_mcap_bit_for_bit() {
    let dir = tempdir("roundtrip");
    let episodes = sim::collect_demos(TaskId::Lift, 2, 5, Profile::Worse, 1).unwrap();
    for (i, episode) in episodes.iter().enumerate() {
        write_episode(&dir.join(format!("ep{i}.mcap")), episode).unwrap();
    }
    let back = read_dir(&dir).unwrap();
    assert_eq!(back, episodes);
    // Nothing but the episode files is left behind.
    let names: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names.len(), 2, "{names:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn truncated_and_foreign_files_fail_naming_the_file() {
    let dir = tempdir("bad");
    let episode = sim::collect_demos(TaskId::Lift, 1, 1, Profile::Okay, 1).unwrap().remove(0);
    let good = dir.join("good.mcap");
    write_episode(&good, &episode).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let truncated = dir.join("truncated.mcap");
    std::fs::write(&truncated, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let foreign = dir.join("foreign.mcap");
    std::fs::write(&foreign, b"this is not an MCAP file at all").unwrap();
    for path in [&truncated, &foreign] {
        let err = read_episode(path).unwrap_err();
        assert!(matches!(err, EpisodeFileError::Mcap { .. } | EpisodeFileError::Format { .. }));
        assert!(err.to_string().contains(path.to_str().unwrap()), "{err}");
    }
    let missing = dir.join("missing.mcap");
    assert!(read_episode(&missing).unwrap_err().to_string().contains("missing.mcap"));
    std::fs::remove_dir_all(&dir).unwrap();
}
