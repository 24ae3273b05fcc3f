"""The environments the runtime trains and evaluates on, by vocabulary name (`ADAPTERS`); importing
this registers their gymnasium ids."""

import gymnasium

from runtime.envs.base import EnvAdapter, to_unit_float
from runtime.envs.goalgrid import MAIN_REWARD, GoalGridAdapter, GoalGridBatch, GoalGridEnv

ADAPTERS: dict[str, type[EnvAdapter]] = {a.vocab.name: a for a in (GoalGridAdapter,)}
"""One adapter per runnable vocabulary of `kprlang.registry.ENVIRONMENTS`."""

for _adapter in ADAPTERS.values():
    if _adapter.vocab.gym_id not in gymnasium.registry:
        gymnasium.register(id=_adapter.vocab.gym_id, entry_point=_adapter.entry_point)

__all__ = ["ADAPTERS", "MAIN_REWARD", "EnvAdapter", "GoalGridAdapter", "GoalGridBatch", "GoalGridEnv", "to_unit_float"]
