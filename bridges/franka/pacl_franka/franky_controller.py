"""`Controller` on a real Franka Panda / FR3 through franky (pip `franky-control`, over
libfranka): the only module that imports franky. Never run on hardware (docs/robot.md).

Each 20 Hz action becomes an absolute Cartesian target (the previous target moved by the
action's delta) sent as an asynchronous `CartesianMotion`, which franky's Ruckig planner
reaches within the robot's velocity, acceleration and jerk limits (scaled by
`relative_dynamics_factor`) and which the next action preempts in flight: delta-pose control
at the control rate, the way robomimic's OSC_POSE is driven, with franky's trajectory tracking
in place of an impedance law (docs/robot.md says why).
"""

import numpy as np

import franky  # noqa: F401  (pip install franky-control; needs a real-time kernel for libfranka)

from .control import Controller

# franky's (and libfranka's) home configuration, radians.
HOME_Q = [0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398]


def _rotvec_to_quat(v):
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    axis = np.asarray(v, dtype=float) / angle
    return np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]])


def _quat_mul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


class FrankyController(Controller):
    def __init__(self, host, dynamics_factor=0.15, grasp_force=20.0, gripper_speed=0.1):
        self.robot = franky.Robot(host)
        self.robot.recover_from_errors()
        self.robot.relative_dynamics_factor = dynamics_factor
        self.gripper = franky.Gripper(host)
        self.grasp_force = grasp_force
        self.gripper_speed = gripper_speed
        self._target = None

    def pose(self):
        p = self.robot.current_cartesian_state.pose.end_effector_pose
        return list(np.asarray(p.translation, dtype=float)), list(np.asarray(p.quaternion, dtype=float))

    def gripper_width(self):
        return float(self.gripper.width)

    def move_delta(self, delta_pos, delta_rotvec, duration):
        if self._target is None:
            pos, quat = self.pose()
            self._target = (np.asarray(pos), np.asarray(quat))
        pos, quat = self._target
        pos = pos + np.asarray(delta_pos, dtype=float)
        # A base-frame rotation: applied on the left.
        quat = _quat_mul(_rotvec_to_quat(delta_rotvec), quat)
        quat /= np.linalg.norm(quat)
        self._target = (pos, quat)
        motion = franky.CartesianMotion(franky.Affine(list(pos), list(quat)), franky.ReferenceType.Absolute)
        self.robot.move(motion, asynchronous=True)

    def set_gripper(self, closed):
        if closed:
            self.gripper.grasp_async(0.0, self.gripper_speed, self.grasp_force, epsilon_outer=1.0)
        else:
            self.gripper.open_async(self.gripper_speed)

    def hold(self):
        self.robot.move(franky.CartesianStopMotion(), asynchronous=False)
        self._target = None

    def home(self):
        self.robot.recover_from_errors()
        self.robot.move(franky.JointMotion(HOME_Q))
        self.gripper.open(self.gripper_speed)
        self._target = None
