"""The environments the runtime trains and evaluates on, by vocabulary name (`ADAPTERS`); importing
this registers their gymnasium ids (ale-py registers the Atari ones itself on import). A user's own env
(declared in its .kpr file or by a package's `kprlang.environments` entry point) has no entry here: its
adapter is `UserEnvAdapter.for_program` (`runtime.envs.user`)."""

import gymnasium

from runtime.envs.atari import ATARI_ADAPTERS, AtariAdapter, AtariBatch
from runtime.envs.base import EnvAdapter, storage_high, to_unit_float, unit_float
from runtime.envs.foodcourt import FoodCourtAdapter, FoodCourtBatch, FoodCourtEnv
from runtime.envs.goalgrid import MAIN_REWARD, GoalGridAdapter, GoalGridBatch, GoalGridEnv
from runtime.envs.user import EnvReportError, UserEnvAdapter, UserEnvBatch

ADAPTERS: dict[str, type[EnvAdapter]] = {a.vocab.name: a for a in (GoalGridAdapter, *ATARI_ADAPTERS, FoodCourtAdapter)}
"""One adapter per runnable vocabulary of `kprlang.registry.ENVIRONMENTS`."""

for _adapter in ADAPTERS.values():
    if _adapter.vocab.gym_id not in gymnasium.registry:
        gymnasium.register(id=_adapter.vocab.gym_id, entry_point=_adapter.entry_point)

__all__ = ["ADAPTERS", "MAIN_REWARD", "AtariAdapter", "AtariBatch", "EnvAdapter", "EnvReportError", "FoodCourtAdapter",
           "FoodCourtBatch", "FoodCourtEnv", "GoalGridAdapter", "GoalGridBatch", "GoalGridEnv", "UserEnvAdapter",
           "UserEnvBatch", "storage_high", "to_unit_float", "unit_float"]
