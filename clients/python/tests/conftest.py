"""Fixtures that start the real server binary and franky-sim on loopback.

The server binary is `$IMLE_VLA_BIN`, else `$CARGO_TARGET_DIR/debug/imle-vla`, else
`target/debug/imle-vla` at the repository root; tests that need it skip (with that reason) when
it does not exist, except under CI (`CI` set), where a missing binary fails them. franky-sim is
`$FRANKY_SIM_BIN` or `franky-sim` on PATH (the same rule); it listens on the fixed ports
1337/1338.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[3]


def skip_or_fail(reason: str) -> None:
    """Skip locally; under CI a missing prerequisite is a failure, never a silent skip."""
    if os.environ.get("CI"):
        pytest.fail(f"{reason} (CI is set: prerequisites must be installed)")
    pytest.skip(reason)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def server_binary() -> Path:
    if "IMLE_VLA_BIN" in os.environ:
        return Path(os.environ["IMLE_VLA_BIN"])
    # A shared CARGO_TARGET_DIR (as in this project's worktrees) comes before <repo>/target.
    target = Path(os.environ.get("CARGO_TARGET_DIR", REPO_ROOT / "target"))
    return target / "debug" / "imle-vla"


@dataclass
class Server:
    proc: subprocess.Popen[bytes]
    grpc_port: int
    http_port: int
    ws_port: int
    log_path: Path

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    def log_tail(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:]


def _ready(http_port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/readyz", timeout=1) as r:
            return int(r.status) == 200
    except (urllib.error.URLError, ConnectionError, OSError):
        return False


def start_server(
    checkpoint: Path, log_path: Path, timeout_s: float = 180.0, wait: bool = True
) -> Server:
    binary = server_binary()
    g, h, w = free_port(), free_port(), free_port()
    log = log_path.open("wb")
    proc = subprocess.Popen(
        [
            str(binary),
            "serve",
            "--checkpoint",
            str(checkpoint),
            "--grpc-port",
            str(g),
            "--http-port",
            str(h),
            "--ws-port",
            str(w),
            "--host",
            "127.0.0.1",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    server = Server(proc, g, h, w, log_path)
    if wait:
        wait_ready(server, timeout_s)
    return server


def wait_ready(server: Server, timeout_s: float = 180.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if server.proc.poll() is not None:
            raise RuntimeError(f"server exited with {server.proc.returncode}:\n{server.log_tail()}")
        if _ready(server.http_port):
            return
        time.sleep(0.2)
    stop_server(server)
    raise RuntimeError(f"server not ready within {timeout_s} s:\n{server.log_tail()}")


def stop_server(server: Server) -> None:
    if server.proc.poll() is None:
        server.proc.terminate()
        try:
            server.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            server.proc.kill()
            server.proc.wait()


@pytest.fixture(scope="session")
def demo_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    binary = server_binary()
    if not binary.exists():
        skip_or_fail(f"server binary {binary} not built (set IMLE_VLA_BIN or cargo build)")
    out = tmp_path_factory.mktemp("demo") / "checkpoint"
    r = subprocess.run(
        [str(binary), "init-demo", str(out)], capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, f"init-demo failed: {r.stdout}\n{r.stderr}"
    return out


@pytest.fixture(scope="session")
def server(demo_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = start_server(demo_checkpoint, tmp_path_factory.mktemp("logs") / "server.log")
    yield s
    stop_server(s)


@pytest.fixture(scope="session")
def client(server: Server) -> Iterator[Any]:
    from imle_vla_client import PolicyClient

    with PolicyClient(server.grpc_target, timeout_s=120.0) as c:
        yield c


@pytest.fixture(scope="session")
def metadata(client: Any) -> Any:
    return client.metadata()


def make_observation(
    meta: Any, seed: int = 0, prompt: str = "pick up the red cube"
) -> dict[str, Any]:
    """An openpi-keyed observation matching the server's robot preset and image size."""
    rng = np.random.default_rng(seed)
    h, w = meta.image_height or 224, meta.image_width or 224

    def img() -> np.ndarray:
        return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)

    if meta.robot == "libero":
        return {
            "observation/image": img(),
            "observation/wrist_image": img(),
            "observation/state": rng.uniform(-1, 1, meta.state_dim or 8),
            "prompt": prompt,
        }
    if meta.robot == "droid":
        return {
            "observation/exterior_image_1_left": img(),
            "observation/wrist_image_left": img(),
            "observation/joint_position": rng.uniform(-1, 1, 7),
            "observation/gripper_position": rng.uniform(0, 1, 1),
            "prompt": prompt,
        }
    return {
        "images": {cam: img() for cam in (meta.required_cameras or meta.cameras)},
        "state": rng.uniform(-1, 1, meta.state_dim),
        "prompt": prompt,
    }


def _port_taken(port: int) -> bool:
    # Bind rather than connect: franky-sim would take a probing connection for a robot client.
    with socket.socket() as s:
        # SO_REUSEADDR: connections of an earlier run in TIME_WAIT do not count, listeners do.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
        return False


@pytest.fixture(scope="session")
def franky_sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    try:
        import franky  # noqa: F401
    except ImportError:
        skip_or_fail("franky-control is not installed")
    exe = os.environ.get("FRANKY_SIM_BIN") or shutil.which("franky-sim")
    if not exe:
        skip_or_fail("franky-sim not found (set FRANKY_SIM_BIN or put franky-sim on PATH)")
        raise AssertionError  # unreachable: skip_or_fail raises
    if _port_taken(1337) or _port_taken(1338):
        skip_or_fail("ports 1337/1338 are taken (another franky-sim or robot server is running)")
    log_path = tmp_path_factory.mktemp("franky") / "franky-sim.log"
    proc = subprocess.Popen(
        [exe, "-s", "mujoco", "--hostname", "127.0.0.1"],
        stdout=log_path.open("wb"),
        stderr=subprocess.STDOUT,
    )
    deadline = time.monotonic() + 60
    # franky-sim prints this once both ports listen.
    while "Connect to the server" not in log_path.read_text(errors="replace"):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"franky-sim did not start:\n{log_path.read_text(errors='replace')}")
        time.sleep(0.2)
    yield "127.0.0.1"
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
