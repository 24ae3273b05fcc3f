"""The kprlang runtime: environments, policies, learners, fusion and attacks.

What a user calls from Python to use a finished run (`runtime.api`): `load_policy`, `list_policies`,
`run_episode`, the `LoadedPolicy` and `StudyEnv` they return, and the errors `RunDirError`,
`MissingArtifactError` and `UnknownPolicyError`. They are imported on first use, so ``import runtime``
(which the ``kprc`` command line does to register ``kprc run``) imports neither torch nor the study.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__all__ = ["Episode", "LoadedPolicy", "MissingArtifactError", "PolicyRef", "RunDirError", "StudyEnv",
           "UnknownPolicyError", "list_policies", "load_policy", "run_episode"]
_API = frozenset(__all__)

if TYPE_CHECKING:
    from runtime.api import (Episode, LoadedPolicy, MissingArtifactError, PolicyRef, RunDirError, StudyEnv,
                             UnknownPolicyError, list_policies, load_policy, run_episode)


def __getattr__(name: str) -> Any:
    if name in _API:
        from runtime import api

        return getattr(api, name)
    raise AttributeError(f"module 'runtime' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_API])

