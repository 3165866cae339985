import numpy as np
import pytest

from imle_vla_client import InvalidObservation, StatusCode, build_request, from_openpi
from imle_vla_client.observation import BASE, LEFT_WRIST, detect_robot


def droid_obs() -> dict:
    rng = np.random.default_rng(0)
    return {
        "observation/exterior_image_1_left": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image_left": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/joint_position": np.arange(7) * 0.1,
        "observation/gripper_position": np.array([0.5]),
        "prompt": "pick up the cube",
    }


def test_droid_keys_map_onto_camera_slots_and_state() -> None:
    obs = droid_obs()
    o = from_openpi(obs)
    assert detect_robot(obs) == "droid"
    assert set(o.images) == {BASE, LEFT_WRIST}
    np.testing.assert_array_equal(o.images[BASE], obs["observation/exterior_image_1_left"])
    np.testing.assert_array_equal(o.images[LEFT_WRIST], obs["observation/wrist_image_left"])
    np.testing.assert_allclose(o.state, [0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.5], rtol=1e-6)
    assert o.prompt == "pick up the cube"


def test_droid_scalar_gripper_is_promoted() -> None:
    obs = droid_obs()
    obs["observation/gripper_position"] = np.float64(0.25)
    assert from_openpi(obs).state.shape == (8,)


def test_libero_keys_and_float_chw_images() -> None:
    img = np.full((3, 32, 48), 0.5, dtype=np.float32)  # LeRobot-style float CHW
    obs = {
        "observation/image": img,
        "observation/wrist_image": np.zeros((32, 48, 3), np.uint8),
        "observation/state": np.linspace(0, 1, 8),
        "prompt": b"open the drawer",
    }
    o = from_openpi(obs)
    assert o.images[BASE].shape == (32, 48, 3) and o.images[BASE].dtype == np.uint8
    assert int(o.images[BASE][0, 0, 0]) == 127
    assert o.state.shape == (8,) and o.prompt == "open the drawer"


@pytest.mark.parametrize(
    "mutate, needle",
    [
        (lambda o: o.pop("observation/wrist_image_left"), "wrist_image_left"),
        (lambda o: o.__setitem__("observation/joint_position", [np.nan] * 7), "non-finite"),
        (lambda o: o.__setitem__("observation/wrist_image_left", np.zeros((5, 5))), "shape"),
        (
            lambda o: o.__setitem__("observation/wrist_image_left", np.zeros((5, 5, 3), np.int32)),
            "dtype",
        ),
    ],
)
def test_bad_observations_are_refused_with_clear_messages(mutate, needle) -> None:  # type: ignore[no-untyped-def]
    obs = droid_obs()
    mutate(obs)
    with pytest.raises(InvalidObservation) as info:
        from_openpi(obs)
    assert info.value.code is StatusCode.INVALID_ARGUMENT
    assert needle in info.value.message


def test_build_request_carries_raw_bytes_and_options() -> None:
    obs = droid_obs()
    req = build_request(obs, head="flow", flow_steps=5, seed=7, deadline_s=0.25, request_id="r1")
    raw = req.images[BASE].raw
    assert (raw.height, raw.width) == (224, 224)
    assert raw.data == obs["observation/exterior_image_1_left"].tobytes()
    assert req.head == "flow" and req.flow_steps == 5 and req.seed == 7
    assert req.deadline_ms == 250 and req.request_id == "r1"
    assert len(req.state) == 8
    with pytest.raises(ValueError):
        build_request(obs, seed=1, initial_noise=np.zeros(4))
    noisy = build_request(obs, initial_noise=np.ones((2, 3)))
    assert list(noisy.initial_noise.values) == [1.0] * 6 and not noisy.HasField("seed")
