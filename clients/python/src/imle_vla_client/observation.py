"""Observations: the dicts robot scripts build, mapped onto the server's camera slots and state.

openpi scripts send DROID- or LIBERO-keyed dicts; the server's model has camera slots named as in
pi0.5 (`base_0_rgb`, `left_wrist_0_rgb`, `right_wrist_0_rgb`). The mappings follow openpi's
`DroidInputs` / `LiberoInputs` transforms: exterior (or agent-view) camera -> base, wrist camera ->
left wrist, right wrist left empty; DROID state = joint_position (7) ++ gripper_position (1),
LIBERO state = observation/state (8).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from imle_vla_client.errors import InvalidObservation

BASE = "base_0_rgb"
LEFT_WRIST = "left_wrist_0_rgb"
RIGHT_WRIST = "right_wrist_0_rgb"

DROID_KEYS = {
    "observation/exterior_image_1_left": BASE,
    "observation/wrist_image_left": LEFT_WRIST,
}
LIBERO_KEYS = {
    "observation/image": BASE,
    "observation/wrist_image": LEFT_WRIST,
}


@dataclass
class Observation:
    """One observation in the server's terms: images by camera slot, flat state, prompt."""

    images: dict[str, npt.NDArray[np.uint8]] = field(default_factory=dict)
    state: npt.NDArray[np.float32] = field(default_factory=lambda: np.zeros(0, np.float32))
    prompt: str = ""


def as_uint8_hwc(image: Any, name: str) -> npt.NDArray[np.uint8]:
    """Coerce an image to uint8 HWC RGB, as openpi's `_parse_image` does.

    Floats are taken as [0, 1] and scaled by 255 (LeRobot stores images that way); CHW with three
    channels first is transposed. Anything else that is not HxWx3 is refused with a clear message.
    """
    arr = np.asarray(image)
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)):
            raise InvalidObservation(f"image {name!r} has non-finite values")
        arr = (255.0 * np.clip(arr, 0.0, 1.0)).astype(np.uint8)
    elif arr.dtype != np.uint8:
        raise InvalidObservation(f"image {name!r} has dtype {arr.dtype}; expected uint8 or float")
    if arr.ndim == 3 and arr.shape[0] == 3 and arr.shape[-1] != 3:
        arr = np.transpose(arr, (1, 2, 0))
    if arr.ndim != 3 or arr.shape[-1] != 3 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise InvalidObservation(f"image {name!r} has shape {arr.shape}; expected (H, W, 3)")
    return np.ascontiguousarray(arr)


def _vector(value: Any, name: str) -> npt.NDArray[np.float32]:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(arr)):
        raise InvalidObservation(f"{name!r} has non-finite values")
    return arr.astype(np.float32)


def _prompt(obs: Mapping[str, Any]) -> str:
    prompt = obs.get("prompt", "")
    if isinstance(prompt, bytes):
        prompt = prompt.decode("utf-8")
    if isinstance(prompt, np.ndarray):
        prompt = str(prompt.item()) if prompt.size == 1 else str(prompt)
    return str(prompt)


def detect_robot(obs: Mapping[str, Any]) -> str:
    """Which key convention a dict uses: "droid", "libero" or "native" (server slot names)."""
    if "observation/joint_position" in obs or "observation/exterior_image_1_left" in obs:
        return "droid"
    if "observation/state" in obs or "observation/image" in obs:
        return "libero"
    return "native"


def from_openpi(obs: Mapping[str, Any], robot: str | None = None) -> Observation:
    """Map a DROID-, LIBERO- or natively-keyed dict onto camera slots, state and prompt.

    Native dicts look like `{"images": {"base_0_rgb": ...}, "state": [...], "prompt": "..."}`.
    """
    kind = robot or detect_robot(obs)
    out = Observation(prompt=_prompt(obs))
    if kind == "droid":
        for key, slot in DROID_KEYS.items():
            if key not in obs:
                raise InvalidObservation(f"DROID observation is missing {key!r}")
            out.images[slot] = as_uint8_hwc(obs[key], key)
        for key in ("observation/joint_position", "observation/gripper_position"):
            if key not in obs:
                raise InvalidObservation(f"DROID observation is missing {key!r}")
        joints = _vector(obs["observation/joint_position"], "observation/joint_position")
        # openpi promotes a scalar gripper position to a 1-vector before concatenating.
        gripper = _vector(obs["observation/gripper_position"], "observation/gripper_position")
        out.state = np.concatenate([joints, gripper]).astype(np.float32)
    elif kind == "libero":
        for key, slot in LIBERO_KEYS.items():
            if key not in obs:
                raise InvalidObservation(f"LIBERO observation is missing {key!r}")
            out.images[slot] = as_uint8_hwc(obs[key], key)
        if "observation/state" not in obs:
            raise InvalidObservation("LIBERO observation is missing 'observation/state'")
        out.state = _vector(obs["observation/state"], "observation/state")
    elif kind == "native":
        images = obs.get("images", {})
        if not isinstance(images, Mapping):
            raise InvalidObservation("'images' must map camera names to arrays")
        for slot, img in images.items():
            out.images[str(slot)] = as_uint8_hwc(img, str(slot))
        out.state = _vector(obs.get("state", []), "state")
    else:
        raise InvalidObservation(f"unknown robot key convention {kind!r}")
    return out
