"""Every error the runtime reports to a user, under one base: `RunError`.

A `RunError` is a study (or a policy, a run directory) that cannot go on as asked; its message says why
and, where one is known, leads with the place at fault (a .kpr position ``path:line:col``, a file).
``kprc run`` catches the base once and prints the message, never a traceback; the Python API raises the
same classes. Each failure has its class, so a caller can tell them apart:

* `EnvReportError`: a user env that breaks the events convention or cannot be made;
* `CheckpointError`, `DamagedArtifactError`: a policy file that cannot be read or does not fit, an
  artifact whose bytes are not the ones published (both also `ValueError`, as they were);
* `ModuleError`, `BindError`, `RuleError`: a ``module(...)`` factory that fails, a policy source that
  cannot be resolved, a rule or module policy that fails (or runs past its time limit) mid-run;
* `RunDirError` (`MissingArtifactError`, `UnknownPolicyError`): a run directory that cannot give the
  policy `runtime.api.load_policy` asks for;
* `ResumeFileError`: a learner's resume file left by another version, config or run (also `ValueError`).

The time limit's own signal, `runtime.exec.usercode.CallTimeout`, is a BaseException on purpose (user code
must not swallow it) and not one of these.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


class RunError(Exception):
    """A study that cannot run as asked; the message says why (and where in the .kpr file)."""


class EnvReportError(RunError):
    """A user env whose ``info["events"]`` breaks the convention (`runtime.envs.user`), or that cannot be
    made; the message names the env, and the event and the step where one is at fault."""


class CheckpointError(RunError, ValueError):
    """A checkpoint file is missing, unreadable, or does not fit the network spec it carries."""


class DamagedArtifactError(RunError, ValueError):
    """An artifact whose bytes are not the ones published: their SHA-256 is not the one recorded."""


class ModuleError(RunError):
    """A ``module(...)`` factory that fails, returns something that is not a fitting ``nn.Module``, or
    whose output is not differentiable logits; the message names the factory."""


class BindError(RunError):
    """A policy source that cannot be resolved; the message names the task and the file position."""


class RuleError(RunError):
    """A rule-based policy that failed or returned something that is not action probabilities, or a rule
    or module policy whose call ran past the time limit, on any call of the run; the message names the
    task, its position in the .kpr file and the rule or module."""


class RunDirError(RunError):
    """A run directory that cannot give the policy asked for; the message says why and what to do."""


class MissingArtifactError(RunDirError):
    """An artifact the policy needs is not in the run directory, or cannot be read back."""

    def __init__(self, path: Path, message: str) -> None:
        super().__init__(message)
        self.path = path
        """The file that is missing or unreadable."""


class ResumeFileError(RunError, ValueError):
    """A learner's resume file (``policies/*.resume``) that this run cannot go on from: written by another
    file format, learner, config or run; the message names the file and says what to do."""


class UnknownPolicyError(RunDirError, LookupError):
    """No such method, level, draw or seed in the run; the message (and ``valid``) lists what there is."""

    def __init__(self, message: str, valid: Sequence[str]) -> None:
        super().__init__(message)
        self.valid = tuple(valid)


__all__ = ["BindError", "CheckpointError", "DamagedArtifactError", "EnvReportError", "MissingArtifactError",
           "ModuleError", "ResumeFileError", "RuleError", "RunDirError", "RunError", "UnknownPolicyError"]
