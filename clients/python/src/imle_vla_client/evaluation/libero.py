"""LIBERO evaluation: openpi's `examples/libero/main.py`, drop-in, against IMLE-VLA (or openpi).

openpi's flags work unchanged, hyphen or underscore (`--task_suite_name libero_10
--replan_steps 5 --video_out_path ...`), and mean what they mean there: `--num-steps-wait`
dummy steps while objects settle, then at most the suite's step budget; images rotated 180
degrees and letterboxed client-side with openpi's `resize_with_pad`; state = end-effector
position ++ axis-angle ++ gripper joints. By default it speaks the openpi websocket protocol
(port 8000); `--transport grpc` uses IMLE-VLA's gRPC API (port 50051).

`--n-action-steps H` is the IMLE-VLA authors' (and LeRobot's) name for the execution horizon:
the first H actions of each predicted chunk run open-loop before the next forward pass. openpi
calls it `--replan-steps`; either flag sets it (default 5, openpi's).

Per episode: a video `rollout_<suite>_task<id>_ep<n>_<success|failure>.mp4` under
`--video-out-path` (GIF without imageio-ffmpeg) of the frames the policy saw, and one CSV row;
an exception in an episode (simulator or server) is recorded in that row (`error`) and the run
goes on with the next episode, as openpi's script does. At the end: a results table per task and
per suite (success rate, VLA wall-clock per successful episode, inference frequency, action
throughput), printed and written to `--results-dir` as `episodes.csv`, `tasks.csv`,
`suites.csv` and `results.md`.

Needs the LIBERO simulator (`pip install 'imle-vla-client[libero]'`, which pulls LeRobot's
LIBERO packaging with robosuite and MuJoCo; assets download on first use). The loop itself is
tested against a fake LIBERO (tests/test_eval_scripts.py).
"""

from __future__ import annotations

import argparse
import collections
import csv
import json
import logging
import math
import pathlib
import sys
import time
import traceback
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from imle_vla_client import metrics
from imle_vla_client.evaluation import common
from imle_vla_client.evaluation.common import DEFAULT_PORTS, flag_adder
from imle_vla_client.image_tools import convert_to_uint8, resize_with_pad
from imle_vla_client.video import VideoWriter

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
        "observation/image": convert_to_uint8(resize_with_pad(img, resize, resize)),
        "observation/wrist_image": convert_to_uint8(resize_with_pad(wrist, resize, resize)),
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


class LiberoTask(Protocol):
    language: str


class LiberoEnv(Protocol):
    def reset(self) -> Any: ...

    def set_init_state(self, state: Any) -> Any: ...

    def step(self, action: list[float]) -> tuple[Any, float, bool, Any]: ...

    def close(self) -> None: ...


class Libero(Protocol):
    """What the loop needs from LIBERO: suites of tasks, and an environment per task."""

    def n_tasks(self, suite: str) -> int: ...

    def task(self, suite: str, task_id: int) -> LiberoTask: ...

    def init_states(self, suite: str, task_id: int) -> Sequence[Any]: ...

    def make_env(self, suite: str, task_id: int, resolution: int, seed: int) -> LiberoEnv: ...


class RealLibero:
    """The LIBERO package (imported here, with a clear message when it is missing)."""

    def __init__(self) -> None:
        try:
            from libero.libero import benchmark, get_libero_path
            from libero.libero.envs import OffScreenRenderEnv
        except ImportError as err:
            raise SystemExit(
                f"libero_eval: LIBERO is not installed ({err}): pip install "
                "'imle-vla-client[libero]' (LeRobot's LIBERO packaging, robosuite, MuJoCo)"
            ) from err
        self._suites = benchmark.get_benchmark_dict()
        self._path = get_libero_path
        self._env = OffScreenRenderEnv
        self._cache: dict[str, Any] = {}

    def _suite(self, name: str) -> Any:
        if name not in self._cache:
            self._cache[name] = self._suites[name]()
        return self._cache[name]

    def n_tasks(self, suite: str) -> int:
        return int(self._suite(suite).n_tasks)

    def task(self, suite: str, task_id: int) -> Any:
        return self._suite(suite).get_task(task_id)

    def init_states(self, suite: str, task_id: int) -> Any:
        return self._suite(suite).get_task_init_states(task_id)

    def make_env(self, suite: str, task_id: int, resolution: int, seed: int) -> Any:
        task = self.task(suite, task_id)
        bddl = pathlib.Path(self._path("bddl_files")) / task.problem_folder / task.bddl_file
        env = self._env(bddl_file_name=bddl, camera_heights=resolution, camera_widths=resolution)
        env.seed(seed)  # affects object positions even with a fixed initial state
        return env


@dataclass
class EpisodeResult:
    suite: str
    task_id: int
    task: str
    episode: int
    success: bool
    steps: int
    forward_s: list[float] = field(default_factory=list)
    error: str = ""
    video: str = ""

    def row(self, horizon: int) -> dict[str, Any]:
        return {
            "suite": self.suite,
            "task_id": self.task_id,
            "task": self.task,
            "episode": self.episode,
            "success": int(self.success),
            "steps": self.steps,
            **metrics.episode_summary(self.forward_s, horizon),
            "error": self.error,
            "video": self.video,
        }


def summarise(results: Sequence[EpisodeResult], horizon: int, **key: Any) -> dict[str, Any]:
    """Success rate, VLA-WC per successful episode (the paper's), frequency, throughput."""
    forward = [t for r in results for t in r.forward_s]
    wins = [r for r in results if r.success]
    return {
        **key,
        "episodes": len(results),
        "successes": len(wins),
        "success_rate": len(wins) / len(results) if results else 0.0,
        "errors": sum(1 for r in results if r.error),
        "vla_wc_s": (
            float(np.mean([metrics.vla_wall_clock(r.forward_s) for r in wins])) if wins else 0.0
        ),
        "forward_passes": float(np.mean([len(r.forward_s) for r in wins])) if wins else 0.0,
        "inference_hz": metrics.inference_frequency(forward),
        "action_throughput_hz": metrics.action_throughput(forward, horizon),
    }


def run_episode(
    args: argparse.Namespace,
    env: LiberoEnv,
    init_state: Any,
    policy: Any,
    prompt: str,
    max_steps: int,
    video: VideoWriter,
    result: EpisodeResult,
) -> None:
    """One rollout (openpi's loop); fills `result`. Exceptions propagate to the caller."""
    env.reset()
    obs = env.set_init_state(init_state)
    plan = ActionPlan(args.n_action_steps)
    t = 0
    while t < max_steps + args.num_steps_wait:
        if t < args.num_steps_wait:
            obs, _, done, _ = env.step(DUMMY_ACTION)
            t += 1
            continue
        request = build_observation(obs, prompt, args.resize_size)
        video.append(request["observation/image"])
        if plan.needs_chunk():
            out = policy.infer(request)
            result.forward_s.append(float(out.get("policy_timing", {}).get("infer_ms", 0.0)) / 1e3)
            plan.add_chunk(out["actions"])
        obs, _, done, _ = env.step(plan.next_action())
        t += 1
        result.steps = t - args.num_steps_wait
        if done:
            result.success = True
            return


def run_suite(
    args: argparse.Namespace, suite_name: str, policy: Any, libero: Libero
) -> list[EpisodeResult]:
    results: list[EpisodeResult] = []
    video_dir = pathlib.Path(args.video_out_path)
    video_dir.mkdir(parents=True, exist_ok=True)
    for task_id in range(libero.n_tasks(suite_name)):
        task = libero.task(suite_name, task_id)
        init_states = libero.init_states(suite_name, task_id)
        env = libero.make_env(suite_name, task_id, ENV_RESOLUTION, args.seed)
        try:
            for episode in range(args.num_trials_per_task):
                result = EpisodeResult(suite_name, task_id, str(task.language), episode, False, 0)
                stem = video_dir / f"rollout_{suite_name}_task{task_id}_ep{episode}"
                video = VideoWriter(stem, fps=10)
                try:
                    run_episode(
                        args,
                        env,
                        init_states[episode % len(init_states)],
                        policy,
                        str(task.language),
                        MAX_STEPS[suite_name],
                        video,
                        result,
                    )
                except Exception as err:  # recorded; the run goes on (openpi does the same)
                    result.error = f"{type(err).__name__}: {err}"
                    logging.error(
                        "%s task %d episode %d failed: %s",
                        suite_name,
                        task_id,
                        episode,
                        traceback.format_exc(),
                    )
                finally:
                    written = video.close()
                if written is not None:
                    # openpi's suffix: success or failure.
                    final = written.with_name(
                        f"{stem.name}_{'success' if result.success else 'failure'}{written.suffix}"
                    )
                    written.replace(final)
                    result.video = str(final)
                results.append(result)
                logging.info(
                    "%s task %d episode %d: success=%s steps=%d%s",
                    suite_name,
                    task_id,
                    episode,
                    result.success,
                    result.steps,
                    f" error={result.error}" if result.error else "",
                )
        finally:
            env.close()
    return results


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> str:
    def cell(v: Any) -> str:
        return f"{v:.3f}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


TABLE_COLUMNS = (
    "success_rate",
    "episodes",
    "errors",
    "vla_wc_s",
    "forward_passes",
    "inference_hz",
    "action_throughput_hz",
)


def write_results(
    out_dir: pathlib.Path, results: Sequence[EpisodeResult], horizon: int, extra: dict[str, Any]
) -> dict[str, Any]:
    """episodes.csv, tasks.csv, suites.csv, results.md and results.json; returns the summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    by_task: dict[tuple[str, int], list[EpisodeResult]] = collections.defaultdict(list)
    by_suite: dict[str, list[EpisodeResult]] = collections.defaultdict(list)
    for r in results:
        by_task[(r.suite, r.task_id)].append(r)
        by_suite[r.suite].append(r)
    tasks = [
        summarise(rs, horizon, suite=s, task_id=t, task=rs[0].task)
        for (s, t), rs in sorted(by_task.items())
    ]
    suites = [summarise(rs, horizon, suite=s) for s, rs in by_suite.items()]
    for name, rows in (
        ("episodes", [r.row(horizon) for r in results]),
        ("tasks", tasks),
        ("suites", suites),
    ):
        with (out_dir / f"{name}.csv").open("w", newline="") as f:
            if rows:
                w = csv.DictWriter(f, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(rows)
    md = (
        "## Per suite\n\n"
        + markdown_table(suites, ("suite", *TABLE_COLUMNS))
        + "\n\n## Per task\n\n"
        + markdown_table(tasks, ("suite", "task_id", "task", *TABLE_COLUMNS))
        + "\n"
    )
    (out_dir / "results.md").write_text(md)
    summary = {**extra, "horizon": horizon, "suites": suites, "tasks": tasks, "table": md}
    (out_dir / "results.json").write_text(json.dumps(summary, indent=2))
    return summary


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    # No abbreviations: tyro (openpi's parser) takes whole flag names only.
    p = argparse.ArgumentParser(
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        allow_abbrev=False,
    )
    add = flag_adder(p)
    # openpi's flags: same names, defaults and meaning.
    add("--host", default="0.0.0.0")
    add("--port", type=int, default=None, help="[default: 8000 websocket, 50051 grpc]")
    add("--resize-size", type=int, default=224)
    add("--replan-steps", type=int, default=None, help="openpi's name for --n-action-steps")
    add("--task-suite-name", default="libero_spatial", choices=("all", *MAX_STEPS))
    add("--num-steps-wait", type=int, default=10)
    add("--num-trials-per-task", type=int, default=50)
    add("--video-out-path", default="data/libero/videos")
    add("--seed", type=int, default=7)
    # Ours.
    add(
        "--n-action-steps",
        type=int,
        default=None,
        help="execution horizon H: actions run from each chunk before the next forward pass "
        "[default: 5]",
    )
    add("--transport", choices=("websocket", "grpc"), default="websocket")
    add("--api-key", default=None)
    add("--head", choices=("cimle", "flow"), default=None, help="[default: the server's]")
    add("--flow-steps", type=int, default=None)
    add("--image-format", choices=("raw", "jpeg", "png"), default="raw", help="grpc only")
    add("--jpeg-quality", type=int, default=90)
    add("--results-dir", default="results/libero")
    args = p.parse_args(argv)
    if args.port is None:
        args.port = DEFAULT_PORTS[args.transport]
    if (
        args.n_action_steps is not None
        and args.replan_steps is not None
        and args.n_action_steps != args.replan_steps
    ):
        p.error("--n-action-steps and --replan-steps name the same horizon; give one value")
    args.n_action_steps = args.n_action_steps or args.replan_steps or 5
    if args.n_action_steps < 1:
        p.error("--n-action-steps must be at least 1")
    if args.image_format != "raw" and args.transport != "grpc":
        p.error("--image-format jpeg/png needs --transport grpc")
    return args


def main(
    argv: Sequence[str] | None = None, libero: Libero | None = None, policy: Any = None
) -> dict[str, Any]:
    """Run the evaluation; `libero` and `policy` replace the simulator and the server connection
    (tests use a fake LIBERO)."""
    logging.basicConfig(level=logging.INFO, stream=sys.stderr)
    args = parse_args(argv)
    np.random.seed(args.seed)
    libero = libero if libero is not None else RealLibero()
    suites = SUITES if args.task_suite_name == "all" else (args.task_suite_name,)
    policy = policy or common.make_policy(
        args.transport,
        args.host,
        args.port,
        robot="libero",
        head=args.head,
        flow_steps=args.flow_steps,
        api_key=args.api_key,
        image_format=args.image_format,
        jpeg_quality=args.jpeg_quality,
    )
    started = time.time()
    results: list[EpisodeResult] = []
    try:
        for suite in suites:
            results += run_suite(args, suite, policy, libero)
    finally:
        close = getattr(policy, "close", None)
        if close is not None:
            close()
        summary = write_results(
            pathlib.Path(args.results_dir),
            results,
            args.n_action_steps,
            {"head": args.head or "", "transport": args.transport, "wall_s": time.time() - started},
        )
        print(summary["table"])
        traffic = getattr(policy, "traffic", None)
        if traffic is not None and traffic.images:
            print(f"bandwidth ({args.image_format}): {traffic.summary()}")
    return summary


def cli() -> None:
    """The console script: run, and exit 0 (`main`'s return value is for callers)."""
    main()


if __name__ == "__main__":  # pragma: no cover
    cli()
