"""Faults of the policy server and the robot client: hostile or broken messages, bad numbers,
mismatched cameras, strangers on the network, crowds of clients.

Each test injects one fault from outside and checks what a careful robot user needs: the robot
never moves on a bad number, the server never goes down, and every refusal names the field.
Each docstring reads: fault / expected / observed.
"""

from __future__ import annotations

import json
import logging
import os
import random
import re
import socket
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from dspv2.policies.dspv2 import DSPv2Policy
from dspv2.serving.client import ChunkExecutor, PolicyClient, ServerBusy
from dspv2.serving.protocol import TOKEN_ENV, pack, unpack

try:  # the fault-table plugin (tests/fault_table.py) words each test's row of docs/reliability.md
    import fault_table  # noqa: F401
except ImportError:  # without it the tests run the same; what they observed is only asserted

    @pytest.fixture()
    def fault_observed():
        return lambda observed, data_lost="": None


pytestmark = pytest.mark.usefixtures("single_thread")

S1_HEAD = np.array([748.029, 747.688, 633.376, 355.198])  # the S1 head camera at 1280x720
CAM_LOOKING_FORWARD = np.array(
    [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]]
)  # OpenCV camera 1 m up, looking along the base's +x


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A tiny random-init DSPv2 (views head + left_wrist, 28x28, chunk 8) with plausible statistics."""
    from tests_helpers import robot_range_stats, tiny_dspv2_config

    path = tmp_path_factory.mktemp("serving") / "ckpt"
    cfg = tiny_dspv2_config(image=28)
    DSPv2Policy(cfg, robot_range_stats(cfg)).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def runtime(checkpoint):
    from dspv2.serving.server import PolicyRuntime

    return PolicyRuntime(checkpoint)


@pytest.fixture(scope="module")
def sim_obs():
    """A real simulator observation at the policy's size (28x28), only the cameras it reads."""
    from dspv2.sim.env import make_env

    env = make_env("PickAndPlace", image_size=28)
    obs, _ = env.reset(seed=3)
    env.close()
    keep = ("head", "left_wrist")
    return {
        k: ({c: v for c, v in obs[k].items() if c in keep} if isinstance(obs[k], dict) else obs[k])
        for k in obs
    }


def copy_obs(obs):
    return {
        k: ({c: np.array(v) for c, v in v_.items()} if isinstance(v_, dict) else np.array(v_))
        for k, v_ in obs.items()
    }


def native_obs(rng: np.random.Generator, depth_dtype=np.float32) -> dict:
    """The real S1 camera sizes: a 1280x720 head (rgb + depth) and a 640x360 wrist."""
    wrist_k = np.array([374.0, 374.0, 320.0, 180.0])
    state = np.zeros(33)
    for s in (3, 10, 18, 26):  # torso, arms, head poses: identity orientation, 0.5 m ahead
        state[s : s + 3] = [0.5, 0.0, 0.8]
        state[s + 6] = 1.0
    state[[17, 25]] = 1.0
    return {
        "rgb": {
            "head": rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8),
            "left_wrist": rng.integers(0, 256, (360, 640, 3), dtype=np.uint8),
        },
        "depth": {"head": np.full((720, 1280), 1.0, depth_dtype)},
        "intrinsics": {"head": S1_HEAD.copy(), "left_wrist": wrist_k},
        "T_base_cam": {"head": CAM_LOOKING_FORWARD.copy(), "left_wrist": np.eye(4)},
        "state": state,
    }


# ------------------------------------------------------------------------------------- item 1


@pytest.mark.fault(
    area="serving",
    item=1,
    fault="a state holding 1e30 (or NaN, inf, a wrong length) is sent to the server",
    expected="an error naming the state entry and component; never a reply with NaN actions",
)
def test_non_finite_or_absurd_state_is_refused(runtime, sim_obs, fault_observed):
    """fault: state[6] = 1e30 (before: a normal reply holding 272 NaN actions).
    expected: an error naming ``state[...]`` and the component; the next good request still works.
    observed: the message quoted in the row."""
    messages = []
    for value, index, needle in [
        (1e30, 3, r"state\[3:10\] \(torso position\) is 1e\+30 m from the base"),
        (np.nan, 12, r"state\[10:17\] \(left_arm\) is not finite"),
        (np.inf, 17, r"state\[17:18\] \(left_gripper\) is not finite"),
        (7.0, 17, r"state\[17:18\] \(left_gripper\) is 7, outside \[0.0, 1.0\]"),
        (2.0, 0, r"state\[0:3\] \(chassis step dx, dy, dyaw\)"),
    ]:
        obs = copy_obs(sim_obs)
        obs["state"][index] = value
        with pytest.raises(ValueError, match=needle) as err:
            runtime.check(obs)
        messages.append(str(err.value))
        with pytest.raises(ValueError, match=needle):
            runtime.infer(obs)
    short = copy_obs(sim_obs)
    short["state"] = short["state"][:30]
    with pytest.raises(ValueError, match=r"observation state: must be \(33,\), got shape \(30,\)"):
        runtime.check(short)
    assert np.isfinite(runtime.infer(sim_obs)["actions"]).all()
    fault_observed(f"refused: '{messages[0]}'", data_lost="none")


@pytest.mark.fault(
    area="serving",
    item=1,
    fault="the policy itself produces NaN or far-out actions (a corrupt or diverged checkpoint)",
    expected="the server answers an error naming the action entry instead of sending them",
)
def test_non_finite_or_out_of_limit_actions_are_not_sent(checkpoint, sim_obs, fault_observed):
    """fault: a weight set to inf / the action statistics scaled by 1e4.
    expected: ``actions[row, a:b] (component) is not finite`` / ``... beyond the embodiment's limit``.
    observed: both refused with those messages."""
    import torch

    from dspv2.serving.server import PolicyRuntime

    broken = PolicyRuntime(checkpoint)
    with torch.no_grad():
        next(p for n, p in broken.policy.named_parameters() if "head" in n and p.ndim == 2).fill_(
            float("inf")
        )
    with pytest.raises(ValueError, match=r"actions\[0, \d+:\d+\] \(\w+\) is not finite") as nan_err:
        broken.infer(sim_obs)
    far = PolicyRuntime(checkpoint)
    norm = far.policy.normalizers["action"]
    norm.scale.mul_(1e4)
    with pytest.raises(
        ValueError, match=r"actions\[\d+, \d+:\d+\] \(\w+.*\) is .* beyond the embodiment's limit"
    ):
        far.infer(sim_obs)
    fault_observed(f"refused: '{str(nan_err.value)[:90]}...'", data_lost="none")


@pytest.mark.fault(
    area="serving",
    item=1,
    fault="a server (older or buggy) replies with an action chunk holding NaN",
    expected="the client's executor never passes a non-finite action on: it holds the robot and asks again",
)
@pytest.mark.parametrize("mode", ["open_loop", "ensemble", "async"])
def test_client_executor_holds_on_a_nan_chunk(mode, fault_observed):
    """fault: the reply's actions contain NaN (every executor mode).
    expected: ``act()`` returns the hold action (last executed action, chassis still; before any,
    the measured state), ``rejected`` counts the chunk, the next step asks again.
    observed: finite hold actions; one new request per step until a good chunk arrives."""

    class NaNServer:
        metadata = {
            "embodiment": {
                "components": [{"name": "chassis", "kind": "se2_delta"}, {"name": "g", "kind": "scalar"}]
            },
            "chunk_size": 4,
            "n_action_steps": 4,
        }
        calls = 0

        def infer(self, obs):
            self.calls += 1
            chunk = np.tile([0.05, 0.0, 0.01, 0.3], (4, 1))
            if self.calls <= 2:
                chunk[1, 3] = np.nan
            return chunk

    server = NaNServer()
    ex = ChunkExecutor(server, mode=mode, control_hz=1)  # 1 Hz: the client waits up to 0.5 s
    state = np.array([0.04, 0.0, 0.0, 0.9])
    first = ex.act({"state": state}, now=0.0)
    second = ex.act({"state": state}, now=1.0)
    np.testing.assert_allclose(first, [0, 0, 0, 0.9])  # the measured state, chassis still
    np.testing.assert_allclose(second, [0, 0, 0, 0.9])
    third = ex.act({"state": state}, now=2.0)
    ex.close()
    assert ex.rejected == 2 and server.calls == 3 and np.isfinite(third).all()
    np.testing.assert_allclose(third, [0.05, 0.0, 0.01, 0.3])
    fault_observed("2 NaN chunks refused, 2 hold actions sent, the third (good) chunk executed")


# ------------------------------------------------------------------------------------- item 2


@pytest.mark.fault(
    area="serving",
    item=2,
    fault="live inference with the S1's real camera sizes: a 1280x720 head and a 640x360 wrist",
    expected="each view resized on its own, exactly as preprocessing does; the chunk is computed",
)
def test_cameras_of_different_resolutions(runtime, fault_observed):
    """fault: views of different sizes (before: "all input arrays must have the same shape").
    expected: a finite chunk; the images the network sees equal preprocessing's per-view resize.
    observed: as expected."""
    from dspv2.constants import OBS_IMAGES
    from dspv2.observation import resize_images

    obs = native_obs(np.random.default_rng(0))
    batch = runtime.processor(obs)
    size = tuple(runtime.policy.config.observation.image_size)
    for i, view in enumerate(["head", "left_wrist"]):  # what `dspv2 preprocess` stores per view
        np.testing.assert_array_equal(
            batch[OBS_IMAGES][0, i].numpy(), resize_images(obs["rgb"][view], size).numpy()
        )
    assert batch["voxel_coords"].shape[0] > 0
    reply = runtime.infer(obs)
    assert reply["actions"].shape == (8, 33) and np.isfinite(reply["actions"]).all()
    fault_observed(f"chunk computed; preprocessing {reply['timing']['preprocess_ms']:.0f} ms at 1280x720")


# ------------------------------------------------------------------------------------- item 3


@pytest.mark.fault(
    area="serving",
    item=3,
    fault="a 7x9 depth image for a 64x64 camera; intrinsics of another resolution; a bad T_base_cam",
    expected="an error naming depth/intrinsics/T_base_cam of the camera and both sizes",
)
def test_mismatched_image_depth_intrinsics_are_refused(runtime, sim_obs, fault_observed):
    """fault: depth (7, 9) with a 28x16 rgb; 1280x720 intrinsics with a 640x360 frame; non-rigid T.
    expected: ObservationError naming the field (before: accepted, a cloud from the wrong pixels).
    observed: the message quoted in the row."""
    obs = copy_obs(sim_obs)
    obs["depth"]["head"] = np.ones((7, 9), np.float32)
    with pytest.raises(
        ValueError, match=r"observation depth\['head'\]: is 9x7 but rgb\['head'\] is 28x16"
    ) as err:
        runtime.infer(obs)
    half = native_obs(np.random.default_rng(0))
    half["rgb"]["head"] = half["rgb"]["head"][::2, ::2].copy()
    half["depth"]["head"] = half["depth"]["head"][::2, ::2].copy()  # 640x360 with the 1280x720 intrinsics
    with pytest.raises(
        ValueError, match=r"intrinsics\['head'\]: principal point \(633.376, 355.198\) does not fit"
    ):
        runtime.check(half)
    wrist = copy_obs(sim_obs)
    wrist["intrinsics"]["left_wrist"] = np.array([40.0, 40.0, 100.0, 100.0])
    with pytest.raises(ValueError, match=r"intrinsics\['left_wrist'\]: principal point"):
        runtime.check(wrist)
    skew = copy_obs(sim_obs)
    skew["T_base_cam"]["head"][0, 0] = 3.0
    with pytest.raises(ValueError, match=r"T_base_cam\['head'\] rotation part is not a proper rotation"):
        runtime.check(skew)
    big = copy_obs(sim_obs)
    big["rgb"]["left_wrist"] = np.zeros((720, 1280, 3), np.uint8)
    with pytest.raises(
        ValueError, match=r"rgb\['left_wrist'\]: is 1280x720, larger than the largest legal 640x360"
    ):
        runtime.check(big)
    for key, value, needle in [
        ("rgb", np.zeros((28, 28, 3), np.float32), r"rgb\['head'\]: must be uint8 \(H, W, 3\), got float32"),
        ("depth", np.zeros((28, 28), bool), r"depth\['head'\]: must be numeric, got dtype bool"),
    ]:
        bad = copy_obs(sim_obs)
        bad[key]["head"] = value
        with pytest.raises(ValueError, match=needle):
            runtime.check(bad)
    fault_observed(f"refused: '{err.value}'")


# ------------------------------------------------------------------------------------- item 4


@pytest.mark.fault(
    area="serving",
    item=4,
    fault="`dspv2 serve` started without --host",
    expected="it listens on 127.0.0.1 only",
)
def test_listens_on_loopback_by_default(fault_observed):
    """fault: default settings. expected: 127.0.0.1 (before: 0.0.0.0, every interface).
    observed: the parser's and ``serve()``'s defaults are 127.0.0.1."""
    import inspect

    from dspv2.serving.server import build_parser, serve

    assert build_parser().parse_args(["--checkpoint", "x"]).host == "127.0.0.1"
    assert inspect.signature(serve).parameters["host"].default == "127.0.0.1"
    fault_observed("host 127.0.0.1 unless --host says otherwise")


@pytest.mark.fault(
    area="serving",
    item=4,
    fault="a client without the shared token (or with a wrong one) connects",
    expected="HTTP 401 at the handshake, logged with the address; the right token (--token or env) works",
)
def test_shared_token_checked_on_connect(runtime, sim_obs, monkeypatch, caplog, fault_observed):
    """fault: no token / a wrong token. expected: refused before any observation is read.
    observed: ConnectionRefusedError 'HTTP 401 (wrong or missing token ...)'; /healthz stays open."""
    from tests_helpers import serve_in_thread

    monkeypatch.delenv(TOKEN_ENV, raising=False)
    caplog.set_level(logging.INFO)
    with serve_in_thread(runtime, token="s3cret") as address:
        with pytest.raises(ConnectionRefusedError, match="HTTP 401") as err:
            PolicyClient(f"ws://{address}", timeout=10)
        with pytest.raises(ConnectionRefusedError, match="HTTP 401"):
            PolicyClient(f"ws://{address}", timeout=10, token="guess")
        with PolicyClient(f"ws://{address}", timeout=10, token="s3cret") as client:
            assert np.isfinite(client.infer(sim_obs)).all()
        monkeypatch.setenv(TOKEN_ENV, "s3cret")
        with PolicyClient(f"ws://{address}", timeout=10) as client:
            assert client.metadata["policy"] == "dspv2"
        with urllib.request.urlopen(f"http://{address}/healthz", timeout=10) as r:
            assert r.status == 200
    assert re.search(r"127\.0\.0\.1:\d+: refused: missing or wrong token", caplog.text)
    fault_observed(f"refused: '{err.value}'")


@pytest.mark.fault(
    area="serving",
    item=4,
    fault="a message larger than the policy's largest legal observation (and the largest legal one)",
    expected="the limit is the policy's own (not 128 MiB); over it the connection closes with 1009, logged",
)
def test_message_size_limit_sized_to_the_policy(runtime, caplog, fault_observed):
    """fault: a frame one byte over ``max_message_bytes``; the largest legal frame.
    expected: limit = the legal cameras at full size + small entries; the legal frame is answered,
    the larger one closes that connection (code 1009) and the server goes on.
    observed: limit in the row; both as expected."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    from dspv2.serving.server import MESSAGE_OVERHEAD

    limit = runtime.max_message_bytes
    legal = 720 * 1280 * (3 + 8) + 360 * 640 * 3  # head rgb + float64 depth, wrist rgb
    assert limit == legal + 2 * MESSAGE_OVERHEAD and runtime.metadata["max_message_bytes"] == limit
    largest = native_obs(np.random.default_rng(1), depth_dtype=np.float64)
    caplog.set_level(logging.INFO)
    from tests_helpers import serve_in_thread

    with serve_in_thread(runtime) as address:
        with PolicyClient(f"ws://{address}", timeout=60) as client:
            assert len(pack(client.trim(largest))) <= limit
            assert np.isfinite(client.infer(largest)).all()
            with pytest.raises(ValueError, match=f"the server accepts at most {limit}"):
                client.infer({"state": np.zeros(33), "rgb": {"head": np.zeros(limit, np.uint8)}})
        with connect(f"ws://{address}", max_size=2**20, compression=None) as ws:
            ws.recv(timeout=10)
            ws.send(b"\x00" * (limit + 1))
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=30)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
        with PolicyClient(f"ws://{address}", timeout=10) as client:
            assert client.metadata["max_message_bytes"] == limit
    assert re.search(rf"127\.0\.0\.1:\d+: closed: message larger than {limit} bytes", caplog.text)
    fault_observed(f"limit {limit / 2**20:.1f} MiB for this policy; over it: closed with 1009, server up")


@pytest.mark.fault(
    area="serving",
    item=4,
    fault="bad requests, and clients that drop the connection mid-request",
    expected="each logged once with the client's address; no traceback for a disconnect",
)
def test_errors_logged_with_address_and_no_traceback_on_disconnect(runtime, sim_obs, caplog, fault_observed):
    """fault: a request missing its state; a client that closes its socket while its request runs.
    expected: '<ip>:<port>: bad request: ...'; '<ip>:<port>: disconnected (...)' with no traceback
    (before: websockets logged 'connection handler failed' with a traceback).
    observed: as expected."""
    from websockets.sync.client import connect

    from tests_helpers import serve_in_thread

    caplog.set_level(logging.INFO)
    with serve_in_thread(runtime) as address:
        with PolicyClient(f"ws://{address}", timeout=10) as client:
            port = client._ws.local_address[1]
            with pytest.raises(RuntimeError, match="observation state: missing"):
                client.infer({"rgb": sim_obs["rgb"]})
        ws = connect(f"ws://{address}", compression=None)
        ws.recv(timeout=10)
        ws.send(pack(sim_obs))
        ws.socket.shutdown(socket.SHUT_RDWR)  # gone without a close frame, before the reply
        ws.socket.close()
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and caplog.text.count("disconnected") < 2:
            time.sleep(0.05)
    assert f"127.0.0.1:{port}: bad request: observation state: missing" in caplog.text
    assert caplog.text.count("disconnected") >= 2, caplog.text
    server_records = [r for r in caplog.records if r.name.startswith(("dspv2", "websockets.server"))]
    assert not [r for r in server_records if r.exc_info], "the server logged a traceback"
    assert "connection handler failed" not in caplog.text
    fault_observed("one line per event with the address; 0 tracebacks")


# ------------------------------------------------------------------------------------- item 5


@pytest.mark.fault(
    area="serving",
    item=5,
    fault="more concurrent requests than the queue admits (one inference at a time)",
    expected="the extra request is answered 'busy' at once; the queued ones are served in order",
)
def test_bounded_queue_answers_busy(checkpoint, sim_obs, fault_observed):
    """fault: 3 clients at once with --max-queue 2 and a 1 s inference.
    expected: 2 answered with actions (in arrival order), 1 gets ServerBusy within a fraction of a
    second (before: the queue grew without bound and every client waited).
    observed: busy reply time in the row."""
    from dspv2.serving.server import PolicyRuntime
    from tests_helpers import serve_in_thread

    slow = PolicyRuntime(checkpoint)
    infer = slow.infer

    def slow_infer(message):
        time.sleep(1.0)
        return infer(message)

    slow.infer = slow_infer
    results: dict[int, object] = {}
    with serve_in_thread(slow, max_queue=2) as address:
        clients = [PolicyClient(f"ws://{address}", timeout=30) for _ in range(3)]

        def ask(i):
            t0 = time.monotonic()
            try:
                results[i] = ("actions", clients[i].infer(sim_obs), time.monotonic() - t0)
            except ServerBusy as err:
                results[i] = ("busy", err, time.monotonic() - t0)

        threads = [threading.Thread(target=ask, args=(i,)) for i in range(3)]
        for t in threads:
            t.start()
            time.sleep(0.2)  # arrival order 0, 1, 2
        for t in threads:
            t.join(30)
        for c in clients:
            c.close()
    kinds = [results[i][0] for i in range(3)]
    assert kinds == ["actions", "actions", "busy"], results
    assert results[2][2] < 0.5 and results[1][2] > 1.5  # busy at once; #1 waited for #0
    assert "busy: 2 requests already queued (max 2)" in str(results[2][1])
    fault_observed(f"busy answered in {1000 * results[2][2]:.0f} ms; the 2 admitted served in order")


# ------------------------------------------------------------------------------------- fuzz


def _mutations(base: dict, rng: random.Random):
    """Random and mutated messages: (kind, payload bytes or text)."""
    packed = pack(base)
    leaves = [(k, c) for k, v in base.items() if isinstance(v, dict) for c in v] + [("state", None)]
    odd_values = [None, True, 42, -1, 2**63 - 1, "text", b"bytes", [], {}, [1, 2, 3], {"__nd__": True}, 1e308]
    nd_junk = [
        {"__nd__": True, "dtype": "<f8", "shape": [3], "data": b"\x00" * 5},
        {"__nd__": True, "dtype": "|O", "shape": [1], "data": b"\x00" * 8},
        {"__nd__": True, "dtype": "<U4", "shape": [1], "data": b"\x00" * 16},
        {"__nd__": True, "dtype": "(100000000,)f8", "shape": [1], "data": b""},
        {"__nd__": True, "dtype": "<f8", "shape": [-1, 2**40], "data": b"\x00" * 8},
        {"__nd__": True, "dtype": 5, "shape": "x", "data": 3},
        {"__nd__": True, "dtype": "<c16", "shape": [1], "data": b"\x00" * 16},
    ]
    while True:
        r = rng.random()
        if r < 0.04:
            yield "valid", packed
            continue
        if r < 0.10:
            yield "random bytes", bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 400)))
            continue
        if r < 0.16:
            yield "truncated", packed[: rng.randrange(0, len(packed))]
            continue
        if r < 0.24:
            buf = bytearray(packed)
            for _ in range(rng.randrange(1, 8)):
                buf[rng.randrange(len(buf))] = rng.getrandbits(8)
            yield "bit flips", bytes(buf)
            continue
        if r < 0.26:
            yield "text frame", "{'state': [0, 0, 0]}"
            continue
        if r < 0.262:
            yield "oversized", None  # one byte over the server's limit (known once connected)
            continue
        msg = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
        for _ in range(rng.randrange(1, 4)):
            key, cam = rng.choice(leaves)
            target = msg[key] if cam is not None and isinstance(msg.get(key), dict) else None
            value = (target.get(cam) if target is not None else msg.get(key)) if key in msg else None
            op = rng.randrange(9)
            try:
                if op == 0 and isinstance(value, np.ndarray):  # a bad number somewhere
                    value = value.astype(np.float64)
                    value.reshape(-1)[rng.randrange(value.size)] = rng.choice(
                        [np.nan, np.inf, -np.inf, 1e30, -1e30]
                    )
                elif op == 1 and isinstance(value, np.ndarray):
                    dtype = rng.choice(
                        [np.float16, np.float32, np.int8, np.int64, np.uint16, np.bool_, np.uint8]
                    )
                    value = value.astype(dtype)
                elif op == 2 and isinstance(value, np.ndarray):
                    value = rng.choice(
                        [value.reshape(-1), value[None], value.T, value[: rng.randrange(0, 3)]]
                    )
                elif op == 3:
                    value = rng.choice(odd_values)
                elif op == 4:
                    value = rng.choice(nd_junk)
                elif op == 5 and isinstance(value, np.ndarray):
                    value = np.asarray(value) * rng.choice([-1.0, 10.0, 1e6, 0.0])
                elif op == 6:
                    msg.pop(key, None)
                    continue
                elif op == 7:
                    msg[rng.choice(["history", "junk", "__nd__", "rgb", key])] = rng.choice(odd_values)
                    continue
                else:
                    shape = (rng.randrange(1, 64), rng.randrange(1, 64), rng.choice([1, 3, 4]))
                    value = np.zeros(shape, np.uint8)
            except (ValueError, TypeError, IndexError):
                continue
            if target is not None:
                target[cam] = value
            elif key in msg or cam is None:
                msg[key] = value
        if rng.random() < 0.05:
            msg = rng.choice([[msg], "obs", 7, None, {"history": [msg] * rng.randrange(0, 3)}])
        try:
            yield "mutated", pack(msg)
        except (TypeError, ValueError, OverflowError):
            continue


def _rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


@pytest.mark.slow
@pytest.mark.fault(
    area="serving",
    fault="fuzz: 10,000 random, truncated, bit-flipped and mutated messages from 3 clients to `dspv2 serve`",
    expected="0 crashes, 0 non-finite replies, no traceback logged, memory bounded, still serving after",
)
def test_fuzz_live_server(checkpoint, sim_obs, tmp_path, monkeypatch, fault_observed):
    """fault: 10,000 hostile messages on loopback to a real ``dspv2 serve`` process (3 connections,
    --max-queue 2, a tiny random-init policy). Bounded in time (about 30-60 s on 2 busy cores).
    expected: every message answered (an error, 'busy', finite actions, or a 1009 close for an
    oversized frame); the process alive, /healthz 200, RSS growth after warm-up < 64 MiB.
    observed: the counts in the row."""
    from dspv2.serving.bench import start_server, stop_server

    log_path = tmp_path / "serve.log"
    src = str(Path(__file__).parents[2] / "src")
    monkeypatch.setenv(
        "PYTHONPATH", os.pathsep.join([src, os.environ.get("PYTHONPATH", "")])
    )  # this checkout
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    proc, port, _ = start_server(checkpoint, ["--max-queue", "2", "--device", "cpu"], log_path)
    try:
        address = f"ws://127.0.0.1:{port}"
        counts = {"sent": 0, "error": 0, "busy": 0, "actions": 0, "closed": 0, "non_finite": 0}
        lock = threading.Lock()
        total, n_clients = 10_000, 3
        rss: dict[str, float] = {}
        failures: list[str] = []

        def client(seed: int) -> None:
            from websockets.exceptions import ConnectionClosed
            from websockets.sync.client import connect

            rng = random.Random(seed)
            ws = None
            for kind, payload in _mutations(sim_obs, rng):
                with lock:
                    if counts["sent"] >= total or failures:
                        break
                    counts["sent"] += 1
                    if counts["sent"] == 2000:
                        rss["warm"] = _rss_mib(proc.pid)
                try:
                    if ws is None:
                        ws = connect(address, max_size=2**24, compression=None, open_timeout=30)
                        limit = unpack(ws.recv(timeout=30))["metadata"]["max_message_bytes"]
                    ws.send(payload if payload is not None else bytes(limit + 1))
                    reply = unpack(ws.recv(timeout=60))
                except ConnectionClosed:
                    ws = None
                    with lock:
                        counts["closed"] += 1
                    continue
                except Exception as err:  # noqa: BLE001 - anything else is a failure of the server
                    failures.append(f"{kind}: {type(err).__name__}: {err}")
                    break
                with lock:
                    if "actions" in reply:
                        counts["actions"] += 1
                        if not np.isfinite(np.asarray(reply["actions"], dtype=np.float64)).all():
                            counts["non_finite"] += 1
                    elif reply.get("busy"):
                        counts["busy"] += 1
                    elif isinstance(reply.get("error"), str):
                        counts["error"] += 1
                    else:
                        failures.append(f"{kind}: reply with neither actions nor error: {list(reply)}")
            if ws is not None:
                ws.close()

        t0 = time.monotonic()
        threads = [threading.Thread(target=client, args=(seed,)) for seed in range(n_clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(300)
        elapsed = time.monotonic() - t0
        rss["end"] = _rss_mib(proc.pid)
        assert not failures, failures[:5]
        assert proc.poll() is None, "the server died"
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10) as r:
            assert r.status == 200
        with PolicyClient(address, timeout=30) as c:
            assert np.isfinite(c.infer(sim_obs)).all()
        answered = counts["error"] + counts["busy"] + counts["actions"] + counts["closed"]
        assert counts["sent"] >= total and answered == counts["sent"], counts
        assert counts["non_finite"] == 0, counts
        assert min(counts["actions"], counts["error"], counts["closed"]) > 0, counts
        assert rss["end"] - rss["warm"] < 64, rss
        log_text = log_path.read_text()
        assert "Traceback" not in log_text, log_text[log_text.index("Traceback") - 500 :][:3000]
        (tmp_path / "fuzz.json").write_text(json.dumps({**counts, "seconds": elapsed, "rss_mib": rss}))
    finally:
        stop_server(proc)
    fault_observed(
        f"{counts['sent']} messages in {elapsed:.0f} s: {counts['error']} errors, {counts['busy']} busy, "
        f"{counts['actions']} finite chunks, {counts['closed']} closed (oversized/garbled frames); "
        f"0 crashes, 0 non-finite, RSS {rss['warm']:.0f} -> {rss['end']:.0f} MiB"
    )
