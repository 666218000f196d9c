"""`python -m pacl_robosuite --task lift [--port 0] [--images]`: serves one robosuite
environment until interrupted; prints `listening on HOST:PORT` once it does (what
`pacl serve sim` prints). pacl's `backend = "robosuite"` starts it with `--exit-with-parent`."""

import argparse
import logging
import os
import signal
import threading
import time

from pacl_bridge.server import Server

from .bridge import TASKS, RobosuiteRobot


def main(argv=None):
    parent = os.getppid()  # before robosuite's seconds of building: the parent may end meanwhile
    p = argparse.ArgumentParser(prog="python -m pacl_robosuite", description=__doc__)
    p.add_argument("--task", required=True, help=f"one of {', '.join(TASKS)} (or robosuite's name: Lift, ...)")
    p.add_argument("--listen", default="127.0.0.1")
    p.add_argument("--port", type=int, default=0, help="0 picks a free port")
    p.add_argument("--images", action="store_true", help="robomimic's cameras (needs MUJOCO_GL=egl or osmesa)")
    p.add_argument("--max-steps", type=int, default=0, help="0: robomimic's horizon for the task")
    p.add_argument(
        "--exit-with-parent",
        action="store_true",
        help="stop serving once the process that started this one has ended (pacl starts its bridges so)",
    )
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    robot = RobosuiteRobot(args.task, images=args.images, max_steps=args.max_steps)
    server = Server(robot, args.listen, args.port, workers=4)
    print(f"listening on {server.address}", flush=True)
    signal.signal(signal.SIGTERM, lambda *_: server.stop(0))
    if args.exit_with_parent:
        threading.Thread(target=_stop_with_parent, args=(server, parent), daemon=True).start()
    try:
        server.wait()
    except KeyboardInterrupt:
        server.stop(0)


def _stop_with_parent(server, parent, poll_s=0.5):
    """Stops `server` once this process's parent is no longer `parent` (it ended: a killed pacl
    leaves no bridge serving, and computing, behind)."""
    while os.getppid() == parent:
        time.sleep(poll_s)
    server.stop(0)


if __name__ == "__main__":
    main()
