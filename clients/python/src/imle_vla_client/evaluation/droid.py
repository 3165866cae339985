"""DROID evaluation in the shape of openpi's `examples/droid/main.py`, against IMLE-VLA over gRPC.

Same flags and loop: 15 Hz control, an open-loop horizon of 8 actions per forward pass, joint
velocity actions clipped to [-1, 1], gripper binarised at 0.5, Ctrl-C ends a rollout early, and a
success prompt after each episode. Added: `--head cimle|flow`, and per-episode VLA-only wall-clock,
forward-pass count, action throughput and proprioceptive jerk, written to a CSV.

`--robot droid` drives a real DROID setup through DROID's `RobotEnv` (imported only then).
`--robot franky-sim` / `--robot franky` run the same loop through `imle_vla_client.franka` with
franky-control (franky-sim on loopback, or a real Panda/FR3 at `--robot-ip`), with synthetic
cameras unless OpenCV/RealSense sources are given; `--robot kinematic` needs no robot at all.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import datetime
import pathlib
import signal
import time
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from imle_vla_client import metrics
from imle_vla_client.franka.cameras import resize_with_pad

CONTROL_HZ = 15


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    # Hardware parameters (DROID RobotEnv camera serials), as openpi's script.
    p.add_argument("--left-camera-id", default="<your_camera_id>")
    p.add_argument("--right-camera-id", default="<your_camera_id>")
    p.add_argument("--wrist-camera-id", default="<your_camera_id>")
    # Policy parameters.
    p.add_argument("--external-camera", choices=("left", "right"), default=None)
    p.add_argument("--head", choices=("cimle", "flow"), default="cimle")
    p.add_argument("--flow-steps", type=int, default=None)
    # Rollout parameters.
    p.add_argument("--max-timesteps", type=int, default=600)
    p.add_argument("--open-loop-horizon", type=int, default=8)
    # Remote server parameters (our gRPC port; openpi's websocket default would be 8000).
    p.add_argument("--remote-host", default="127.0.0.1")
    p.add_argument("--remote-port", type=int, default=50051)
    p.add_argument("--api-key", default=None)
    # Robot selection (our addition).
    p.add_argument(
        "--robot", choices=("droid", "franky", "franky-sim", "kinematic"), default="droid"
    )
    p.add_argument("--robot-ip", default="127.0.0.1")
    p.add_argument("--mode", choices=("sync", "async"), default="sync", help="franka bridge mode")
    p.add_argument(
        "--blend", choices=("latest_only", "weighted_average"), default="weighted_average"
    )
    p.add_argument(
        "--velocity-scale", type=float, default=0.5, help="rad/s per unit action (franky)"
    )
    p.add_argument(
        "--velocity-fraction", type=float, default=0.5, help="fraction of Panda dq limits"
    )
    # Non-interactive use (CI, batch runs): fixed instruction, episode count, success value.
    p.add_argument("--instruction", default=None)
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--success", type=float, default=None, help="0-100, skips the success prompt")
    p.add_argument("--results-dir", default="results")
    return p.parse_args(argv)


@contextlib.contextmanager
def prevent_keyboard_interrupt() -> Iterator[None]:
    """Hold Ctrl-C until a server call completes, then raise it (as openpi's script does)."""
    interrupted = False
    original = signal.getsignal(signal.SIGINT)

    def handler(signum: int, frame: Any) -> None:
        nonlocal interrupted
        interrupted = True

    signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, original)
        if interrupted:
            raise KeyboardInterrupt


def extract_droid_observation(args: argparse.Namespace, obs_dict: dict[str, Any]) -> dict[str, Any]:
    """Left stereo images by camera serial (alpha dropped, BGR -> RGB), joint and gripper state."""
    images = obs_dict["image"]
    found: dict[str, Any] = {}
    for key, img in images.items():
        if "left" not in key:
            continue
        for name, serial in (
            ("left", args.left_camera_id),
            ("right", args.right_camera_id),
            ("wrist", args.wrist_camera_id),
        ):
            if serial in key:
                found[name] = np.asarray(img)[..., :3][..., ::-1]
    state = obs_dict["robot_state"]
    return {
        "left_image": found.get("left"),
        "right_image": found.get("right"),
        "wrist_image": found.get("wrist"),
        "joint_position": np.asarray(state["joint_positions"], dtype=np.float64),
        "gripper_position": np.asarray([state["gripper_position"]], dtype=np.float64),
    }


def request_from(
    args: argparse.Namespace, curr: dict[str, Any], instruction: str
) -> dict[str, Any]:
    return {
        "observation/exterior_image_1_left": resize_with_pad(
            curr[f"{args.external_camera}_image"], 224, 224
        ),
        "observation/wrist_image_left": resize_with_pad(curr["wrist_image"], 224, 224),
        "observation/joint_position": curr["joint_position"],
        "observation/gripper_position": curr["gripper_position"],
        "prompt": instruction,
    }


def postprocess_action(action: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Binarise the gripper at 0.5 and clip every dimension to [-1, 1] (openpi's DROID client)."""
    a = np.asarray(action, dtype=np.float64).copy()
    a[-1] = 1.0 if a[-1] > 0.5 else 0.0
    return np.clip(a, -1.0, 1.0)


def rollout_droid(
    args: argparse.Namespace, env: Any, policy: Any, instruction: str
) -> dict[str, Any]:  # pragma: no cover - needs a DROID robot
    forward_s: list[float] = []
    joints: list[npt.NDArray[np.float64]] = []
    chunk: npt.NDArray[np.float64] | None = None
    done_in_chunk = 0
    t_step = 0
    for t_step in range(args.max_timesteps):  # noqa: B007 - read after the loop
        start = time.time()
        try:
            curr = extract_droid_observation(args, env.get_observation())
            joints.append(curr["joint_position"])
            if chunk is None or done_in_chunk >= args.open_loop_horizon:
                done_in_chunk = 0
                with prevent_keyboard_interrupt():
                    out = policy.infer(request_from(args, curr, instruction))
                chunk = np.asarray(out["actions"])
                forward_s.append(out["policy_timing"]["infer_ms"] / 1000.0)
            action = postprocess_action(chunk[done_in_chunk])
            done_in_chunk += 1
            env.step(action)
            elapsed = time.time() - start
            if elapsed < 1 / CONTROL_HZ:
                time.sleep(1 / CONTROL_HZ - elapsed)
        except KeyboardInterrupt:
            break
    summary = metrics.episode_summary(
        forward_s, args.open_loop_horizon, np.asarray(joints), 1 / CONTROL_HZ
    )
    return {"duration": t_step, **summary}


def rollout_bridge(
    args: argparse.Namespace, bridge: Any, instruction: str, log_path: pathlib.Path
) -> dict[str, Any]:
    log = bridge.run_episode(instruction, args.max_timesteps, log_path)
    return {"duration": len(log.timestamps), "log": str(log_path), **log.summary()}


def make_bridge(args: argparse.Namespace, client: Any) -> tuple[Any, Any]:
    from imle_vla_client.franka import (
        BridgeConfig,
        FrankaBridge,
        SafetyLimits,
        SessionPolicy,
        SyntheticCamera,
        make_backend,
    )

    robot = (
        make_backend("kinematic")
        if args.robot == "kinematic"
        else make_backend(args.robot, hostname=args.robot_ip)
    )
    cams = {
        "exterior": SyntheticCamera(robot.joint_positions),
        "wrist": SyntheticCamera(robot.joint_positions, joints=(2, 3), tint=(32, 200, 64)),
    }
    cfg = BridgeConfig(
        control_hz=CONTROL_HZ,
        horizon=args.open_loop_horizon,
        mode=args.mode,
        blend=args.blend,
        velocity_scale=args.velocity_scale,
        limits=SafetyLimits(velocity_fraction=args.velocity_fraction),
    )
    policy = SessionPolicy(client, args.head, flow_steps=args.flow_steps)
    return FrankaBridge(policy, robot, cams, cfg, head=args.head), robot


def ask_success(args: argparse.Namespace) -> float:
    if args.success is not None:
        return float(args.success) / 100.0
    while True:
        answer = input(
            "Did the rollout succeed? (enter y for 100%, n for 0%), or a numeric value 0-100: "
        )
        value = {"y": 100.0, "n": 0.0}.get(answer.strip().lower())
        try:
            value = float(answer) if value is None else value
        except ValueError:
            continue
        if 0.0 <= value <= 100.0:
            return value / 100.0
        print(f"Success must be a number in [0, 100] but got: {value}")


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    from imle_vla_client import PolicyClient
    from imle_vla_client.openpi_policy import ImleVlaPolicy

    args = parse_args(argv)
    if args.robot == "droid":
        assert args.external_camera in ("left", "right"), "choose --external-camera left or right"
    client = PolicyClient(
        f"{args.remote_host}:{args.remote_port}", head=args.head, api_key=args.api_key
    )
    env: Any = None
    bridge: Any = None
    robot: Any = None
    if args.robot == "droid":  # pragma: no cover - needs DROID
        from droid.robot_env import RobotEnv

        env = RobotEnv(action_space="joint_velocity", gripper_action_space="position")
        policy = ImleVlaPolicy(
            client=client, head=args.head, flow_steps=args.flow_steps, robot="droid"
        )
    else:
        bridge, robot = make_bridge(args, client)
    results_dir = pathlib.Path(args.results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    episode = 0
    try:
        while True:
            instruction = (
                args.instruction if args.instruction is not None else input("Enter instruction: ")
            )
            stamp = datetime.datetime.now().strftime("%Y_%m_%d_%H-%M-%S")
            if env is not None:  # pragma: no cover
                row = rollout_droid(args, env, policy, instruction)
            else:
                row = rollout_bridge(
                    args, bridge, instruction, results_dir / f"episode_{stamp}_{episode}.npz"
                )
            row.update(
                success=ask_success(args), instruction=instruction, head=args.head, episode=episode
            )
            rows.append(row)
            print(
                {
                    k: row[k]
                    for k in (
                        "episode",
                        "success",
                        "forward_passes",
                        "vla_wc_s",
                        "action_throughput_hz",
                    )
                    if k in row
                },
                "jerk",
                row.get("jerk"),
            )
            episode += 1
            if args.episodes is not None:
                if episode >= args.episodes:
                    break
            elif input("Do one more eval? (enter y or n) ").lower() != "y":
                break
            if env is not None:  # pragma: no cover
                env.reset()
            elif hasattr(robot, "move_to"):
                robot.move_to(np.array([0.0, 0.0, 0.0, -1.5708, 0.0, 1.5708, 0.7854]))
    finally:
        if robot is not None:
            robot.close()
        client.close()
    csv_path = results_dir / f"eval_{datetime.datetime.now().strftime('%I-%M%p_%B_%d_%Y')}.csv"
    keys = sorted({k for r in rows for k in r})
    with csv_path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)
    print(f"Results saved to {csv_path}")
    return rows


if __name__ == "__main__":  # pragma: no cover
    main()
