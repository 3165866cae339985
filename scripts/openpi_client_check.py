"""Drive a running `imle-vla serve` with the unmodified openpi client from PyPI.

Usage: python scripts/openpi_client_check.py [--host 127.0.0.1] [--port 8000] [--api-key KEY]
Needs `pip install openpi-client typing_extensions` (openpi-client 0.1.2 imports
typing_extensions without declaring it). Sends DROID-keyed observations and checks the reply.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from openpi_client import websocket_client_policy


def droid_observation(rng: np.random.Generator) -> dict[str, object]:
    return {
        "observation/exterior_image_1_left": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image_left": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/joint_position": rng.uniform(-1, 1, 7),
        "observation/gripper_position": rng.uniform(0, 1, 1),
        "prompt": "put the marker in the cup",
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--api-key", default=None)
    ap.add_argument("--requests", type=int, default=5)
    args = ap.parse_args()

    policy = websocket_client_policy.WebsocketClientPolicy(args.host, args.port, api_key=args.api_key)
    meta = policy.get_server_metadata()
    print("server metadata:", meta)
    rng = np.random.default_rng(0)
    for i in range(args.requests):
        t0 = time.perf_counter()
        out = policy.infer(droid_observation(rng))
        ms = (time.perf_counter() - t0) * 1e3
        actions = out["actions"]
        assert isinstance(actions, np.ndarray), type(actions)
        assert actions.shape == (meta["action_horizon"], meta["action_dim"]), actions.shape
        assert np.isfinite(actions).all()
        assert "infer_ms" in out["policy_timing"]
        assert ("prev_total_ms" in out["server_timing"]) == (i > 0)
        print(f"request {i}: actions {actions.shape} {actions.dtype}, client {ms:.1f} ms, server {out['server_timing']}")
    # A bad observation: the client raises on the server's text frame.
    try:
        policy.infer({"prompt": "no cameras"})
    except RuntimeError as e:
        print("bad observation raised as expected:", str(e).splitlines()[-1])
    else:
        print("bad observation did not raise", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
