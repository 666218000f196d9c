"""`python -m pacl_franka --host FCI_IP --identity SERIAL --task pick_cup [--port 50051]`:
serves the arm until interrupted; prints `listening on HOST:PORT` once it does."""

import argparse
import logging
import signal

from pacl_bridge.server import Server

from .bridge import BridgeConfig, FrankaRobot
from .cameras import open_camera
from .operator import Operator, TerminalKeys
from .safety import SafetyLimits


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m pacl_franka", description=__doc__)
    p.add_argument("--host", required=True, help="the arm's FCI address (the control box's IP)")
    p.add_argument("--identity", required=True, help="a stable name of this arm (its serial): pacl's robot.identity")
    p.add_argument("--task", required=True, help="the task the cell is set up for (pick_cup, stack_cup, ...)")
    p.add_argument("--listen", default="127.0.0.1", help="address to serve on (default loopback)")
    p.add_argument("--port", type=int, default=50051, help="0 picks a free port")
    p.add_argument("--max-steps", type=int, default=400)
    p.add_argument(
        "--watchdog-ms",
        type=float,
        default=500.0,
        help="hold the arm and end the episode when no action comes this long after an observation (sync), "
        "or no chunk this long after the queue ran out (async)",
    )
    p.add_argument("--workspace-min", type=float, nargs=3, default=list(SafetyLimits.workspace_min))
    p.add_argument("--workspace-max", type=float, nargs=3, default=list(SafetyLimits.workspace_max))
    p.add_argument("--max-linear-speed", type=float, default=SafetyLimits.max_linear_speed, help="m/s")
    p.add_argument("--max-angular-speed", type=float, default=SafetyLimits.max_angular_speed, help="rad/s")
    p.add_argument("--camera", action="append", default=[], help="NAME=realsense|v4l2:DEVICE:WIDTHxHEIGHT (repeatable)")
    p.add_argument("--teleop", choices=["spacemouse", "keyboard", "none"], default="keyboard")
    p.add_argument("--dynamics-factor", type=float, default=0.15, help="franky's relative_dynamics_factor")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")

    from .franky_controller import FrankyController

    operator = Operator()
    TerminalKeys(operator).start()
    teleop = None
    if args.teleop == "keyboard":
        from .teleop import KeyboardTeleop

        teleop = KeyboardTeleop(operator)
    elif args.teleop == "spacemouse":
        from .teleop import SpaceMouse

        teleop = SpaceMouse()
    config = BridgeConfig(
        identity=args.identity,
        task=args.task,
        max_steps=args.max_steps,
        watchdog_s=args.watchdog_ms / 1000.0,
        limits=SafetyLimits(
            workspace_min=tuple(args.workspace_min),
            workspace_max=tuple(args.workspace_max),
            max_linear_speed=args.max_linear_speed,
            max_angular_speed=args.max_angular_speed,
        ),
    )
    controller = FrankyController(args.host, dynamics_factor=args.dynamics_factor)
    cameras = [open_camera(spec) for spec in args.camera]
    robot = FrankaRobot(config, controller, operator, cameras, teleop)
    server = Server(robot, args.listen, args.port, workers=4)
    print(f"listening on {server.address}", flush=True)
    signal.signal(signal.SIGTERM, lambda *_: server.stop())
    try:
        server.wait()
    except KeyboardInterrupt:
        pass
    finally:
        controller.hold()
        server.stop()
        for camera in cameras:
            camera.close()


if __name__ == "__main__":
    main()
