"""The paper's execution metrics: proprioceptive jerk, VLA-only wall-clock, action throughput.

Definitions (paper, Sec. 4 and 5.3):
- proprioceptive jerk: third backward finite difference of the measured joint positions (7 arm
  joints, gripper excluded) divided by dt^3, averaged over joints and steps. The paper does not say
  "absolute"; averaging signed third differences would telescope to (almost) zero for any bounded
  motion, so we average magnitudes, which is what makes it a smoothness measure.
- VLA-WC: total time spent in VLA forward passes per episode, excluding robot execution and other
  non-inference overhead.
- action throughput: inference frequency x H (executable actions delivered per second).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

ARM_JOINTS = 7


def third_backward_difference(q: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """q[t] - 3 q[t-1] + 3 q[t-2] - q[t-3] for t = 3..T-1, along axis 0."""
    x = np.asarray(q, dtype=np.float64)
    if x.shape[0] < 4:
        raise ValueError(f"need at least 4 samples for a third difference, got {x.shape[0]}")
    d: npt.NDArray[np.float64] = x[3:] - 3.0 * x[2:-1] + 3.0 * x[1:-2] - x[:-3]
    return d


def proprioceptive_jerk(
    joint_positions: npt.ArrayLike, dt: float, *, arm_joints: int = ARM_JOINTS
) -> float:
    """Mean |third backward difference| / dt^3 over the first `arm_joints` joints and all steps.

    `joint_positions` is [T, n] measured positions sampled every `dt` seconds (n >= arm_joints;
    extra columns such as the gripper are ignored) or a 1-D trajectory of one joint.
    """
    if dt <= 0:
        raise ValueError("dt must be positive")
    q = np.asarray(joint_positions, dtype=np.float64)
    if q.ndim == 1:
        q = q[:, None]
    else:
        q = q[:, :arm_joints]
    return float(np.mean(np.abs(third_backward_difference(q))) / dt**3)


def vla_wall_clock(forward_pass_seconds: Sequence[float]) -> float:
    """VLA-WC: the sum of the forward-pass durations of one episode, seconds."""
    return float(np.sum(np.asarray(forward_pass_seconds, dtype=np.float64)))


def inference_frequency(forward_pass_seconds: Sequence[float]) -> float:
    """Forward passes per second of forward-pass time (1 / mean latency)."""
    t = np.asarray(forward_pass_seconds, dtype=np.float64)
    if t.size == 0 or np.sum(t) <= 0:
        return 0.0
    return float(t.size / np.sum(t))


def action_throughput(forward_pass_seconds: Sequence[float], horizon: int) -> float:
    """Inference frequency x H, actions per second."""
    return inference_frequency(forward_pass_seconds) * horizon


def episode_summary(
    forward_pass_seconds: Sequence[float],
    horizon: int,
    joint_positions: npt.ArrayLike | None = None,
    dt: float | None = None,
) -> dict[str, float]:
    """The per-episode numbers the evaluation scripts log."""
    out = {
        "forward_passes": float(len(forward_pass_seconds)),
        "vla_wc_s": vla_wall_clock(forward_pass_seconds),
        "inference_hz": inference_frequency(forward_pass_seconds),
        "action_throughput_hz": action_throughput(forward_pass_seconds, horizon),
    }
    if joint_positions is not None and dt is not None and np.asarray(joint_positions).shape[0] >= 4:
        out["jerk"] = proprioceptive_jerk(joint_positions, dt)
    return out
