"""Franka bridge: receding-horizon execution of action chunks on a Panda/FR3, or kinematically."""

from imle_vla_client.franka.backends import FrankyRobot, KinematicRobot, RobotBackend, make_backend
from imle_vla_client.franka.bridge import (
    BridgeConfig,
    Chunk,
    ChunkPolicy,
    FrankaBridge,
    OpenpiChunkPolicy,
    SessionPolicy,
)
from imle_vla_client.franka.cameras import (
    Camera,
    CameraUnavailable,
    OpenCVCamera,
    RealSenseCamera,
    SyntheticCamera,
    ZedCamera,
    open_camera,
)
from imle_vla_client.franka.episode_log import EpisodeLog, plot_episode
from imle_vla_client.franka.safety import SafetyLimits, UnsafeCommand

__all__ = [
    "BridgeConfig",
    "Camera",
    "CameraUnavailable",
    "Chunk",
    "ChunkPolicy",
    "EpisodeLog",
    "FrankaBridge",
    "FrankyRobot",
    "KinematicRobot",
    "OpenCVCamera",
    "OpenpiChunkPolicy",
    "RealSenseCamera",
    "RobotBackend",
    "SafetyLimits",
    "SessionPolicy",
    "SyntheticCamera",
    "UnsafeCommand",
    "ZedCamera",
    "make_backend",
    "open_camera",
    "plot_episode",
]
