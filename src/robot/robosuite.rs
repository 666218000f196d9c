//! `backend = "robosuite"`: robomimic's tasks in robosuite 1.5.2 itself, through the robot
//! protocol. A rollout stage starts its own bridge processes (`python -m pacl_robosuite`, one
//! robosuite environment each, `bridges/robosuite`), drives them as [`RobotEnv`]s in `sync` mode
//! (one action sent, the observation it produced received: the stage steps exactly as it does on
//! the native simulator) and stops them when its environments are dropped. Each process watches
//! pacl too (`--exit-with-parent`), so a killed pacl leaves no bridge behind.
//!
//! [`probe`] is `pacl check`'s question: does `robosuite.python` have the bridge?

use std::collections::{HashMap, VecDeque};
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, OnceLock, mpsc};
use std::time::Duration;

use super::client::{self, RobotSettings, SafetyLimits};
use super::{Blending, ControlMode, RobotError};
use crate::config::{Experiment, Robosuite};
use crate::episode::{Environment, EnvironmentEnd, Fault, Observation, RealtimeEnvironment, RecordedStart, StepResult};

/// The line a bridge prints once it serves (what `pacl serve sim` prints too).
const LISTENING: &str = "listening on ";

/// Lines of a bridge's stderr kept for the error that says why it did not start.
const STDERR_TAIL: usize = 12;

/// Whether `python` can run the bridge: it exists and imports `pacl_robosuite.bridge` (and so
/// robosuite). Asked once per Python for the life of the process (the import takes seconds).
pub fn probe(python: &str) -> Result<(), String> {
    static ANSWERS: OnceLock<Mutex<HashMap<String, Result<(), String>>>> = OnceLock::new();
    let answers = ANSWERS.get_or_init(|| Mutex::new(HashMap::new()));
    if let Some(answer) = answers.lock().expect("lock").get(python) {
        return answer.clone();
    }
    let answer = probe_uncached(python);
    answers.lock().expect("lock").insert(python.to_string(), answer.clone());
    answer
}

fn probe_uncached(python: &str) -> Result<(), String> {
    let output = Command::new(python)
        .args(["-c", "import pacl_robosuite.bridge, robosuite; print(robosuite.__version__)"])
        .env("MUJOCO_GL", "disable")
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("cannot run the robosuite bridge's Python `{python}`: {e}"))?;
    if output.status.success() {
        return Ok(());
    }
    let stderr = String::from_utf8_lossy(&output.stderr);
    let last = stderr.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("no message");
    Err(format!("`{python}` cannot import the robosuite bridge (`pacl_robosuite`): {last}"))
}

/// The bridge processes of one rollout, stopped (killed and reaped) when dropped.
pub struct Bridges {
    children: Mutex<Vec<Child>>,
    /// `host:port` of each, in start order.
    pub addresses: Vec<String>,
}

impl Drop for Bridges {
    fn drop(&mut self) {
        for child in self.children.get_mut().expect("lock").iter_mut() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// What one starting bridge says: its address, or that its stdout closed first.
type Started = Result<String, ()>;

/// Starts `workers` bridges serving `task` with `python`, all at once, and waits until each
/// serves (at most `startup`). A bridge that exits or stays silent fails the start with its
/// command and the end of its stderr; the others are stopped.
pub fn start(python: &str, task: &str, workers: usize, startup: Duration) -> Result<Bridges, RobotError> {
    let mut bridges = Bridges { children: Mutex::new(Vec::new()), addresses: Vec::new() };
    let mut pending = Vec::new();
    let command = format!("{python} -m pacl_robosuite --task {task}");
    for _ in 0..workers.max(1) {
        let mut child = Command::new(python)
            .args(["-u", "-m", "pacl_robosuite", "--task", task, "--port", "0", "--exit-with-parent"])
            .env("MUJOCO_GL", "disable")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| RobotError::Bridge { command: command.clone(), message: format!("cannot start it: {e}") })?;
        let (tx, rx) = mpsc::channel::<Started>();
        let stdout = child.stdout.take().expect("piped stdout");
        std::thread::spawn(move || {
            let mut told = false;
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if !told && let Some(address) = line.trim().strip_prefix(LISTENING) {
                    told = tx.send(Ok(address.to_string())).is_ok();
                } else {
                    tracing::debug!(target: "pacl::robosuite", "{line}");
                }
            }
            let _ = tx.send(Err(()));
        });
        let tail = Arc::new(Mutex::new(VecDeque::new()));
        let stderr = child.stderr.take().expect("piped stderr");
        let kept = Arc::clone(&tail);
        let reader = std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                tracing::debug!(target: "pacl::robosuite", "{line}");
                let mut kept = kept.lock().expect("lock");
                if kept.len() == STDERR_TAIL {
                    kept.pop_front();
                }
                kept.push_back(line);
            }
        });
        bridges.children.get_mut().expect("lock").push(child);
        pending.push((rx, tail, reader));
    }
    let deadline = std::time::Instant::now() + startup;
    for (i, (rx, tail, reader)) in pending.into_iter().enumerate() {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        match rx.recv_timeout(left) {
            Ok(Ok(address)) => bridges.addresses.push(address),
            outcome => {
                let children = bridges.children.get_mut().expect("lock");
                let why = match outcome {
                    Err(mpsc::RecvTimeoutError::Timeout) => {
                        format!("it did not serve within {} s (robosuite.startup_s)", startup.as_secs_f64())
                    }
                    _ => {
                        let status = children[i].wait().map(|s| s.to_string()).unwrap_or_else(|e| e.to_string());
                        // Its stderr ends with it.
                        let _ = reader.join();
                        format!("it exited ({status}) before serving")
                    }
                };
                let tail: Vec<String> = tail.lock().expect("lock").iter().cloned().collect();
                let message =
                    if tail.is_empty() { why } else { format!("{why}; its stderr ends:\n{}", tail.join("\n")) };
                return Err(RobotError::Bridge { command, message });
            }
        }
    }
    tracing::info!(workers = bridges.addresses.len(), task, "robosuite bridges serving");
    Ok(bridges)
}

/// How pacl's client drives a robosuite bridge: `robosuite:TASK`'s identity, sync mode, no
/// client-side speed or workspace limits (robosuite's controller clips as robomimic's policies
/// see it), `robosuite.watchdog_ms` per step, never an operator to ask (robosuite's check
/// always gives the verdict).
pub fn settings(exp: &Experiment, rs: &Robosuite, addresses: Vec<String>) -> RobotSettings {
    RobotSettings {
        addresses,
        identity: format!("robosuite:{}", exp.task.name()),
        task: exp.task.name().to_string(),
        control_hz: 20.0,
        max_steps: exp.max_steps,
        limits: SafetyLimits { max_linear_speed: f64::INFINITY, max_angular_speed: f64::INFINITY, workspace: None },
        watchdog: Duration::from_millis(rs.watchdog_ms),
        grace: Duration::from_secs(30),
        mode: ControlMode::Sync,
        blending: Blending::Switch,
        queue_threshold: crate::config::DEFAULT_QUEUE_THRESHOLD,
        ask: None,
    }
}

/// The environments of a rollout of `n` episodes on robosuite: `robosuite.workers` bridges
/// (default `jobs`), at most `n`, started now and stopped when the last environment is dropped.
pub fn environments(exp: &Experiment, n: usize, jobs: usize) -> Result<Vec<Box<dyn Environment>>, RobotError> {
    let rs = exp.robosuite.clone().unwrap_or_default();
    let workers = rs.workers.map_or(jobs, |w| w.get() as usize).min(n).max(1);
    let bridges = Arc::new(start(&rs.python, exp.task.name(), workers, Duration::from_secs_f64(rs.startup_s))?);
    let settings = settings(exp, &rs, bridges.addresses.clone());
    Ok(client::environments(&settings, n)?
        .into_iter()
        .map(|inner| Box::new(Bridged { inner, _bridges: Arc::clone(&bridges) }) as Box<dyn Environment>)
        .collect())
}

/// An environment on a bridge this process started, keeping the bridges alive while it lives.
struct Bridged {
    inner: Box<dyn Environment>,
    _bridges: Arc<Bridges>,
}

impl Environment for Bridged {
    fn action_dim(&self) -> usize {
        self.inner.action_dim()
    }
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }
    fn control_hz(&self) -> f64 {
        self.inner.control_hz()
    }
    fn reset(&mut self, seed: u64) -> Observation {
        self.inner.reset(seed)
    }
    fn step(&mut self, action: &[f32]) -> StepResult {
        self.inner.step(action)
    }
    fn reset_to_state(&mut self, seed: u64, start: &RecordedStart) -> Option<Observation> {
        self.inner.reset_to_state(seed, start)
    }
    fn take_fault(&mut self) -> Option<Fault> {
        self.inner.take_fault()
    }
    fn episode_end(&mut self) -> Option<EnvironmentEnd> {
        self.inner.episode_end()
    }
    fn realtime(&mut self) -> Option<&mut dyn RealtimeEnvironment> {
        self.inner.realtime()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh scratch directory for one test.
    fn scratch(test: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("pacl-robosuite-{test}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// A stand-in for the bridge's Python: a shell script that prints what it is given.
    fn script(dir: &std::path::Path, name: &str, body: &str) -> String {
        use std::os::unix::fs::PermissionsExt;
        let path = dir.join(name);
        std::fs::write(&path, format!("#!/bin/sh\n{body}\n")).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).unwrap();
        path.to_str().unwrap().to_string()
    }

    #[test]
    fn a_python_without_the_bridge_is_refused_with_its_error() {
        let err = probe("/nonexistent/bin/python").unwrap_err();
        assert!(err.contains("cannot run the robosuite bridge's Python `/nonexistent/bin/python`"), "{err}");
        let dir = scratch("probe");
        let python =
            script(&dir, "python", "echo \"ModuleNotFoundError: No module named 'pacl_robosuite'\" >&2; exit 1");
        let err = probe(&python).unwrap_err();
        assert!(err.ends_with("cannot import the robosuite bridge (`pacl_robosuite`): ModuleNotFoundError: No module named 'pacl_robosuite'"), "{err}");
        let ok = script(&dir, "ok", "exit 0");
        assert_eq!(probe(&ok), Ok(()));
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn bridges_start_with_their_address_and_failures_say_why() {
        let dir = scratch("start");
        // Arguments as pacl passes them, then the line a bridge prints; it serves until killed.
        let serving = script(
            &dir,
            "serving",
            "[ \"$*\" = \"-u -m pacl_robosuite --task lift --port 0 --exit-with-parent\" ] || exit 3\n\
             [ \"$MUJOCO_GL\" = disable ] || exit 4\necho warming up; echo 'listening on 127.0.0.1:4567'; exec sleep 60",
        );
        let bridges = start(&serving, "lift", 2, Duration::from_secs(20)).unwrap();
        assert_eq!(bridges.addresses, ["127.0.0.1:4567", "127.0.0.1:4567"]);
        let pids: Vec<u32> = bridges.children.lock().unwrap().iter().map(Child::id).collect();
        drop(bridges);
        for pid in pids {
            assert!(!std::path::Path::new(&format!("/proc/{pid}")).exists(), "bridge {pid} stopped and reaped");
        }

        let failing = script(&dir, "failing", "echo 'ValueError: task `lift` is not served' >&2; exit 2");
        let Err(RobotError::Bridge { command, message }) = start(&failing, "lift", 1, Duration::from_secs(20)) else {
            panic!("a bridge that exits must fail the start");
        };
        assert_eq!(command, format!("{failing} -m pacl_robosuite --task lift"));
        assert!(message.starts_with("it exited (exit status: 2) before serving"), "{message}");
        assert!(message.ends_with("ValueError: task `lift` is not served"), "{message}");

        let silent = script(&dir, "silent", "exec sleep 60");
        let Err(RobotError::Bridge { message, .. }) = start(&silent, "lift", 1, Duration::from_millis(300)) else {
            panic!("a silent bridge must fail the start");
        };
        assert_eq!(message, "it did not serve within 0.3 s (robosuite.startup_s)");
        let _ = std::fs::remove_dir_all(dir);
    }
}
