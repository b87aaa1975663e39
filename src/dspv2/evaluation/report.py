"""Evaluation reports: JSON, a Markdown table in the paper's format, and a bar chart PNG."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dspv2.evaluation.metrics import Rate, success_rate


def stage_rates(stage_flags: Sequence[dict[str, bool]]) -> dict[str, Rate]:
    """Per-stage success rates over episodes (each episode: {stage: reached})."""
    names: list[str] = []
    for flags in stage_flags:
        names += [n for n in flags if n not in names]
    return {n: success_rate([bool(f.get(n, False)) for f in stage_flags]) for n in names}


def markdown_table(rows: dict[str, dict[str, Rate]], title: str = "") -> str:
    """rows: {row label: {column: Rate}} -> Markdown, cells ``rate% [95 % CI]``."""
    columns: list[str] = []
    for cols in rows.values():
        columns += [c for c in cols if c not in columns]
    lines = [f"### {title}", ""] if title else []
    lines.append("| | " + " | ".join(f"{c} (%)" for c in columns) + " |")
    lines.append("|---|" + "---|" * len(columns))
    for label, cols in rows.items():
        cells = [cols[c].percent() if c in cols else "" for c in columns]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    n = {r.trials for cols in rows.values() for r in cols.values()}
    lines += [
        "",
        f"Success rate in % with 95 % Wilson interval; {', '.join(map(str, sorted(n)))} episodes per cell.",
    ]
    return "\n".join(lines) + "\n"


def bar_chart(rows: dict[str, dict[str, Rate]], path: Path, title: str = "") -> Path:
    """Grouped bars per stage with Wilson error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    columns: list[str] = []
    for cols in rows.values():
        columns += [c for c in cols if c not in columns]
    labels = list(rows)
    width = 0.8 / max(1, len(labels))
    fig, ax = plt.subplots(figsize=(max(4.0, 1.6 * len(columns) * max(1, len(labels)) ** 0.5), 3.2))
    x = np.arange(len(columns))
    for i, label in enumerate(labels):
        rates = [rows[label].get(c) for c in columns]
        vals = [100 * r.rate if r else 0.0 for r in rates]
        err = [  # clipped at 0: at 0/n or n/n the bound equals the rate up to rounding
            [max(0.0, 100 * (r.rate - r.low)) if r else 0 for r in rates],
            [max(0.0, 100 * (r.high - r.rate)) if r else 0 for r in rates],
        ]
        ax.bar(x + (i - (len(labels) - 1) / 2) * width, vals, width, yerr=err, capsize=3, label=label)
    ax.set_xticks(x, columns)
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%)")
    if title:
        ax.set_title(title)
    if len(labels) > 1:
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_json(data: dict[str, Any], path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(path)
    return path
