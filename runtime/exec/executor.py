"""Where a run's independent jobs run, and what every worker does first.

`Executor` is the protocol: a stage hands each batch of jobs to the run's executor, chosen once
(`StudyPlan.executor`, ``kprc run --executor``): `runtime.exec.local.LocalPool`, fresh processes on this
machine (the default, `runtime.exec.local.LOCAL`), or `runtime.exec.ray_cluster.RayCluster`, one Ray task per
job (that module is imported only by a run that asks for it). Either way a job is the same pure function
of its inputs, so the artifacts and the results are the same.

What every job of a batch shares (the fusion data, the evaluated deciders) is the batch's *context*, a
typed object (`runtime.study.models.FitContext`, `runtime.study.evaluation.EvalContext`): sent once per
worker, not once per job, set up there by `init_worker` and read with `worker_context`.
"""

from __future__ import annotations

import os
import pickle
import signal
import sys
import threading
import time
from typing import Any, Callable, Protocol, Sequence, TypeVar

import torch

J = TypeVar("J")
R = TypeVar("R")

_CONTEXT: list[Any] = [None]


class Executor(Protocol):
    """Where a run's parallel jobs run: chosen once per run and the same for every batch."""

    remote: bool
    """Whether jobs may run on other machines (the run directory must then be the same absolute path on
    every node: a trained policy is written by its job)."""

    def for_device(self, device: str) -> Executor:
        """This executor for a study computing on ``device`` (a Ray task asks for a GPU share on cuda)."""
        ...

    def run(self, fn: Callable[[J], R], jobs: Sequence[J], workers: int, on_done: Callable[[J, R], None],
            context: Any = None, import_paths: Sequence[str] = ()) -> None:
        """Call ``fn`` on every job (at most ``workers`` at once where the executor counts them) and hand
        each result to ``on_done`` as soon as it is ready, in this process (so a killed run keeps every
        finished job's artifact). ``fn`` must be module-level; it reads ``context`` through
        `worker_context`; ``import_paths`` go on the workers' ``sys.path`` (for `rule(...)` policies)."""
        ...


def end_worker() -> None:
    """Forget the batch's context (the in-process run of `runtime.exec.local.LocalPool`, once done)."""
    _CONTEXT[0] = None


def worker_context() -> Any:
    """The context of the batch this process is working on (the ``context`` of `Executor.run`)."""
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
