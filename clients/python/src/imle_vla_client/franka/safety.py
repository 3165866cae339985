"""Joint limits of the Franka Emika Panda, enforced before any command reaches a robot.

Limits are the ones Franka publishes for the Panda (FCI documentation, "Robot and interface
specifications"): joint positions in rad, joint velocities in rad/s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

PANDA_Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
PANDA_Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
PANDA_DQ_MAX = np.array([2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100])

Vec = npt.NDArray[np.float64]


class UnsafeCommand(RuntimeError):
    """A command that cannot be made safe (non-finite values, or a start outside the limits)."""


@dataclass
class SafetyLimits:
    """Position and velocity limits with margins; `clamp` turns a velocity step into a safe one."""

    q_min: Vec = field(default_factory=lambda: PANDA_Q_MIN.copy())
    q_max: Vec = field(default_factory=lambda: PANDA_Q_MAX.copy())
    dq_max: Vec = field(default_factory=lambda: PANDA_DQ_MAX.copy())
    # Keep this far from the hard position limits (the robot faults at the limit itself).
    position_margin: float = 0.05
    # Fraction of the rated joint velocity allowed (real arms are commonly run well below 1.0).
    velocity_fraction: float = 1.0

    def clamp(self, q: Vec, dq: Vec, dt: float) -> tuple[Vec, Vec, bool]:
        """Clip a commanded joint velocity so that it and the position after `dt` are in limits.

        Returns (safe target position, safe velocity, whether anything was clipped).
        """
        q = np.asarray(q, dtype=np.float64)
        dq = np.asarray(dq, dtype=np.float64)
        if q.shape != (7,) or dq.shape != (7,):
            raise UnsafeCommand(f"expected 7 joint values, got q{q.shape} dq{dq.shape}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            raise UnsafeCommand("non-finite joint command")
        lo = self.q_min + self.position_margin
        hi = self.q_max - self.position_margin
        vmax = self.dq_max * self.velocity_fraction
        safe_dq = np.clip(dq, -vmax, vmax)
        target = np.clip(q + safe_dq * dt, lo, hi)
        # A start already outside the margin may only move back towards the allowed range.
        target = np.where(q < lo, np.maximum(target, q), target)
        target = np.where(q > hi, np.minimum(target, q), target)
        safe_dq = (target - q) / dt
        clipped = bool(np.any(np.abs(safe_dq - dq) > 1e-12))
        return target, safe_dq, clipped

    def check_position(self, q: Vec) -> None:
        q = np.asarray(q, dtype=np.float64)
        if np.any(q < self.q_min) or np.any(q > self.q_max):
            raise UnsafeCommand(
                f"joint position {np.round(q, 4).tolist()} outside the Panda limits"
            )
