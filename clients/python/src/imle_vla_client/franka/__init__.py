"""Franka bridge: receding-horizon execution of action chunks on a Panda/FR3, or kinematically."""

from imle_vla_client.franka.backends import FrankyRobot, KinematicRobot, RobotBackend, make_backend
from imle_vla_client.franka.bridge import (
    BridgeConfig,
    Chunk,
    ChunkPolicy,
    FrankaBridge,
    SessionPolicy,
)
from imle_vla_client.franka.cameras import Camera, OpenCVCamera, RealSenseCamera, SyntheticCamera
from imle_vla_client.franka.episode_log import EpisodeLog, plot_episode
from imle_vla_client.franka.safety import SafetyLimits, UnsafeCommand

__all__ = [
    "BridgeConfig",
    "Camera",
    "Chunk",
    "ChunkPolicy",
    "EpisodeLog",
    "FrankaBridge",
    "FrankyRobot",
    "KinematicRobot",
    "OpenCVCamera",
    "RealSenseCamera",
    "RobotBackend",
    "SafetyLimits",
    "SessionPolicy",
    "SyntheticCamera",
    "UnsafeCommand",
    "make_backend",
    "plot_episode",
]
