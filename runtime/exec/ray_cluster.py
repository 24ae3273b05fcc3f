"""The Ray executor (``kprc run --executor ray``): every job of a batch as one Ray task on a cluster.

`RayCluster` is the run's `runtime.exec.executor.Executor` when ``kprc run --executor ray`` asks for it; this
module is the only one that imports Ray, and only then. A job runs as it does in a local worker:

* one task per job, ``num_cpus=1`` (and the executor's ``gpus_per_job`` when the study's device is
  cuda), set up by `runtime.exec.executor.init_worker` (one torch thread, the import paths on ``sys.path``);
* the batch's context is put in Ray's object store once (`ray.put`) and unpickled once per worker
  process, after the import paths are set; the function and the job are unpickled there too, as a
  spawned local worker does;
* a worker lost mid-job (killed, out of memory, its node gone) is retried up to `MAX_RETRIES` times;
  an exception the job raises is not retried: it reaches the caller as it would locally;
* results reach ``on_done`` in the order they finish (`ray.wait`), in the driver, which writes the
  evaluated cells and fitted models; a trained policy is written by its task, so the run directory
  must be reachable at the same path from every node (docs/guide/ray.md).

The run log gets a line per job naming the artifact it made and the node that ran it.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import socket
import uuid
from typing import Any, Callable, Sequence, TypeVar

import ray

from runtime.errors import RunError
from runtime.exec.logs import log
from runtime.exec.executor import init_worker, worker_context

J = TypeVar("J")
R = TypeVar("R")

RAY_GPU_SHARE = 0.25
"""The GPU share a task asks for when the study's device is cuda: a learner of this runtime's networks
uses a fraction of a GPU, so four jobs share one."""

MAX_RETRIES = 3
"""Times a job is retried after losing its worker process (a job's own exception is never retried)."""

_BATCH: dict[str, Any] = {}
"""In a Ray worker process: the id of the batch whose context it holds, and that context."""


@ray.remote(num_cpus=1, max_retries=MAX_RETRIES, retry_exceptions=False)
def _run_job(batch: str, context: list[ray.ObjectRef], import_paths: list[str], call: bytes) -> tuple[Any, str]:
    """Ray task: one job of the batch ``batch``; returns its result and the node that computed it.
    ``context`` holds the reference in a list so that Ray hands it over unresolved: it is fetched and
    unpickled only when this worker has not seen the batch, and after the import paths are set."""
    if batch in _BATCH:
        init_worker(_BATCH[batch], import_paths)
    else:
        init_worker(ray.get(context[0]), import_paths)
        _BATCH.clear()
        _BATCH[batch] = worker_context()
    fn, job = pickle.loads(call)
    node = f"{socket.gethostname()} (Ray node {ray.get_runtime_context().get_node_id()[:12]}, pid {os.getpid()})"
    return fn(job), node


def _labels(job: object) -> list[str]:
    """What the run log calls a job: the file name of each artifact a study's job makes (a joined
    evaluation job, a tuple of cells, makes several), else its repr."""
    parts = job if isinstance(job, tuple) else (job,)
    artifacts = [getattr(part, "artifact", None) for part in parts]
    return [a.path.name for a in artifacts] if all(a is not None for a in artifacts) else [repr(job)]


def connect(address: str | None) -> None:
    """Join the executor's cluster (start a local one when it names none), once per process; the run log
    gets the cluster's size and, when Ray serves one, the dashboard's address."""
    if ray.is_initialized():
        return
    try:
        info = ray.init(address=address)
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise RunError(f"--ray-address {address}: cannot join the Ray cluster: {e}") from None
    resources = ray.cluster_resources()
    log.info("Ray: %d node(s), %g CPUs, %g GPUs%s", len([n for n in ray.nodes() if n["Alive"]]),
             resources.get("CPU", 0), resources.get("GPU", 0),
             f", dashboard http://{info.dashboard_url}" if info.dashboard_url else "")


@dataclasses.dataclass(frozen=True)
class RayCluster:
    """`runtime.exec.executor.Executor` on a Ray cluster: one task per job, as many at once as the cluster
    has CPUs."""

    address: str | None = None
    """The cluster to join (``auto``, ``ray://host:10001``, ``host:6379``); None starts a local one."""
    gpus_per_job: float = 0.0
    """The GPU share each task asks for (`for_device` sets it on cuda)."""

    remote = True

    def for_device(self, device: str) -> RayCluster:
        return dataclasses.replace(self, gpus_per_job=RAY_GPU_SHARE) if device.startswith("cuda") else self

    def run(self, fn: Callable[[J], R], jobs: Sequence[J], workers: int, on_done: Callable[[J, R], None],
            context: Any = None, import_paths: Sequence[str] = ()) -> None:
        """One task per job whatever ``workers``, each result to ``on_done`` as it finishes; what is
        still pending when one fails (or the driver is interrupted) is cancelled."""
        if not jobs:
            return
        connect(self.address)
        batch, shared = uuid.uuid4().hex, ray.put(pickle.dumps(context))
        task = _run_job.options(num_gpus=self.gpus_per_job) if self.gpus_per_job else _run_job
        pending = {task.remote(batch, [shared], list(import_paths), pickle.dumps((fn, job))): job for job in jobs}
        try:
            while pending:
                [ready], _ = ray.wait(list(pending), num_returns=1)
                job = pending.pop(ready)
                try:
                    result, node = ray.get(ready)
                except ray.exceptions.RayTaskError as e:  # the job's own exception, as a local run raises it
                    raise e.cause from e
                except ray.exceptions.RayError as e:  # its worker or node lost more than MAX_RETRIES times
                    raise RunError(f"{', '.join(_labels(job))}: the Ray task failed {MAX_RETRIES + 1} times: {e}") from None
                for label in _labels(job):
                    log.info("job %s ran on %s", label, node)
                on_done(job, result)
        finally:
            for ref in pending:
                ray.cancel(ref)
