use pacl::episode::Environment;
use pacl::sim::{self, Profile, demo::Operator};
fn main() {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let (task, i, base, from, to) = (&a[0], a[1].parse::<u64>().unwrap(), a[2].parse::<u64>().unwrap(), a[3].parse::<usize>().unwrap(), a[4].parse::<usize>().unwrap());
    let mut env = sim::make_env(task).unwrap();
    let seed = sim::episode_seed(base, i);
    let mut op = Operator::new(task, Profile::Okay, seed);
    let mut obs = env.reset(seed);
    for step in 0..to {
        let act = op.act(&obs);
        if step >= from {
            let o = &obs.low_dim["object"]; let e = &obs.low_dim["robot0_eef_pos"]; let g = &obs.low_dim["robot0_gripper_qpos"];
            println!("{step:3} {:8} eef [{:.3} {:.3} {:.3}] obj [{:.3} {:.3} {:.3}] q [{:.2} {:.2} {:.2} {:.2}] rel [{:.3} {:.3} {:.3}] g [{:.3} {:.3}] a [{}]", op.phase_name(), e[0],e[1],e[2],o[0],o[1],o[2],o[3],o[4],o[5],o[6],o[7],o[8],o[9],g[0],g[1], act.iter().map(|x| format!("{x:.2}")).collect::<Vec<_>>().join(" "));
        }
        let r = env.step(&act); obs = r.observation;
        if r.done { break; }
    }
}
