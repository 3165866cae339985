"""Episode logs: what the bridge did, as arrays in one `.npz`, and a plot with replan marks."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from imle_vla_client import metrics

MISSING_MATPLOTLIB = (
    "matplotlib is not installed, so no episode plots are drawn "
    "(pip install 'imle-vla-client[plots]'); logs and metrics are written as usual"
)
_warned: set[str] = set()


def warn_once(message: str) -> None:
    if message not in _warned:
        _warned.add(message)
        print(f"note: {message}", file=sys.stderr)


@dataclass
class EpisodeLog:
    control_hz: float
    horizon: int
    head: str = ""
    mode: str = "sync"
    prompt: str = ""
    # Per control step.
    timestamps: list[float] = field(default_factory=list)
    joint_positions: list[npt.NDArray[np.float64]] = field(default_factory=list)
    commanded_positions: list[npt.NDArray[np.float64]] = field(default_factory=list)
    # The robot controller's own desired positions (franky's q_d) at each step.
    desired_positions: list[npt.NDArray[np.float64]] = field(default_factory=list)
    actions: list[npt.NDArray[np.float64]] = field(default_factory=list)
    safe_velocities: list[npt.NDArray[np.float64]] = field(default_factory=list)
    clipped: list[bool] = field(default_factory=list)
    # Per forward pass.
    chunk_starts: list[int] = field(default_factory=list)  # step at which the chunk took over
    request_steps: list[int] = field(default_factory=list)  # step whose observation it used
    forward_s: list[float] = field(default_factory=list)  # server backbone + head
    roundtrip_s: list[float] = field(default_factory=list)  # client request -> response
    batch_sizes: list[int] = field(default_factory=list)
    events: list[str] = field(default_factory=list)
    final_joint_positions: npt.NDArray[np.float64] | None = None
    interrupted: bool = False

    def summary(self) -> dict[str, float]:
        q = np.asarray(self.joint_positions) if self.joint_positions else None
        out = metrics.episode_summary(self.forward_s, self.horizon, q, 1.0 / self.control_hz)
        out["steps"] = float(len(self.timestamps))
        out["roundtrip_wc_s"] = float(np.sum(self.roundtrip_s)) if self.roundtrip_s else 0.0
        if len(self.timestamps) > 1:
            out["duration_s"] = self.timestamps[-1] - self.timestamps[0]
        return out

    def arrays(self) -> dict[str, Any]:
        def stack(rows: list[npt.NDArray[np.float64]], width: int) -> npt.NDArray[np.float64]:
            return np.asarray(rows, dtype=np.float64).reshape(len(rows), width)

        action_dim = len(self.actions[0]) if self.actions else 0
        return {
            "timestamps": np.asarray(self.timestamps, dtype=np.float64),
            "joint_positions": stack(self.joint_positions, 7),
            "commanded_positions": stack(self.commanded_positions, 7),
            "desired_positions": stack(self.desired_positions, 7),
            "actions": stack(self.actions, action_dim),
            "safe_velocities": stack(self.safe_velocities, 7),
            "clipped": np.asarray(self.clipped, dtype=bool),
            "chunk_starts": np.asarray(self.chunk_starts, dtype=np.int64),
            "request_steps": np.asarray(self.request_steps, dtype=np.int64),
            "inference_latency_s": np.asarray(self.roundtrip_s, dtype=np.float64),
            "forward_s": np.asarray(self.forward_s, dtype=np.float64),
            "batch_sizes": np.asarray(self.batch_sizes, dtype=np.int64),
            "events": np.asarray(self.events, dtype=str),
            "final_joint_positions": (
                self.final_joint_positions
                if self.final_joint_positions is not None
                else np.zeros(0)
            ),
            "control_hz": np.float64(self.control_hz),
            "horizon": np.int64(self.horizon),
            "head": np.asarray(self.head),
            "mode": np.asarray(self.mode),
            "prompt": np.asarray(self.prompt),
            "interrupted": np.bool_(self.interrupted),
        }

    def save(self, path: str | Path, plot: bool = True) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **self.arrays())
        if plot:
            try:
                import matplotlib  # noqa: F401
            except ImportError:
                warn_once(MISSING_MATPLOTLIB)
            else:
                plot_episode(self, path.with_suffix(".png"))
        return path


def plot_episode(log: EpisodeLog, out: str | Path) -> Path:
    """Joint trajectories (measured solid, commanded dashed) with a vertical mark at each replan."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(log.timestamps) - (log.timestamps[0] if log.timestamps else 0.0)
    q = np.asarray(log.joint_positions).reshape(-1, 7)
    qc = np.asarray(log.commanded_positions).reshape(-1, 7)
    fig, axes = plt.subplots(7, 1, figsize=(9, 12), sharex=True)
    for j, ax in enumerate(axes):
        ax.plot(t, q[:, j], lw=1.2, label="measured")
        ax.plot(t, qc[:, j], lw=1.0, ls="--", label="commanded")
        for s in log.chunk_starts:
            if 0 <= s < len(t):
                ax.axvline(t[s], color="red", alpha=0.3, lw=0.8)
        ax.set_ylabel(f"q{j + 1} [rad]")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(
        f"{log.head} {log.mode}: H={log.horizon}, {len(log.chunk_starts)} replans (red)"
    )
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out
