//! Runs scripted operator episodes and prints each one's phase timeline: a tool for tuning the
//! demonstrators and the physics.
//!
//! `cargo run --release --example trace -- TASK EPISODES [PROFILE] [--all] [--seed S]`
//! prints failed episodes (all with `--all`) and the success count and mean length; the seeds are
//! those of `pacl demos --seed S` (default 1).

use pacl::episode::Environment;
use pacl::sim::{self, Profile, TaskId, demo::Operator};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: trace TASK EPISODES [PROFILE] [--all] [--seed S]";
    let task: TaskId = args.first().expect(usage).parse().unwrap_or_else(|e| {
        eprintln!("{e}");
        std::process::exit(2)
    });
    let n: u64 = args.get(1).and_then(|s| s.parse().ok()).expect(usage);
    let profile = args.get(2).and_then(|s| s.parse::<Profile>().ok()).unwrap_or(Profile::Okay);
    let all = args.iter().any(|a| a == "--all");
    let base_seed: u64 =
        args.iter().position(|a| a == "--seed").and_then(|i| args.get(i + 1)).and_then(|s| s.parse().ok()).unwrap_or(1);
    if let Err(e) = Operator::new(task, profile, 0) {
        eprintln!("{e}");
        std::process::exit(2)
    }
    let mut env = sim::make_env(task).expect("the scene compiles");
    let (mut successes, mut total_len) = (0, 0);
    for i in 0..n {
        let seed = sim::episode_seed(base_seed, i);
        let mut operator = Operator::new(task, profile, seed).expect("checked above");
        let mut obs = env.reset(seed);
        let (mut timeline, mut last, mut len, mut success) = (String::new(), String::new(), 0, false);
        for step in 0..env.horizon() {
            let action = operator.act(&obs);
            let phase = operator.phase_name();
            if phase != last {
                timeline.push_str(&format!(" {step}:{phase}"));
                last = phase;
            }
            let result = env.step(&action);
            obs = result.observation;
            len = step + 1;
            success |= result.success;
            if result.done {
                break;
            }
        }
        successes += success as usize;
        total_len += len;
        if all || !success {
            let at = task.object_pose_index();
            let object = &obs.low_dim["object"][at..at + 3];
            println!(
                "episode {i} {} in {len} steps:{timeline}; object at {object:?}",
                if success { "ok" } else { "FAILED" }
            );
        }
    }
    println!("{task} {profile}: {successes}/{n} successful, mean length {:.1}", total_len as f64 / n as f64);
}
