"""Independent jobs in fresh processes (spawn), one torch thread each: the way this runtime uses both
cores while every result stays a pure function of its job.

What every job of a batch shares (the fusion data, the evaluated deciders) is the batch's *context*, a
typed object (`runtime.study.models.FitContext`, `runtime.study.evaluation.EvalContext`): sent once per
worker, not once per job, and read there with `worker_context`. Contexts, jobs and results cross between
processes as plain pickled bytes (`_pickled_call`), tensors copied: torch's own reductions would share
them through file descriptors handed over by a socket server thread in the sending process, whose
handshake with a worker ended by Ctrl-C printed a ConnectionResetError traceback.

Where the jobs run is the run's `Executor`, chosen once (`StudyPlan.executor`, ``kprc run --executor``):
the local pool below (the default), or one Ray task per job on a cluster (`runtime.ray_executor`,
imported only then). Either way a job is the same pure function of its inputs, so the artifacts and
the results are the same.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Literal, Sequence, TypeVar

import torch

J = TypeVar("J")
R = TypeVar("R")

_CONTEXT: list[Any] = [None]


@dataclass(frozen=True)
class Executor:
    """Where a run's parallel jobs run: chosen once per run and the same for every batch."""

    kind: Literal["local", "ray"] = "local"
    """``local``: spawned processes on this machine, ``workers`` of them; ``ray``: one Ray task per job,
    as many at once as the cluster has CPUs (`runtime.ray_executor`)."""
    address: str | None = None
    """The Ray cluster to join (``auto``, ``ray://host:10001``, ``host:6379``); None starts a local one."""
    gpus_per_job: float = 0.0
    """The GPU share each Ray task asks for (`runtime.study.plan.make_plan` sets it when the study's
    device is cuda)."""


LOCAL = Executor()


def worker_context() -> Any:
    """The context of the batch this process is working on (`run_parallel`'s ``context``)."""
    return _CONTEXT[0]


def _exit_with(parent: int) -> None:
    """Exit this worker once its parent is gone: a study killed by a signal its pool cannot see
    (SIGKILL, ``pkill``) must not leave workers training on (measured: they kept writing into the run
    directory of the next run)."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def init_worker(context: bytes | Any, import_paths: Sequence[str], worker: bool = False) -> None:
    """Set up a worker: one torch thread, ``import_paths`` on ``sys.path`` (for `rule(...)` policies),
    then the context (unpickled only after the paths are there); a worker process also watches its
    parent (`_exit_with`)."""
    if worker:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle (`_sigint_held`)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
        threading.Thread(target=_exit_with, args=(os.getppid(),), daemon=True).start()
    torch.set_num_threads(1)
    for folder in import_paths:
        if folder not in sys.path:
            sys.path.append(folder)
    _CONTEXT[0] = pickle.loads(context) if isinstance(context, bytes) else context


def _pickled_call(fn: Callable[[J], R], job: bytes) -> bytes:
    """Worker: ``fn`` on the unpickled ``job``; its result pickled (`run_parallel` unpickles it)."""
    return pickle.dumps(fn(pickle.loads(job)))


def run_parallel(fn: Callable[[J], R], jobs: Sequence[J], workers: int, on_done: Callable[[J, R], None],
                 context: Any = None, import_paths: Sequence[str] = (), executor: Executor = LOCAL) -> None:
    """Call ``fn`` on every job (``workers`` processes; in this process when 1 or one job; on Ray, one
    task per job whatever ``workers``) and hand each result to ``on_done`` as soon as it is ready (so a
    killed run keeps every finished job's artifact). ``fn`` must be module-level; it reads ``context``
    through `worker_context`."""
    if executor.kind == "ray":
        from runtime.ray_executor import run_on_ray  # Ray is imported only by a run that asks for it

        run_on_ray(fn, jobs, on_done, context, import_paths, executor)
        return
    if workers <= 1 or len(jobs) <= 1:
        init_worker(context, import_paths)  # in this process: the context as it is, on its device
        try:
            for job in jobs:
                on_done(job, fn(job))
        finally:
            _CONTEXT[0] = None
        return
    spawn = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=spawn, initializer=init_worker,
                               initargs=(pickle.dumps(context), list(import_paths), True))
    try:
        with _sigint_held():  # the workers start in the first submits (as many as there are workers)
            futures = {pool.submit(_pickled_call, fn, pickle.dumps(job)): job for job in jobs}
        for future in as_completed(futures):
            on_done(futures[future], pickle.loads(future.result()))
    except BaseException:  # Ctrl-C, a failed job: the other jobs' work would be thrown away; end it now
        for process in list((pool._processes or {}).values()):  # no public way before Python 3.14
            process.terminate()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


@contextmanager
def _sigint_held() -> Iterator[None]:
    """SIGINT blocked in this thread while it starts workers, which inherit it blocked (from their first
    instruction: a Ctrl-C while one imports torch does nothing there) until `init_worker` ignores it.
    So Ctrl-C, which a terminal sends to every process of the run, interrupts the run alone, which ends
    its workers (`run_parallel`): no worker prints a KeyboardInterrupt traceback. One pressed meanwhile
    is kept from the workers, not lost: it interrupts this process."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)
