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


class FakeLiberoEnv:
    """Renders a 256x256 scene, counts steps, finishes (or raises) where the init state says."""

    def __init__(self, log: list[Any]) -> None:
        self.log = log
        self.t = 0
        self.state: dict[str, int] = {}

    def reset(self) -> None:
        self.t = 0

    def _obs(self) -> dict[str, Any]:
        img = np.zeros((256, 256, 3), np.uint8)
        img[:8, :8] = [255, 0, 0]  # top-left: bottom-right after openpi's 180 degree turn
        img[100:140, 60 + self.t : 100 + self.t] = [30, 160, 60]
        return {
            "agentview_image": img,
            "robot0_eye_in_hand_image": np.full((256, 256, 3), 90, np.uint8),
            "robot0_eef_pos": np.array([0.1, 0.2, 0.3]) + 0.01 * self.t,
            "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
            "robot0_gripper_qpos": np.array([0.04, -0.04]),
        }

    def set_init_state(self, state: dict[str, int]) -> dict[str, Any]:
        self.state = state
        return self._obs()

    def step(self, action: list[float]) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        self.log.append(list(action))
        self.t += 1
        after_wait = self.t - 2  # the test runs with --num-steps-wait 2
        if after_wait == self.state.get("raise_at"):
            raise RuntimeError("MuJoCo: simulation unstable")
        return self._obs(), 0.0, after_wait == self.state.get("done_at"), {}

    def close(self) -> None:
        pass


class FakeLibero:
    """Two tasks of two episodes: success, simulator failure, timeout, success."""

    def __init__(self) -> None:
        self.actions: list[Any] = []

    def n_tasks(self, suite: str) -> int:
        return 2

    def task(self, suite: str, task_id: int) -> Any:
        return type("Task", (), {"language": f"task {task_id}: put the bowl on the plate"})()

    def init_states(self, suite: str, task_id: int) -> list[dict[str, int]]:
        return [{"done_at": 7}, {"raise_at": 4}] if task_id == 0 else [{}, {"done_at": 3}]

    def make_env(self, suite: str, task_id: int, resolution: int, seed: int) -> FakeLiberoEnv:
        assert resolution == 256
        return FakeLiberoEnv(self.actions)


class FakeChunkPolicy:
    def __init__(self) -> None:
        self.requests: list[dict[str, Any]] = []

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        self.requests.append(obs)
        return {"actions": np.full((10, 7), 0.1), "policy_timing": {"infer_ms": 5.0}}


def test_libero_with_a_fake_env_writes_videos_tables_and_survives_failures(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(libero.MAX_STEPS, "libero_goal", 12)
    fake, policy = FakeLibero(), FakeChunkPolicy()
    summary = libero.main(
        [
            "--task_suite_name",
            "libero_goal",
            "--num_trials_per_task",
            "2",
            "--num-steps-wait",
            "2",
            "--n-action-steps",
            "5",
            "--video_out_path",
            str(tmp_path / "videos"),
            "--results-dir",
            str(tmp_path / "results"),
        ],
        libero=fake,
        policy=policy,
    )
    with (tmp_path / "results" / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    got = [(r["task_id"], r["episode"], r["success"], r["steps"]) for r in rows]
    assert got == [
        ("0", "0", "1", "7"),
        ("0", "1", "0", "3"),
        ("1", "0", "0", "12"),
        ("1", "1", "1", "3"),
    ]
    assert "simulation unstable" in rows[1]["error"] and not rows[0]["error"]
    # H = 5 actions per forward pass: ceil(steps / 5) passes (the failed one asked once).
    assert [float(r["forward_passes"]) for r in rows] == [2, 1, 3, 1]
    assert len(policy.requests) == 7
    # The wait steps are openpi's dummy action, then the chunk's actions.
    assert fake.actions[:2] == [libero.DUMMY_ACTION] * 2 and fake.actions[2] == [0.1] * 7
    req = policy.requests[0]
    assert (
        req["observation/image"].shape == (224, 224, 3)
        and req["observation/image"].dtype == np.uint8
    )
    assert req["observation/image"][-1, -1, 0] == 255  # rotated
    # One video per episode, named as openpi does (success / failure), with every frame the
    # policy saw: one per step, and for the failed episode also the one before the failing step.
    for r, frames in zip(rows, (7, 4, 12, 3), strict=True):
        suffix = "success" if r["success"] == "1" else "failure"
        assert r["video"].endswith(f"_ep{r['episode']}_{suffix}.mp4"), r["video"]
        assert video_frames(Path(r["video"])) == frames
    # Tables per task and per suite.
    (suite,) = summary["suites"]
    assert suite["episodes"] == 4 and suite["success_rate"] == 0.5 and suite["errors"] == 1
    assert [t["success_rate"] for t in summary["tasks"]] == [0.5, 0.5]
    assert suite["vla_wc_s"] == pytest.approx((2 * 0.005 + 1 * 0.005) / 2)
    assert suite["action_throughput_hz"] == pytest.approx(5 / 0.005)
    table = (tmp_path / "results" / "results.md").read_text()
    assert "| libero_goal | 0.500 | 4 | 1 |" in table and "task 1: put the bowl" in table
    for name in ("tasks.csv", "suites.csv", "results.json"):
        assert (tmp_path / "results" / name).exists()


def video_frames(path: Path) -> int:
    from imle_vla_client import video

    return int(video.read_video(path).shape[0])
