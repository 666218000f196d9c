"""Teleoperation devices: `read()` gives the operator's action for this control step, 7 numbers
in [-1, 1] (translation, axis-angle rotation, gripper: +1 closed, -1 open), in the robot's base
frame, the same layout as a policy's action.

- `SpaceMouse`: a 3Dconnexion SpaceMouse through `pyspacemouse` (optional import); its left
  button toggles the gripper.
- `KeyboardTeleop`: keys at the bridge's terminal (through the `Operator`): `w/s` ±x, `a/d` ±y,
  `q/e` ±z, `i/k` ±rx, `j/l` ±ry, `o/p` ±rz, `g` toggles the gripper. A terminal has no key-up
  events, so each keypress moves for one control step (holding a key repeats it).
"""

import threading

KEY_AXES = {
    "w": (0, 1.0), "s": (0, -1.0), "a": (1, 1.0), "d": (1, -1.0), "q": (2, 1.0), "e": (2, -1.0),
    "i": (3, 1.0), "k": (3, -1.0), "j": (4, 1.0), "l": (4, -1.0), "o": (5, 1.0), "p": (5, -1.0),
}  # fmt: skip


class Teleop:
    def read(self):
        raise NotImplementedError


class KeyboardTeleop(Teleop):
    def __init__(self, operator, step=0.5):
        self.step = step
        self._lock = threading.Lock()
        self._pending = [0.0] * 6
        self._closed = False
        operator.teleop_listeners.append(self._key)

    def _key(self, key):
        with self._lock:
            if key in KEY_AXES:
                axis, sign = KEY_AXES[key]
                self._pending[axis] = max(-1.0, min(1.0, self._pending[axis] + sign * self.step))
            elif key == "g":
                self._closed = not self._closed

    def read(self):
        with self._lock:
            motion, self._pending = self._pending, [0.0] * 6
            return motion + [1.0 if self._closed else -1.0]


class SpaceMouse(Teleop):
    def __init__(self, deadzone=0.05):
        import pyspacemouse  # optional: pip install pyspacemouse

        if not pyspacemouse.open():
            raise RuntimeError("no SpaceMouse found")
        self._mouse = pyspacemouse
        self.deadzone = deadzone
        self._closed = False
        self._button = False

    def read(self):
        state = self._mouse.read()
        pressed = bool(state.buttons and state.buttons[0])
        if pressed and not self._button:
            self._closed = not self._closed
        self._button = pressed

        def dz(v):
            return 0.0 if abs(v) < self.deadzone else max(-1.0, min(1.0, float(v)))

        return [dz(state.y), dz(-state.x), dz(state.z), dz(state.roll), dz(state.pitch), dz(-state.yaw), 1.0 if self._closed else -1.0]
