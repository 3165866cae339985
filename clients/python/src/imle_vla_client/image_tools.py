"""Client-side image preparation exactly as openpi's `openpi_client.image_tools` does it.

openpi's robot clients letterbox every camera frame to 224x224 with `resize_with_pad` (PIL,
bilinear) before sending it; the server's own resize leaves 224x224 inputs unchanged, so this
client-side resize is the one the model sees. `resize_with_pad` below performs the same PIL calls
in the same order (same ratio and rounding, same zero padding), so its output is byte-equal to
openpi_client's (tests/test_image_tools.py checks that on photographs and camera-sized frames).

`encode_jpeg` / `encode_png` produce the `Image.encoded` bytes the gRPC API accepts.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import numpy.typing as npt
from PIL import Image

BILINEAR = Image.Resampling.BILINEAR


def convert_to_uint8(img: npt.NDArray[Any]) -> npt.NDArray[np.uint8]:
    """Float images (taken as [0, 1]) to uint8 as openpi does: `(255 * img).astype(uint8)`."""
    if np.issubdtype(img.dtype, np.floating):
        scaled: npt.NDArray[np.uint8] = (255 * img).astype(np.uint8)
        return scaled
    return np.asarray(img, dtype=np.uint8)


def _resize_with_pad_pil(
    image: Image.Image, height: int, width: int, method: Image.Resampling
) -> Image.Image:
    cur_width, cur_height = image.size
    if cur_width == width and cur_height == height:
        return image
    ratio = max(cur_width / width, cur_height / height)
    resized_height = int(cur_height / ratio)
    resized_width = int(cur_width / ratio)
    resized = image.resize((resized_width, resized_height), resample=method)
    canvas = Image.new(resized.mode, (width, height), 0)
    pad_height = max(0, int((height - resized_height) / 2))
    pad_width = max(0, int((width - resized_width) / 2))
    canvas.paste(resized, (pad_width, pad_height))
    return canvas


def resize_with_pad(
    images: npt.NDArray[np.uint8],
    height: int,
    width: int,
    method: Image.Resampling = BILINEAR,
) -> npt.NDArray[np.uint8]:
    """Letterbox `[..., H, W, C]` uint8 images to (height, width) keeping the aspect ratio.

    openpi's `image_tools.resize_with_pad`: images already of the target size come back as they
    are (the same object); others are resized with PIL (`method`, bilinear by default) so the
    longer side fits and padded with zeros, centred.
    """
    if images.shape[-3:-1] == (height, width):
        return images
    original_shape = images.shape
    flat = images.reshape(-1, *original_shape[-3:])
    resized = np.stack(
        [
            np.asarray(_resize_with_pad_pil(Image.fromarray(im), height, width, method))
            for im in flat
        ]
    )
    out: npt.NDArray[np.uint8] = resized.reshape(*original_shape[:-3], *resized.shape[-3:])
    return out


def encode_jpeg(image: npt.NDArray[np.uint8], quality: int = 90) -> bytes:
    """JPEG bytes of an HxWx3 uint8 RGB image (PIL/libjpeg, 4:2:0 chroma, no EXIF)."""
    if not 1 <= quality <= 100:
        raise ValueError(f"JPEG quality must be in 1..100, got {quality}")
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def encode_png(image: npt.NDArray[np.uint8]) -> bytes:
    """Lossless PNG bytes of an HxWx3 uint8 RGB image."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG")
    return buf.getvalue()


def decode(data: bytes) -> npt.NDArray[np.uint8]:
    """JPEG/PNG bytes back to HxWx3 uint8 RGB (PIL's decoder)."""
    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"))
