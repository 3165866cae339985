"""The Franka bridge against the real server: kinematic backend and franky through franky-sim."""

from __future__ import annotations

import signal
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from imle_vla_client.franka import (
    BridgeConfig,
    FrankaBridge,
    KinematicRobot,
    SessionPolicy,
    SyntheticCamera,
)

HOME = np.array([0.0, 0.0, 0.0, -1.5708, 0.0, 1.5708, 0.7854])


def _require_droid_actions(metadata: Any) -> None:
    assert metadata.action_dim >= 7, "the bridge needs >= 7 joint-velocity actions per step"


def _cameras(robot: Any) -> dict[str, SyntheticCamera]:
    return {
        "exterior": SyntheticCamera(robot.joint_positions),
        "wrist": SyntheticCamera(robot.joint_positions, joints=(2, 3), tint=(32, 200, 64)),
    }


def _integrated(log: Any, q0: np.ndarray) -> np.ndarray:
    a = log.arrays()
    return q0 + np.sum(a["safe_velocities"], axis=0) / log.control_hz


def _check_log(path: Path, steps: int, horizon: int, mode: str) -> dict[str, Any]:
    data = dict(np.load(path))
    assert path.with_suffix(".png").stat().st_size > 1000
    assert data["timestamps"].shape == (steps,)
    assert data["joint_positions"].shape == (steps, 7)
    assert data["actions"].shape[0] == steps
    assert data["chunk_starts"][0] == 0 and np.all(np.diff(data["chunk_starts"]) >= 0)
    assert len(data["inference_latency_s"]) == len(data["chunk_starts"]) >= steps // horizon
    assert np.all(data["inference_latency_s"] > 0)
    assert str(data["mode"]) == mode
    if mode == "sync":
        np.testing.assert_array_equal(data["chunk_starts"], np.arange(0, steps, horizon))
    return data


@pytest.mark.parametrize("mode", ["sync", "async"])
@pytest.mark.parametrize("head", ["cimle", "flow"])
def test_kinematic_bridge(client: Any, metadata: Any, tmp_path: Path, mode: str, head: str) -> None:
    _require_droid_actions(metadata)
    robot = KinematicRobot(HOME)
    h = min(4, metadata.horizon)
    cfg = BridgeConfig(mode=mode, horizon=h, velocity_scale=0.2, stale_timeout_s=120.0)  # type: ignore[arg-type]
    bridge = FrankaBridge(SessionPolicy(client, head), robot, _cameras(robot), cfg, head=head)
    steps = 3 * h
    log = bridge.run_episode("pick up the cube", steps, tmp_path / f"{head}_{mode}.npz")
    data = _check_log(tmp_path / f"{head}_{mode}.npz", steps, h, mode)
    # The kinematic arm ends exactly where the integrated, limit-checked actions put it.
    np.testing.assert_allclose(log.final_joint_positions, _integrated(log, HOME), atol=1e-9)
    assert np.abs(log.final_joint_positions - HOME).max() > 1e-4, "the arm did not move"
    assert log.summary()["forward_passes"] == len(data["chunk_starts"])
    assert np.isfinite(log.summary()["jerk"])


def test_stale_chunk_stops_the_arm(client: Any, metadata: Any) -> None:
    _require_droid_actions(metadata)
    robot = KinematicRobot(HOME)
    # A stale timeout shorter than one control period: every chunk goes stale after its first
    # action, so the arm must be stopped and the episode must keep replanning.
    cfg = BridgeConfig(mode="sync", horizon=min(4, metadata.horizon), stale_timeout_s=0.001)
    bridge = FrankaBridge(SessionPolicy(client, "cimle"), robot, _cameras(robot), cfg)
    log = bridge.run_episode("x", 3)
    assert sum("stale" in e for e in log.events) == 2
    assert len(log.chunk_starts) == 3  # one action per chunk
    assert robot.stops >= 2


def test_ctrl_c_stops_cleanly_and_writes_the_log(
    client: Any, metadata: Any, tmp_path: Path
) -> None:
    _require_droid_actions(metadata)
    robot = KinematicRobot(HOME)
    cfg = BridgeConfig(mode="async", horizon=min(4, metadata.horizon), stale_timeout_s=120.0)
    bridge = FrankaBridge(SessionPolicy(client, "cimle"), robot, _cameras(robot), cfg)
    timer = threading.Timer(1.0, signal.raise_signal, args=(signal.SIGINT,))
    timer.start()
    try:
        log = bridge.run_episode("x", 100000, tmp_path / "interrupted.npz")
    finally:
        timer.cancel()
    assert log.interrupted and robot.stopped
    assert bool(np.load(tmp_path / "interrupted.npz")["interrupted"])
    np.testing.assert_allclose(robot.joint_velocities(), 0.0)


@pytest.mark.parametrize("mode", ["sync", "async"])
@pytest.mark.parametrize("head", ["cimle", "flow"])
def test_franky_bridge_against_franky_sim(
    client: Any, metadata: Any, franky_sim: str, tmp_path: Path, mode: str, head: str
) -> None:
    """Two short episodes per head and mode through franky-control and franky-sim."""
    _require_droid_actions(metadata)
    from imle_vla_client.franka import FrankyRobot

    robot = FrankyRobot(franky_sim)
    h = min(8, metadata.horizon)
    cfg = BridgeConfig(mode=mode, horizon=h, velocity_scale=0.2, stale_timeout_s=120.0)  # type: ignore[arg-type]
    try:
        for episode in range(2):
            robot.move_to(HOME)
            q0 = robot.joint_positions()
            bridge = FrankaBridge(
                SessionPolicy(client, head), robot, _cameras(robot), cfg, head=head
            )
            steps = 2 * h
            path = tmp_path / f"{head}_{mode}_{episode}.npz"
            log = bridge.run_episode("pick up the cube", steps, path)
            data = _check_log(path, steps, h, mode)
            expected = _integrated(log, q0)
            # franky's desired joint positions follow the integrated actions exactly; the measured
            # ones lag during motion and settle onto them after the stop.
            np.testing.assert_allclose(robot.commanded_positions(), expected, atol=5e-3)
            np.testing.assert_allclose(log.final_joint_positions, expected, atol=5e-3)
            # While moving, the controller's q_d and the measured positions track the commanded
            # targets to a few 0.01 rad (jerk and acceleration limits smooth each step).
            assert np.abs(data["desired_positions"] - data["commanded_positions"]).max() < 0.03
            assert np.abs(data["joint_positions"] - data["commanded_positions"]).max() < 0.05
            assert np.abs(expected - q0).max() > 0.005, "the arm did not move"
    finally:
        robot.close()
