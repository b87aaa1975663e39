"""Small builders shared by several test files."""

from __future__ import annotations

import asyncio
import contextlib
import threading

import numpy as np

from dspv2.models.dense_head import DenseHeadConfig
from dspv2.models.qformer import QFormerConfig
from dspv2.models.readout import ReadoutConfig
from dspv2.models.sparse_encoder import SparseEncoderConfig
from dspv2.models.vision import VisionEncoderConfig
from dspv2.observation import ObservationSpec
from dspv2.pointcloud import PointCloudConfig
from dspv2.policies.dspv2 import DSPv2Config, DSPv2Policy


def tiny_dspv2_config(image: int = 28, views: tuple[str, ...] = ("head", "left_wrist"), **kw) -> DSPv2Config:
    """A DSPv2 of a few hundred thousand parameters: same code paths, milliseconds per step."""
    base = dict(
        dim_model=32,
        chunk_size=8,
        n_action_steps=8,
        observation=ObservationSpec(
            views=list(views), image_size=(image, image), pointcloud=PointCloudConfig(voxel_size=0.02)
        ),
        vision=VisionEncoderConfig(
            pretrained=None, finetune="full", hidden_size=32, num_layers=1, num_heads=2
        ),
        sparse=SparseEncoderConfig(stem_channels=8, planes=(8, 16, 16, 32), max_tokens=24),
        qformer=QFormerConfig(num_layers=1, num_heads=4),
        readout=ReadoutConfig(num_layers=1, num_heads=4),
        head=DenseHeadConfig(num_layers=1, num_heads=4),
    )
    base.update(kw)
    return DSPv2Config(**base)


def tiny_dspv2_policy(image: int = 28, **kw) -> DSPv2Policy:
    return DSPv2Policy(tiny_dspv2_config(image, **kw))


def tiny_dp3_config(points: int = 64, **kw):
    """DP3 with To = 2 (observation history, chunk starting at the previous frame), milliseconds per call."""
    from dspv2.models.diffusion import DiffusionConfig, UNetConfig
    from dspv2.policies.dp3.configuration_dp3 import small_config

    obs = small_config().observation
    obs.num_points = points
    base = dict(
        observation=obs,
        point_channels=(16, 32),
        encoder_dim=16,
        state_hidden=16,
        state_dim_out=16,
        unet=UNetConfig(down_dims=(16, 32), blocks_per_level=1, mid_blocks=1, diffusion_step_embed_dim=16),
        diffusion=DiffusionConfig(prediction_type="sample", num_inference_steps=2),
    )
    base.update(kw)
    return small_config(**base)


def tiny_dp3_policy(**kw):
    from dspv2.policies.base import make_policy

    return make_policy(tiny_dp3_config(**kw))


def robot_range_stats(config=None):
    """Normalization statistics of plausible robot vectors (chassis steps of a few cm, poses within
    half a metre with any orientation, grippers 0..1) in ``config``'s feature layout (default: the
    s1 embodiment, rot6d), so a random-init policy emits commands inside the embodiment's limits, as
    a trained one does (identity statistics would give chassis steps of ~1 per control step)."""
    from dspv2.embodiment import FeatureLayout, get_embodiment
    from dspv2.normalization import feature_stats

    features = config.features if config is not None else FeatureLayout(get_embodiment("s1"))
    emb, rng, n = features.embodiment, np.random.default_rng(0), 256
    vectors = np.zeros((n, emb.dim))
    for c in emb.components:
        s = emb.slice(c.name)
        if c.kind == "se2_delta":
            vectors[:, s] = rng.uniform([-0.02, -0.02, -0.05], [0.02, 0.02, 0.05], (n, 3))
        elif c.kind == "pose":
            vectors[:, s.start : s.start + 3] = rng.uniform([0.2, -0.3, 0.6], [0.5, 0.3, 1.0], (n, 3))
            q = rng.normal(size=(n, 4))
            vectors[:, s.start + 3 : s.stop] = q / np.linalg.norm(q, axis=1, keepdims=True)
        else:
            vectors[:, s] = rng.uniform(
                c.low if c.low is not None else -1, c.high if c.high is not None else 1, (n, 1)
            )
    return feature_stats(features, vectors, vectors)


@contextlib.contextmanager
def serve_in_thread(runtime, **kwargs):
    """``dspv2.serving.server.serve(runtime, "127.0.0.1", 0, **kwargs)`` in a thread; yields "host:port"."""
    from dspv2.serving.server import serve

    ready = threading.Event()
    loop = asyncio.new_event_loop()

    async def run():
        with contextlib.suppress(asyncio.CancelledError):
            await serve(runtime, "127.0.0.1", 0, ready, **kwargs)

    task = loop.create_task(run())
    thread = threading.Thread(target=loop.run_until_complete, args=(task,), daemon=True)
    thread.start()
    assert ready.wait(30), "the server did not start"
    try:
        yield f"127.0.0.1:{ready.port}"
    finally:
        loop.call_soon_threadsafe(task.cancel)
        thread.join(10)
        loop.close()
