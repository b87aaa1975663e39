"""``dspv2 view``: what the recording holds (read back with ``rerun rrd print``), the token cells
against the sparse encoder, the Q-former attention capture against a direct computation, errors."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("rerun")

from dspv2.data.episode import read_episode, write_episode  # noqa: E402
from dspv2.data.synthetic import make_synthetic_episode  # noqa: E402
from dspv2.embodiment import (
    FeatureLayout,  # noqa: E402
    get_embodiment,  # noqa: E402
)
from dspv2.models.qformer import QFormer, QFormerConfig, capture_cross_attention  # noqa: E402
from dspv2.models.sparse_encoder import SparseEncoder, SparseEncoderConfig  # noqa: E402
from dspv2.normalization import feature_stats  # noqa: E402
from dspv2.policies.dspv2 import DSPv2Policy  # noqa: E402
from dspv2.viewer import (  # noqa: E402
    ViewOptions,
    choose_tokens,
    component_errors,
    heatmap_overlay,
    token_cells,
    view_cache,
    view_episode,
)
from tests_helpers import tiny_dspv2_config  # noqa: E402


def _entities(rrd: Path) -> set[str]:
    """Entity paths in a .rrd, from rerun's own reader (``rerun rrd print``)."""
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    cmd = [exe] if exe else [sys.executable, "-m", "rerun"]
    out = subprocess.run([*cmd, "rrd", "print", str(rrd)], capture_output=True, text=True, check=True).stdout
    return {part.split(" ")[0] for part in out.split(" - /")[1:]} | set()


def _episode(tmp_path: Path) -> Path:
    ep = make_synthetic_episode(num_frames=4, image_size=(28, 28), seed=1)
    ep.extras["stage_grasp"] = np.array([0, 0, 1, 1], bool)
    return write_episode(tmp_path / "episode_000001.hdf5", ep)


def test_episode_recording_holds_cameras_cloud_voxels_tokens_frames_and_series(tmp_path):
    path = _episode(tmp_path)
    out = view_episode(path, tmp_path / "ep.rrd")
    names = _entities(out)
    for entity in (
        "cameras/head/rgb",
        "cameras/head/depth",
        "cameras/torso/rgb",
        "world/base/cameras/head",
        "world/base/cloud",
        "world/base/voxels",
        "world/base/tokens/kept",
        "world/base/measured/left_arm",
        "world/base/commanded/right_arm",
        "world/base/measured/head",
        "world/chassis_path",
        "plots/gripper/left_gripper/measured",
        "plots/stage/grasp",
    ):
        assert entity in names, (entity, sorted(names))
    assert "world/base/cameras/torso" not in names  # unknown mount: 2D only, never a made-up pose
    assert not any(n.startswith("attention") or n.startswith("plots/error") for n in names)


def test_policy_recording_adds_predictions_errors_and_attention(tmp_path):
    path = _episode(tmp_path)
    ep = read_episode(path)
    stats = feature_stats(FeatureLayout(get_embodiment("s1")), ep.state, ep.action)
    policy = DSPv2Policy(tiny_dspv2_config(image=28, views=("head", "left_wrist")), stats).eval()
    out = view_episode(path, tmp_path / "policy.rrd", ViewOptions(stride=2, tokens=2), policy)
    names = _entities(out)
    for entity in (
        "plots/error/left_arm/position_m",
        "plots/error/chassis/yaw_rad",
        "plots/error/left_gripper",
        "world/base/predicted/left_arm",
        "world/base/recorded/left_arm",
        "world/base/attention_tokens",
        "attention/head/token_0",
        "attention/left_wrist/token_1",
    ):
        assert entity in names, (entity, sorted(names))
    assert "attention/head/token_2" not in names


def test_token_cells_are_the_tokens_the_sparse_encoder_keeps():
    torch.manual_seed(0)
    cfg = SparseEncoderConfig(
        stem_channels=8, planes=(8, 8, 8, 8), max_tokens=6, voxel_size=0.01, backend="torch"
    )
    enc = SparseEncoder(cfg, 16).eval()
    rng = np.random.default_rng(0)
    coords = np.unique(rng.integers(-90, 90, (400, 3)), axis=0)
    feats = torch.as_tensor(coords * 0.01, dtype=torch.float32)
    batch = torch.cat(
        [torch.zeros(len(coords), 1, dtype=torch.int32), torch.as_tensor(coords, dtype=torch.int32)], 1
    )
    with torch.no_grad():
        tokens = enc(batch, feats, batch_size=1)
    kept, dropped = token_cells(coords, cfg.total_stride, cfg.max_tokens)
    assert len(kept) == 6 and len(dropped) == int(tokens.num_tokens[0]) - 6
    want = (kept * cfg.total_stride + cfg.total_stride / 2) * cfg.voxel_size
    np.testing.assert_allclose(tokens.centers[0].numpy(), want, atol=1e-6)


def test_attention_capture_is_exact_and_leaves_the_forward_pass_unchanged():
    torch.manual_seed(0)
    qf = QFormer(16, QFormerConfig(num_layers=2, num_heads=4, num_queries=5, dropout=0.0)).eval()
    tokens, pos = torch.randn(2, 5, 16), torch.randn(2, 5, 16)
    mask = torch.tensor([[False] * 5, [False, False, False, True, True]])
    image, image_pos = torch.randn(2, 7, 16), torch.randn(1, 7, 16)
    plain = qf(tokens, pos, mask, image, image_pos)
    with capture_cross_attention(qf) as weights:
        captured = qf(tokens, pos, mask, image, image_pos)
    assert torch.equal(plain, captured)
    assert len(weights) == 2 and weights[0].shape == (2, 4, 5, 7)
    torch.testing.assert_close(weights[1].sum(-1), torch.ones(2, 4, 5))
    # layer 0 by hand: its cross-attention query is the first sub-layer's output
    layer = qf.layers[0]
    q_in = qf.input_norm(qf.queries + pos)
    q1 = layer.norm1(q_in + layer.self_attn(q_in, q_in, q_in, mask))
    memory = image + image_pos
    att = layer.cross_attn
    q = att.q_proj(q1).view(2, 5, 4, 4).transpose(1, 2)
    k = att.k_proj(memory).view(2, 7, 4, 4).transpose(1, 2)
    torch.testing.assert_close(weights[0], ((q @ k.transpose(-1, -2)) / 2.0).softmax(-1))
    with torch.no_grad():
        qf(tokens, pos, mask, image, image_pos)
    assert len(weights) == 2  # hooks removed when the context closed


def test_component_errors_heatmap_and_token_choice():
    emb = get_embodiment("s1")
    rec = make_synthetic_episode(num_frames=3).action[1]
    assert all(v == 0.0 for v in component_errors(emb, rec, rec).values())
    pred = rec.copy()
    pred[emb.slice("left_arm")][0:3] += [0.03, 0.04, 0.0]
    pred[emb.slice("left_gripper")] += 0.25
    err = component_errors(emb, pred, rec)
    assert err["left_arm/position_m"] == pytest.approx(0.05) and err["left_gripper"] == pytest.approx(0.25)
    assert err["right_arm/position_m"] == 0.0
    img = np.zeros((8, 8, 3), np.uint8)
    att = np.zeros((2, 2))
    att[1, 0] = 1.0
    over = heatmap_overlay(img, att)
    assert over[6, 1, 0] > 100 and over[1, 6].sum() == 0  # hot patch bottom-left only
    centers = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    assert choose_tokens(centers, [np.array([0.9, 0, 0]), np.array([0, 0.8, 0])], 3) == [1, 2, 0]


def test_cache_entry_recording(tmp_path):
    from dspv2.data.preprocess import PreprocessConfig, preprocess
    from dspv2.pointcloud import PointCloudConfig

    _episode(tmp_path / "eps")
    preprocess(
        PreprocessConfig(episodes=str(tmp_path / "eps"), out=str(tmp_path / "cache"), image_size=(16, 16),
                         pointcloud=PointCloudConfig(voxel_size=0.02), workers=1, progress=False)
    )  # fmt: skip
    names = _entities(view_cache(tmp_path / "cache", "episode_000001", tmp_path / "cache.rrd"))
    assert {
        "cameras/head/rgb",
        "world/base/voxels",
        "world/base/tokens/kept",
        "world/base/measured/torso",
    } <= names
    with pytest.raises(FileNotFoundError, match="no cache entry 'nope'"):
        view_cache(tmp_path / "cache", "nope", tmp_path / "x.rrd")


def test_view_command(tmp_path, capsys):
    from dspv2.cli import main

    path = _episode(tmp_path)
    assert main(["view", "--episode", str(path), "--out", str(tmp_path / "v.rrd"), "--frames", "1:3"]) == 0
    assert (tmp_path / "v.rrd").is_file() and "rerun" in capsys.readouterr().out
    assert main(["view", "--episode", str(tmp_path / "missing.hdf5"), "--out", str(tmp_path / "m.rrd")]) == 2
    assert "episode file not found" in capsys.readouterr().err
