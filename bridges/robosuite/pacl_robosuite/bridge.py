"""A robosuite 1.5.2 environment served through the pacl robot protocol: one environment, one
session at a time, one process (pacl starts one per parallel environment).

The environment is built as robomimic evaluates it: Panda arms with robosuite 1.5's default
OSC_POSE composite controller (`default_panda.json`: deltas in the base frame, ×0.05 m and
×0.5 rad per unit), 20 Hz control, robomimic's `ph` horizons and, with `images=True`, its cameras
(84×84; ToolHang 240×240), rendered offscreen. Success is robosuite's own `_check_success()`,
checked after every action: the episode ends `success` at the first successful state, `failure`
at the horizon, both labelled by the detector, as in `pacl serve sim`.

Observations carry robosuite's own names, the ones robomimic's low-dim policies read and pacl's
tasks use: per arm `robotK_eef_pos` (3), `robotK_eef_quat` (4, x y z w), `robotK_gripper_qpos`
(2), and `object` (robosuite's `object-state`). Images go out as `{camera}` RGB8, top row
first (robosuite renders bottom-up; the rows are flipped).

In `async` mode (`Reset.mode`) the episode runs on `pacl_bridge.realtime`'s control loop: it
waits after the reset for the first chunk (the simulation does not step meanwhile), whose
arrival is step 0's tick, then one robosuite step per control period on the bridge's clock, the
queued action or the hold (zero motion, the grippers kept), the detector checked after each;
robosuite has no operator and no watchdog, as in `sync` mode (an async episode whose first
chunk never comes waits until the client stops it, resets or leaves).

A reset takes a seed (which seeds robosuite's generator, so the same seed gives the same start)
or an initial MuJoCo state, with the MJCF model it belongs to where the scene varies (robomimic's
`states` row and `model_file`), restored the way robomimic's `EnvRobosuite.reset_to` does.
"""

import logging
import os
import threading
from dataclasses import dataclass

import numpy as np

from pacl_bridge.protocol import pb
from pacl_bridge.realtime import Actuator, End, Executed, RealtimeEpisode
from pacl_bridge.server import Busy, Refusal, Robot, Session, check_chunk, episode_end, message, observation

log = logging.getLogger("pacl_robosuite")


@dataclass(frozen=True)
class TaskSpec:
    env_name: str
    robots: int
    horizon: int
    cameras: tuple
    image_size: int
    env_configuration: str = "default"


# pacl's task names (and robomimic's) → robosuite's environments, robomimic's ph horizons and
# image cameras (robomimic/__init__.py and its paper configs).
TASKS = {
    "lift": TaskSpec("Lift", 1, 400, ("agentview", "robot0_eye_in_hand"), 84),
    "can": TaskSpec("PickPlaceCan", 1, 400, ("agentview", "robot0_eye_in_hand"), 84),
    "square": TaskSpec("NutAssemblySquare", 1, 400, ("agentview", "robot0_eye_in_hand"), 84),
    "transport": TaskSpec(
        "TwoArmTransport",
        2,
        700,
        ("shouldercamera0", "shouldercamera1", "robot0_eye_in_hand", "robot1_eye_in_hand"),
        84,
        "single-arm-opposed",
    ),
    "tool_hang": TaskSpec("ToolHang", 1, 700, ("sideview", "robot0_eye_in_hand"), 240),
}
ALIASES = {spec.env_name: name for name, spec in TASKS.items()}
ARM_AXES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
CONTROL_HZ = 20.0
# default_panda.json's OSC_POSE output limits for an input of ±1.
TRANSLATION_SCALE_M = 0.05
ROTATION_SCALE_RAD = 0.5


def task_name(name):
    """pacl's name of a task given either its name or robosuite's (`lift`, `Lift`)."""
    if name in TASKS:
        return name
    if name in ALIASES:
        return ALIASES[name]
    known = ", ".join(f"{n} ({s.env_name})" for n, s in TASKS.items())
    raise ValueError(f"task `{name}` is not served by this bridge: one of {known}")


def env_kwargs(task, images=False):
    """The keyword arguments of `robosuite.make` for `task` as robomimic evaluates it (JSON-able:
    what a robomimic dataset records as `env_args["env_kwargs"]`, beside `env_name`)."""
    from robosuite.controllers import load_composite_controller_config

    spec = TASKS[task]
    kwargs = dict(
        robots=["Panda"] * spec.robots,
        controller_configs=load_composite_controller_config(robot="Panda"),
        has_renderer=False,
        has_offscreen_renderer=images,
        use_camera_obs=images,
        use_object_obs=True,
        reward_shaping=False,
        control_freq=int(CONTROL_HZ),
        # The bridge keeps the horizon; robosuite's own `done` never ends an episode.
        horizon=spec.horizon,
        ignore_done=True,
        hard_reset=True,
    )
    if images:
        kwargs.update(camera_names=list(spec.cameras), camera_heights=spec.image_size, camera_widths=spec.image_size)
    if spec.robots == 2:
        kwargs["env_configuration"] = spec.env_configuration
    return kwargs


def make_env(task, images=False):
    """The robosuite environment of `task` as robomimic evaluates it."""
    if not images:
        os.environ.setdefault("MUJOCO_GL", "disable")
    import robosuite

    return robosuite.make(env_name=TASKS[task].env_name, **env_kwargs(task, images))


def low_dim(obs, arms):
    """pacl's low-dim observation of a robosuite observation dict: per arm `robotK_eef_pos`,
    `robotK_eef_quat` (x y z w), `robotK_gripper_qpos`, then `object` (`object-state`)."""
    out = {}
    for arm in arms:
        for key in ("eef_pos", "eef_quat", "gripper_qpos"):
            out[f"{arm}_{key}"] = obs[f"{arm}_{key}"]
    out["object"] = obs["object-state"]
    return out


class RobosuiteRobot(Robot):
    def __init__(self, task, images=False, max_steps=0, env=None):
        self.task = task_name(task)
        self.spec = TASKS[self.task]
        self.images = images
        self.env = env if env is not None else make_env(self.task, images)
        self.max_steps = max_steps or self.spec.horizon
        self._open = threading.Lock()
        self.env.reset()
        # One step before serving: robosuite's controllers are numba functions compiled (or
        # loaded from numba's cache) at their first call, seconds that would otherwise fall in
        # a client's first step and trip its watchdog.
        self.env.step(np.zeros(7 * self.spec.robots))
        first = self._low_dim(self.env.reset())
        self._keys = [(k, len(v)) for k, v in first.items()]
        self.state_size = len(self.env.sim.get_state().flatten())

    def arms(self):
        return [f"robot{k}" for k in range(self.spec.robots)]

    def capabilities(self):
        size = self.spec.image_size
        return pb.Capabilities(
            identity=f"robosuite:{self.task}",
            task=self.task,
            arms=self.arms(),
            action=pb.ActionSpace(
                dim=7 * self.spec.robots,
                meaning=[f"{arm}_{a}" for arm in self.arms() for a in ARM_AXES],
                translation_scale_m=TRANSLATION_SCALE_M,
                rotation_scale_rad=ROTATION_SCALE_RAD,
            ),
            control_hz=CONTROL_HZ,
            cameras=[pb.CameraSpec(name=c, width=size, height=size) for c in self.spec.cameras] if self.images else [],
            observation_keys=[pb.LowDimKey(name=k, dim=d) for k, d in self._keys],
            success_detector=True,
            demonstrator=pb.DEMONSTRATOR_NONE,
            max_steps=self.max_steps,
            max_sessions=1,
        )

    def open(self, send):
        if not self._open.acquire(blocking=False):
            raise Busy("this environment is serving another session (one process per environment)")
        return RobosuiteSession(self, send)

    def _low_dim(self, obs):
        return low_dim(obs, self.arms())

    def observe(self, obs, step, applied_action=()):
        images = []
        if self.images:
            for camera in self.spec.cameras:
                rgb = np.ascontiguousarray(obs[f"{camera}_image"][::-1], dtype=np.uint8)
                images.append((camera, rgb.shape[1], rgb.shape[0], rgb.tobytes()))
        return observation(step, step / CONTROL_HZ, self._low_dim(obs), images, applied_action)


class RobosuiteActuator(Actuator):
    """One robosuite step per control tick, for `RealtimeEpisode`."""

    def __init__(self, robot):
        self.robot = robot
        self.env = robot.env

    def execute(self, action):
        applied = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        obs, _, _, _ = self.env.step(applied)
        end = End(pb.EPISODE_OUTCOME_SUCCESS, pb.LABELLER_DETECTOR, "success") if self.env._check_success() else None
        return Executed(self.robot.observe(obs, 0), [float(v) for v in applied], end)

    # The hold is a step of zero motion: the simulation goes on under it.
    hold = execute

    def observe(self):
        return self.robot.observe(self.env._get_observations(force_update=True), 0)


class RobosuiteSession(Session):
    def __init__(self, robot, send):
        self.robot = robot
        self.send = send
        self.env = robot.env
        self.steps = None
        self.horizon = 0
        # The running or last async episode (its late chunks are ignored until the next reset).
        self.realtime = None
        self._released = False

    def _leave_realtime(self):
        if self.realtime is not None:
            self.realtime.abandon()
            self.realtime = None

    def reset(self, msg):
        env = self.env
        state = list(msg.initial_state)
        if state and len(state) != self.robot.state_size:
            raise Refusal(
                f"an initial state of {len(state)} values: {self.robot.spec.env_name}'s flattened MuJoCo state has "
                f"{self.robot.state_size}"
            )
        self._leave_realtime()
        self.steps = None
        # Seed robosuite's generator in place: the placement samplers and robots hold it.
        env.rng.bit_generator.state = np.random.default_rng(msg.seed).bit_generator.state
        obs = env.reset()
        if msg.initial_model:
            env.reset_from_xml_string(env.edit_model_xml(msg.initial_model))
            env.sim.reset()
        if state:
            env.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
            env.sim.forward()
        if msg.initial_model or state:
            obs = env._get_observations(force_update=True)
        horizon = self.robot.max_steps if msg.max_steps == 0 else min(msg.max_steps, self.robot.max_steps)
        first = self.robot.observe(obs, 0)
        if msg.mode == pb.CONTROL_MODE_ASYNC:
            self.realtime = RealtimeEpisode(
                RobosuiteActuator(self.robot),
                dim=7 * self.robot.spec.robots,
                control_hz=CONTROL_HZ,
                horizon=horizon,
                horizon_end=End(pb.EPISODE_OUTCOME_FAILURE, pb.LABELLER_DETECTOR, "horizon"),
                blending=msg.blending,
                send=self.send,
            )
            self.realtime.start(first)
            return
        self.steps = 0
        self.horizon = horizon
        self.send(message(observation=first))

    def chunk(self, msg):
        rows = check_chunk(msg, 7 * self.robot.spec.robots)
        if self.realtime is not None:
            self.realtime.chunk(msg.index, msg.start_time, rows)
            return
        if self.steps is None:
            raise Refusal("no episode is running: send a Reset first")
        for row in rows:
            if self.steps is None:
                return  # the session closed meanwhile
            obs, _, _, _ = self.env.step(np.clip(np.asarray(row, dtype=np.float64), -1.0, 1.0))
            self.steps += 1
            success = bool(self.env._check_success())
            last = self.robot.observe(obs, self.steps)
            if success or self.steps >= self.horizon:
                self.steps = None
                outcome = pb.EPISODE_OUTCOME_SUCCESS if success else pb.EPISODE_OUTCOME_FAILURE
                if not self.send(episode_end(last, outcome, pb.LABELLER_DETECTOR, "success" if success else "horizon")):
                    return
                # The rest of a chunk that outlives its episode is not executed.
                return
            if not self.send(message(observation=last)):
                return

    def stop(self, msg):
        if self.realtime is not None:
            self.realtime.stop(msg.reason)
            return
        if self.steps is None:
            return
        obs = self.env._get_observations(force_update=True)
        last = self.robot.observe(obs, self.steps)
        self.steps = None
        self.send(episode_end(last, pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_NONE, f"stopped: {msg.reason}"))

    def close(self):
        self._leave_realtime()
        if not self._released:
            self._released = True
            self.steps = None
            self.robot._open.release()
