"""The chunk executor shared by the robot client and simulator evaluation (dspv2.execution)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from dspv2.execution import (
    ActionLayout,
    ActionScheduler,
    SimulatedLatency,
    UnsafeActionError,
    latency_steps,
    mean_action,
    seam_jumps,
)

GRIPPER = ActionLayout.from_embodiment({"components": [{"name": "g", "kind": "scalar"}]})
ARM = ActionLayout.from_embodiment(
    {"components": [{"name": "base", "kind": "se2_delta"}, {"name": "arm", "kind": "pose"}]}
)


def ramp_chunk(start: int, horizon: int) -> np.ndarray:
    """A policy that knows the future exactly: row k of a chunk observed at step s is the value s + k."""
    return (start + np.arange(horizon, dtype=float))[:, None]


def run(sched: ActionScheduler, latency: int, steps: int) -> tuple[np.ndarray, list[bool], SimulatedLatency]:
    driver = SimulatedLatency(sched, latency)
    out, seams = [], []
    for _ in range(steps):
        t = sched.t
        out.append(driver.step(lambda t=t: ramp_chunk(t, sched.horizon), state=np.array([-1.0]))[0])
        seams.append(sched.seam)
    return np.array(out), seams, driver


def test_ensemble_weights_older_predictions_more():
    sched = ActionScheduler(GRIPPER, horizon=4, mode="ensemble", ensemble_decay=0.5)
    sched.receive(np.array([[0.0], [1.0], [2.0], [3.0]]), obs_step=0)
    assert sched.next_action()[0] == 0.0
    sched.receive(np.array([[10.0], [11.0], [12.0], [13.0]]), obs_step=1)
    w = np.exp(-0.5 * np.arange(2))
    assert sched.next_action()[0] == pytest.approx((w[0] * 1.0 + w[1] * 10.0) / w.sum())


def test_negative_decay_weights_the_newest_prediction_more_and_nonsense_is_refused():
    sched = ActionScheduler(GRIPPER, horizon=4, mode="ensemble", ensemble_decay=-1.0)
    sched.receive(np.array([[0.0], [1.0], [2.0], [3.0]]), obs_step=0)
    sched.next_action()
    sched.receive(np.array([[10.0], [11.0], [12.0], [13.0]]), obs_step=1)
    w = np.exp(1.0 * np.arange(2))
    got = sched.next_action()[0]
    assert got == pytest.approx((w[0] * 1.0 + w[1] * 10.0) / w.sum()) and got > 5.5  # nearer the new one
    from dspv2.evaluation.rollout import EvalConfig

    for bad in (float("nan"), float("inf"), 50.0):
        with pytest.raises(ValueError, match="ensemble_decay"):
            ActionScheduler(GRIPPER, horizon=4, mode="ensemble", ensemble_decay=bad)
        with pytest.raises(ValueError, match="ensemble_decay"):
            EvalConfig(ensemble_decay=bad)
    assert EvalConfig(ensemble_decay=-0.3).ensemble_decay == -0.3


def test_quaternions_are_averaged_sign_aligned():
    """Two predictions of almost the same 180-degree turn about x, canonicalized (w >= 0) to opposite
    signs: a plain average cancels to the identity (a 180-degree error); aligned, it stays the turn."""
    qa = np.array([1.0, 0.0, 0.0, 0.02]) / np.linalg.norm([1.0, 0.0, 0.0, 0.02])
    qb = np.array([-1.0, 0.0, 0.0, 0.02]) / np.linalg.norm([1.0, 0.0, 0.0, 0.02])  # = -(1, 0, 0, -0.02)
    rows = np.zeros((2, ARM.dim))
    rows[:, 6:10] = [qa, qb]
    mean = mean_action(rows, np.ones(2), ARM)[6:10]
    assert abs(mean[0]) == pytest.approx(1.0, abs=1e-3) and mean[3] >= 0
    # the same through the ensembling executor and through an async blend
    sched = ActionScheduler(ARM, horizon=4, mode="ensemble", ensemble_decay=0.0)
    for q in (qa, qb):
        chunk = np.zeros((4, ARM.dim))
        chunk[:, 6:10] = q
        sched.receive(chunk, obs_step=0)  # both predicted from step 0
    assert abs(sched.next_action()[6]) == pytest.approx(1.0, abs=1e-3)
    blend = ActionScheduler(ARM, horizon=8, mode="async", blend_steps=1)
    first, second = np.zeros((8, ARM.dim)), np.zeros((8, ARM.dim))
    first[:, 6:10], second[:, 6:10] = qa, qb
    blend.receive(first, 0)
    blend.next_action()
    blend.receive(second, 1)
    assert abs(blend.next_action()[6]) == pytest.approx(1.0, abs=1e-3)


def test_open_loop_holds_for_the_latency_and_starts_each_chunk_from_its_first_row():
    sched = ActionScheduler(GRIPPER, horizon=8, n_action_steps=4, mode="open_loop")
    actions, seams, driver = run(sched, latency=2, steps=12)
    # request at 0, hold 0-1, rows 0..3 at steps 2-5, request at 6, hold 6-7, rows 0..3 of the chunk from 6
    np.testing.assert_array_equal(actions, [-1, -1, 0, 1, 2, 3, 3, 3, 6, 7, 8, 9])
    assert driver.requests == 2 and sched.holds == 4
    assert [i for i, s in enumerate(seams) if s] == [2, 8]


def test_async_drops_the_stale_rows_and_never_stops_when_asked_early_enough():
    sched = ActionScheduler(GRIPPER, horizon=8, mode="async", request_at=4, blend_steps=2)
    actions, seams, driver = run(sched, latency=3, steps=30)
    # the first chunk arrives at step 3 with rows for steps 0.. : row 3 is executed at step 3;
    # afterwards every chunk arrives before the current one runs out and is used from "now" on
    np.testing.assert_allclose(actions[3:], np.arange(3, 30))
    assert sched.holds == 3 and sched.latency_steps == 3
    jumps = seam_jumps(actions[3:, None], seams[3:], GRIPPER)
    assert jumps["seam"]["g"]["value"] == pytest.approx(1.0) and jumps["within"]["g"]["value"] == 1.0


def test_async_blends_old_into_new_over_blend_steps():
    sched = ActionScheduler(GRIPPER, horizon=8, mode="async", request_at=4, blend_steps=3)
    sched.receive(np.zeros((8, 1)), obs_step=0)
    got = [sched.next_action()[0] for _ in range(4)]
    sched.receive(np.full((8, 1), 8.0), obs_step=3)  # one step late: row 1 is for step 4
    got += [sched.next_action()[0] for _ in range(5)]
    np.testing.assert_allclose(got, [0, 0, 0, 0, 2, 4, 6, 8, 8])


def test_automatic_request_point_follows_the_measured_latency():
    sched = ActionScheduler(GRIPPER, horizon=16, mode="async", blend_steps=2)
    actions, _, driver = run(sched, latency=5, steps=60)
    assert sched.request_threshold() == 7 and sched.holds == 5  # only the first wait
    np.testing.assert_allclose(actions[5:], np.arange(5, 60))


def test_a_latency_beyond_the_chunk_holds_instead_of_replaying_old_actions():
    sched = ActionScheduler(GRIPPER, horizon=4, mode="async", request_at=4)
    actions, _, _ = run(sched, latency=6, steps=20)
    assert np.all(actions == -1.0) and sched.holds == 20


def test_ensemble_compensates_latency():
    sched = ActionScheduler(GRIPPER, horizon=8, mode="ensemble")
    actions, _, driver = run(sched, latency=2, steps=20)
    np.testing.assert_allclose(actions[2:], np.arange(2, 20))
    assert driver.requests == 10  # one in flight at a time


def test_a_non_finite_chunk_is_refused_and_the_robot_holds():
    sched = ActionScheduler(ARM, horizon=4, mode="open_loop")
    state = np.zeros(ARM.dim)
    state[:3] = [0.1, 0.0, 0.2]  # the chassis moved into this step
    state[3:6], state[9] = [0.5, 0.0, 0.8], 1.0
    bad = np.tile(state, (4, 1))
    bad[2, 4] = np.nan
    assert sched.receive(bad, 0) is False and sched.rejected == 1
    hold = sched.next_action(state)
    assert np.isfinite(hold).all() and np.all(hold[:3] == 0) and np.allclose(hold[3:], state[3:])
    assert sched.wants_chunk(), "after a refused chunk the executor asks again"
    sched.receive(np.tile(state, (4, 1)), 1)
    sched.next_action(state)
    assert np.allclose(sched.next_action(np.full(ARM.dim, np.nan))[3:], state[3:])
    with pytest.raises(UnsafeActionError, match="nothing to hold"):
        ActionScheduler(ARM, horizon=4).next_action()
    with pytest.raises(UnsafeActionError, match="not a finite"):
        ActionScheduler(ARM, horizon=4).next_action(np.full(ARM.dim, np.nan))


def test_seam_jumps_in_centimetres_and_degrees():
    n = 6
    actions = np.zeros((n, ARM.dim))
    actions[:, 3] = 0.01 * np.arange(n)  # 1 cm per step
    actions[3:, 3] += 0.10  # a 10 cm jump into step 3
    angle = np.radians([0, 0, 0, 30, 30, 30])
    actions[:, 6], actions[:, 9] = np.sin(angle / 2), np.cos(angle / 2)
    actions[:, 2] = [0, 0, 0, 0.1, 0.1, 0.1]  # chassis yaw step
    jumps = seam_jumps(actions, [True, False, False, True, False, False], ARM)
    assert jumps["seam"]["arm"] == pytest.approx({"cm": 11.0, "deg": 30.0})
    assert jumps["within"]["arm"] == pytest.approx({"cm": 1.0, "deg": 0.0}, abs=1e-4)
    assert jumps["seam"]["base"]["deg"] == pytest.approx(np.degrees(0.1))


def test_latency_steps_rounds_to_the_control_period():
    assert [latency_steps(ms, 10) for ms in (0, 40, 50, 200, 1000)] == [0, 0, 1, 2, 10]


class FakeClient:
    """The client executor's view of a server: metadata and ``infer``; replies when released."""

    def __init__(self, horizon: int = 8) -> None:
        self.metadata = {
            "embodiment": {"components": [{"name": "g", "kind": "scalar"}]},
            "chunk_size": horizon,
            "n_action_steps": horizon,
        }
        self.release = threading.Event()
        self.calls: list[float] = []
        self.scale = 1.0

    def infer(self, obs):
        self.release.wait(10)
        self.release.clear()
        value = float(obs["state"][0])
        self.calls.append(value)
        return (self.scale * value + np.arange(self.metadata["chunk_size"], dtype=float))[:, None]


def test_client_executor_compensates_latency_from_timestamps():
    """The async client keeps its control rate while the server computes, and skips the rows whose
    time passed (measured by the clock: ``now``), then blends from the old chunk into the new one."""
    from dspv2.serving.client import ChunkExecutor

    client = FakeClient()
    ex = ChunkExecutor(client, mode="async", control_hz=1, request_at=4)  # 1 Hz: waits of 0.5 s
    client.release.set()
    assert ex.act({"state": np.array([0.0])}, now=0.0)[0] == 0.0  # row 0 (or the hold, state 0)
    got = []
    for t in range(1, 5):
        if ex.pending is not None:
            ex.pending[0].result(10)
        got.append(ex.act({"state": np.array([float(t)])}, now=float(t))[0])
    assert got == [1, 2, 3, 4] and ex.pending is not None  # asked at step 4, with 4 rows left
    client.scale = 10.0  # the next chunk (from state 4) is 40, 41, ...: a different plan
    assert ex.act({"state": np.array([5.0])}, now=5.0)[0] == 5.0  # still computing: the old plan
    client.release.set()
    ex.pending[0].result(10)
    # asked at t = 4, now t = 6: rows 0 and 1 are in the past; row 2 (42) enters the blend at 1/4
    assert ex.act({"state": np.array([6.0])}, now=6.0)[0] == pytest.approx(0.75 * 6 + 0.25 * 42)
    assert ex.scheduler.latency_steps == 2 and ex.scheduler.holds == 0
    ex.close()


def test_client_open_loop_blocks_for_its_chunk():
    from dspv2.serving.client import ChunkExecutor

    client = FakeClient(horizon=4)
    ex = ChunkExecutor(client, mode="open_loop")
    threading.Timer(0.2, client.release.set).start()
    assert ex.act({"state": np.array([7.0])}, now=0.0)[0] == 7.0  # waited for the reply
    assert [ex.act({"state": np.array([0.0])})[0] for _ in range(3)] == [8.0, 9.0, 10.0]
    ex.close()
