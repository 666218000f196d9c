"""A fake of the control library behind `Controller`: it records every command, in order, and
moves an ideal end effector exactly by the deltas it is sent."""

import threading


class FakeController:
    def __init__(self, home_pos=(0.5, 0.0, 0.3)):
        self.home_pos = list(home_pos)
        self.pos = list(home_pos)
        self.quat = [1.0, 0.0, 0.0, 0.0]
        self.width = 0.08
        self.commands = []
        self._lock = threading.Lock()

    def _record(self, *command):
        with self._lock:
            self.commands.append(command)

    def named(self, name):
        with self._lock:
            return [c for c in self.commands if c[0] == name]

    def pose(self):
        return list(self.pos), list(self.quat)

    def gripper_width(self):
        return self.width

    def move_delta(self, delta_pos, delta_rotvec, duration):
        self._record("move_delta", tuple(delta_pos), tuple(delta_rotvec), duration)
        self.pos = [p + d for p, d in zip(self.pos, delta_pos)]

    def set_gripper(self, closed):
        self._record("set_gripper", closed)
        self.width = 0.0 if closed else 0.08

    def hold(self):
        self._record("hold")

    def home(self):
        self._record("home")
        self.pos = list(self.home_pos)
        self.width = 0.08
