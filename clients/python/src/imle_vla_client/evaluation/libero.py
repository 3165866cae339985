"""LIBERO evaluation in the shape of openpi's `examples/libero/main.py`, against IMLE-VLA over gRPC.

Four suites (spatial, object, goal, 10), 50 episodes per task, success per suite, plus VLA-only
wall-clock per successful episode and action throughput, with `--head cimle|flow`.

Needs the LIBERO simulator (`pip install libero` plus its robosuite/MuJoCo stack; the package
downloads its assets on first use), which is not installed in this repository's CI: the observation
building and action handling below are unit-tested on their own.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import math
import pathlib
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from imle_vla_client import metrics
from imle_vla_client.franka.cameras import resize_with_pad

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
# Longest training demonstration per suite plus margin (openpi's values).
MAX_STEPS = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
DUMMY_ACTION = [0.0] * 6 + [-1.0]  # keep the gripper open while objects settle
ENV_RESOLUTION = 256


def quat_to_axis_angle(quat: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Quaternion (x, y, z, w), robosuite's order, to an axis-angle 3-vector."""
    q = np.asarray(quat, dtype=np.float64).copy()
    w = float(np.clip(q[3], -1.0, 1.0))
    s = math.sqrt(max(0.0, 1.0 - w * w))  # sin(angle / 2)
    if math.isclose(s, 0.0, abs_tol=1e-12):
        return np.zeros(3)
    return q[:3] * (2.0 * math.acos(w)) / s


def build_observation(raw: Mapping[str, Any], prompt: str, resize: int = 224) -> dict[str, Any]:
    """The LIBERO-keyed request openpi's LIBERO client builds from a robosuite observation.

    Images are rotated 180 degrees (to match training preprocessing) and letterboxed to `resize`;
    the state is end-effector position (3) ++ axis-angle (3) ++ gripper joint positions (2).
    """
    img = np.ascontiguousarray(np.asarray(raw["agentview_image"])[::-1, ::-1])
    wrist = np.ascontiguousarray(np.asarray(raw["robot0_eye_in_hand_image"])[::-1, ::-1])
    state = np.concatenate(
        (
            np.asarray(raw["robot0_eef_pos"], dtype=np.float64),
            quat_to_axis_angle(raw["robot0_eef_quat"]),
            np.asarray(raw["robot0_gripper_qpos"], dtype=np.float64),
        )
    )
    return {
        "observation/image": resize_with_pad(img.astype(np.uint8), resize, resize),
        "observation/wrist_image": resize_with_pad(wrist.astype(np.uint8), resize, resize),
        "observation/state": state,
        "prompt": str(prompt),
    }


class ActionPlan:
    """The open-loop queue: the first `replan_steps` actions of each chunk, then ask again."""

    def __init__(self, replan_steps: int) -> None:
        if replan_steps < 1:
            raise ValueError("replan_steps must be >= 1")
        self.replan_steps = replan_steps
        self._queue: collections.deque[npt.NDArray[np.float64]] = collections.deque()

    def needs_chunk(self) -> bool:
        return not self._queue

    def add_chunk(self, chunk: npt.ArrayLike) -> None:
        actions = np.asarray(chunk, dtype=np.float64)
        if actions.ndim != 2 or actions.shape[0] < self.replan_steps:
            raise ValueError(
                f"we replan every {self.replan_steps} steps, but the policy returned a chunk of "
                f"shape {actions.shape}"
            )
        self._queue.extend(actions[: self.replan_steps])

    def next_action(self) -> list[float]:
        """The next action as the list LIBERO's `env.step` takes (7: delta pose + gripper)."""
        return [float(x) for x in self._queue.popleft()]


@dataclass
class SuiteResult:
    suite: str
    episodes: int = 0
    successes: int = 0
    vla_wc_success_s: list[float] = field(default_factory=list)
    forward_passes_success: list[int] = field(default_factory=list)
    forward_s: list[float] = field(default_factory=list)

    def record(self, success: bool, forward_s: Sequence[float]) -> None:
        self.episodes += 1
        self.forward_s.extend(forward_s)
        if success:
            self.successes += 1
            self.vla_wc_success_s.append(metrics.vla_wall_clock(forward_s))
            self.forward_passes_success.append(len(forward_s))

    def summary(self, horizon: int) -> dict[str, float | str]:
        return {
            "suite": self.suite,
            "episodes": float(self.episodes),
            "success_rate": self.successes / self.episodes if self.episodes else 0.0,
            "vla_wc_s": float(np.mean(self.vla_wc_success_s)) if self.vla_wc_success_s else 0.0,
            "forward_passes": (
                float(np.mean(self.forward_passes_success)) if self.forward_passes_success else 0.0
            ),
            "inference_hz": metrics.inference_frequency(self.forward_s),
            "action_throughput_hz": metrics.action_throughput(self.forward_s, horizon),
        }


def run_suite(
    args: argparse.Namespace, suite_name: str, policy: Any
) -> SuiteResult:  # pragma: no cover - needs LIBERO
    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    suite = benchmark.get_benchmark_dict()[suite_name]()
    result = SuiteResult(suite_name)
    video_dir = pathlib.Path(args.video_out_path)
    video_dir.mkdir(parents=True, exist_ok=True)
    for task_id in range(suite.n_tasks):
        task = suite.get_task(task_id)
        init_states = suite.get_task_init_states(task_id)
        bddl = pathlib.Path(get_libero_path("bddl_files")) / task.problem_folder / task.bddl_file
        env = OffScreenRenderEnv(
            bddl_file_name=bddl, camera_heights=ENV_RESOLUTION, camera_widths=ENV_RESOLUTION
        )
        env.seed(args.seed)
        for episode in range(args.num_trials_per_task):
            env.reset()
            obs = env.set_init_state(init_states[episode])
            plan = ActionPlan(args.replan_steps)
            forward_s: list[float] = []
            done = False
            for t in range(MAX_STEPS[suite_name] + args.num_steps_wait):
                if t < args.num_steps_wait:
                    obs, _, done, _ = env.step(DUMMY_ACTION)
                    continue
                if plan.needs_chunk():
                    out = policy.infer(build_observation(obs, task.language, args.resize_size))
                    forward_s.append(out["policy_timing"]["infer_ms"] / 1000.0)
                    plan.add_chunk(out["actions"])
                obs, _, done, _ = env.step(plan.next_action())
                if done:
                    break
            result.record(bool(done), forward_s)
            logging.info("%s task %d episode %d: %s", suite_name, task_id, episode, done)
        env.close()
    return result


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=50051, help="the server's gRPC port")
    p.add_argument("--head", choices=("cimle", "flow"), default="cimle")
    p.add_argument("--flow-steps", type=int, default=None)
    p.add_argument("--resize-size", type=int, default=224)
    p.add_argument("--replan-steps", type=int, default=5, help="H: actions executed per chunk")
    p.add_argument("--task-suite-name", default="all", choices=("all", *MAX_STEPS))
    p.add_argument("--num-steps-wait", type=int, default=10)
    p.add_argument("--num-trials-per-task", type=int, default=50)
    p.add_argument("--video-out-path", default="data/libero/videos")
    p.add_argument("--results", default="results/libero.json")
    p.add_argument("--seed", type=int, default=7)
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> None:  # pragma: no cover - needs LIBERO
    from imle_vla_client.openpi_policy import ImleVlaPolicy

    logging.basicConfig(level=logging.INFO)
    args = parse_args(argv)
    np.random.seed(args.seed)
    suites = SUITES if args.task_suite_name == "all" else (args.task_suite_name,)
    policy = ImleVlaPolicy(
        args.host, args.port, head=args.head, flow_steps=args.flow_steps, robot="libero"
    )
    started = time.time()
    summaries = [run_suite(args, s, policy).summary(args.replan_steps) for s in suites]
    for s in summaries:
        logging.info("%s", s)
    out = pathlib.Path(args.results)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {"head": args.head, "suites": summaries, "wall_s": time.time() - started}, indent=2
        )
    )


if __name__ == "__main__":  # pragma: no cover
    main()
