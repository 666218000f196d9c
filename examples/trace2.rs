use pacl::episode::Environment;
use pacl::sim::{self, demo::Operator, Profile};
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let task = &args[1];
    let i: u64 = args[2].parse().unwrap();
    let profile = Profile::parse(&args[3]).unwrap();
    let mut env = sim::make_env(task).unwrap();
    let seed = sim::episode_seed(1, i);
    let mut op = Operator::new(task, profile, seed);
    let mut obs = env.reset(seed);
    for step in 0..(args[4].parse::<usize>().unwrap()) {
        let a = op.act(&obs);
        let o = &obs.low_dim["object"]; let e = &obs.low_dim["robot0_eef_pos"]; let g = &obs.low_dim["robot0_gripper_qpos"];
        println!("{step:3} {:8} eef [{:.3} {:.3} {:.3}] obj [{:.3} {:.3} {:.3}] g [{:.3} {:.3}] a [{}]", op.phase_name(), e[0],e[1],e[2],o[0],o[1],o[2],g[0],g[1], a.iter().map(|x| format!("{x:.2}")).collect::<Vec<_>>().join(" "));
        let r = env.step(&a); obs = r.observation;
        if r.done { break; }
    }
}
