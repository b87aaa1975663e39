import numpy as np
import pytest
import torch

from dspv2.configs import ConfigError, from_dict, to_dict
from dspv2.embodiment import Component, Embodiment, get_embodiment


def test_s1_layout_matches_authors():
    e = get_embodiment("s1")
    assert e.dim == 33
    s = e.slices()
    assert s["chassis"] == slice(0, 3) and s["torso"] == slice(3, 10)
    assert s["left_arm"] == slice(10, 17) and s["left_gripper"] == slice(17, 18)
    assert s["right_arm"] == slice(18, 25) and s["right_gripper"] == slice(25, 26)
    assert s["head"] == slice(26, 33)
    assert e.view_names == ["head", "left_wrist", "right_wrist", "torso"]
    assert e.depth_camera == "head" and e.chassis == "chassis"
    assert e.state_indices() == list(range(3, 33))
    assert [q.start for q in e.quaternion_slices()] == [6, 13, 21, 29]


def test_split_join_roundtrip_numpy_and_torch():
    e = get_embodiment("s1")
    v = np.arange(66, dtype=float).reshape(2, 33)
    parts = e.split(v)
    assert parts["right_gripper"].shape == (2, 1) and parts["right_gripper"][0, 0] == 25
    assert np.array_equal(e.join(parts), v)
    vt = torch.tensor(v)
    assert torch.equal(e.join(e.split(vt)), vt)
    with pytest.raises(ValueError, match="expected last dimension 33"):
        e.split(np.zeros((2, 32)))
    with pytest.raises(KeyError, match="missing components"):
        e.join({"chassis": v[:, :3]})


def test_standardize_quaternions_yaw_and_grippers():
    e = get_embodiment("s1")
    v = np.zeros((3, 33))
    v[:, 2] = 4.0  # yaw beyond pi
    for s in e.quaternion_slices():
        v[:, s] = [0.0, 0.0, 0.0, -3.0]
    v[:, 17] = 1.7
    out = e.standardize(v)
    for s in e.quaternion_slices():
        assert np.allclose(out[:, s], [0, 0, 0, 1])
    assert np.allclose(out[:, 2], 4.0 - 2 * np.pi)
    assert np.allclose(out[:, 17], 1.0)
    assert v[0, 17] == 1.7, "standardize must not modify its input"
    t = e.standardize(torch.tensor(v))
    assert torch.allclose(t, torch.tensor(out))


def test_embodiment_validation_errors():
    with pytest.raises(ValueError, match="duplicate component"):
        Embodiment("x", (Component("a", "scalar"), Component("a", "pose")))
    with pytest.raises(ValueError, match="kind"):
        Component("a", "joint")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="at most one se2_delta"):
        Embodiment("x", (Component("a", "se2_delta"), Component("b", "se2_delta")))
    with pytest.raises(KeyError, match="unknown embodiment preset"):
        get_embodiment("nope")


def test_embodiment_config_roundtrip_and_shorthand():
    e = get_embodiment("s1")
    assert from_dict(Embodiment, to_dict(e)) == e
    fixed = Embodiment("arm", (Component("arm", "pose"), Component("gripper", "scalar", 0, 1)))
    assert fixed.chassis is None and fixed.state_indices() == list(range(8))
    with pytest.raises(ConfigError, match=r"components\[0\].kind"):
        from_dict(Embodiment, {"name": "x", "components": [{"name": "a", "kind": "bogus"}]})
