"""Policy server + robot client over a real websocket on localhost."""

from __future__ import annotations

import subprocess
import sys
import urllib.request

import numpy as np
import pytest

from dspv2.policies.dspv2 import DSPv2Policy
from dspv2.serving.client import ChunkExecutor, PolicyClient
from dspv2.serving.protocol import pack, unpack

pytestmark = pytest.mark.usefixtures("single_thread")


def test_protocol_roundtrip_and_refuses_objects():
    msg = {"rgb": {"head": np.arange(12, dtype=np.uint8).reshape(2, 2, 3)}, "state": np.ones(33), "n": 3}
    back = unpack(pack(msg))
    assert back["n"] == 3 and back["rgb"]["head"].dtype == np.uint8
    np.testing.assert_array_equal(back["rgb"]["head"], msg["rgb"]["head"])
    with pytest.raises(TypeError):
        pack({"x": np.array([object()])})


def test_client_imports_without_torch():
    code = "import sys, dspv2.serving.client; assert 'torch' not in sys.modules, 'client pulled in torch'"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.fixture()
def server(tmp_path):
    from dspv2.serving.server import PolicyRuntime
    from tests_helpers import robot_range_stats, serve_in_thread, tiny_dspv2_config

    cfg = tiny_dspv2_config(image=28)
    DSPv2Policy(cfg, robot_range_stats(cfg)).save_pretrained(tmp_path / "ckpt")
    with serve_in_thread(PolicyRuntime(tmp_path / "ckpt")) as address:
        yield address


def observation(rng):
    from dspv2.sim.env import make_env

    env = make_env("PickAndPlace", image_size=28)
    obs, _ = env.reset(seed=3)
    env.close()
    return obs


def test_serve_metadata_inference_errors_and_health(server):
    obs = observation(np.random.default_rng(0))
    with PolicyClient(f"ws://{server}") as client:
        meta = client.metadata
        assert (
            meta["policy"] == "dspv2" and meta["chunk_size"] == 8 and meta["views"] == ["head", "left_wrist"]
        )
        chunk = client.infer(obs)
        assert chunk.shape == (8, 33) and np.isfinite(chunk).all()
        assert np.allclose(np.linalg.norm(chunk[:, 6:10], axis=1), 1, atol=1e-5)
        with pytest.raises(RuntimeError, match=r"observation rgb: missing \(the policy reads rgb\['head'\]"):
            client.infer({"state": obs["state"]})
        assert client.infer(obs).shape == (8, 33), "a bad request must not break the connection"
        ex = ChunkExecutor(client, mode="ensemble")
        assert ex.act(obs).shape == (33,) and ex.act(obs).shape == (33,)
        ex.close()  # waits for a request still in flight
        ol = ChunkExecutor(client, mode="open_loop")
        first = [ol.act(obs) for _ in range(8)]
        np.testing.assert_allclose(np.stack(first), client.infer(obs), atol=1e-5)
    with urllib.request.urlopen(f"http://{server}/healthz", timeout=10) as r:
        assert r.status == 200


def test_serve_a_policy_with_observation_history(tmp_path):
    """DP3 looks at two frames: the client keeps the history and sends it; the server stacks it."""
    from dspv2.policies.base import make_policy
    from dspv2.serving.server import PolicyRuntime
    from tests_helpers import robot_range_stats, tiny_dp3_config

    cfg = tiny_dp3_config()
    make_policy(cfg, robot_range_stats(cfg)).save_pretrained(tmp_path / "dp3")
    runtime = PolicyRuntime(tmp_path / "dp3")
    obs = observation(None)
    assert runtime.metadata["n_obs_steps"] == 2
    out = runtime.infer({"history": [obs, obs]})
    assert out["actions"].shape == (16, 33)
    with pytest.raises(ValueError, match="send \\{'history'"):
        runtime.infer(obs)

    class Loopback:  # the client's executor against the runtime, without a socket
        metadata = runtime.metadata
        sent: list = []

        def infer(self, message):
            self.sent.append(message)
            return runtime.infer(message)["actions"]

    client = Loopback()
    ex = ChunkExecutor(client, mode="open_loop")
    ex.reset()
    for _ in range(3):
        assert ex.act(obs).shape == (33,)
    assert len(client.sent) == 1 and len(client.sent[0]["history"]) == 2


def test_bench_frames_resampled_to_native_sizes_keep_the_scene():
    """``dspv2 bench serve --frames native``: the simulator frame resampled to the S1 camera sizes
    is a legal observation for the server and unprojects to the same points."""
    from dspv2.embodiment import get_embodiment
    from dspv2.observation import ObservationSpec, check_raw_observation, legal_image_sizes
    from dspv2.pointcloud import depth_to_base_points
    from dspv2.serving.bench import resample_frames

    obs = observation(None)
    native = resample_frames(obs, {"head": (720, 1280), "left_wrist": (360, 640)})
    assert native["rgb"]["head"].shape == (720, 1280, 3) and native["depth"]["head"].shape == (720, 1280)
    spec = ObservationSpec(views=["head", "left_wrist"], image_size=(28, 28))
    emb = get_embodiment("s1")
    check_raw_observation(native, spec, emb, legal_image_sizes(spec, emb))
    before, after = (
        depth_to_base_points(o["depth"]["head"], o["intrinsics"]["head"], o["T_base_cam"]["head"])
        for o in (obs, native)
    )
    np.testing.assert_allclose(after.mean(0), before.mean(0), atol=0.02)
