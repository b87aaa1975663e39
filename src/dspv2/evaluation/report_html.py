"""HTML reports of ``dspv2 eval`` and ``dspv2 compare``: one self-contained page to look at.

``report.html`` next to the results holds the success table (rate and 95 % Wilson interval per
stage), the bar chart, the recorded videos grouped into successes and failures (each with its
first frame as a poster, so the page shows something before a video is played), and the
per-component open-loop diagnosis plot ``diagnose.png`` written by ``dspv2 diagnose`` when it sits
next to the results (or is passed in). Images are embedded; videos are linked relative to the page.

``dspv2 report DIR [--diagnose PNG]`` (re)writes the page of an evaluation or comparison folder.
"""

from __future__ import annotations

import argparse
import base64
import html
import io
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from dspv2.evaluation.metrics import Rate
from dspv2.evaluation.report import bar_chart

CSS = """
body { font-family: DejaVu Sans, Arial, sans-serif; margin: 24px; color: #222; background: #fff; }
h1 { font-size: 22px; } h2 { font-size: 18px; margin-top: 28px; } h3 { font-size: 15px; }
table { border-collapse: collapse; margin: 8px 0; }
th, td { border: 1px solid #bbb; padding: 4px 10px; text-align: center; }
th { background: #eee; } td.label { text-align: left; font-weight: bold; }
.videos { display: flex; flex-wrap: wrap; gap: 12px; }
figure { margin: 0; } figcaption { font-size: 12px; text-align: center; }
.success figcaption { color: #137a13; } .failure figcaption { color: #b01515; }
.note { color: #666; font-size: 12px; }
"""


def _data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode()


def _png_file(path: Path) -> str:
    return _data_uri(path.read_bytes())


def _first_frame(video: Path, width: int = 320) -> str | None:
    """The video's first frame as an embedded PNG poster (None if it cannot be decoded)."""
    try:
        import imageio.v2 as imageio
        from PIL import Image

        with imageio.get_reader(video) as reader:
            frame = np.asarray(reader.get_data(0))
    except Exception:  # a broken video still gets its link
        return None
    img = Image.fromarray(frame)
    img.thumbnail((width, width))
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return _data_uri(buf.getvalue())


def _rate(stage: dict[str, Any]) -> Rate:
    low, high = stage["ci95"]
    return Rate(int(stage["successes"]), int(stage["trials"]), float(low), float(high))


def _table(rows: dict[str, dict[str, Rate]], caption: str) -> str:
    columns: list[str] = []
    for cols in rows.values():
        columns += [c for c in cols if c not in columns]
    head = "".join(f"<th>{html.escape(c)} (%)</th>" for c in columns)
    body = []
    for label, cols in rows.items():
        cells = "".join(
            f"<td>{cols[c].percent() if c in cols else ''}<br><span class='note'>"
            f"{cols[c].successes}/{cols[c].trials}</span></td>"
            if c in cols
            else "<td></td>"
            for c in columns
        )
        body.append(f"<tr><td class='label'>{html.escape(label)}</td>{cells}</tr>")
    return (
        f"<table><caption>{html.escape(caption)}</caption><tr><th></th>{head}</tr>{''.join(body)}</table>"
        "<p class='note'>Success rate in % with its 95 % Wilson interval [low-high]; successes/episodes.</p>"
    )


def _videos(eval_dir: Path, page_dir: Path, episodes: list[dict[str, Any]], title: str) -> str:
    by_seed = {int(e["seed"]): e for e in episodes}
    groups: dict[bool, list[str]] = {True: [], False: []}
    for video in sorted((eval_dir / "videos").glob("episode_*.mp4")):
        try:
            seed = int(video.stem.split("_")[-1])
        except ValueError:
            continue
        record = by_seed.get(seed)
        if record is None:
            continue
        ok = bool(record.get("success"))
        poster = _first_frame(video)
        rel = os.path.relpath(video, page_dir)
        stages = ", ".join(f"{k} {'✓' if v else '✗'}" for k, v in record.get("stages", {}).items())
        groups[ok].append(
            f"<figure class='{'success' if ok else 'failure'}'><video controls width='320' preload='none'"
            + (f" poster='{poster}'" if poster else "")
            + f" src='{html.escape(rel)}'></video><figcaption>seed {seed}: "
            f"{'success' if ok else 'failure'} — {html.escape(stages)} ({record.get('steps', '?')} steps)"
            "</figcaption></figure>"
        )
    parts = [f"<h3>{html.escape(title)}</h3>"] if title else []
    for ok, label in ((True, "Successes"), (False, "Failures")):
        items = groups[ok]
        parts.append(f"<h4>{label} ({len(items)} recorded)</h4>")
        parts.append(
            f"<div class='videos'>{''.join(items)}</div>" if items else "<p class='note'>none recorded</p>"
        )
    return "".join(parts)


def _diagnosis(candidates: list[Path]) -> str:
    for path in candidates:
        if path.is_file():
            return (
                "<h2>Open-loop diagnosis</h2>"
                f"<img alt='per-component open-loop error' src='{_png_file(path)}' style='max-width: 100%'>"
                f"<p class='note'>{html.escape(path.name)} from dspv2 diagnose.</p>"
            )
    return ""


def _page(title: str, body: str) -> str:
    return (
        f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>{body}</body></html>"
    )


def write_eval_report(eval_dir: str | Path, diagnose: str | Path | None = None) -> Path:
    """``report.html`` of one ``dspv2 eval`` folder (its ``eval.json``, ``success.png``, videos)."""
    eval_dir = Path(eval_dir)
    summary = json.loads((eval_dir / "eval.json").read_text())
    rates = {k: _rate(v) for k, v in summary["stages"].items()}
    parts = Path(summary.get("checkpoint", "policy")).parts
    label = parts[parts.index("checkpoints") - 1] if "checkpoints" in parts[1:] else "/".join(parts[-2:])
    chart = eval_dir / "success.png"
    if not chart.is_file():
        bar_chart({label: rates}, chart, title=summary.get("name", ""))
    body = [
        f"<p>checkpoint <code>{html.escape(summary.get('checkpoint', ''))}</code>, task "
        f"<b>{html.escape(summary.get('name', ''))}</b>, {len(summary.get('episodes', []))} episodes</p>",
        "<h2>Success per stage</h2>",
        _table({label: rates}, ""),
        f"<img alt='success per stage' src='{_png_file(chart)}'>",
        _diagnosis(
            [Path(diagnose)] if diagnose else [eval_dir / "diagnose.png", eval_dir.parent / "diagnose.png"]
        ),
        "<h2>Videos</h2>",
        _videos(eval_dir, eval_dir, summary.get("episodes", []), ""),
    ]
    out = eval_dir / "report.html"
    out.write_text(_page(f"Evaluation: {summary.get('name', '')}", "".join(body)))
    return out


def write_compare_report(compare_dir: str | Path, diagnose: str | Path | None = None) -> Path:
    """``report.html`` of a ``dspv2 compare`` folder: per task, the methods' tables and bar chart for
    every setting, then each method's videos and diagnosis plots."""
    compare_dir = Path(compare_dir)
    results = json.loads((compare_dir / "comparison.json").read_text())
    body: list[str] = [_diagnosis([Path(diagnose)] if diagnose else [compare_dir / "diagnose.png"])]
    for task, methods in results["tasks"].items():
        body.append(f"<h2>{html.escape(task)}</h2>")
        settings = list(next(iter(methods.values()))["evals"])
        for setting in settings:
            rows = {
                m: {k: _rate(v) for k, v in r["evals"][setting]["stages"].items()} for m, r in methods.items()
            }
            chart = bar_chart(
                rows, compare_dir / "report_files" / f"{task}-{setting}.png", title=f"{task} {setting}"
            )
            body.append(_table(rows, f"{task}, {setting}"))
            body.append(f"<img alt='{html.escape(task)} {html.escape(setting)}' src='{_png_file(chart)}'>")
        for method, r in methods.items():
            for setting, ev in r["evals"].items():
                ev_dir = Path(ev["out"])
                summary = ev_dir / "eval.json"
                episodes = json.loads(summary.read_text()).get("episodes", []) if summary.is_file() else []
                body.append(_videos(ev_dir, compare_dir, episodes, f"{method}, {setting}"))
            run = Path(r.get("run", ""))
            body.append(_diagnosis([run / "diagnose.png", run / "diagnose" / "diagnose.png"]))
    out = compare_dir / "report.html"
    out.write_text(_page("Comparison", "".join(body)))
    return out


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="dspv2 report", description=__doc__.split("\n\n")[0])
    p.add_argument("folder", help="an evaluation folder (eval.json) or a comparison folder (comparison.json)")
    p.add_argument(
        "--diagnose", help="diagnose.png of `dspv2 diagnose` to include (default: one found next to it)"
    )
    args = p.parse_args(argv)
    folder = Path(args.folder)
    try:
        if (folder / "comparison.json").is_file():
            out = write_compare_report(folder, args.diagnose)
        elif (folder / "eval.json").is_file():
            out = write_eval_report(folder, args.diagnose)
        else:
            raise FileNotFoundError(f"{folder} has neither eval.json nor comparison.json")
    except (FileNotFoundError, KeyError, json.JSONDecodeError) as err:
        print(f"dspv2 report: {err}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0
