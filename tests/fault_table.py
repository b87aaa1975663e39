"""pytest plugin: every test marked ``fault`` is one row of the fault table in ``docs/reliability.md``.

A fault test injects one fault from outside (a kill, a damaged file, a full disk, a bad config,
a hostile message) and checks what a careful user needs to happen. Mark it and say what it found::

    @pytest.mark.fault(
        area="data",                          # a key of AREAS: the section the row goes to
        item=7,                               # the issue item it guards (optional)
        fault="a collect worker is SIGKILLed",
        expected="collect stops with one error line; finished episodes stay valid",
    )
    def test_collect_worker_killed(fault_observed, tmp_path):
        ...
        fault_observed("stopped after 1.2 s: 'a worker process died ...'", data_lost="none (1/3 kept)")

The test's assertions decide pass/fail as usual; ``fault_observed`` only words the row. Running
the suite normally writes nothing. Writing the table::

    python -m pytest -q -m fault tests --fault-table docs/reliability.md

replaces the part of that file between the ``fault-table`` markers with one table per area, built
from the tests that ran (a failing test shows as FAILED with its error; a skipped one with the
reason). Any test module can hold fault tests; the serving suite's go to area "serving".
"""

from __future__ import annotations

import datetime
import platform
import re
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import pytest

AREAS = {
    "serving": "Serving",
    "data": "Data",
    "training": "Training and evaluation",
    "configs": "Configs and CLI",
    "first-run": "The first run",
}
BEGIN, END = "<!-- fault-table:begin -->", "<!-- fault-table:end -->"
_ROWS = pytest.StashKey[dict]()
_OBSERVED = pytest.StashKey[dict]()


@dataclass
class Row:
    area: str
    item: int | None
    fault: str
    expected: str
    test: str
    observed: str = ""
    data_lost: str = ""
    outcome: str = "not run"
    extra: dict = field(default_factory=dict)


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--fault-table",
        metavar="MARKDOWN",
        default=None,
        help="write the fault table of the fault tests that ran into this file (between its markers)",
    )


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "fault(area, fault, expected, item=None): a fault-injection test, one row of the fault table",
    )
    config.stash[_ROWS] = {}


@pytest.fixture()
def fault_observed(request: pytest.FixtureRequest):
    """Call with what the fault did (``observed``) and what data it cost (``data_lost``)."""

    def record(observed: str, data_lost: str = "none") -> None:
        request.node.stash[_OBSERVED] = {"observed": observed, "data_lost": data_lost}

    return record


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        mark = item.get_closest_marker("fault")
        if mark is None:
            continue
        kw = mark.kwargs
        missing = [k for k in ("area", "fault", "expected") if k not in kw]
        if missing or kw["area"] not in AREAS:
            raise pytest.UsageError(
                f"{item.nodeid}: @pytest.mark.fault needs area (one of {list(AREAS)}), fault and "
                f"expected; got {sorted(kw)}"
            )
        config.stash[_ROWS][item.nodeid] = Row(
            kw["area"], kw.get("item"), kw["fault"], kw["expected"], item.nodeid.split("::")[-1]
        )


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    report = yield
    row = item.config.stash[_ROWS].get(item.nodeid)
    if row is None:
        return report
    if report.when == "call" or (report.when == "setup" and not report.passed):
        observed = item.stash.get(_OBSERVED, {})
        row.observed = observed.get("observed", "")
        row.data_lost = observed.get("data_lost", "")
        if report.skipped:
            reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
            row.outcome, row.observed = "skipped", reason.removeprefix("Skipped: ")
        elif report.failed:
            message = call.excinfo.exconly().splitlines()[0] if call.excinfo else "failed"
            row.outcome = "FAILED"
            row.observed = f"**FAILED**: {message[:300]}" + (f" ({row.observed})" if row.observed else "")
        else:
            row.outcome = "passed"
    return report


_TMP = re.compile(re.escape(tempfile.gettempdir()) + r"/pytest-of-[^/]+/pytest-\d+/[^/\s'\"]+")


def _cell(text: str) -> str:
    """One table cell: one line, pipes escaped, the test's temporary folder shown as <tmp>."""
    text = _TMP.sub("<tmp>", " ".join(str(text).split()))
    return (text if len(text) <= 360 else text[:359] + "…").replace("|", "\\|")


def render_table(rows: list[Row]) -> str:
    """Markdown: one section per area, one row per fault test, in the order the tests ran."""
    ran = [r for r in rows if r.outcome != "not run"]
    counts = {k: sum(r.outcome == k for r in ran) for k in ("passed", "FAILED", "skipped")}
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    lines = [
        f"Generated {datetime.date.today().isoformat()} at commit {commit} on {platform.system()} "
        f"(Python {platform.python_version()}): {len(ran)} fault tests, {counts['passed']} passed, "
        f"{counts['FAILED']} failed, {counts['skipped']} skipped.",
        "",
    ]
    for area, title in AREAS.items():
        mine = [r for r in ran if r.area == area]
        lines += [f"### {title}", ""]
        if not mine:
            lines += ["_No fault tests of this area ran._", ""]
            continue
        lines += ["| # | Fault | Expected | Observed | Data lost | Test |", "|---|---|---|---|---|---|"]
        for r in mine:
            cells = [str(r.item or ""), r.fault, r.expected, r.observed, r.data_lost, f"`{r.test}`"]
            lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
        lines.append("")
    return "\n".join(lines)


def write_table(path: Path, table: str) -> None:
    text = path.read_text() if path.is_file() else f"# Reliability\n\n{BEGIN}\n{END}\n"
    if BEGIN not in text or END not in text:
        raise pytest.UsageError(f"{path}: no {BEGIN} ... {END} markers to put the table between")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    path.write_text(f"{head}{BEGIN}\n{table}\n{END}{tail}")


def pytest_sessionfinish(session: pytest.Session) -> None:
    target = session.config.getoption("fault_table")
    if target:
        rows = list(session.config.stash[_ROWS].values())
        write_table(Path(target), render_table(rows))
