"""What a run tells while it works and leaves behind: ``RUN/run.log``, progress, training curves.

* ``RUN/run.log`` (`open_run_log`): stages, their wall times, every artifact built or reused, warnings;
  Python's `logging` under the ``kprc`` logger, appended to across resumed runs.
* Progress (`Progress`): a tqdm bar on a terminal; when stderr is not a terminal (a CI log, a file) or is
  one that reports no window size (a serial console, ``docker exec`` without ``-t``'s size), one plain
  line per finished job instead of a wall of carriage returns or an invisible bar.
* Training curves (`MetricRows`): one CSV per trained policy under ``RUN/logs/``, a row per logging
  step with CleanRL's metric names (``charts/episodic_return``, ``losses/td_loss``, ``charts/SPS`` ...).
"""

from __future__ import annotations

import csv
import io
import logging
import os
import sys
import time
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Iterator

from tqdm import tqdm

from kprlang.files import write_text_atomic

log = logging.getLogger("kprc")


class _RunLogHandler(logging.FileHandler):
    """``RUN/run.log``'s handler: a record that cannot be written (a full disk) stops the run with an
    OSError naming run.log, rather than logging's own traceback on stderr and a log with holes."""

    def handleError(self, record: logging.LogRecord) -> None:
        e = sys.exc_info()[1]
        if isinstance(e, OSError) and e.errno is not None:
            raise OSError(e.errno, e.strerror, self.baseFilename) from None
        super().handleError(record)


@contextmanager
def open_run_log(run_dir: Path) -> Iterator[None]:
    """Send the ``kprc`` logger to ``run_dir/run.log`` (appended) and its warnings to stderr, for the
    duration of a run; the log ends with why a run stopped (Ctrl-C, an error) when it did."""
    run_dir.mkdir(parents=True, exist_ok=True)
    handler = _RunLogHandler(run_dir / "run.log", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s"))
    console = logging.StreamHandler(sys.stderr)  # warnings reach the user too
    console.setLevel(logging.WARNING)
    console.setFormatter(logging.Formatter("kprc run: %(levelname)s: %(message)s"))
    level, propagate = log.level, log.propagate
    for h in (handler, console):
        log.addHandler(h)
    log.setLevel(logging.INFO)
    log.propagate = False
    try:
        yield
    except BaseException as e:
        with suppress(OSError):  # run.log cannot be written (what stopped the run, then): the error says so
            if isinstance(e, KeyboardInterrupt):
                log.info("interrupted (Ctrl-C): what is finished is kept; the same command resumes")
            else:
                log.info("stopped: %s", e)
        raise
    finally:
        for h in (handler, console):
            log.removeHandler(h)
        log.setLevel(level)
        log.propagate = propagate
        with suppress(OSError):  # every record was flushed as written: nothing is left to say
            handler.close()


def stopped_by(e: OSError, run_dir: Path) -> str:
    """The line that says why a run stopped on ``e``: its run directory cannot be made (a file in the
    way, a read-only file system) or a file in it cannot be written (a full disk), naming the path."""
    blocker = next((p for p in (run_dir, *run_dir.parents) if p.exists() and not p.is_dir()), None)
    if blocker is not None:
        return f"--out {run_dir}{' is' if blocker == run_dir else f': {blocker} is'} a file, not a directory"
    path = e.filename if e.filename is not None else run_dir
    if not run_dir.is_dir():
        return f"{path}: cannot make the run directory {run_dir} ({e.strerror or e})"
    return (f"{path}: {e.strerror or e}; what the run finished is kept: rerun the same command to resume once "
            "this is fixed")


class Stages:
    """Wall time per stage, logged as each ends."""

    def __init__(self) -> None:
        self.timings: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        log.info("stage %s: start", name)
        t0 = time.perf_counter()
        yield
        self.timings[name] = round(time.perf_counter() - t0, 2)
        log.info("stage %s: done in %.1f s", name, self.timings[name])


def has_window(stream: object) -> bool:
    """Whether ``stream`` is a terminal that reports its window's size. A terminal of 0 columns or 0 rows
    (a serial console, a pseudo-terminal nobody sized) would draw a tqdm bar invisibly."""
    try:
        size = os.get_terminal_size(stream.fileno())  # type: ignore[attr-defined]
    except (AttributeError, OSError, ValueError):
        return False
    return stream.isatty() and size.columns > 0 and size.lines > 0  # type: ignore[attr-defined]


_ON_CONSOLE = [False]
"""Whether `Progress` shows on the console: `console_progress` turns it on for a run."""


@contextmanager
def console_progress(enabled: bool) -> Iterator[None]:
    """Progress on the console for the duration of a run (``kprc run`` without ``--no-progress``); off
    outside one (the Python API, benchmarks, tests): a UI setting, kept out of the study's plan."""
    before = _ON_CONSOLE[0]
    _ON_CONSOLE[0] = enabled
    try:
        yield
    finally:
        _ON_CONSOLE[0] = before


class Progress:
    """Jobs done out of ``total``: a bar on a terminal that has a size, else a line per job on stderr
    (``enabled``, default `console_progress`'s setting, False: nothing on the console; the run log
    records every job either way)."""

    def __init__(self, total: int, desc: str, enabled: bool | None = None) -> None:
        self.total, self.desc, self.done = total, desc, 0
        self.console = (_ON_CONSOLE[0] if enabled is None else enabled) and total > 0
        self.bar = tqdm(total=total, desc=desc, dynamic_ncols=True) if self.console and has_window(sys.stderr) else None

    def update(self, what: str) -> None:
        self.done += 1
        log.info("%s %d/%d: %s", self.desc, self.done, self.total, what)
        if self.bar is not None:
            self.bar.update()
            self.bar.set_postfix_str(what)
        elif self.console:
            print(f"{self.desc} {self.done}/{self.total}: {what}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class MetricRows:
    """Training metrics as rows ``{"global_step": ..., name: value, ...}``; `write` saves them as CSV."""

    def __init__(self) -> None:
        self.rows: list[dict[str, float]] = []

    def __call__(self, global_step: int, metrics: dict[str, float]) -> None:
        self.rows.append({"global_step": global_step, **metrics})

    def write(self, path: Path) -> None:
        names = list(dict.fromkeys(k for row in self.rows for k in row))
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=names, lineterminator="\n")
        writer.writeheader()
        writer.writerows(self.rows)
        write_text_atomic(path, buf.getvalue())


def read_metrics(path: Path) -> dict[str, list[float]]:
    """A metrics CSV back as columns (name -> values)."""
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: [float(r[k]) for r in rows] for k in (rows[0] if rows else {})}
