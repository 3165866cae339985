"""Camera sources behind one interface: `read() -> uint8 HxWx3 RGB`, `close()`, `synthetic`.

Real cameras: `OpenCVCamera` (a device index such as `0`, a `/dev/videoN` path, or any URL/file
OpenCV's VideoCapture opens: RTSP, HTTP MJPEG, a video file), `RealSenseCamera` (pyrealsense2)
and `ZedCamera` (the ZED SDK's `pyzed`). Each imports its library only when constructed and says
which package to install when it is missing. `open_camera("opencv:0")` builds one from a spec.

`SyntheticCamera` draws a test pattern whose marker moves with the arm's joints, so a policy sees
different images when the arm moves. It is marked `synthetic = True`: the DROID script refuses it
for a real arm.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

Image = npt.NDArray[np.uint8]


class CameraUnavailable(RuntimeError):
    """A camera backend's package is missing, or the device cannot be opened."""


class Camera(Protocol):
    synthetic: bool

    def read(self) -> Image: ...

    def close(self) -> None: ...


class SyntheticCamera:
    """Gradient background plus a square whose position follows two joints."""

    synthetic = True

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


def _missing(package: str, extra: str, err: ImportError) -> CameraUnavailable:
    return CameraUnavailable(
        f"{package} is not installed ({err}); install it with `pip install {extra}`"
    )


class OpenCVCamera:
    """A camera through OpenCV: device index, `/dev/videoN`, or a URL/file VideoCapture opens."""

    synthetic = False

    def __init__(
        self, source: int | str = 0, *, width: int | None = None, height: int | None = None
    ):
        try:
            import cv2  # lazily
        except ImportError as err:
            raise _missing(
                "OpenCV", "'imle-vla-client[droid]' (opencv-python-headless)", err
            ) from err
        self._cv2: Any = cv2
        self.source = source
        self._cap: Any = cv2.VideoCapture(source)
        if width:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        if height:
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        if not self._cap.isOpened():
            raise CameraUnavailable(f"OpenCV cannot open camera {source!r}")

    def read(self) -> Image:
        ok, frame_any = self._cap.read()
        frame: Any = frame_any
        if not ok or frame is None:
            raise CameraUnavailable(f"OpenCV camera {self.source!r}: read failed")
        if frame.ndim == 2:
            frame = self._cv2.cvtColor(frame, self._cv2.COLOR_GRAY2BGR)
        rgb: Image = self._cv2.cvtColor(frame[..., :3], self._cv2.COLOR_BGR2RGB)
        return rgb

    def close(self) -> None:
        self._cap.release()


class RealSenseCamera:
    """An Intel RealSense colour stream (`pip install pyrealsense2`)."""

    synthetic = False

    def __init__(
        self, serial: str | None = None, *, width: int = 640, height: int = 480, fps: int = 30
    ):
        try:
            import pyrealsense2 as rs  # lazily
        except ImportError as err:
            raise _missing("pyrealsense2", "pyrealsense2", err) from err
        self._pipeline: Any = rs.pipeline()
        config = rs.config()
        if serial:
            config.enable_device(serial)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        try:
            self._pipeline.start(config)
        except RuntimeError as err:
            raise CameraUnavailable(f"RealSense {serial or '(first)'}: {err}") from err

    def read(self) -> Image:
        frames = self._pipeline.wait_for_frames()
        color = frames.get_color_frame()
        frame: Image = np.asanyarray(color.get_data())[..., :3].copy()
        return frame

    def close(self) -> None:
        self._pipeline.stop()


class ZedCamera:
    """A Stereolabs ZED camera's left (or right) view through the ZED SDK's `pyzed.sl`.

    pyzed comes with the ZED SDK installer (not PyPI). Frames arrive BGRA and are returned RGB,
    as DROID's own ZED reader does before openpi's script sees them.
    """

    synthetic = False

    def __init__(
        self, serial: int | None = None, *, view: str = "left", resolution: str = "HD720"
    ) -> None:
        try:
            import pyzed.sl as sl  # lazily
        except ImportError as err:
            raise _missing(
                "pyzed (ZED SDK)", "the ZED SDK's Python API (get_python_api.py)", err
            ) from err
        self._sl = sl
        init = sl.InitParameters()
        init.camera_resolution = getattr(sl.RESOLUTION, resolution)
        if serial is not None:
            init.set_from_serial_number(int(serial))
        self._cam = sl.Camera()
        status = self._cam.open(init)
        if status != sl.ERROR_CODE.SUCCESS:
            raise CameraUnavailable(f"ZED {serial or '(first)'}: {status}")
        self._view = sl.VIEW.LEFT if view == "left" else sl.VIEW.RIGHT
        self._mat = sl.Mat()
        self._runtime = sl.RuntimeParameters()

    def read(self) -> Image:
        if self._cam.grab(self._runtime) != self._sl.ERROR_CODE.SUCCESS:
            raise CameraUnavailable("ZED: grab failed")
        self._cam.retrieve_image(self._mat, self._view)
        bgra = np.asarray(self._mat.get_data())
        rgb: Image = np.ascontiguousarray(bgra[..., 2::-1])
        return rgb

    def close(self) -> None:
        self._cam.close()


CAMERA_KINDS = ("opencv", "realsense", "zed", "synthetic")


def open_camera(spec: str, **kwargs: Any) -> Camera:
    """A camera from `KIND[:SOURCE]`: `opencv:0`, `opencv:/dev/video2`, `opencv:rtsp://...`,
    `realsense[:SERIAL]`, `zed[:SERIAL[:right]]`. A bare integer or URL means OpenCV.

    `synthetic` is refused here: synthetic images are built by the caller, against an arm's
    joints, and only where the arm is not real.
    """
    kind, _, rest = spec.partition(":")
    if kind not in CAMERA_KINDS:
        kind, rest = "opencv", spec
    if kind == "opencv":
        source: int | str = int(rest) if rest.strip().isdigit() else rest
        if source == "":
            source = 0
        return OpenCVCamera(source, **kwargs)
    if kind == "realsense":
        return RealSenseCamera(rest or None, **kwargs)
    if kind == "zed":
        serial, _, view = rest.partition(":")
        return ZedCamera(int(serial) if serial else None, view=view or "left", **kwargs)
    raise ValueError("synthetic cameras are not opened from a spec")


def resize_with_pad(image: Image, height: int, width: int) -> Image:
    """openpi's `image_tools.resize_with_pad` (PIL bilinear); see `imle_vla_client.image_tools`."""
    from imle_vla_client.image_tools import resize_with_pad as _resize

    return _resize(image, height, width)
