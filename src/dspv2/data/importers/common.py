"""What every importer shares: the batch runner (skip what exists, keep going past bad files,
report at the end) and its report."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from dspv2.errors import UserError
from dspv2.safe_io import DiskFullError
from dspv2.workers import parallel_map


class SourceFormatError(UserError, ValueError):
    """A source recording is corrupt, truncated or not in the expected layout. The message names
    the file and the field (HDF5 path) at fault."""

    def __init__(self, path: str | os.PathLike, field: str | None, message: str):
        self.path = Path(path)
        self.field = field
        where = f"{self.path.name}: " + (f"{field}: " if field else "")
        super().__init__(where + message)


@dataclass
class ImportReport:
    """Outcome of a batch import. ``failed`` pairs each bad source with the reason."""

    converted: list[Path] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)
    failed: list[tuple[Path, str]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failed

    def summary(self) -> str:
        lines = [
            f"{len(self.converted)} converted, {len(self.skipped)} skipped (output exists; "
            f"--overwrite to redo), {len(self.failed)} failed"
        ]
        lines += [f"  FAILED {src}: {why}" for src, why in self.failed]
        return "\n".join(lines)


ConvertFn = Callable[[Path, Path, Any, bool], Path]


def _run_job(job: tuple[ConvertFn, Path, Path, Any, bool]) -> tuple[str, str]:
    return _run_one(*job)


def _run_one(convert: ConvertFn, src: Path, dst: Path, config: Any, overwrite: bool) -> tuple[str, str]:
    try:
        convert(src, dst, config, overwrite)
    except FileExistsError:  # appeared after the up-front check (another process): never replaced
        return "skipped", ""
    except DiskFullError:
        raise  # stops the batch: every further recording would fail the same way
    except Exception as err:  # one bad recording must not stop the batch
        message = str(err)
        return "failed", message if Path(src).name in message else f"{Path(src).name}: {message}"
    return "converted", ""


def run_batch(
    convert: ConvertFn,
    jobs: Sequence[tuple[Path, Path]],
    config: Any,
    overwrite: bool = False,
    workers: int = 1,
    progress: bool = True,
    desc: str = "import",
) -> ImportReport:
    """Run ``convert(src, dst, config, overwrite)`` over ``jobs`` = [(src, dst)].

    Existing outputs are skipped unless ``overwrite`` (so re-running is idempotent and resumes an
    interrupted batch); a failing source is recorded and the rest continue, except for a full disk,
    which stops the batch at once (:class:`~dspv2.safe_io.DiskFullError`), and a worker process
    that dies (:class:`~dspv2.workers.WorkerDied`); the outputs finished before are complete and
    a rerun skips them. ``convert`` must be a module-level function when ``workers > 1``.
    """
    report = ImportReport()
    todo = []
    for src, dst in jobs:
        if dst.exists() and not overwrite:
            report.skipped.append(src)
        else:
            todo.append((src, dst))
    with tqdm(
        total=len(jobs), initial=len(report.skipped), desc=desc, unit="ep", disable=not progress
    ) as bar:

        def record(src: Path, status: str, message: str) -> None:
            if status == "converted":
                report.converted.append(src)
            elif status == "skipped":
                report.skipped.append(src)
            else:
                report.failed.append((src, message))
                bar.write(f"failed: {message}")
            bar.update(1)

        if workers <= 1 or len(todo) <= 1:
            for src, dst in todo:
                record(src, *_run_one(convert, src, dst, config, overwrite))
        else:
            jobs_ = [(convert, src, dst, config, overwrite) for src, dst in todo]
            for job, outcome in parallel_map(_run_job, jobs_, workers, what="recording"):
                record(job[1], *outcome)
    for lst in (report.converted, report.skipped):
        lst.sort()
    report.failed.sort()
    return report
