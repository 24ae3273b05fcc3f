"""Independent jobs in fresh processes (spawn), one torch thread each: the way this runtime uses both
cores while every result stays a pure function of its job."""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Callable, Sequence, TypeVar

import torch
import torch.multiprocessing

J = TypeVar("J")
R = TypeVar("R")


def _init(initializer: Callable | None, initargs: tuple) -> None:
    torch.set_num_threads(1)
    if initializer is not None:
        initializer(*initargs)


def run_parallel(fn: Callable[[J], R], jobs: Sequence[J], workers: int, on_done: Callable[[J, R], None],
                 initializer: Callable | None = None, initargs: tuple = ()) -> None:
    """Call ``fn`` on every job (``workers`` processes; in this process when 1 or one job) and hand
    each result to ``on_done`` as soon as it is ready (so a killed run keeps every finished job's
    artifact). ``fn`` and ``initializer`` must be module-level."""
    if workers <= 1 or len(jobs) <= 1:
        _init(initializer, initargs)
        for job in jobs:
            on_done(job, fn(job))
        return
    context = torch.multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context,
                             initializer=_init, initargs=(initializer, initargs)) as pool:
        futures = {pool.submit(fn, job): job for job in jobs}
        for future in as_completed(futures):
            on_done(futures[future], future.result())
