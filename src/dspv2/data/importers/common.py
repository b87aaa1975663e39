"""What every importer shares: the batch runner (skip what exists, keep going past bad files,
report at the end) and its report."""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from dspv2.errors import UserError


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


def _run_one(convert: ConvertFn, src: Path, dst: Path, config: Any, overwrite: bool) -> tuple[str, str]:
    try:
        convert(src, dst, config, overwrite)
    except FileExistsError:  # appeared after the up-front check (another process): never replaced
        return "skipped", ""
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
    interrupted batch); a failing source is recorded and the rest continue. ``convert`` must be a
    module-level function when ``workers > 1`` (it is sent to worker processes).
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
            ctx = multiprocessing.get_context("spawn")  # safe with h5py/torch state in the parent
            with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx) as pool:
                futures = {
                    pool.submit(_run_one, convert, src, dst, config, overwrite): src for src, dst in todo
                }
                for fut in as_completed(futures):
                    src = futures[fut]
                    try:
                        record(src, *fut.result())
                    except Exception as err:  # a worker died (e.g. out of memory)
                        record(src, "failed", f"{src.name}: worker failed: {err!r}")
    for lst in (report.converted, report.skipped):
        lst.sort()
    report.failed.sort()
    return report
