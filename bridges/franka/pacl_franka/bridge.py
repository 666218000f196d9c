"""The Franka bridge: a Franka Panda / FR3 served through the pacl robot protocol.

One session at a time (an arm serves one client). An episode is either

- a policy's (`Reset`, then `ActionChunk`s): the arm goes home, the operator is shown the
  reset's prompt and presses Enter when the scene is set up, the first observation goes out;
  a control thread then executes one queued action per control period (20 Hz), each through the
  bridge's own safety limits, and sends the observation after it; or
- a demonstration (`Demonstrate`): the same start, then the teleoperation device drives the arm
  at the control rate and each observation carries the (limited) action applied after it.

An episode ends when the operator labels it (`y` success, `n` failure, `u` unknown: labelled by
the operator), stops it (`x`: `unknown`, labelled by the operator), the horizon is reached
(`unknown`, nobody labelled it), the client sends `Stop` (`unknown`), or the watchdog fires: no
action within `watchdog_s` of the last observation sent holds the arm and ends the episode
`unknown` with the reason `watchdog: ...`. Every end holds the arm; so does a session that
closes or breaks.

A policy's episode in `async` mode (`Reset.mode`) runs on `pacl_bridge.realtime`'s control
loop instead: after the reset's observation it waits for the first chunk, whose arrival is step
0's tick, then one step per control period on the bridge's clock, the queued action through the
same limits or the hold (`Controller.hold` once the arm was moving; the gripper as it was). Its
watchdog: no first chunk within `watchdog_s` of the reset, or, after it, with no queued action
left, no chunk accepted within `watchdog_s` of the queue running out (the observation after its
last action) ends the episode at that tick, held, `unknown`. An operator's key halts the arm at
once; the episode's end goes out at the next tick (at once before the first chunk), as that
step's message (a hold).
"""

import logging
import queue
import threading
import time
from dataclasses import dataclass, field

from pacl_bridge.protocol import pb
from pacl_bridge.realtime import Actuator, End, Executed, RealtimeEpisode
from pacl_bridge.server import Busy, Refusal, Robot, Session, check_chunk, episode_end, message, observation

from .safety import SafetyLimits

log = logging.getLogger("pacl_franka")

ARM = "robot0"
AXES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
OUTCOMES = {"success": pb.EPISODE_OUTCOME_SUCCESS, "failure": pb.EPISODE_OUTCOME_FAILURE, "unknown": pb.EPISODE_OUTCOME_UNKNOWN}


@dataclass
class BridgeConfig:
    # A stable name of this arm (its serial number): what pacl's `robot.identity` must say.
    identity: str
    # The task the cell is set up for (`pick_cup`, ...).
    task: str
    control_hz: float = 20.0
    # An action's unit of translation / rotation per control step (robomimic's OSC_POSE scales).
    translation_scale_m: float = 0.05
    rotation_scale_rad: float = 0.5
    max_steps: int = 400
    # Sync: no action within this long after an observation went out; async: no first chunk
    # within this long of the reset, or no chunk within this long of the queue running out.
    # Either holds the arm and ends the episode.
    watchdog_s: float = 0.5
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    # Wait for the operator's Enter after the arm is home (off only for tests and dry runs).
    confirm_reset: bool = True


class FrankaRobot(Robot):
    def __init__(self, config, controller, operator, cameras=(), teleop=None, clock=time.monotonic, sleep=time.sleep):
        self.config = config
        self.controller = controller
        self.operator = operator
        self.cameras = list(cameras)
        self.teleop = teleop
        self.clock = clock
        self.sleep = sleep
        self._open = threading.Lock()
        # Actions the bridge's limits changed, over its life.
        self.clipped = 0

    def capabilities(self):
        c = self.config
        return pb.Capabilities(
            identity=c.identity,
            task=c.task,
            arms=[ARM],
            action=pb.ActionSpace(
                dim=len(AXES),
                meaning=[f"{ARM}_{a}" for a in AXES],
                translation_scale_m=c.translation_scale_m,
                rotation_scale_rad=c.rotation_scale_rad,
            ),
            control_hz=c.control_hz,
            cameras=[pb.CameraSpec(name=k.name, width=k.width, height=k.height) for k in self.cameras],
            observation_keys=[
                pb.LowDimKey(name=f"{ARM}_eef_pos", dim=3),
                pb.LowDimKey(name=f"{ARM}_eef_quat", dim=4),
                pb.LowDimKey(name=f"{ARM}_gripper_qpos", dim=2),
            ],
            success_detector=False,
            demonstrator=pb.DEMONSTRATOR_TELEOPERATED if self.teleop is not None else pb.DEMONSTRATOR_NONE,
            max_steps=c.max_steps,
            max_sessions=1,
        )

    def open(self, send):
        if not self._open.acquire(blocking=False):
            raise Busy("the arm is serving another session (max_sessions 1)")
        return FrankaSession(self, send)

    def observe(self, step, t0, applied_action=()):
        pos, quat = self.controller.pose()
        width = self.controller.gripper_width()
        low_dim = {
            f"{ARM}_eef_pos": pos,
            f"{ARM}_eef_quat": quat,
            # robosuite's convention for the Panda's two finger joints.
            f"{ARM}_gripper_qpos": [width / 2, -width / 2],
        }
        images = [(k.name, k.width, k.height, k.read()) for k in self.cameras]
        return observation(step, self.clock() - t0, low_dim, images, applied_action)


class _Episode:
    def __init__(self, kind, horizon, t0):
        self.kind = kind
        self.horizon = horizon
        self.t0 = t0
        self.steps = 0
        self.actions = queue.Queue()
        self.over = False
        self.thread = None
        # An async episode's control loop (None in sync mode and for demonstrations).
        self.realtime = None


def _operator_asked(asked):
    """The end the operator's `asked` (`Operator.take`) means."""
    what, label = asked
    if what == "stop":
        return End(pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_OPERATOR, "stopped by the operator")
    return End(OUTCOMES[label], pb.LABELLER_OPERATOR, f"operator: {label}")


class _ArmActuator(Actuator):
    """The arm under async mode's control loop: an action through the bridge's limits, or the
    hold."""

    def __init__(self, session, ep):
        self.session = session
        self.robot = session.robot
        self.ep = ep
        self._moving = False

    def execute(self, action):
        applied = self.session._apply(action)
        self._moving = True
        return Executed(self.robot.observe(0, self.ep.t0), applied)

    def hold(self, action):
        # Stopped once; after that the arm stays where it is (franky's stop motion blocks, so it
        # is not sent every period). The gripper keeps its last command.
        if self._moving:
            self.robot.controller.hold()
            self._moving = False
        return Executed(self.robot.observe(0, self.ep.t0), action)

    def poll(self):
        asked = self.robot.operator.take()
        return None if asked is None else _operator_asked(asked)

    def halt(self):
        self.robot.controller.hold()
        self._moving = False

    def observe(self):
        return self.robot.observe(0, self.ep.t0)


class FrankaSession(Session):
    def __init__(self, robot, send):
        self.robot = robot
        self.send = send
        self._lock = threading.Lock()
        self._episode = None
        self._closing = threading.Event()
        self._gripper_closed = None
        self._released = False

    # -- requests ------------------------------------------------------------------------------

    def reset(self, msg):
        prompt = msg.prompt or f"set up `{self.robot.config.task}` (seed {msg.seed})"
        self._begin("policy", msg.max_steps, prompt, msg.mode, msg.blending)

    def demonstrate(self, msg):
        if self.robot.teleop is None:
            raise Refusal.unsupported("this bridge runs without a teleoperation device (--teleop)")
        who = f" (operator `{msg.operator}`)" if msg.operator else ""
        self._begin("demo", msg.max_steps, f"demonstrate `{self.robot.config.task}` with the teleoperator{who}")

    def chunk(self, msg):
        rows = check_chunk(msg, len(AXES))
        ep = self._episode
        if ep is not None and ep.realtime is not None:
            # After the episode's end, ignored until the next reset (it was decided before the
            # client saw the end).
            ep.realtime.chunk(msg.index, msg.start_time, rows)
            return
        if ep is None or ep.kind != "policy" or ep.over:
            raise Refusal("no episode is running: send a Reset first")
        for row in rows:
            ep.actions.put(row)

    def stop(self, msg):
        ep = self._episode
        if ep is None:
            return
        if ep.realtime is not None:
            ep.realtime.stop(msg.reason)
            return
        self._finish(ep, pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_NONE, f"stopped: {msg.reason}")
        self._join(ep)

    def close(self):
        self._closing.set()
        ep = self._episode
        if ep is not None:
            self._abandon(ep)
        self.robot.controller.hold()
        if not self._released:
            self._released = True
            self.robot._open.release()

    # -- episodes ------------------------------------------------------------------------------

    def _abandon(self, ep):
        """Ends `ep`'s thread without a message: the client no longer reads it."""
        if ep.realtime is not None:
            ep.realtime.abandon()
        with self._lock:
            ep.over = True
        self._join(ep)

    def _begin(self, kind, max_steps, prompt, mode=pb.CONTROL_MODE_SYNC, blending=pb.CHUNK_BLENDING_SWITCH):
        old = self._episode
        if old is not None:
            self._abandon(old)
            self._episode = None
        robot = self.robot
        robot.controller.hold()
        robot.controller.home()
        self._gripper_closed = False
        robot.operator.clear()
        if robot.config.confirm_reset and not robot.operator.wait_ready(prompt, self._closing.is_set):
            return
        horizon = robot.config.max_steps if max_steps == 0 else min(max_steps, robot.config.max_steps)
        ep = _Episode(kind, horizon, robot.clock())
        self._episode = ep
        if kind == "policy" and mode == pb.CONTROL_MODE_ASYNC:
            c = robot.config
            ep.realtime = RealtimeEpisode(
                _ArmActuator(self, ep),
                dim=len(AXES),
                control_hz=c.control_hz,
                horizon=horizon,
                horizon_end=End(pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_NONE, "horizon: not labelled by the operator"),
                blending=blending,
                send=self.send,
                clock=robot.clock,
                sleep=robot.sleep,
                watchdog_s=c.watchdog_s,
            )
            ep.realtime.start(robot.observe(0, ep.t0))
            return
        if kind == "policy":
            self.send(message(observation=robot.observe(0, ep.t0)))
            ep.thread = threading.Thread(target=self._run_policy, args=(ep,), daemon=True)
        else:
            ep.thread = threading.Thread(target=self._run_demo, args=(ep,), daemon=True)
        ep.thread.start()

    def _join(self, ep):
        if ep.thread is not None and ep.thread is not threading.current_thread():
            ep.thread.join(timeout=5.0)

    def _finish(self, ep, outcome, labeller, reason):
        """Holds the arm and sends the episode's end, once; False if it had ended already."""
        with self._lock:
            if ep.over:
                return False
            ep.over = True
        self.robot.controller.hold()
        last = self.robot.observe(ep.steps, ep.t0)
        self.send(episode_end(last, outcome, labeller, reason))
        log.info("episode ended after %d steps: %s", ep.steps, reason)
        return True

    def _operator_end(self, ep, asked):
        end = _operator_asked(asked)
        return self._finish(ep, end.outcome, end.labelled_by, end.reason)

    def _apply(self, row):
        """Sends one action to the arm through the limits; returns the action applied."""
        robot, c = self.robot, self.robot.config
        pos, _ = robot.controller.pose()
        action, changed = c.limits.clip(row, pos, c.control_hz, c.translation_scale_m, c.rotation_scale_rad)
        if changed:
            robot.clipped += 1
        robot.controller.move_delta(
            [v * c.translation_scale_m for v in action[0:3]],
            [v * c.rotation_scale_rad for v in action[3:6]],
            1.0 / c.control_hz,
        )
        closed = action[6] > 0
        if closed != self._gripper_closed:
            robot.controller.set_gripper(closed)
            self._gripper_closed = closed
        return action

    def _wait_period(self, ep, start):
        """Sleeps until one control period after `start`; False if the episode ended meanwhile."""
        period = 1.0 / self.robot.config.control_hz
        while not ep.over and not self._closing.is_set():
            left = start + period - self.robot.clock()
            if left <= 0:
                return True
            self.robot.sleep(min(left, 0.005))
        return False

    def _run_policy(self, ep):
        robot = self.robot
        watchdog = robot.config.watchdog_s
        last_sent = robot.clock()
        while not ep.over and not self._closing.is_set():
            asked = robot.operator.take()
            if asked is not None:
                self._operator_end(ep, asked)
                return
            try:
                row = ep.actions.get_nowait()
            except queue.Empty:
                if robot.clock() - last_sent > watchdog:
                    self._finish(
                        ep,
                        pb.EPISODE_OUTCOME_UNKNOWN,
                        pb.LABELLER_NONE,
                        f"watchdog: no action within {watchdog * 1000:.0f} ms; the arm is held",
                    )
                    return
                robot.sleep(0.002)
                continue
            start = robot.clock()
            self._apply(row)
            if not self._wait_period(ep, start):
                return
            ep.steps += 1
            asked = robot.operator.take()
            if asked is not None:
                self._operator_end(ep, asked)
                return
            if ep.steps >= ep.horizon:
                self._finish(ep, pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_NONE, "horizon: not labelled by the operator")
                return
            with self._lock:
                if ep.over:
                    return
                self.send(message(observation=robot.observe(ep.steps, ep.t0)))
            last_sent = robot.clock()

    def _run_demo(self, ep):
        robot = self.robot
        current = robot.observe(0, ep.t0)
        while not ep.over and not self._closing.is_set():
            asked = robot.operator.take()
            if asked is not None:
                self._operator_end(ep, asked)
                return
            start = robot.clock()
            applied = self._apply(robot.teleop.read())
            if not self._wait_period(ep, start):
                return
            current.applied_action.extend(applied)
            with self._lock:
                if ep.over:
                    return
                self.send(message(observation=current))
            ep.steps += 1
            if ep.steps >= ep.horizon:
                self._finish(ep, pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_NONE, "horizon: not labelled by the operator")
                return
            current = robot.observe(ep.steps, ep.t0)
