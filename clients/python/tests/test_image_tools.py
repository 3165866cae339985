"""Client-side images: openpi's resize_with_pad exactly, JPEG/PNG encoding and its byte count.

openpi_client is part of the test environment (requirements-test.txt, installed by ci.sh): these
tests import it directly and fail, not skip, without it.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
from matplotlib import cbook
from openpi_client import image_tools as openpi_image_tools
from PIL import Image

from imle_vla_client import build_request, image_tools
from imle_vla_client.client import ImageTraffic
from imle_vla_client.franka.cameras import resize_with_pad as bridge_resize
from imle_vla_client.observation import BASE

# Camera frame sizes (H, W) robots send: ZED HD720 and its DROID 320x180 downsample, RealSense
# VGA, LIBERO's 256x256 renders, a portrait phone frame, odd sizes, and the target size itself.
SIZES = [(720, 1280), (180, 320), (480, 640), (256, 256), (640, 300), (333, 517), (224, 224)]


def photo() -> npt.NDArray[np.uint8]:
    """A real photograph (matplotlib's sample Grace Hopper portrait, 600x512 JPEG)."""
    with cbook.get_sample_data("grace_hopper.jpg") as f:
        return np.asarray(Image.open(f).convert("RGB"))


def photo_at(h: int, w: int) -> npt.NDArray[np.uint8]:
    """The photograph as a camera of that size would deliver it (high-quality downscale)."""
    return np.asarray(Image.fromarray(photo()).resize((w, h), Image.Resampling.LANCZOS))


def scene(h: int, w: int, seed: int) -> npt.NDArray[np.uint8]:
    """A rendered table-top: shaded background, a lit box with hard edges, texture, sensor noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    img = np.stack([90 + 80 * x, 110 + 60 * y, 140 - 50 * x * y], axis=-1)
    img += 12 * np.sin(40 * x + 7 * y)[..., None]  # wood-grain texture
    y0, x0 = int(0.4 * h), int(0.3 * w)
    img[y0 : y0 + h // 4, x0 : x0 + w // 5] = [200, 40, 30]  # the red cube
    img[y0 + h // 4 : y0 + h // 4 + max(1, h // 40), x0 : x0 + w // 5] = [40, 20, 15]  # shadow
    img += rng.normal(0, 3, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def images() -> list[npt.NDArray[np.uint8]]:
    out = [photo()]
    for i, (h, w) in enumerate(SIZES):
        out += [photo_at(h, w), scene(h, w, seed=i)]
    return out


@pytest.mark.parametrize("index", range(1 + 2 * len(SIZES)))
def test_resize_with_pad_equals_openpi_exactly(index: int) -> None:
    img = images()[index]
    ours = image_tools.resize_with_pad(img, 224, 224)
    theirs = openpi_image_tools.resize_with_pad(img, 224, 224)
    assert ours.dtype == theirs.dtype == np.uint8 and ours.shape == theirs.shape == (224, 224, 3)
    np.testing.assert_array_equal(ours, theirs)
    # The bridge and the evaluation scripts use the same function.
    np.testing.assert_array_equal(bridge_resize(img, 224, 224), theirs)


def test_resize_with_pad_batches_and_other_targets_equal_openpi() -> None:
    batch = np.stack([photo_at(180, 320), scene(180, 320, 1), scene(180, 320, 2)])
    np.testing.assert_array_equal(
        image_tools.resize_with_pad(batch, 224, 224),
        openpi_image_tools.resize_with_pad(batch, 224, 224),
    )
    nested = batch.reshape(3, 1, 180, 320, 3)
    np.testing.assert_array_equal(
        image_tools.resize_with_pad(nested, 128, 96),
        openpi_image_tools.resize_with_pad(nested, 128, 96),
    )
    same = photo_at(224, 224)
    assert image_tools.resize_with_pad(same, 224, 224) is same  # as openpi: returned unchanged


def test_the_old_nearest_neighbour_resize_would_fail_this_comparison() -> None:
    """The equality above discriminates: a nearest-neighbour letterbox (the client's resize
    before) differs from openpi's bilinear one by several grey levels on a photograph."""
    img = photo_at(720, 1280)
    h, w = img.shape[:2]
    scale = min(224 / h, 224 / w)
    nh, nw = int(h * scale), int(w * scale)
    ys = np.minimum((np.arange(nh) / scale).astype(int), h - 1)
    xs = np.minimum((np.arange(nw) / scale).astype(int), w - 1)
    nearest = np.zeros((224, 224, 3), np.uint8)
    top = (224 - nh) // 2
    nearest[top : top + nh] = img[ys][:, xs]
    diff = np.abs(nearest.astype(int) - openpi_image_tools.resize_with_pad(img, 224, 224))
    assert diff.max() > 20 and diff.mean() > 1.0


def test_convert_to_uint8_matches_openpi() -> None:
    f = np.linspace(0, 1, 3 * 16 * 16, dtype=np.float32).reshape(16, 16, 3)
    np.testing.assert_array_equal(
        image_tools.convert_to_uint8(f), openpi_image_tools.convert_to_uint8(f)
    )
    u = scene(16, 16, 0)
    np.testing.assert_array_equal(image_tools.convert_to_uint8(u), u)


def test_jpeg_is_smaller_close_and_quality_controls_size() -> None:
    img = image_tools.resize_with_pad(photo_at(720, 1280), 224, 224)
    q95, q50 = image_tools.encode_jpeg(img, 95), image_tools.encode_jpeg(img, 50)
    assert q95[:3] == b"\xff\xd8\xff" and len(q50) < len(q95) < img.nbytes / 4
    back = image_tools.decode(q95).astype(int)
    assert back.shape == img.shape and np.abs(back - img).mean() < 2.0
    png = image_tools.encode_png(img)
    np.testing.assert_array_equal(image_tools.decode(png), img)  # lossless
    with pytest.raises(ValueError, match="quality"):
        image_tools.encode_jpeg(img, 0)


def _droid_obs(img: npt.NDArray[np.uint8]) -> dict[str, object]:
    return {
        "observation/exterior_image_1_left": img,
        "observation/wrist_image_left": img[::-1].copy(),
        "observation/joint_position": np.zeros(7),
        "observation/gripper_position": np.zeros(1),
        "prompt": "pick up the cube",
    }


def test_build_request_sends_jpeg_and_counts_the_bytes() -> None:
    img = image_tools.resize_with_pad(photo_at(180, 320), 224, 224)
    traffic = ImageTraffic()
    req = build_request(_droid_obs(img), image_format="jpeg", jpeg_quality=80, traffic=traffic)
    data = req.images[BASE].encoded
    assert req.images[BASE].WhichOneof("data") == "encoded" and data[:3] == b"\xff\xd8\xff"
    assert traffic.images == 2 and traffic.raw_bytes == 2 * img.nbytes
    assert traffic.sent_bytes == sum(len(i.encoded) for i in req.images.values())
    assert 0.8 < traffic.saved_fraction < 1.0
    line = traffic.summary(requests_per_s=15 / 8)
    assert "% saved" in line and "Mbit/s" in line
    raw = build_request(_droid_obs(img), traffic=(t2 := ImageTraffic()))
    assert raw.images[BASE].raw.data == img.tobytes() and t2.saved_fraction == 0.0
    with pytest.raises(ValueError, match="image_format"):
        build_request(_droid_obs(img), image_format="webp")
