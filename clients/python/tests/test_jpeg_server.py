"""JPEG over gRPC against the real server: smaller requests, (nearly) the same actions.

Tolerance, and why: JPEG at quality 90 moves the pixels of a real-looking 224x224 view by
1-2 grey levels on average (checked below), so the actions cannot be bit-equal; how far they move
depends on the model's sensitivity to its images. For the demo checkpoint (seeded noise, both
heads; actions of magnitude ~3) the measured change is ~0.0015, whereas swapping the exterior view
for another scene moves the actions by 0.03-0.08. We require the JPEG change to be at most
0.01 in absolute terms (below 0.5 % of the actions' range) and at most a fifth of the scene-swap
change: compression must matter far less than what the camera shows. PNG is lossless, so its
actions must equal the raw ones exactly (the server decodes encoded views to the same pixels).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from test_image_tools import photo_at, scene

from conftest import Server
from imle_vla_client import PolicyClient, image_tools

ABS_TOL = 0.01
REL_TO_SCENE_SWAP = 0.2


def _obs(exterior: np.ndarray, wrist: np.ndarray) -> dict[str, Any]:
    return {
        "observation/exterior_image_1_left": exterior,
        "observation/wrist_image_left": wrist,
        "observation/joint_position": np.linspace(-0.5, 0.5, 7),
        "observation/gripper_position": np.array([0.2]),
        "prompt": "pick up the red cube",
    }


@pytest.mark.parametrize("head", ["cimle", "flow"])
def test_jpeg_requests_are_smaller_and_give_the_same_actions(
    server: Server, metadata: Any, head: str
) -> None:
    assert metadata.robot == "droid"
    views = [image_tools.resize_with_pad(photo_at(720, 1280), 224, 224)]
    views.append(image_tools.resize_with_pad(scene(720, 1280, 3), 224, 224))
    wrist = image_tools.resize_with_pad(scene(480, 640, 1), 224, 224)
    clients = {
        fmt: PolicyClient(server.grpc_target, image_format=fmt, jpeg_quality=90, timeout_s=120)
        for fmt in ("raw", "jpeg", "png")
    }
    try:
        for i, exterior in enumerate(views):
            decoded = image_tools.decode(image_tools.encode_jpeg(exterior, 90)).astype(int)
            assert 0.2 < np.abs(decoded - exterior).mean() < 3.0  # lossy, but slightly

            def act(fmt: str, ext: np.ndarray = exterior) -> np.ndarray:
                r = clients[fmt].infer(_obs(ext, wrist), head=head, seed=3)
                return np.asarray(r.actions, dtype=np.float64)

            raw, jpeg, png = act("raw"), act("jpeg"), act("png")
            swapped = act("raw", views[1 - i])
            np.testing.assert_array_equal(png, raw)
            scene_change = float(np.abs(swapped - raw).max())
            jpeg_change = float(np.abs(jpeg - raw).max())
            assert scene_change > 2 * ABS_TOL  # the model does look at the image
            assert jpeg_change <= ABS_TOL, (jpeg_change, scene_change)
            assert jpeg_change <= REL_TO_SCENE_SWAP * scene_change, (jpeg_change, scene_change)
        raw_t, jpeg_t = clients["raw"].traffic, clients["jpeg"].traffic
        assert jpeg_t.images == 2 * len(views) and jpeg_t.raw_bytes == raw_t.sent_bytes / 2
        assert jpeg_t.sent_bytes < 0.2 * jpeg_t.raw_bytes  # > 80 % saved at quality 90
        assert clients["png"].traffic.sent_bytes < clients["png"].traffic.raw_bytes
    finally:
        for c in clients.values():
            c.close()
