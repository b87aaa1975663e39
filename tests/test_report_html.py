"""The HTML report of an evaluation and of a comparison, rendered in headless Chromium: the
screenshot must show the bar chart, the success and failure video posters and the diagnosis plot."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from dspv2.evaluation.metrics import success_rate
from dspv2.evaluation.report import bar_chart, stage_rates, write_json
from dspv2.evaluation.report_html import write_compare_report, write_eval_report

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
GREEN, RED, MAGENTA = (20, 200, 40), (220, 30, 30), (255, 0, 255)
BAR_BLUE = (31, 119, 180)  # matplotlib's first colour: the bars of the success chart


def _video(path: Path, colour: tuple[int, int, int]) -> None:
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    frame = np.zeros((96, 128, 3), np.uint8)
    frame[:] = colour
    with imageio.get_writer(path, fps=5, codec="libx264", quality=8, macro_block_size=1) as w:
        for _ in range(3):
            w.append_data(frame)


def _eval_dir(
    folder: Path, outcomes: list[bool], checkpoint: str = "runs/x/checkpoints/last/pretrained"
) -> Path:
    """An evaluation folder laid out as ``dspv2 eval`` writes it (eval.json, success.png, videos)."""
    episodes = [
        {"seed": 100 + i, "stages": {"pick": ok or i == 1, "place": ok}, "success": ok, "steps": 50 + i}
        for i, ok in enumerate(outcomes)
    ]
    rates = stage_rates([e["stages"] for e in episodes])
    write_json(
        {"checkpoint": checkpoint, "task": "PickAndPlace", "name": "PickAndPlace",
         "stages": {k: v.to_dict() for k, v in rates.items()}, "episodes": episodes},
        folder / "eval.json",
    )  # fmt: skip
    bar_chart({"dspv2": rates}, folder / "success.png", title="PickAndPlace")
    for e in episodes:
        _video(folder / "videos" / f"episode_{e['seed']}.mp4", GREEN if e["success"] else RED)
    return folder


def _diagnose_png(path: Path) -> Path:
    from PIL import Image

    Image.fromarray(np.full((120, 360, 3), MAGENTA, np.uint8)).save(path)
    return path


def _screenshot(page: Path, tmp_path: Path) -> np.ndarray:
    from PIL import Image

    shot = tmp_path / "shot.png"
    profile = tmp_path / "chromium-profile"
    profile.mkdir(parents=True)
    cmd = [
        CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--no-first-run", "--hide-scrollbars", f"--user-data-dir={profile}", "--window-size=1200,2600",
        f"--screenshot={shot}", page.as_uri(),
    ]  # fmt: skip
    subprocess.run(cmd, capture_output=True, timeout=120, check=True)
    return np.asarray(Image.open(shot).convert("RGB")).astype(int)


def _area(img: np.ndarray, colour: tuple[int, int, int], tol: int = 30) -> int:
    return int((np.abs(img - np.array(colour)).max(-1) <= tol).sum())


def _rows_with(img: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    return np.flatnonzero((np.abs(img - np.array(colour)).max(-1) <= 30).sum(1) > 20)


# slow: each headless Chromium start takes 5-10 s on two loaded cores; the eval test renders twice
@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="needs chromium (scripts/setup.sh installs it)")
def test_eval_report_renders_table_chart_videos_and_diagnosis(tmp_path):
    folder = _eval_dir(tmp_path / "eval", [True, False, True, False])
    page = write_eval_report(folder)
    text = page.read_text()
    assert "50 [15-85]" in text and "75 [30-95]" in text  # place 2/4, pick 3/4 with Wilson intervals
    assert "Successes (2 recorded)" in text and "Failures (2 recorded)" in text
    img = _screenshot(page, tmp_path)
    assert _area(img, BAR_BLUE) > 2000, "the bar chart is not visible"
    assert _area(img, GREEN) > 2 * 8000 and _area(img, RED) > 2 * 8000, "video posters missing"
    # successes come before failures on the page
    assert _rows_with(img, GREEN).min() < _rows_with(img, RED).min()
    assert _area(img, MAGENTA) == 0  # no diagnosis plot yet: none is shown, the page still renders
    _diagnose_png(folder / "diagnose.png")  # dspv2 diagnose wrote its plot next to the results
    img = _screenshot(write_eval_report(folder), tmp_path / "again")
    assert _area(img, MAGENTA) > 120 * 300, "diagnose.png not shown"
    assert _rows_with(img, BAR_BLUE).max() < _rows_with(img, MAGENTA).min() < _rows_with(img, GREEN).min()


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="needs chromium (scripts/setup.sh installs it)")
def test_compare_report_renders_every_method(tmp_path):
    runs = {}
    for method, outcomes in (("dspv2", [True, True, False]), ("dp", [False, False, False])):
        run = tmp_path / "PickAndPlace" / f"{method}-small"
        evals = {}
        for setting in ("original", "light"):
            ev = _eval_dir(run / "eval" / setting, outcomes)
            summary = json.loads((ev / "eval.json").read_text())
            evals[setting] = {"stages": summary["stages"], "out": str(ev)}
        runs[method] = {"run": str(run), "cache": "", "evals": evals}
    write_json({"config": {}, "tasks": {"PickAndPlace": runs}}, tmp_path / "comparison.json")
    diag = _diagnose_png(tmp_path / "diag.png")
    page = write_compare_report(tmp_path, diagnose=diag)
    text = page.read_text()
    assert text.count("<table>") == 2 and "dspv2, light" in text and "dp, original" in text
    assert success_rate([True, True, False]).percent() in text
    img = _screenshot(page, tmp_path)
    assert _area(img, BAR_BLUE) > 2 * 1000  # one chart per setting
    assert _area(img, GREEN) > 0 and _area(img, RED) > 0 and _area(img, MAGENTA) > 120 * 300
