//! The robot backend on loopback: the quickstart's smoke profile against `pacl serve sim` gives
//! the numbers of `backend = "sim"`, and a server killed mid-run fails the run promptly and
//! cleanly, keeping the finished episodes, a rerun against a restarted server (on a new port)
//! finishing it from the cache and the kept episodes.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

use super::{pacl, scratch};

/// A server process, killed (SIGKILL) when dropped, also when a test fails.
struct Server(Child);

impl Server {
    fn kill(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.kill();
    }
}

/// `pacl serve sim --task lift --port 0`, and the address it printed.
fn serve_lift() -> (Server, String) {
    serve("lift")
}

/// `pacl serve sim --task TASK --port 0`, and the address it printed.
fn serve(task: &str) -> (Server, String) {
    serve_with(&["--task", task])
}

/// `pacl serve sim ARGS --port 0`, and the address it printed.
fn serve_with(args: &[&str]) -> (Server, String) {
    let mut child =
        pacl().args(["serve", "sim"]).args(args).args(["--port", "0"]).stdout(Stdio::piped()).spawn().unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let address = line.trim().strip_prefix("listening on ").unwrap_or_else(|| panic!("printed {line:?}")).to_string();
    assert!(address.starts_with("127.0.0.1:"), "{address}");
    (Server(child), address)
}

/// The smoke run's arguments, against the robot at `address` when given.
fn smoke(out: &Path, robot: Option<&str>, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> =
        ["run", "experiments/quickstart.toml", "--profile", "smoke", "-q", "--out"].map(String::from).to_vec();
    args.push(out.to_str().unwrap().to_string());
    if let Some(address) = robot {
        for set in [
            "backend=\"robot\"".to_string(),
            format!("robot.address=\"{address}\""),
            "robot.identity=\"sim:lift\"".into(),
            // Loose enough never to bind: the simulator's actions reach 1 m/s and 17 rad/s.
            "robot.max_linear_speed=2.0".into(),
            "robot.max_angular_speed=20.0".into(),
        ] {
            args.extend(["--set".to_string(), set]);
        }
    }
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

/// Every `metrics.json` of the evaluate stages and `summary.json` of the collections, by stage,
/// without the timings: what a run measured.
fn measured(out: &Path) -> Vec<(String, Value)> {
    let mut found = Vec::new();
    for (stage, file) in [("demos", "summary.json"), ("deploy", "summary.json"), ("evaluate", "metrics.json")] {
        let dir = out.join("stages").join(stage);
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path().join(file);
            let mut value: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
            value.as_object_mut().unwrap().remove("seconds");
            found.push((stage.to_string(), value));
        }
    }
    found.sort_by_key(|(stage, v)| (stage.clone(), v.to_string()));
    found
}

/// The episodes of the run's one deploy stage, in episode order.
fn deployed(out: &Path) -> Vec<pacl::episode::Episode> {
    let dir = out.join("stages").join("deploy");
    let stage = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).find(|p| p.is_dir()).unwrap();
    let mut episodes = pacl::episode_file::read_dir(&stage.join("episodes")).unwrap();
    episodes.sort_by_key(|e| e.meta.episode_id);
    episodes
}

#[test]
fn the_smoke_profile_against_serve_sim_gives_the_simulators_numbers() {
    let (mut server, address) = serve_lift();
    let (sim_out, robot_out) = (scratch("robot-smoke-sim"), scratch("robot-smoke-robot"));
    let status = pacl().args(smoke(&sim_out, None, &[])).status().unwrap();
    assert!(status.success());
    let output = pacl().args(smoke(&robot_out, Some(&address), &[])).output().unwrap();
    server.kill();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let (sim, robot) = (measured(&sim_out), measured(&robot_out));
    assert_eq!(sim.len(), 4, "demos, deploy and two evaluations: {sim:?}");
    assert_eq!(sim, robot);
    // The deployment episodes, step by step: the same observations and actions, bit for bit
    // (their metadata names the pretrain stage, whose key records the backend).
    let (sim, robot) = (deployed(&sim_out), deployed(&robot_out));
    assert_eq!(sim.len(), 6);
    for (s, r) in sim.iter().zip(&robot) {
        assert_eq!((s.meta.seed, s.outcome, &s.low_dim, &s.actions), (r.meta.seed, r.outcome, &r.low_dim, &r.actions));
        // The robot's own record, read back from the file: identity, labeller, timing, chunks.
        assert!(s.robot.is_none() && s.labelled_by.is_none(), "simulated episodes are as before");
        let record = r.robot.as_ref().expect("a robot record");
        assert_eq!((record.identity.as_str(), record.mode.as_str()), ("sim:lift", "sync"));
        assert_eq!(r.labelled_by, Some(pacl::episode::Labeller::Detector));
        assert!(r.meta.producer.starts_with("pretrain:"), "{}", r.meta.producer);
        let steps = r.len() as u64;
        assert_eq!((record.control_period_ms.count, record.chunks_sent, record.chunks_dropped), (steps, steps, 0));
        assert_eq!(record.inference_ms.count, steps.div_ceil(8), "one decision per 8-step chunk");
        assert!(record.inference_ms.p99 > 0.0 && record.inference_ms.max >= record.inference_ms.p99);
    }
    // The robot's evaluation episodes are kept as episode files too.
    for entry in std::fs::read_dir(robot_out.join("stages").join("evaluate")).unwrap() {
        let dir = entry.unwrap().path();
        let episodes = pacl::episode_file::read_dir(&dir.join("episodes")).unwrap();
        assert!(!episodes.is_empty() && episodes.iter().all(|e| e.robot.is_some()), "{}", dir.display());
    }
}

/// `robot.mode = "async"`: the whole smoke run against `pacl serve sim`, the robot executing at
/// 20 Hz on its own clock while the policy decides (default `--jobs`: the stages share the
/// server's sessions).
#[test]
fn the_smoke_profile_runs_in_async_mode_at_the_control_rate() {
    let (mut server, address) = serve_lift();
    let out = scratch("robot-smoke-async");
    let output = pacl().args(smoke(&out, Some(&address), &["--set", "robot.mode=\"async\""])).output().unwrap();
    server.kill();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert_eq!(measured(&out).len(), 4, "demos, deploy and two evaluations");
    let episodes = deployed(&out);
    assert_eq!(episodes.len(), 6);
    for e in &episodes {
        let record = e.robot.as_ref().expect("a robot record");
        assert_eq!((record.identity.as_str(), record.mode.as_str()), ("sim:lift", "async"));
        assert_eq!(e.labelled_by, Some(pacl::episode::Labeller::Detector));
        let steps = e.len() as u64;
        assert_eq!(record.control_period_ms.count, steps);
        // A chunk at the start, then one whenever half of the 8 queued actions are left.
        assert!(record.chunks_sent >= steps.div_ceil(8) && record.chunks_sent <= steps.div_ceil(4) + 1, "{record:?}");
        assert_eq!(record.inference_ms.count, record.chunks_sent);
        // On the robot's clock: the loop's periods average the 50 ms of 20 Hz.
        assert!((record.control_period_ms.mean - 50.0).abs() < 10.0, "{record:?}");
    }
}

/// `task` may be a robot's own task (`pick_cup`): the whole smoke run against the Lift
/// simulation standing in for a robot set up for it (`pacl serve sim --serve-as pick_cup`),
/// nothing in the pipeline asking the simulator for the task; a robot set up for another task
/// is refused by name.
#[test]
fn a_robots_own_task_runs_against_a_robot_set_up_for_it() {
    let (mut server, address) = serve_with(&["--task", "lift", "--serve-as", "pick_cup"]);
    let out = scratch("robot-own-task");
    let own = |task: &str| {
        let mut args = smoke(&out, Some(&address), &[]);
        for set in [format!("task=\"{task}\""), "robot.identity=\"sim:pick_cup\"".into()] {
            args.extend(["--set".to_string(), set]);
        }
        args
    };
    let refused = pacl().args(own("stack_cup")).output().unwrap();
    assert!(!refused.status.success());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(stderr.contains("it is set up for task `pick_cup`, the experiment's is `stack_cup`"), "{stderr}");
    let output = pacl().args(own("pick_cup")).output().unwrap();
    server.kill();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert_eq!(measured(&out).len(), 4, "demos, deploy and two evaluations");
    let episodes = deployed(&out);
    assert_eq!(episodes.len(), 6);
    for e in &episodes {
        assert_eq!(e.meta.task, "pick_cup");
        assert_eq!(e.robot.as_ref().expect("a robot record").identity, "sim:pick_cup");
    }
}

#[test]
fn a_server_killed_mid_run_fails_it_promptly_and_a_restarted_one_finishes_it() {
    let (mut server, address) = serve_lift();
    let out = scratch("robot-kill");
    // More evaluation episodes, so that the server is killed while they run.
    let extra = ["--set", "eval.episodes=200"];
    let mut run = pacl().args(smoke(&out, Some(&address), &extra)).stderr(Stdio::piped()).spawn().unwrap();
    // Kill the server once an evaluation has kept a finished episode (in its partial directory).
    let evaluate = out.join("stages").join("evaluate");
    let kept = |evaluate: &Path| -> usize {
        let Ok(entries) = std::fs::read_dir(evaluate) else { return 0 };
        entries
            .map(|e| e.unwrap().path())
            .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with(".partial-"))
            .filter_map(|p| std::fs::read_dir(p.join("episodes")).ok())
            .map(|files| files.filter(|f| f.as_ref().unwrap().path().extension().is_some_and(|x| x == "mcap")).count())
            .sum()
    };
    let started = Instant::now();
    while kept(&evaluate) == 0 {
        assert!(run.try_wait().unwrap().is_none(), "the run ended before the server was killed");
        assert!(started.elapsed() < Duration::from_secs(300), "no evaluation episode was kept");
        std::thread::sleep(Duration::from_millis(20));
    }
    server.kill();
    let killed = Instant::now();
    let output = run.wait_with_output().unwrap();
    assert!(killed.elapsed() < Duration::from_secs(30), "the run took {:?} to fail", killed.elapsed());
    let finished = kept(&evaluate);
    assert!(finished >= 1, "the finished evaluation episodes are kept");
    assert_eq!(output.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&output.stderr);
    // Killed mid-episode the connection is lost; on a machine so loaded that an evaluation had
    // not connected yet, it cannot connect: either way the stage fails at once, naming the robot.
    let lost = format!("the connection to the robot at {address} was lost");
    let refused = format!("could not connect to the robot at {address}");
    assert!(stderr.contains(&lost) || stderr.contains(&refused), "{stderr}");

    // A new server on a new port: the stages done before the kill are reused, the rest run.
    let (mut server, moved) = serve_lift();
    assert_ne!(moved, address);
    let rerun = pacl().args(smoke(&out, Some(&moved), &extra)).output().unwrap();
    server.kill();
    assert!(rerun.status.success(), "{}", String::from_utf8_lossy(&rerun.stderr));
    let stdout = String::from_utf8_lossy(&rerun.stdout);
    assert!(!stdout.contains(" 0 were cached"), "the new address kept the cache: {stdout}");
    // The evaluations resumed at their next episode, and their partial directories are gone.
    let log = std::fs::read_to_string(out.join("quickstart").join("pacl.log")).unwrap();
    assert!(log.contains("resuming: episodes finished by an earlier attempt"), "{log}");
    assert_eq!(kept(&evaluate), 0);
}

/// `pacl serve sim --cameras`: without the `render` feature refused by name; with it, every
/// observation the client receives carries each camera's frame, exactly the frame the same
/// simulation renders in process.
#[test]
fn served_cameras_need_the_render_feature_or_reach_the_client_as_rendered() {
    use pacl::episode::Environment;
    use pacl::robot::client::{RobotEnv, RobotSettings, SafetyLimits};
    use pacl::robot::{Blending, ControlMode, sim_server::SimRobot, wire};
    use pacl::sim::{self, Cameras, TaskId};
    let names = ["agentview", "robot0_eye_in_hand"];
    let cameras = Cameras { names: names.map(String::from).to_vec(), width: 32, height: 24, every_step: true };
    let robot = SimRobot::new(TaskId::Lift, 1).unwrap().with_cameras(cameras.clone());
    if !cfg!(feature = "render") {
        let err = robot.err().expect("cameras refused without the render feature").to_string();
        assert!(err.contains("--features render"), "{err}");
        let out =
            pacl().args(["serve", "sim", "--task", "lift", "--port", "0", "--cameras", "agentview"]).output().unwrap();
        assert_eq!(out.status.code(), Some(1));
        assert!(String::from_utf8_lossy(&out.stderr).contains("--features render"));
        return;
    }
    let server =
        wire::spawn(std::sync::Arc::new(robot.unwrap()), std::net::TcpListener::bind("127.0.0.1:0").unwrap()).unwrap();
    let address = server.address.to_string();
    let settings = RobotSettings {
        addresses: vec![address.clone()],
        identity: "sim:lift".into(),
        task: "lift".into(),
        control_hz: 20.0,
        max_steps: 5,
        limits: SafetyLimits { max_linear_speed: 10.0, max_angular_speed: 100.0, workspace: None },
        watchdog: Duration::from_secs(5),
        grace: Duration::from_secs(5),
        mode: ControlMode::Sync,
        blending: Blending::Switch,
        queue_threshold: 0.5,
        ask: None,
    };
    let mut remote = RobotEnv::open(settings, &address).unwrap();
    assert_eq!(remote.capabilities().cameras.iter().map(|c| c.name.as_str()).collect::<Vec<_>>(), names);
    let compiled = sim::compile(TaskId::Lift).unwrap();
    let mut local = cameras.apply(sim::SimEnv::new(&compiled)).unwrap();
    let (mut got, mut want) = (remote.reset(3), local.reset(3));
    for step in 0..4 {
        for name in names {
            let (g, w) = (&got.images[name], &want.images[name]);
            assert_eq!((g.width, g.height, g.rgb.len()), (32, 24, 32 * 24 * 3), "{name} at step {step}");
            assert!(g.rgb == w.rgb, "{name} at step {step}: the served frame is not the rendered one");
            assert!(g.rgb.iter().any(|&b| b != g.rgb[0]), "{name} is blank");
        }
        let action = [0.3, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
        (got, want) = (remote.step(&action).observation, local.step(&action).observation);
    }
}

/// `pacl serve sim --task transport` describes both arms over the wire: 14 action entries,
/// robot0's then robot1's, and both arms' observation keys.
#[test]
fn serve_sim_describes_transports_two_arms() {
    let (mut server, address) = serve("transport");
    let caps = pacl::robot::wire::describe(&address, Duration::from_secs(10), pacl::robot::PROTOCOL_VERSION).unwrap();
    server.kill();
    assert_eq!(
        (caps.identity.as_str(), caps.arms.clone()),
        ("sim:transport", vec!["robot0".to_string(), "robot1".into()])
    );
    assert_eq!((caps.action.dim, caps.action.meaning.len()), (14, 14));
    assert_eq!((caps.action.meaning[7].as_str(), caps.max_steps), ("robot1_dx", 700));
    let keys: std::collections::BTreeMap<_, _> = caps.observation_keys.iter().cloned().collect();
    assert_eq!((keys["robot1_eef_pos"], keys["robot1_gripper_qpos"], keys["object"]), (3, 2, 41));
}
