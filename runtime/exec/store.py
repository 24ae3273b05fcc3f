"""The run directory's one artifact store: every trained policy, fitted model and evaluated cell.

An artifact lives at ``RUN/<kind>/<name>-<key>.<suffix>`` where ``key`` is a hash of the store's format
version, the artifact's kind and *every* input that changes its content (the config dataclasses, the
upstream artifacts' keys, the seeds). So a changed setting can never silently reuse a stale result, a
changed formula refits only the fusion models, and a changed PGD step count re-evaluates only the
PGD cells.

Keys are built from plain data only (`canonical`): dataclasses, pydantic models, paths, tuples,
numbers, strings. Anything else is a TypeError rather than a ``repr`` (which could hold a memory address
and differ between runs). Writes are atomic (`kprlang.files`); an artifact that exists but cannot be
read back (truncated, damaged) is reported in the run log, set aside as ``*.damaged`` and rebuilt.

Every artifact is published with the SHA-256 of its bytes beside it (`Artifact.publish`:
``<file>.sha256``, in ``sha256sum``'s format) and checked against it on every load (`Artifact.verify`), so
a file changed since it was written (edited by hand, a flipped bit in a policy's weights) is one that
cannot be read back. An artifact written before digests were recorded is accepted when it reads back, and
its digest recorded then.

A run directory is held by one run at a time (`ArtifactStore.lock`): a second run on it waits for the
first, then finds its artifacts.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import logging
import math
import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar

from pydantic import BaseModel

from kprlang.files import write_bytes_atomic, write_text_atomic
from runtime.errors import DamagedArtifactError

FORMAT_VERSION = 2
"""Bumped whenever the layout of an artifact or what a key covers changes: every old key then misses."""

LOCK_FILE = "run.lock"
"""The run directory's lock file (`ArtifactStore.lock`); it holds the pid of the run that last held it."""

log = logging.getLogger("kprc.store")
T = TypeVar("T")


def canonical(data: Any) -> Any:
    """``data`` as JSON-able plain data, the same in every process; a TypeError for anything else."""
    if dataclasses.is_dataclass(data) and not isinstance(data, type):
        return {"__dataclass__": type(data).__name__,
                **{f.name: canonical(getattr(data, f.name)) for f in dataclasses.fields(data)}}
    if isinstance(data, BaseModel):
        return canonical(data.model_dump(mode="json"))
    if isinstance(data, dict):
        return {str(k): canonical(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [canonical(v) for v in data]
    if isinstance(data, os.PathLike):
        return os.fspath(data)
    if isinstance(data, float) and not math.isfinite(data):
        return repr(data)  # 'nan', 'inf': JSON has no such numbers
    if data is None or isinstance(data, (bool, int, float, str)):
        return data
    raise TypeError(f"cannot use a {type(data).__name__} in an artifact key: {data!r}"[:300])


def stable_hash(data: Any) -> str:
    """A short hex digest of ``canonical(data)``, the same in every process and on every run."""
    text = json.dumps(canonical(data), sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def derive_seed(master: int, *names: object) -> int:
    """A 31-bit seed for one artifact, a pure function of the master seed and the artifact's names."""
    return int(stable_hash([master, *names]), 16) % (2**31 - 1)


@dataclasses.dataclass(frozen=True)
class Artifact:
    """One stored result: where it lives and what it was keyed by."""

    kind: str
    """The folder: ``policies``, ``fusion``, ``eval``."""
    name: str
    key: str
    path: Path

    @property
    def digest_path(self) -> Path:
        """Where the SHA-256 of the artifact's bytes is recorded: ``<file>.sha256``."""
        return self.path.with_name(self.path.name + ".sha256")

    def publish(self, data: bytes) -> None:
        """Write ``data`` as the artifact, each file atomically: its digest first, then the file. Renaming
        the file into place publishes it, so a published file always has its digest beside it (a crash in
        between leaves a digest without its file, which the next publication replaces)."""
        self._write_digest(hashlib.sha256(data).hexdigest())
        write_bytes_atomic(self.path, data)

    def verify(self) -> bool:
        """Whether the artifact has a recorded digest (False: written before digests were); a
        `DamagedArtifactError` when its SHA-256 is not the recorded one (the message names the digest's
        file, its callers the artifact's). Reads the file once."""
        try:
            words = self.digest_path.read_text(encoding="ascii", errors="replace").split()
        except FileNotFoundError:
            return False
        recorded = words[0] if words else "(nothing)"
        actual = self._sha256()
        if actual != recorded:
            raise DamagedArtifactError(f"its SHA-256 {actual[:16]} is not the {recorded[:16]} recorded in "
                                       f"{self.digest_path.name} when it was written: it has changed since")
        return True

    def record(self) -> None:
        """Record the SHA-256 of the file as it is now (an artifact written before digests were)."""
        self._write_digest(self._sha256())

    def _sha256(self) -> str:
        with self.path.open("rb") as f:
            return hashlib.file_digest(f, "sha256").hexdigest()

    def _write_digest(self, digest: str) -> None:
        """``sha256sum``'s line, so ``sha256sum -c *.sha256`` in the artifact's folder checks it too."""
        write_text_atomic(self.digest_path, f"{digest}  {self.path.name}\n")


class ArtifactStore:
    """Hash-keyed artifacts under one run directory (see the module docstring)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def made_since(self, start: float) -> dict[str, int]:
        """Artifacts per kind whose file was published at or after ``start`` (a `time.time()`), by any
        process: what an invocation built rather than reused (`Results.built`)."""
        made: dict[str, int] = {}
        for digest in sorted(self.root.glob("*/*.sha256")):
            target = digest.with_name(digest.name[: -len(".sha256")])
            if target.exists() and target.stat().st_mtime >= start:
                made[digest.parent.name] = made.get(digest.parent.name, 0) + 1
        return made

    def artifact(self, kind: str, name: str, inputs: Any, suffix: str = "pt") -> Artifact:
        """The artifact ``name`` of ``kind`` whose content is a pure function of ``inputs``."""
        key = stable_hash({"format": FORMAT_VERSION, "kind": kind, "name": name, "inputs": inputs})
        return Artifact(kind, name, key, self.root / kind / f"{name}-{key}.{suffix}")

    def load(self, artifact: Artifact, read: Callable[[Path], T]) -> T | None:
        """``read(path)`` of a stored artifact whose bytes are the ones published (`Artifact.verify`); None
        when it is not there yet, or when it has changed since or cannot be read back (then it is moved
        aside to ``<file>.damaged`` and the run log says so). One written before digests were recorded is
        accepted when it reads back, and its digest recorded."""
        if not artifact.path.exists():
            return None
        try:
            recorded = artifact.verify()
            value = read(artifact.path)
        except Exception as e:  # a truncated, damaged or changed file: rebuilt, never trusted
            damaged = artifact.path.with_name(artifact.path.name + ".damaged")
            os.replace(artifact.path, damaged)
            log.warning("%s cannot be read back (%s); moved to %s and rebuilt", artifact.path, e, damaged.name)
            return None
        if not recorded:
            artifact.record()
            log.info("%s has no digest (written before kprc recorded them): accepted as it reads back, its SHA-256 "
                     "recorded in %s", artifact.path, artifact.digest_path.name)
        log.info("reused %s/%s", artifact.kind, artifact.path.name)
        return value

    def get_or_create(self, artifact: Artifact, build: Callable[[], T], encode: Callable[[T], bytes],
                      read: Callable[[Path], T]) -> T:
        """The stored artifact if it can be read back, else ``build()``, published as ``encode``'s bytes."""
        value = self.load(artifact, read)
        if value is None:
            value = build()
            artifact.publish(encode(value))
        return value

    @contextmanager
    def lock(self, waiting: Callable[[str], None]) -> Iterator[str | None]:
        """Hold the run directory for this process: ``fcntl.flock`` on `LOCK_FILE`, which the system
        releases when the process ends however it ends (no stale lock). While another process holds it,
        ``waiting(sentence)`` says so and this waits. Yields None, or what the run log says of the wait."""
        self.root.mkdir(parents=True, exist_ok=True)
        path = self.root / LOCK_FILE
        with path.open("a+", encoding="utf-8") as f:

            def holder() -> str:
                """The pid the lock file holds: its holder's, or once this holds it, its last holder's."""
                f.seek(0)
                return f"pid {f.read().strip() or '?'}"

            waited = None
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                waiting(f"{self.root} is in use by another run ({holder()}, {path}): waiting for it to finish")
                start = time.monotonic()
                fcntl.flock(f, fcntl.LOCK_EX)
                waited = (f"waited {time.monotonic() - start:.1f} s for another run ({holder()}) on this run "
                          "directory to finish; what it made is reused")
            f.truncate(0)
            f.write(f"{os.getpid()}\n")
            f.flush()
            yield waited
