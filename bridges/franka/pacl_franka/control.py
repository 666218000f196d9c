"""The control library behind a small interface: what the bridge asks of the arm and gripper.

`Controller` is all the bridge uses; `FrankyController` (in `franky_controller.py`, the only
module that imports `franky`) implements it on a real Franka, and the tests' fake records every
command. Poses are in the robot's base frame, metres; quaternions are `x y z w` (robosuite's and
pacl's order).
"""


class Controller:
    def pose(self):
        """`(position[3], quaternion_xyzw[4])` of the end effector now."""
        raise NotImplementedError

    def gripper_width(self):
        """The distance between the fingers, metres."""
        raise NotImplementedError

    def move_delta(self, delta_pos, delta_rotvec, duration):
        """Start moving the end effector by `delta_pos` (m) and the rotation `delta_rotvec`
        (axis-angle, rad, base frame) from its current commanded target, over `duration`
        seconds; returns at once. A new call replaces the motion in flight."""
        raise NotImplementedError

    def set_gripper(self, closed):
        """Start closing (grasping) or opening the gripper; returns at once."""
        raise NotImplementedError

    def hold(self):
        """Stop any motion and keep the arm where it is."""
        raise NotImplementedError

    def home(self):
        """Move to the home pose and open the gripper; blocks until there."""
        raise NotImplementedError
