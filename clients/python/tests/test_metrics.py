import numpy as np
import pytest

from imle_vla_client import metrics


def test_jerk_of_a_cubic_is_six_times_its_leading_coefficient() -> None:
    # q_j(t) = a_j t^3 + b_j t^2 + c_j t + d_j: the third difference is exactly 6 a_j dt^3, so
    # the jerk is 6 a_j; averaged over joints in magnitude: 6 * mean(|a_j|).
    dt = 1.0 / 15.0
    t = np.arange(60) * dt
    a = np.array([0.5, -1.0, 2.0, 0.25, -0.75, 1.5, -3.0])
    b, c, d = np.linspace(-1, 1, 7), np.linspace(2, -2, 7), np.linspace(0, 1, 7)
    q = a * t[:, None] ** 3 + b * t[:, None] ** 2 + c * t[:, None] + d
    assert metrics.proprioceptive_jerk(q, dt) == pytest.approx(6.0 * np.mean(np.abs(a)), rel=1e-6)


def test_third_difference_values() -> None:
    q = np.array([0.0, 1.0, 8.0, 27.0, 64.0])  # t^3 at dt = 1
    np.testing.assert_allclose(metrics.third_backward_difference(q), [6.0, 6.0])


def test_jerk_ignores_gripper_and_is_zero_for_quadratics() -> None:
    dt = 0.01
    t = np.arange(100) * dt
    arm = np.stack([0.3 * t**2 + k for k in range(7)], axis=1)
    gripper = (np.sin(40 * t) > 0).astype(float)[:, None]  # very jerky, must not count
    q = np.concatenate([arm, gripper], axis=1)
    assert metrics.proprioceptive_jerk(q, dt) == pytest.approx(0.0, abs=1e-6)
    assert metrics.proprioceptive_jerk(np.concatenate([arm, gripper], 1), dt, arm_joints=8) > 1.0


def test_jerk_rejects_short_trajectories_and_bad_dt() -> None:
    with pytest.raises(ValueError):
        metrics.proprioceptive_jerk(np.zeros((3, 7)), 0.1)
    with pytest.raises(ValueError):
        metrics.proprioceptive_jerk(np.zeros((10, 7)), 0.0)


def test_vla_wall_clock_and_throughput() -> None:
    passes = [0.02, 0.03, 0.05]  # 3 passes in 0.1 s -> 30 Hz
    assert metrics.vla_wall_clock(passes) == pytest.approx(0.1)
    assert metrics.inference_frequency(passes) == pytest.approx(30.0)
    assert metrics.action_throughput(passes, horizon=10) == pytest.approx(300.0)
    assert metrics.action_throughput([], horizon=10) == 0.0
    s = metrics.episode_summary(passes, 8)
    assert s["forward_passes"] == 3 and s["action_throughput_hz"] == pytest.approx(240.0)
