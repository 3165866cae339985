"""Robot backends behind one interface: `kinematic` (numpy) and `franky` (real arm / franky-sim).

The bridge hands every backend a joint-space target to reach in `dt` seconds together with the
velocity to have there (the integrated joint-velocity action), so both backends follow the same
commanded trajectory and measured motion can be compared with it.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

Vec = npt.NDArray[np.float64]

DEFAULT_HOME = np.array([0.0, 0.0, 0.0, -1.5708, 0.0, 1.5708, 0.7854])


class RobotBackend(Protocol):
    def joint_positions(self) -> Vec:
        """Measured joint positions (7)."""
        ...

    def commanded_positions(self) -> Vec:
        """The controller's desired joint positions (q_d) right now."""
        ...

    def gripper_position(self) -> float:
        """Normalised gripper opening: 0 open, 1 closed (DROID's convention)."""
        ...

    def command(self, q_target: Vec, dq_target: Vec, dt: float) -> None:
        """Reach `q_target` with velocity `dq_target` in `dt` seconds (non-blocking)."""
        ...

    def set_gripper(self, closed: bool) -> None: ...

    def stop(self) -> None:
        """Bring the arm to rest now."""
        ...

    def finish(self) -> None:
        """Block until the last command (which ends at rest) has been carried out."""
        ...

    def close(self) -> None: ...


class KinematicRobot:
    """Integrates commanded joint velocities in wall time; no dynamics. For fast tests."""

    def __init__(self, q0: npt.ArrayLike = DEFAULT_HOME, clock: Any = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._q = np.asarray(q0, dtype=np.float64).copy()
        self._dq = np.zeros(7)
        self._t = self._clock()
        self._until = self._t
        self._gripper = 0.0
        self.stopped = False
        self.commands = 0
        self.stops = 0

    def _advance(self) -> None:
        now = self._clock()
        moving = max(0.0, min(now, self._until) - self._t)
        self._q = self._q + self._dq * moving
        self._t = now
        if now >= self._until:
            self._dq = np.zeros(7)

    def joint_positions(self) -> Vec:
        with self._lock:
            self._advance()
            return self._q.copy()

    def commanded_positions(self) -> Vec:
        return self.joint_positions()

    def joint_velocities(self) -> Vec:
        with self._lock:
            self._advance()
            return self._dq.copy()

    def gripper_position(self) -> float:
        return self._gripper

    def command(self, q_target: Vec, dq_target: Vec, dt: float) -> None:
        with self._lock:
            self._advance()
            # Move linearly onto the target within dt: velocity = displacement / dt.
            self._dq = (np.asarray(q_target, dtype=np.float64) - self._q) / dt
            self._until = self._t + dt
            self.stopped = False
            self.commands += 1

    def set_gripper(self, closed: bool) -> None:
        self._gripper = 1.0 if closed else 0.0

    def finish(self) -> None:
        with self._lock:
            remaining = self._until - self._clock()
        if remaining > 0:
            time.sleep(remaining)
        self.joint_positions()

    def stop(self) -> None:
        with self._lock:
            self._advance()
            self._dq = np.zeros(7)
            self._until = self._t
            self.stopped = True
            self.stops += 1

    def close(self) -> None:
        self.stop()


class FrankyRobot:
    """A Panda/FR3 through franky-control (real arm, or franky-sim on loopback).

    Each command is an asynchronous joint waypoint motion to (q_target, dq_target) with a minimum
    time of dt; franky replaces the running motion on the fly, so consecutive commands form one
    continuous trajectory whose desired positions equal the integrated actions.
    """

    def __init__(
        self,
        hostname: str = "127.0.0.1",
        *,
        realtime: bool = False,
        dynamics_factor: float = 1.0,
        gripper: bool = True,
        gripper_speed: float = 0.1,
    ) -> None:
        import franky  # lazily: only this backend needs franky-control

        self._franky = franky
        config = franky.RealtimeConfig.Enforce if realtime else franky.RealtimeConfig.Ignore
        self.robot = franky.Robot(hostname, realtime_config=config)
        self.robot.recover_from_errors()
        self.robot.relative_dynamics_factor = dynamics_factor
        self._gripper = franky.Gripper(hostname) if gripper else None
        self._last_target: Vec | None = None
        self.planner_failures = 0
        self._gripper_speed = gripper_speed
        self._gripper_max = float(self._gripper.max_width) if self._gripper else 0.08
        self._gripper_width = self._gripper_max
        # Gripper commands block for the whole finger motion and the gripper server takes one at a
        # time, so they run on their own thread; the control loop only sets the wanted state.
        self._gripper_wanted: bool | None = None
        self._gripper_done: bool | None = None
        self._gripper_wake = threading.Event()
        self._gripper_quit = False
        self._gripper_thread: threading.Thread | None = None
        if self._gripper is not None:
            self._gripper_thread = threading.Thread(
                target=self._gripper_loop, args=(self._gripper,), name="franky-gripper", daemon=True
            )
            self._gripper_thread.start()
        self._closed = False

    def _gripper_loop(self, gripper: Any) -> None:
        while not self._gripper_quit:
            self._gripper_wake.wait(timeout=0.5)
            self._gripper_wake.clear()
            wanted = self._gripper_wanted
            if wanted is None or wanted == self._gripper_done:
                continue
            width = 0.0 if wanted else self._gripper_max
            try:
                gripper.move(width, self._gripper_speed)
            except self._franky.Exception:
                pass  # a grasp that meets an object, or a fault: the next wish retries
            self._gripper_done = wanted
            self._gripper_width = float(gripper.width)

    def joint_positions(self) -> Vec:
        return np.asarray(self.robot.state.q, dtype=np.float64)

    def commanded_positions(self) -> Vec:
        return np.asarray(self.robot.state.q_d, dtype=np.float64)

    def gripper_position(self) -> float:
        if self._gripper is None:
            return 0.0
        return float(np.clip(1.0 - self._gripper_width / (self._gripper_max or 0.08), 0.0, 1.0))

    def _motion_failed(self) -> bool:
        """True (and errors cleared) if the running or last motion raised."""
        f = self._franky
        try:
            self.robot.poll_motion()
            return False
        except (RuntimeError, f.Exception):
            self.planner_failures += 1
            self.robot.recover_from_errors()
            return True

    def command(self, q_target: Vec, dq_target: Vec, dt: float) -> None:
        f = self._franky
        # Ruckig occasionally fails to synchronise a waypoint that has a non-zero target velocity
        # (error -111); the motion then ends where it was. Targets are absolute, so the next
        # command puts the trajectory back on track; the failure is only counted.
        self._motion_failed()
        waypoint = f.JointWaypoint(
            f.JointState(np.asarray(q_target, dtype=np.float64), np.asarray(dq_target)),
            minimum_time=f.Duration(max(1, int(round(dt * 1000.0)))),
        )
        self.robot.move(f.JointWaypointMotion([waypoint]), asynchronous=True)
        self._last_target = np.asarray(q_target, dtype=np.float64).copy()

    def set_gripper(self, closed: bool) -> None:
        if self._gripper is None or closed == self._gripper_wanted:
            return
        self._gripper_wanted = closed
        self._gripper_wake.set()

    def stop(self) -> None:
        f = self._franky
        try:
            self.robot.move(f.JointStopMotion(), asynchronous=True)
            self.robot.join_motion()
        except (RuntimeError, f.Exception):
            # The planner could not take over the running motion (or a reflex already stopped
            # the arm): let the running motion, which ends at rest, finish; then clear errors so
            # the next episode can start.
            try:
                self.robot.join_motion()
            except (RuntimeError, f.Exception):
                pass
            self.robot.recover_from_errors()

    def finish(self) -> None:
        f = self._franky
        try:
            self.robot.join_motion()
        except (RuntimeError, f.Exception):
            self.planner_failures += 1
            self.robot.recover_from_errors()
        if self._last_target is not None:
            # franky can report the last waypoint done with a residual desired velocity, which a
            # stop motion would then run out; settle onto the final target at rest instead.
            self.robot.move(
                f.JointWaypointMotion([f.JointWaypoint(f.JointState(self._last_target))])
            )

    def move_to(self, q: Vec, dynamics_factor: float = 0.2) -> None:
        """Blocking move to a joint configuration (episode reset)."""
        f = self._franky
        self.robot.move(
            f.JointMotion(np.asarray(q, dtype=np.float64), relative_dynamics_factor=dynamics_factor)
        )

    def close(self) -> None:
        """Stop the arm and drop both connections now.

        franky has no explicit disconnect: a connection ends when its object is freed. Whoever
        still holds this backend (a traceback, a log) would otherwise keep the robot's single
        client slot, and the next `franky.Robot(...)` for that robot would wait forever.
        """
        if self._closed:
            return
        self._closed = True
        self._gripper_quit = True
        self._gripper_wake.set()
        try:
            self.stop()
        finally:
            if self._gripper_thread is not None:
                # A finger motion in progress blocks the thread for at most its duration.
                self._gripper_thread.join(timeout=10.0)
            self._gripper = None
            del self.robot


def make_backend(name: str, **kwargs: Any) -> RobotBackend:
    if name == "kinematic":
        return KinematicRobot(**kwargs)
    if name in ("franky", "franky-sim"):
        return FrankyRobot(**kwargs)
    raise ValueError(f"unknown robot backend {name!r} (kinematic, franky)")
