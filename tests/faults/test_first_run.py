"""The first run, as a new user meets it: threads, where things go, offline weights, videos."""

from __future__ import annotations

import contextlib
import io
import re
import subprocess
import sys

import numpy as np
import pytest
from fault_helpers import SRC, env

from dspv2.cli import main as dspv2_main

README = (SRC.parent / "README.md").read_text()


def _help(*argv: str) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        dspv2_main([*argv, "--help"])
    return out.getvalue()


# ------------------------------------------------------------------------------------ item 18


@pytest.mark.fault(
    area="first-run",
    item=18,
    fault="train/eval/quickstart on a busy CPU machine with torch's default of one thread per core",
    expected="a default that cannot collapse (1 thread on CPU), a --threads option on train, eval, "
    "serve and quickstart, and the README says so",
)
def test_thread_default_and_option(fault_observed):
    import torch

    for command in ("train", "eval", "serve", "quickstart"):
        assert "--threads" in _help(command), command
    from dspv2.threads import CPU_DEFAULT_THREADS, configure_threads

    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert configure_threads(None, "cpu") == CPU_DEFAULT_THREADS == torch.get_num_threads() == 1
        assert configure_threads(2, "cpu") == 2 == torch.get_num_threads()
    finally:
        torch.set_num_threads(previous)
    assert "--threads" in README
    fault_observed("default 1 intra-op thread on CPU; --threads N on all four commands; README section")


# ------------------------------------------------------------------------------------ item 19


@pytest.mark.fault(
    area="first-run",
    item=19,
    fault="a new user looks for the quickstart's outputs and copies the example of `dspv2 eval --help`",
    expected="the README names runs/quickstart/run; the example's --checkpoint is a folder the quickstart "
    "creates and eval accepts",
)
def test_quickstart_paths_and_the_eval_example(tmp_path, monkeypatch, fault_observed):
    from dspv2.evaluation.rollout import resolve_checkpoint
    from tests_helpers import tiny_dspv2_policy

    assert "runs/quickstart/run" in README
    example = re.search(r"dspv2 eval --checkpoint (\S+)", _help("eval")).group(1)
    ckpt = tmp_path / example / "checkpoints" / "000003"
    tiny_dspv2_policy(image=28).save_pretrained(ckpt / "pretrained")
    (ckpt.parent / "last").symlink_to(ckpt.name)
    monkeypatch.chdir(tmp_path)
    assert resolve_checkpoint(example) == (ckpt / "pretrained").resolve()
    with pytest.raises(FileNotFoundError, match="quickstart folder"):
        resolve_checkpoint(str(tmp_path / example).removesuffix("/run"))
    fault_observed(
        f"`eval --help` example `--checkpoint {example}` resolves; the quickstart folder itself "
        "gets a hint to its run/"
    )


# ------------------------------------------------------------------------------------ item 20


@pytest.mark.fault(
    area="first-run",
    item=20,
    fault="the paper configuration's DINOv2 backbone is built on a machine without internet access",
    expected="the README says the weights come from the hub; offline, one ConfigError line saying how "
    "to point vision.pretrained at a local folder",
)
def test_offline_dinov2_says_what_to_do(tmp_path, fault_observed):
    code = (
        "from dspv2.configs import ConfigError\n"
        "from dspv2.models.vision import VisionEncoderConfig, build_backbone\n"
        "try:\n"
        "    build_backbone(VisionEncoderConfig())\n"
        "except ConfigError as err:\n"
        "    print('CONFIGERROR', err)\n"
    )
    offline = env(HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", HF_HOME=str(tmp_path / "hf"))
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=offline, timeout=300
    )
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("CONFIGERROR")), "")
    assert "vision.pretrained" in line and "facebook/dinov2-base" in line, (proc.stdout, proc.stderr[-2000:])
    assert "Hugging Face" in README and "vision.pretrained" in README
    fault_observed(f"`{line.removeprefix('CONFIGERROR ')}`")


# ------------------------------------------------------------------------------------ item 23


@pytest.mark.fault(
    area="first-run",
    item=23,
    fault="an evaluation video of a policy on 28-pixel cameras",
    expected="every camera at >= 256 px, step and stage flags burned in, the outcome and failure "
    "reason on the last frame (held for a second)",
)
def test_eval_video_is_readable(tmp_path, fault_observed):
    import imageio.v2 as imageio

    from dspv2.evaluation.rollout import EvalConfig, evaluate
    from tests_helpers import tiny_dspv2_policy

    tiny_dspv2_policy(image=28).save_pretrained(tmp_path / "ckpt")
    cfg = EvalConfig(
        checkpoint=str(tmp_path / "ckpt"), episodes=1, max_steps=6, videos=1, out=str(tmp_path / "e"),
        progress=False,
    )  # fmt: skip
    summary = evaluate(cfg)
    record = summary["episodes"][0]
    assert not record["success"] and record["failure"]  # 6 steps: the time limit
    frames = [np.asarray(f) for f in imageio.mimread(tmp_path / "e" / "videos" / "episode_100000.mp4")]
    h, w = frames[0].shape[:2]
    assert h >= 2 * 256 and w >= 2 * 256, (h, w)  # 4 cameras in a 2 x 2 grid, each >= 256 px
    fps = 10
    assert len(frames) == record["steps"] + fps, len(frames)  # every step, the last one held 1 s
    box = frames[-1][:60, :120].astype(int).sum(-1)  # the text box at the top left
    assert (box < 120).mean() > 0.5 and (box > 600).any()  # dark box, bright letters

    def text_rows(frame: np.ndarray) -> int:  # rows of the top-left text box (mostly dark)
        return int(((frame[:160, 4:60].astype(int).sum(-1) < 120).mean(1) > 0.5).sum())

    assert text_rows(frames[-1]) > text_rows(frames[0]) + 10  # the outcome line was added
    fault_observed(
        f"{w}x{h} video, {len(frames)} frames; overlay: step, stage flags, "
        f"'FAILED: {record['failure']}' on the held last frame"
    )
