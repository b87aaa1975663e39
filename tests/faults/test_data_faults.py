"""Faults of the data pipeline (collect, import, preprocess): kills, damaged files, full disks."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from fault_helpers import (
    alive,
    assert_one_line_error,
    cli,
    env,
    listing,
    on_small_disk,
    run,
    wait_for,
    worker_pids,
)

from dspv2.configs import ConfigError
from dspv2.data.dataset import DatasetConfig, build_datasets
from dspv2.data.episode import EpisodeReader, read_episode, write_episode
from dspv2.data.preprocess import PreprocessConfig, preprocess
from dspv2.data.synthetic import make_synthetic_episode
from dspv2.pointcloud import PointCloudConfig

IMG = (16, 16)
PC = PointCloudConfig(voxel_size=0.02)


def _episodes(folder: Path, n: int, frames: int = 10, size=IMG, drop_camera: dict[int, str] | None = None):
    paths = []
    for i in range(n):
        ep = make_synthetic_episode(frames, size, seed=i)
        if drop_camera and i in drop_camera:
            del ep.cameras[drop_camera[i]]
        paths.append(write_episode(folder / f"episode_{i:06d}.hdf5", ep))
    return paths


def _preprocess_cfg(tmp_path: Path, **kw) -> PreprocessConfig:
    base = dict(
        episodes=str(tmp_path / "episodes"),
        out=str(tmp_path / "cache"),
        image_size=IMG,
        pointcloud=PC,
        workers=1,
        progress=False,
    )
    return PreprocessConfig(**{**base, **kw})


# ------------------------------------------------------------------------------------- item 6


@pytest.mark.fault(
    area="data",
    item=6,
    fault="one episode of three lacks the left_wrist camera; preprocess with the default views",
    expected="that episode fails, the message names the file and the camera; the others are cached",
)
def test_preprocess_reports_an_episode_missing_a_camera(tmp_path, fault_observed):
    _episodes(tmp_path / "episodes", 3, drop_camera={2: "left_wrist"})
    meta = preprocess(_preprocess_cfg(tmp_path))
    assert sorted(meta["episodes"]) == ["episode_000000", "episode_000001"]
    error = meta["errors"]["episode_000002"]
    assert "episode_000002.hdf5" in error and "left_wrist" in error
    for name, entry in meta["episodes"].items():
        assert "left_wrist" in entry["views"], name
    fault_observed(f"episode_000002 failed: {error}", "none (2/2 good episodes cached)")


@pytest.mark.fault(
    area="data",
    item=6,
    fault="a cache in which one episode lacks a view the policy uses (e.g. built by an older dspv2)",
    expected="building the datasets fails at once, naming the cache file and the camera",
)
def test_dataset_checks_every_episodes_views(tmp_path, fault_observed):
    from test_pipeline import ToyConfig

    _episodes(tmp_path / "episodes", 3)
    preprocess(_preprocess_cfg(tmp_path))
    cache = tmp_path / "cache"
    meta = json.loads((cache / "meta.json").read_text())
    meta["episodes"]["episode_000002"]["views"] = ["head"]  # as if cached without left_wrist
    (cache / "meta.json").write_text(json.dumps(meta))
    with h5py.File(cache / "episodes" / "episode_000002.h5", "a") as f:
        del f["images/left_wrist"]
    cfg = DatasetConfig(cache_dir=str(cache), val_fraction=0.0)
    with pytest.raises(ConfigError) as err:
        build_datasets(cfg, ToyConfig(), seed=0)
    message = str(err.value)
    assert "episode_000002.h5" in message and "left_wrist" in message
    fault_observed(f"ConfigError before training: {message}")


# ------------------------------------------------------------------------------------- item 7


def _kill_first_worker(proc: subprocess.Popen, ready) -> int:
    wait_for(ready, 90, "the first finished file")
    pids = wait_for(lambda: worker_pids(proc.pid), 30, "worker processes")
    os.kill(pids[0], signal.SIGKILL)
    return pids[0]


@pytest.mark.slow  # ~15 s idle (~50 s on a loaded 2-core machine): two runs of a 2-worker pool
@pytest.mark.fault(
    area="data",
    item=7,
    fault="`preprocess --workers 2`: one worker is SIGKILLed (as by the OOM killer) mid-run",
    expected="exits non-zero within seconds with one line; finished cache files valid; a rerun completes",
)
def test_preprocess_worker_killed(tmp_path, fault_observed):
    _episodes(tmp_path / "episodes", 6, frames=80, size=(48, 48))
    out = tmp_path / "cache"
    cmd = cli("preprocess", "--episodes", str(tmp_path / "episodes"), "--out", str(out), "--workers", "2")
    cmd += ["image_size=[48,48]", "pointcloud.voxel_size=0.01", "progress=false"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    try:
        _kill_first_worker(proc, lambda: list((out / "episodes").glob("episode_*.h5")))
        t0 = time.monotonic()
        try:
            _, stderr = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail("preprocess hung after one of its workers was killed")
        waited = time.monotonic() - t0
    finally:
        proc.kill()
    done = sorted((out / "episodes").glob("*.h5"))
    result = subprocess.CompletedProcess(cmd, proc.returncode, "", stderr)
    line = assert_one_line_error(result, "worker process died")
    for path in done:
        with h5py.File(path, "r") as f:
            assert f["images/head"][:].shape[0] == 80 and "index" in f.attrs
    left = len(list((out / "episodes").glob(".*.tmp")))  # the killed workers' (the pool kills both)
    rerun = run(cmd)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert f"{len(done)} up to date" in rerun.stdout
    assert not list((out / "episodes").glob(".*.tmp"))  # the rerun removed the dead workers' temporaries
    fault_observed(
        f"exit {proc.returncode} {waited:.1f} s after the kill: `{line}`; the rerun removed "
        f"{left} dead temporaries, reused the {len(done)} finished file(s) and built the rest",
        f"none ({len(done)} finished file(s) valid and reused)",
    )


@pytest.mark.slow  # ~15 s idle: two simulator workers must start and record one episode
@pytest.mark.fault(
    area="data",
    item=7,
    fault="`collect --workers 2`: one worker is SIGKILLed after the first episode is written",
    expected="exits non-zero within seconds with one line; the written episodes read back completely",
)
def test_collect_worker_killed(tmp_path, fault_observed):
    out = tmp_path / "episodes"
    cmd = cli("collect", "--task", "PickAndPlace", "--episodes", "4", "--image-size", "16")
    cmd += ["--out", str(out), "--workers", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
    try:
        _kill_first_worker(proc, lambda: list(out.glob("episode_*.hdf5")))
        t0 = time.monotonic()
        try:
            _, stderr = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail("collect hung after one of its workers was killed")
        waited = time.monotonic() - t0
    finally:
        proc.kill()
    result = subprocess.CompletedProcess(cmd, proc.returncode, "", stderr)
    line = assert_one_line_error(result, "worker process died")
    written = sorted(out.glob("episode_*.hdf5"))
    assert written
    for path in written:
        read_episode(path)  # every frame decompressed
    fault_observed(
        f"exit {proc.returncode} {waited:.1f} s after the kill: `{line}`",
        f"none ({len(written)} written episode(s) read back completely)",
    )


@pytest.mark.slow  # ~15 s idle: records two episodes, the second does not fit
@pytest.mark.fault(
    area="data",
    item=7,
    fault="`collect` (1 worker) onto a disk that fills up after the first episode",
    expected="stops at the first episode that does not fit with one line naming it; no segfault, "
    "no temporary left, the first episode valid",
)
def test_collect_disk_full(tmp_path, fault_observed):
    disk = tmp_path / "disk"
    cmd = cli(
        "collect", "--task", "PickAndPlace", "--episodes", "3", "--image-size", "16", "--out", str(disk)
    )
    proc = on_small_disk(disk, 8 * 1024 + 700, cmd)  # the 8 MiB reserve + room for one episode
    line = assert_one_line_error(proc, "disk full", "episode_000001.hdf5")
    files = listing(proc)
    assert list(files) == ["episode_000000.hdf5"], files
    fault_observed(f"exit {proc.returncode}: `{line}`", "none (episode_000000 complete, no temporary)")


@pytest.mark.fault(
    area="data",
    item=7,
    fault="`preprocess` (1 worker) onto a disk that fills up",
    expected="stops at the first cache file that does not fit, one line naming it; no segfault or temporary",
)
def test_preprocess_disk_full(tmp_path, fault_observed):
    _episodes(tmp_path / "episodes", 4, frames=30, size=(64, 64))  # cache files of ~3.9 MB
    disk = tmp_path / "disk"
    cmd = cli("preprocess", "--episodes", str(tmp_path / "episodes"), "--out", str(disk), "--workers", "1")
    cmd += ["image_size=[64,64]", "pointcloud.voxel_size=0.01", "compression=none", "progress=false"]
    proc = on_small_disk(disk, 8 * 1024 + 6000, cmd)  # the 8 MiB reserve + room for one cache file
    line = assert_one_line_error(proc, "disk full", ".h5")
    files = listing(proc)
    assert not [f for f in files if f.endswith(".tmp")], files
    assert "meta.json" not in files  # a half-built cache is not announced as a cache
    done = [f for f in files if f.endswith(".h5")]
    assert done == ["episodes/episode_000000.h5"], files
    fault_observed(f"exit {proc.returncode}: `{line}`", "none (episode_000000.h5 complete, no temporary)")


# ------------------------------------------------------------------------------------- item 8


def _collect(out: Path, episodes: int = 1, **kw):
    from dspv2.sim.collect import collect

    return collect("PickAndPlace", episodes, out, image_size=16, progress=False, **kw)


def _damage_middle(path: Path) -> None:
    """Overwrite 4 KiB in the middle of the file with garbage (a bad sector, a torn copy)."""
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.seek(size // 2)
        f.write(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())


@pytest.mark.fault(
    area="data",
    item=8,
    fault="an existing episode with 4 KiB of garbage in the middle; `collect` is run again",
    expected="the damaged file is reported (not counted as skipped, not replaced); the call fails",
)
def test_collect_does_not_reuse_a_damaged_episode(tmp_path, fault_observed):
    from dspv2.data.episode import EpisodeError

    out = tmp_path / "episodes"
    _collect(out)
    path = out / "episode_000000.hdf5"
    EpisodeReader(path).close()  # opens fine: only the image data is damaged
    _damage_middle(path)
    damaged = path.read_bytes()
    with pytest.raises(EpisodeError) as err:
        _collect(out)
    assert "episode_000000.hdf5" in str(err.value) and "damaged" in str(err.value)
    assert path.read_bytes() == damaged  # never replaced or deleted
    fault_observed(f"EpisodeError: {str(err.value)}", "none (the damaged file is left for inspection)")


@pytest.mark.fault(
    area="data",
    item=8,
    fault="an output folder recorded with `--noise 0.2`; `collect` is run again with `--noise 0.5`",
    expected="refused before recording, naming the setting (episodes of two settings never mix)",
)
def test_collect_refuses_episodes_of_other_settings(tmp_path, fault_observed):
    out = tmp_path / "episodes"
    _collect(out, noise=0.2)
    with pytest.raises(ValueError, match="noise") as err:
        _collect(out, episodes=2, noise=0.5)
    assert not (out / "episode_000001.hdf5").exists()
    summary = _collect(out, noise=0.2)
    assert summary["skipped"] == 1
    fault_observed(f"ValueError: {str(err.value)}")


# ------------------------------------------------------------------------------------- item 9


@pytest.mark.fault(
    area="data",
    item=9,
    fault="an Astribot recording whose camera group is overwritten with garbage mid-file",
    expected="reported as unreadable (corrupt), not as a missing camera; no hint to skip cameras",
)
def test_astribot_corrupt_group_is_not_reported_missing(tmp_path, fault_observed):
    from dspv2.data.importers.astribot import AstribotImportConfig, import_astribot_file
    from dspv2.data.importers.common import SourceFormatError
    from test_astribot_import import make_raw

    raw = tmp_path / "raw.hdf5"
    make_raw(raw)
    with h5py.File(raw, "r") as f:
        offset = h5py.h5o.get_info(f["images_dict/torso"].id).addr
    with open(raw, "r+b") as f:  # garbage over the torso camera's group header
        f.seek(offset)
        f.write(b"\xff" * 512)
    with pytest.raises(SourceFormatError) as err:
        import_astribot_file(raw, tmp_path / "out.hdf5", AstribotImportConfig())
    message = str(err.value)
    assert "missing_cameras=skip" not in message and "is missing" not in message
    assert "corrupt" in message or "cannot be read" in message
    assert not (tmp_path / "out.hdf5").exists()
    fault_observed(f"SourceFormatError: {message}")


# ------------------------------------------------------------------------------------ item 10


@pytest.mark.fault(
    area="data",
    item=10,
    fault="`collect --workers 2` is SIGKILLed while its workers record",
    expected="the workers die with it within seconds (nothing keeps writing into the folder)",
)
def test_collect_workers_die_with_the_parent(tmp_path, fault_observed):
    cmd = cli("collect", "--task", "PickAndPlace", "--episodes", "6", "--image-size", "16")
    cmd += ["--out", str(tmp_path / "episodes"), "--workers", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env())
    try:
        pids = wait_for(lambda: len(worker_pids(proc.pid)) == 2 and worker_pids(proc.pid), 60, "2 workers")
        time.sleep(1.0)  # let them start recording
        proc.kill()
        proc.wait()
        t0 = time.monotonic()
        deadline = t0 + 10
        while time.monotonic() < deadline and any(alive(p) for p in pids):
            time.sleep(0.1)
        survivors = [p for p in pids if alive(p)]
    finally:
        for p in worker_pids(proc.pid):
            os.kill(p, signal.SIGKILL)
    for p in survivors:
        os.kill(p, signal.SIGKILL)
    assert not survivors, f"workers {survivors} outlived the killed collect by 10 s"
    fault_observed(f"both workers gone {time.monotonic() - t0:.1f} s after the kill")


@pytest.mark.fault(
    area="data",
    item=10,
    fault="temporaries left by killed writers in the episode and cache folders; the command is rerun",
    expected="those of dead processes are removed at start; one of a live writer is kept",
)
def test_stale_temporaries_are_removed_on_start(tmp_path, fault_observed):
    from dspv2.safe_io import temp_path

    _episodes(tmp_path / "episodes", 1)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    cache_eps = tmp_path / "cache" / "episodes"
    cache_eps.mkdir(parents=True)
    live = temp_path(cache_eps / "episode_000009.h5")  # this process: alive
    stale = Path(str(temp_path(cache_eps / "episode_000003.h5")).replace(f"-{os.getpid()}-", f"-{dead.pid}-"))
    legacy = cache_eps / ".episode_000004.h5.0123abcd.tmp"  # named by dspv2 before this fix
    for p in (live, stale, legacy):
        p.write_bytes(b"\0" * 1024)
    preprocess(_preprocess_cfg(tmp_path))
    assert live.exists() and not stale.exists() and not legacy.exists()
    fault_observed("removed the dead writer's and the old-style temporary, kept the live writer's")


# ------------------------------------------------------------------------------------ item 11


@pytest.mark.fault(
    area="data",
    item=11,
    fault="`dspv2 import astribot --src` an empty folder",
    expected="an error naming the folder and a non-zero exit (not '0 converted')",
)
def test_import_of_an_empty_folder_is_an_error(tmp_path, fault_observed):
    from dspv2.data.importers.cli import main

    (tmp_path / "raw").mkdir()
    (tmp_path / "raw" / "notes.txt").write_text("not a recording")
    proc = run(cli("import", "astribot", "--src", str(tmp_path / "raw"), "--out", str(tmp_path / "out")))
    line = assert_one_line_error(proc, str(tmp_path / "raw"))
    assert main(["astribot", "--src", str(tmp_path / "raw"), "--out", str(tmp_path / "o2")]) != 0
    fault_observed(f"exit {proc.returncode}: `{line}`")
