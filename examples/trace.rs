use pacl::episode::Environment;
use pacl::sim::{self, demo::Operator, Profile};
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let task = &args[1];
    let n: u64 = args[2].parse().unwrap();
    let profile = Profile::parse(args.get(3).map(|s| s.as_str()).unwrap_or("okay")).unwrap();
    let verbose = args.len() > 4;
    let mut env = sim::make_env(task).unwrap();
    let mut ok = 0; let mut lens = vec![];
    for i in 0..n {
        let seed = sim::episode_seed(1, i);
        let mut op = Operator::new(task, profile, seed);
        let mut obs = env.reset(seed);
        let mut last = String::new(); let mut t = 0; let mut succ = false;
        let mut log = String::new();
        for step in 0..env.horizon() {
            let a = op.act(&obs);
            let ph = op.phase_name();
            if ph != last { log.push_str(&format!(" {step}:{ph}")); last = ph; }
            let r = env.step(&a); obs = r.observation; t = step + 1;
            if r.success { succ = true; }
            if r.done { break; }
        }
        if succ { ok += 1; }
        lens.push(t);
        if verbose || !succ { println!("ep {i} {} len {t}:{log} obj {:?} eef {:?}", if succ {"OK"} else {"FAIL"}, &obs.low_dim["object"][..3], obs.low_dim["robot0_eef_pos"]); }
    }
    println!("{task} {}: {ok}/{n} mean len {:.1}", profile.name(), lens.iter().sum::<usize>() as f64 / n as f64);
}
