"""What a study produces, as pydantic models: one row per (method, level, attack, eps, target)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Row(BaseModel):
    model_config = ConfigDict(frozen=True)

    method: str
    """A `kprlang.registry.METHODS` key (``kpr_no_state``: KPR without the state node)."""
    level: str | None
    """The knowledge level (rule set) of a KPR row; for mlp_fusion, the rule set whose aux tasks it reads."""
    attack: str
    """``none`` (benign) or the attack's name."""
    eps: float
    target: str | None
    """``main`` (perturbation computed on the main policy, the paper) or ``self`` (adaptive); None benign."""
    episodes: int
    mean_return: float
    stderr: float
    success_rate: float
    normalized_return: float
    """``(R - R_random) / (R_main_benign - R_random)``."""
    flip_rate: float
    """Fraction of decisions the attack changed (0 benign)."""
    seed: int
    budget: str


class Results(BaseModel):
    model_config = ConfigDict(frozen=True)

    program: str
    env: str
    budget: str
    seed: int
    device: str
    episodes: int
    ensemble_size: int
    """Members of the ensemble method (the budget's)."""
    random_return: float
    rows: tuple[Row, ...]
    timings: dict[str, float]
    """Wall seconds per stage of this invocation (cached stages take ~0)."""
    training: dict[str, dict]
    """Per trained policy and fusion model: what it reached in training (return, accuracy, seconds)."""
    machine: dict[str, str]
    """Where the numbers were computed (`runtime.study.plan.describe_machine`): trained weights, and so
    every row, are bit-reproducible on one machine but may differ in the last bits between CPUs whose
    kernels round differently, so compare runs from different machines within their standard errors."""
