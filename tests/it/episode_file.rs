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

/// An episode file of schema version 1 (images as `foxglove.RawImage` JSON with base64 data),
/// written by pacl before version 2: still read, its frames exactly the ones it stored (3 steps,
/// two 4×3 cameras, pixel `i` of step `t` and camera `c` = `7i + 31t + 101c` mod 256).
#[test]
fn episodes_of_schema_version_1_are_still_read() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/episode_v1_raw_image.mcap");
    let episode = read_episode(&path).unwrap();
    assert_eq!((episode.meta.schema_version, episode.len()), (1, 3));
    assert_eq!(episode.images.keys().collect::<Vec<_>>(), ["agentview", "robot0_eye_in_hand"]);
    for (c, frames) in episode.images.values().enumerate() {
        for (t, image) in frames.iter().enumerate() {
            let expected: Vec<u8> = (0..36u32).map(|i| (i * 7 + t as u32 * 31 + c as u32 * 101) as u8).collect();
            assert_eq!((image.width, image.height, &image.rgb), (4, 3, &expected), "camera {c}, step {t}");
        }
    }
    assert_eq!(episode.obs("robot0_eef_pos", 2), Some(&[0.2, 0.2, 0.3][..]));
    // Written again, it is a file of this build's version, with the same contents.
    let dir = tempdir("v1");
    let again = dir.join("again.mcap");
    write_episode(&again, &episode).unwrap();
    let back = read_episode(&again).unwrap();
    assert_eq!(back.meta.schema_version, pacl::episode::EPISODE_SCHEMA_VERSION);
    assert_eq!((back.images, back.low_dim, back.actions), (episode.images, episode.low_dim, episode.actions));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The frames a demonstration rendered read back from its file exactly (PNG is lossless), both
/// cameras on every step.
#[cfg(feature = "render")]
#[test]
fn cameras_recorded_in_an_episode_read_back_exactly() {
    let dir = tempdir("cameras");
    let cameras = sim::Cameras::square(&["agentview".into(), "robot0_eye_in_hand".into()], 84);
    let episode = sim::collect_demos_with(TaskId::Lift, 1, 5, Profile::Better, 1, &cameras, &|_| {}).unwrap().remove(0);
    for frames in episode.images.values() {
        assert_eq!(frames.len(), episode.len());
    }
    assert_eq!(episode.images.len(), 2);
    let path = dir.join("ep.mcap");
    write_episode(&path, &episode).unwrap();
    assert_eq!(read_episode(&path).unwrap(), episode);
    // PNG keeps files well below the raw frames' size.
    let raw = episode.len() * 2 * 84 * 84 * 3;
    let size = std::fs::metadata(&path).unwrap().len() as usize;
    assert!(size < raw / 2, "{size} bytes for {raw} bytes of frames");
    std::fs::remove_dir_all(&dir).unwrap();
}
