"""The local executor: independent jobs in fresh processes (spawn) on this machine, one torch thread
each: the way this runtime uses both cores while every result stays a pure function of its job.

Contexts, jobs and results cross between processes as plain pickled bytes (`_pickled_call`), tensors
copied: torch's own reductions would share them through file descriptors handed over by a socket
server thread in the sending process, whose handshake with a worker ended by Ctrl-C printed a
ConnectionResetError traceback.
"""

from __future__ import annotations

import multiprocessing
import pickle
import signal
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Sequence, TypeVar

from runtime.exec.executor import end_worker, init_worker

J = TypeVar("J")
R = TypeVar("R")


@dataclass(frozen=True)
class LocalPool:
    """`runtime.exec.executor.Executor` on this machine: ``workers`` spawned processes a batch."""

    remote = False

    def for_device(self, device: str) -> LocalPool:
        return self

    def run(self, fn: Callable[[J], R], jobs: Sequence[J], workers: int, on_done: Callable[[J, R], None],
            context: Any = None, import_paths: Sequence[str] = ()) -> None:
        """In this process when ``workers`` is 1 or there is one job (the context as it is, on its
        device); else a pool of ``min(workers, jobs)`` processes, each job's result to ``on_done`` as
        it finishes, the pool ended at once on Ctrl-C or a failed job."""
        if workers <= 1 or len(jobs) <= 1:
            init_worker(context, import_paths)
            try:
                for job in jobs:
                    on_done(job, fn(job))
            finally:
                end_worker()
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


LOCAL = LocalPool()
"""The default executor."""


def _pickled_call(fn: Callable[[J], R], job: bytes) -> bytes:
    """Worker: ``fn`` on the unpickled ``job``; its result pickled (`LocalPool.run` unpickles it)."""
    return pickle.dumps(fn(pickle.loads(job)))


@contextmanager
def _sigint_held() -> Iterator[None]:
    """SIGINT blocked in this thread while it starts workers, which inherit it blocked (from their first
    instruction: a Ctrl-C while one imports torch does nothing there) until `init_worker` ignores it.
    So Ctrl-C, which a terminal sends to every process of the run, interrupts the run alone, which ends
    its workers (`LocalPool.run`): no worker prints a KeyboardInterrupt traceback. One pressed meanwhile
    is kept from the workers, not lost: it interrupts this process."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)
