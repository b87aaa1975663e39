import numpy as np
import pytest
import torch

from dspv2 import geometry
from dspv2.configs import ConfigError, from_dict, to_dict
from dspv2.embodiment import Component, Embodiment, FeatureLayout, get_embodiment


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


# ----------------------------------------------------------------------------- policy features
def _head_yaws_through_w_zero(n: int = 41) -> np.ndarray:
    """s1 vectors whose head turns about z from 170 to 190 degrees: w = cos(yaw / 2) crosses 0."""
    emb = get_embodiment("s1")
    vec = np.zeros((n, emb.dim))
    for s in emb.quaternion_slices():
        vec[:, s.stop - 1] = 1.0
    yaw = np.radians(np.linspace(170.0, 190.0, n))
    head = emb.slice("head")
    vec[:, head.start + 3 : head.stop] = geometry.quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), yaw)
    return emb.standardize(vec)


def test_features_are_continuous_where_sign_canonical_quaternions_jump():
    emb = get_embodiment("s1")
    vec = _head_yaws_through_w_zero()
    head = emb.slice("head")
    quat = vec[:, head.start + 3 : head.stop]
    assert np.abs(np.diff(quat, axis=0)).max() > 1.5  # w >= 0 flips the sign at 180 degrees
    layout = FeatureLayout(emb)  # rot6d by default
    feats = layout.encode(vec)
    assert feats.shape == (len(vec), 41) and layout.dim == 41
    step = np.abs(np.diff(feats, axis=0)).max()
    assert step < 0.02  # 0.5 degree per frame: every feature moves by less than 0.01
    back = layout.decode(feats)
    np.testing.assert_allclose(back, vec, atol=1e-9)  # round trip (standardized quaternions)
    legacy = FeatureLayout(emb, "quat").encode(vec)
    assert np.abs(np.diff(legacy, axis=0)).max() > 1.5  # the authors' target keeps the jump


def test_mean_of_two_close_orientations_is_close_in_features_not_in_quaternions():
    """Orientations 2 degrees apart on both sides of w = 0: a regressor trained on both predicts
    their mean. The mean of the features is between them; the mean of the quaternions is not."""
    emb = get_embodiment("s1")
    vec = _head_yaws_through_w_zero(21)[[9, 11]]  # 179 and 181 degrees
    head = emb.slice("head")
    q = vec[:, head.start + 3 : head.stop]
    assert q[0] @ q[1] < 0  # opposite hemispheres after canonicalization
    for rotation, ok in (("rot6d", True), ("quat", False)):
        layout = FeatureLayout(emb, rotation)
        mean = layout.decode(layout.encode(vec).mean(0))
        err = np.degrees(geometry.quat_angle(mean[head.start + 3 : head.stop], q[0]))
        assert (err < 2.0) == ok, (rotation, err)


def test_feature_layout_state_indices_and_names():
    layout = FeatureLayout(get_embodiment("s1"))
    assert layout.state_indices() == list(range(3, 41))  # all but the chassis
    names = layout.entry_names()
    assert len(names) == 41 and names[:3] == ["chassis.dx", "chassis.dy", "chassis.dyaw"]
    assert names[layout.slice("head").start + 3] == "head.r6d[0]"
    with pytest.raises(ValueError, match="rotation encoding"):
        FeatureLayout(get_embodiment("s1"), "euler")
    with pytest.raises(ValueError, match="expected last dimension 41"):
        layout.decode(np.zeros((2, 33)))


def test_entry_weights_by_component_and_by_entry():
    layout = FeatureLayout(get_embodiment("s1"))
    names = layout.entry_names()
    w = layout.entry_weights({"chassis.dyaw": 8.0, "chassis": 3.0, "left_gripper": 0.0})
    assert len(w) == layout.dim
    assert w[:3] == [3.0, 3.0, 8.0], "an entry's weight wins over its component's, whatever the order"
    assert w[names.index("left_gripper")] == 0.0
    assert sum(w) == 3 + 3 + 8 + 0 + (layout.dim - 4)
    assert layout.entry_weights({}) == [1.0] * layout.dim
    with pytest.raises(KeyError, match="'chasis'.*chassis.dyaw"):
        layout.entry_weights({"chasis": 2.0})
    with pytest.raises(ValueError, match="'head.x' must be finite and >= 0"):
        layout.entry_weights({"head.x": -1.0})
    with pytest.raises(ValueError, match="'head' must be finite"):
        layout.entry_weights({"head": float("nan")})


@pytest.mark.parametrize("as_torch", [False, True])
def test_decode_converts_every_pose_at_once_with_the_per_pose_numbers(as_torch):
    """decode converts all poses' 6-D rotations in one batched call: the bits of one call per pose."""
    emb = get_embodiment("s1")
    layout = FeatureLayout(emb)
    rng = np.random.default_rng(2)
    feat = rng.normal(size=(3, 16, layout.dim))
    feat = torch.from_numpy(feat).float() if as_torch else feat
    parts = []
    for c, s in zip(emb.components, layout.slices().values()):
        v = feat[..., s]
        if c.kind == "pose":
            q = geometry.matrix_to_quat(geometry.rot6d_to_matrix(v[..., 3:9]))
            v = geometry._cat([v[..., :3], q])
        parts.append(v)
    expected = emb.standardize(geometry._cat(parts))
    got = layout.decode(feat)
    assert got.shape == (3, 16, emb.dim)
    if as_torch:
        assert torch.equal(got, expected)
    else:
        assert got.tobytes() == expected.tobytes()


@pytest.mark.parametrize("rotation", ["rot6d", "quat"])
@pytest.mark.parametrize("as_torch", [False, True])
def test_encode_converts_every_pose_at_once_with_the_per_pose_numbers(rotation, as_torch):
    """encode, batched over the poses, gives the bits of one conversion per pose."""
    emb = get_embodiment("s1")
    layout = FeatureLayout(emb, rotation)
    rng = np.random.default_rng(3)
    vec = rng.normal(size=(4, 5, emb.dim))
    for c in emb.components:
        if c.kind == "pose":
            s = emb.slice(c.name)
            q = vec[..., s.start + 3 : s.start + 7]
            vec[..., s.start + 3 : s.start + 7] = q / np.linalg.norm(q, axis=-1, keepdims=True)
    vec = torch.from_numpy(vec) if as_torch else vec
    parts = []
    for c in emb.components:
        v = vec[..., emb.slice(c.name)]
        if c.kind == "pose":
            q = geometry.quat_standardize(v[..., 3:7])
            rot = q if rotation == "quat" else geometry.matrix_to_rot6d(geometry.quat_to_matrix(q))
            v = geometry._cat([v[..., :3], rot])
        parts.append(v)
    expected = geometry._cat(parts)
    got = layout.encode(vec)
    assert got.shape == expected.shape == (4, 5, layout.dim)
    assert torch.equal(got, expected) if as_torch else got.tobytes() == expected.tobytes()
