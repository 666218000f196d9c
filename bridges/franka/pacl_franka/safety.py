"""The bridge's own safety limits, applied to every action before the arm moves, whatever the
client already did (pacl clips on its side too: `robot::client::SafetyLimits`, the same rules).

An action is 7 numbers in [-1, 1]: translation (× `translation_scale_m` metres per step),
axis-angle rotation (× `rotation_scale_rad` radians per step), gripper. The translation is
scaled down so that its speed over one control period is at most `max_linear_speed`, the
rotation likewise against `max_angular_speed`, and the commanded position `eef_pos + Δp` is
clamped into the workspace box. Entries are also clamped into [-1, 1]. An action within the
limits is left exactly as it came.
"""

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class SafetyLimits:
    # Metres, base frame: the box the end effector's commanded position must stay in.
    workspace_min: tuple = (0.25, -0.35, 0.02)
    workspace_max: tuple = (0.75, 0.35, 0.60)
    # m/s and rad/s of end-effector motion (the paper-like defaults pacl uses as well).
    max_linear_speed: float = 0.25
    max_angular_speed: float = 1.0

    def __post_init__(self):
        for lo, hi in zip(self.workspace_min, self.workspace_max):
            if not lo < hi:
                raise ValueError(f"workspace box {self.workspace_min} .. {self.workspace_max} is empty")
        if not (self.max_linear_speed > 0 and self.max_angular_speed > 0):
            raise ValueError("speed limits must be positive")

    def clip(self, action, eef_pos, control_hz, translation_scale_m, rotation_scale_rad):
        """`(clipped action, whether anything changed)` for one arm's 7-entry action."""
        a = [min(1.0, max(-1.0, float(v))) for v in action]
        changed = a != [float(v) for v in action]
        changed |= _limit_norm(a, 0, self.max_linear_speed / (translation_scale_m * control_hz))
        changed |= _limit_norm(a, 3, self.max_angular_speed / (rotation_scale_rad * control_hz))
        for k in range(3):
            target = eef_pos[k] + a[k] * translation_scale_m
            lo, hi = self.workspace_min[k], self.workspace_max[k]
            if target < lo or target > hi:
                a[k] = (min(hi, max(lo, target)) - eef_pos[k]) / translation_scale_m
                changed = True
        return a, changed


def _limit_norm(a, start, max_norm):
    norm = math.sqrt(sum(v * v for v in a[start : start + 3]))
    if norm <= max_norm:
        return False
    for k in range(start, start + 3):
        a[k] *= max_norm / norm
    return True
