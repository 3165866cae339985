"""Camera sources behind one interface: `read() -> uint8 HxWx3 RGB`.

`SyntheticCamera` draws a test pattern whose marker moves with the arm's joints, so a policy sees
different images when the arm moves. OpenCV and RealSense sources import their libraries only when
constructed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

Image = npt.NDArray[np.uint8]


class Camera(Protocol):
    def read(self) -> Image: ...

    def close(self) -> None: ...


class SyntheticCamera:
    """Gradient background plus a square whose position follows two joints."""

    def __init__(
        self,
        joint_positions: Callable[[], npt.NDArray[np.float64]],
        *,
        height: int = 224,
        width: int = 224,
        joints: tuple[int, int] = (0, 1),
        tint: tuple[int, int, int] = (255, 64, 32),
    ) -> None:
        self._q = joint_positions
        self.height, self.width = height, width
        self._joints = joints
        self._tint = np.array(tint, dtype=np.uint8)
        ys = np.linspace(0, 255, height, dtype=np.float64)[:, None]
        xs = np.linspace(0, 255, width, dtype=np.float64)[None, :]
        self._background = np.stack(
            [
                np.broadcast_to(xs, (height, width)),
                np.broadcast_to(ys, (height, width)),
                np.full((height, width), 96.0),
            ],
            axis=-1,
        ).astype(np.uint8)

    def marker_center(self, q: npt.NDArray[np.float64]) -> tuple[int, int]:
        """Pixel centre of the marker for joint positions q (one joint per image axis)."""
        a, b = self._joints
        # One radian moves the marker a quarter of the image; wrap so it never leaves the frame.
        cx = int((0.5 + q[a] / 4.0) * self.width) % self.width
        cy = int((0.5 + q[b] / 4.0) * self.height) % self.height
        return cx, cy

    def read(self) -> Image:
        img: Image = self._background.copy()
        cx, cy = self.marker_center(self._q())
        r = max(2, min(self.height, self.width) // 14)
        img[max(0, cy - r) : cy + r, max(0, cx - r) : cx + r] = self._tint
        return img

    def close(self) -> None:
        pass


class OpenCVCamera:
    """A V4L2/USB camera through OpenCV (`pip install opencv-python`)."""

    def __init__(
        self, index: int | str = 0, *, width: int | None = None, height: int | None = None
    ):
        import cv2  # lazily

        self._cv2 = cv2
        self._cap = cv2.VideoCapture(index)
        if width:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height:
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        if not self._cap.isOpened():
            raise RuntimeError(f"cannot open camera {index!r}")

    def read(self) -> Image:
        ok, frame = self._cap.read()
        if not ok:
            raise RuntimeError("camera read failed")
        rgb: Image = self._cv2.cvtColor(frame, self._cv2.COLOR_BGR2RGB)
        return rgb

    def close(self) -> None:
        self._cap.release()


class RealSenseCamera:
    """An Intel RealSense colour stream (`pip install pyrealsense2`)."""

    def __init__(
        self, serial: str | None = None, *, width: int = 640, height: int = 480, fps: int = 30
    ):
        import pyrealsense2 as rs  # lazily

        self._pipeline: Any = rs.pipeline()
        config = rs.config()
        if serial:
            config.enable_device(serial)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        self._pipeline.start(config)

    def read(self) -> Image:
        frames = self._pipeline.wait_for_frames()
        color = frames.get_color_frame()
        frame: Image = np.asanyarray(color.get_data()).copy()
        return frame

    def close(self) -> None:
        self._pipeline.stop()


def resize_with_pad(image: Image, height: int, width: int) -> Image:
    """Letterbox to (height, width) keeping the aspect ratio (nearest neighbour; numpy only).

    openpi's `image_tools.resize_with_pad` uses PIL bilinear; this one avoids the dependency and is
    exact for images that already have the target size.
    """
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image
    scale = min(height / h, width / w)
    nh, nw = max(1, int(round(h * scale))), max(1, int(round(w * scale)))
    ys = np.minimum((np.arange(nh) / scale).astype(int), h - 1)
    xs = np.minimum((np.arange(nw) / scale).astype(int), w - 1)
    resized = image[ys][:, xs]
    out = np.zeros((height, width, image.shape[2]), dtype=image.dtype)
    top, left = (height - nh) // 2, (width - nw) // 2
    out[top : top + nh, left : left + nw] = resized
    return out
