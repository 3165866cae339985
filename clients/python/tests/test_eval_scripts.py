"""Observation building and action handling of the DROID and LIBERO evaluation scripts."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from imle_vla_client import from_openpi
from imle_vla_client.evaluation import droid, libero


def test_quat_to_axis_angle() -> None:
    s = math.sin(math.pi / 4)
    np.testing.assert_allclose(
        libero.quat_to_axis_angle([0, 0, s, s]), [0, 0, math.pi / 2], atol=1e-12
    )
    np.testing.assert_allclose(libero.quat_to_axis_angle([0, 0, 0, 1]), [0, 0, 0])
    # 180 degrees about x.
    np.testing.assert_allclose(libero.quat_to_axis_angle([1, 0, 0, 0]), [math.pi, 0, 0], atol=1e-12)


def test_libero_observation_is_rotated_resized_and_keyed() -> None:
    agent = np.zeros((256, 256, 3), np.uint8)
    agent[:4, :4] = [255, 0, 0]  # top-left, ends bottom-right after the 180 degree turn
    raw = {
        "agentview_image": agent,
        "robot0_eye_in_hand_image": np.full((256, 256, 3), 7, np.uint8),
        "robot0_eef_pos": np.array([0.1, 0.2, 0.3]),
        "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
        "robot0_gripper_qpos": np.array([0.04, -0.04]),
    }
    obs = libero.build_observation(raw, "put the bowl on the plate", resize=224)
    assert obs["observation/image"].shape == (224, 224, 3)
    assert obs["observation/image"][-1, -1, 0] == 255 and obs["observation/image"][0, 0, 0] == 0
    np.testing.assert_allclose(obs["observation/state"], [0.1, 0.2, 0.3, 0, 0, 0, 0.04, -0.04])
    o = from_openpi(obs)  # and the client maps it onto the server's slots
    assert set(o.images) == {"base_0_rgb", "left_wrist_0_rgb"} and o.state.shape == (8,)


def test_libero_action_plan_replans_every_h_steps() -> None:
    plan = libero.ActionPlan(replan_steps=3)
    assert plan.needs_chunk()
    plan.add_chunk(np.arange(70, dtype=float).reshape(10, 7))
    got = [plan.next_action() for _ in range(3)]
    assert got[0] == list(np.arange(7, dtype=float)) and got[2][0] == 14.0
    assert plan.needs_chunk()
    with pytest.raises(ValueError, match="replan every 3"):
        plan.add_chunk(np.zeros((2, 7)))


def test_libero_suite_summary() -> None:
    r = libero.SuiteResult("libero_goal")
    r.record(True, [0.02, 0.02])
    r.record(False, [0.04])
    s = r.summary(horizon=10)
    assert s["success_rate"] == 0.5 and s["vla_wc_s"] == pytest.approx(0.04)
    assert s["forward_passes"] == 2.0 and s["action_throughput_hz"] == pytest.approx(3 / 0.08 * 10)
    assert libero.SUITES == ("libero_spatial", "libero_object", "libero_goal", "libero_10")
    assert libero.parse_args([]).num_trials_per_task == 50


def test_droid_defaults_match_openpi_and_actions_are_postprocessed() -> None:
    a = droid.parse_args([])
    assert (a.max_timesteps, a.open_loop_horizon, droid.CONTROL_HZ) == (600, 8, 15)
    out = droid.postprocess_action(np.array([2.0, -3.0, 0.5, 0, 0, 0, 0, 0.7]))
    np.testing.assert_allclose(out, [1, -1, 0.5, 0, 0, 0, 0, 1])
    assert droid.postprocess_action(np.array([0.0] * 7 + [0.4]))[-1] == 0.0


def test_droid_observation_extraction() -> None:
    args = droid.parse_args(
        [
            "--left-camera-id",
            "111",
            "--right-camera-id",
            "222",
            "--wrist-camera-id",
            "333",
            "--external-camera",
            "left",
        ]
    )
    bgra = np.zeros((180, 320, 4), np.uint8)
    bgra[..., 0] = 200  # blue in BGR order
    raw = {
        "image": {"111_left": bgra, "111_right": bgra * 0, "222_left": bgra, "333_left": bgra},
        "robot_state": {"joint_positions": list(range(7)), "gripper_position": 0.3},
    }
    curr = droid.extract_droid_observation(args, raw)
    assert curr["left_image"].shape == (180, 320, 3) and curr["left_image"][0, 0, 2] == 200
    req = droid.request_from(args, curr, "wipe the table")
    assert req["observation/exterior_image_1_left"].shape == (224, 224, 3)
    o = from_openpi(req)
    np.testing.assert_allclose(o.state, [0, 1, 2, 3, 4, 5, 6, 0.3], rtol=1e-6)


@pytest.mark.parametrize("robot", ["kinematic", "franky-sim"])
def test_droid_eval_runs_end_to_end(
    server: Any, metadata: Any, tmp_path: Path, robot: str, request: pytest.FixtureRequest
) -> None:
    if robot == "franky-sim":
        request.getfixturevalue("franky_sim")
    rows = droid.main(
        [
            "--robot",
            robot,
            "--remote-port",
            str(server.grpc_port),
            "--head",
            "cimle",
            "--instruction",
            "pick up the cube",
            "--episodes",
            "2",
            "--success",
            "100",
            "--max-timesteps",
            "16",
            "--open-loop-horizon",
            str(min(8, metadata.horizon)),
            "--results-dir",
            str(tmp_path),
        ]
    )
    assert len(rows) == 2
    for row in rows:
        assert row["success"] == 1.0 and row["duration"] == 16
        assert row["forward_passes"] == 16 // min(8, metadata.horizon)
        assert row["vla_wc_s"] > 0 and row["action_throughput_hz"] > 0 and np.isfinite(row["jerk"])
        assert Path(row["log"]).exists()
    (csv_file,) = tmp_path.glob("eval_*.csv")
    with csv_file.open() as f:
        assert len(list(csv.DictReader(f))) == 2
