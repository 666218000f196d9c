#!/usr/bin/env python3
"""`pacl bench sim` beside the same episode loop in robosuite 1.5.2, on one core (issue 11, item 6).

The episode loop: pacl's scripted `okay` operator's episodes (`pacl demos`), each a reset and its
control steps until success or the horizon. `pacl bench sim --task T --json` runs it closed loop;
here robosuite replays the same episodes' actions open loop (reset, then `env.step` per action,
robosuite's own OSC_POSE at every substep, observations and its success check), built as
robomimic evaluates the task (see robosuite_parity.py). Both run pinned to one core
(`taskset -c CORE`, one BLAS/OpenMP thread), alternated `--rounds` times in one run, and both are
reported per CPU second of the process as well as per wall-clock second (a shared machine's
wall clock understates either). The last two columns: robosuite's control steps per CPU second
spent inside MuJoCo's own stepping (`mj_step1` and `mj_step2`: its physics alone, Python left
out), and pacl's whole loop against that.

    tools/parity/.venv/bin/python tools/parity/robosuite_speed.py --pacl target/debug/pacl
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[var] = "1"
os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from robosuite_parity import make_env  # noqa: E402


def pacl_out(binary, *args, core):
    done = subprocess.run(["taskset", "-c", str(core), binary, *args], capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"pacl {' '.join(args)} failed ({done.returncode}):\n{done.stderr}")
    return done.stdout


def episodes_of(binary, task, steps, workdir, core):
    """The actions of scripted `okay` episodes of `task`, enough for `steps` control steps."""
    n = 4
    while True:
        out = Path(workdir) / f"{task}_{n}"
        pacl_out(binary, "demos", "--task", task, "--episodes", str(n), "--seed", "0", "--profile", "okay", "--jobs", "1", "--out", str(out), core=core)
        episodes = []
        for path in sorted(out.glob("*.mcap")):
            lines = pacl_out(binary, "replay", "--task", task, "--json", "--episode", str(path), core=core).splitlines()
            episodes.append([json.loads(line)["action"] for line in lines[1:]])
        if sum(map(len, episodes)) >= steps:
            return episodes
        n *= 2


def robosuite_rate(task, episodes, steps, hard_reset):
    env = make_env(task, hard_reset=hard_reset)
    env.reset()
    # Warm up (numba compiles robosuite's transforms on first use).
    for a in episodes[0][:10]:
        env.step(np.asarray(a))
    # The CPU time spent inside MuJoCo's own stepping: robosuite's `env.step` calls `MjSim.step1`
    # and `step2` per substep (`lite_physics`, its default; `step` without it), and the rest of an
    # `env.step` is robosuite's Python (controllers, observables).
    physics = [0.0]

    def timed(call):
        def wrapper(*args, **kwargs):
            t = time.process_time()
            out = call(*args, **kwargs)
            physics[0] += time.process_time() - t
            return out

        return wrapper

    for name in ("step", "step1", "step2"):
        setattr(env.sim, name, timed(getattr(env.sim, name)))
    done = 0
    wall, cpu = time.perf_counter(), time.process_time()
    while done < steps:
        for actions in episodes:
            env.reset()
            for a in actions:
                env.step(np.asarray(a))
                done += 1
                if done >= steps:
                    break
            if done >= steps:
                break
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    env.close()
    return done / wall, done / cpu, done / physics[0]


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pacl", default="target/debug/pacl")
    parser.add_argument("--tasks", default="lift,can,square,transport,tool_hang")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--core", type=int, default=0)
    parser.add_argument(
        "--hard-reset",
        action="store_true",
        help="robosuite rebuilds and recompiles the scene at every reset (its default); "
        "without it resets are soft, the faster robosuite",
    )
    args = parser.parse_args()
    os.sched_setaffinity(0, {args.core})
    print(f"robosuite resets: {'hard' if args.hard_reset else 'soft'}; {args.steps} control steps per figure; core {args.core}")
    print(
        "task    round  pacl_cpu  robosuite_cpu  ratio_cpu  pacl_wall  robosuite_wall  ratio_wall  pacl_bare_cpu"
        "  robosuite_mj_step_cpu  pacl_vs_mj_step"
    )
    with tempfile.TemporaryDirectory() as workdir:
        for task in args.tasks.split(","):
            episodes = episodes_of(args.pacl, task, args.steps, workdir, args.core)
            for r in range(args.rounds):
                bench = json.loads(
                    pacl_out(args.pacl, "bench", "sim", "--task", task, "--steps", str(args.steps), "--json", core=args.core)
                    .splitlines()[-1]
                )
                rs_wall, rs_cpu, rs_physics = robosuite_rate(task, episodes, args.steps, args.hard_reset)
                pacl_cpu = bench["control_steps_per_cpu_s"]
                pacl_wall = bench["control_steps_per_s"]
                bare_cpu = bench["bare_physics_steps_per_cpu_s"] / 25
                print(
                    f"{task:<8}{r:>5} {pacl_cpu:9.0f} {rs_cpu:14.0f} {pacl_cpu / rs_cpu:10.1f}"
                    f" {pacl_wall:10.0f} {rs_wall:15.0f} {pacl_wall / rs_wall:11.1f} {bare_cpu:14.0f}"
                    f" {rs_physics:22.0f} {pacl_cpu / rs_physics:16.2f}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
