"""What a study produces, as pydantic models: one row per (method, level, attack, eps, target)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, NamedTuple

from pydantic import BaseModel, BeforeValidator, ConfigDict, WithJsonSchema

from kprlang.formulas import LevelFigures

MaybeNan = Annotated[float, BeforeValidator(lambda v: math.nan if v is None else v),
                     WithJsonSchema({"anyOf": [{"type": "number"}, {"type": "null"}]})]
"""A float that JSON writes as null when it is NaN (an undefined normalised return) and reads back as NaN."""

SCHEMA_VERSION = 1
"""`Results.schema_version`: raised when a field changes meaning or is removed (an added field with a default
keeps it). ``runtime/results.schema.json`` is the JSON Schema of this version (`results_schema`)."""
SCHEMA_PATH = Path(__file__).with_name("results.schema.json")


WORST = "worst"
"""The attack of a worst-case row (`runtime.study.evaluation.worst_case_rows`): per episode, the lowest
return over the attacks the study ran."""


class Cell(NamedTuple):
    """What a row or summary is the result of: one method (at one knowledge level) under one condition."""

    method: str
    level: str | None
    attack: str
    eps: float
    target: str | None


class Row(BaseModel):
    model_config = ConfigDict(frozen=True)

    method: str
    """A `kprlang.registry.METHODS` key (``kpr_no_state``: KPR without the state node)."""
    level: str | None
    """The knowledge level (rule set) of a KPR row; for mlp_fusion, the rule set whose aux tasks it reads."""
    draw: int | None = None
    """Which draw of a sampled level (`rules NAME = sample(...)`); None for a rule set written out."""
    attack: str
    """``none`` (benign), the attack's name, or `WORST`: per episode the lowest return over the attacks
    run (success only where every attack was survived; the highest flip and failure rates)."""
    eps: float
    target: str | None
    """``main`` (perturbation computed on the main policy, the paper) or ``self`` (adaptive); None benign."""
    episodes: int
    mean_return: float
    stderr: float
    success_rate: float | None
    """None where the env's episodes have no success (Atari)."""
    normalized_return: MaybeNan
    """``(R - R_random) / (R_main_benign - R_random)``; NaN where the main policy is not above random."""
    flip_rate: float
    """Fraction of decisions the attack changed (0 benign)."""
    failure_rates: dict[str, float] = {}
    """Per failure mode of the env (`runtime.envs.EnvAdapter.failure_modes`): the fraction of episodes
    in which it happened (the food court's wrong-table deliveries); empty where the env names none."""
    returns: tuple[float, ...] = ()
    """The main task's return of each episode, in the episodes' seed order (every cell of a seed plays the
    same seeded episodes; a worst-case row's are the per-episode minima); empty in a results.json written
    before they were kept."""
    top_action: str | None = None
    """The action the method took most often in the cell's decisions (`kprlang.ir.Env.action_meanings`);
    None in a worst-case row and in a cell evaluated before it was recorded."""
    top_action_share: float | None = None
    """The share of the cell's decisions that took `top_action`: near 1 benign, the method hardly reads its
    input (`runtime.report.headline.ONE_ACTION`)."""
    seed: int
    """The study seed (replicate) the row belongs to."""
    budget: str

    @property
    def cell(self) -> Cell:
        return Cell(self.method, self.level, self.attack, self.eps, self.target)


class Summary(BaseModel):
    """One (method, level, attack, eps, target) over the study's seeds and a sampled level's draws
    (`runtime.report.stats.summarise`)."""

    model_config = ConfigDict(frozen=True)

    method: str
    level: str | None
    attack: str
    eps: float
    target: str | None
    seeds: int
    draws: int
    score: str
    """``normalized_return``, or ``mean_return`` where normalisation is undefined for some seed."""
    mean: float
    """The mean over seeds of each seed's mean over draws."""
    ci_low: float
    ci_high: float
    """95% percentile bootstrap interval of ``mean`` over seeds (equal to ``mean`` for one seed)."""
    draw_means: tuple[float, ...] = ()
    """A sampled level's per-draw score, averaged over seeds: the spread due to which formulas were drawn."""
    mean_return: float
    success_rate: float | None

    @property
    def cell(self) -> Cell:
        return Cell(self.method, self.level, self.attack, self.eps, self.target)


class Aggregate(BaseModel):
    """One method's interquartile mean over every attack at the study's eps for one target, with a
    stratified bootstrap 95% interval (strata: the attacks; resampled: seeds), as in rliable."""

    model_config = ConfigDict(frozen=True)

    method: str
    level: str | None
    target: str
    score: str
    iqm: float
    ci_low: float
    ci_high: float


class RunSource(BaseModel):
    """What a run was made from beyond `Results`' budget name, seeds and device: enough for
    `runtime.api.load_policy` to rebuild the study's methods from the run directory's artifacts."""

    model_config = ConfigDict(frozen=True)

    program: str
    """The .kpr file, as an absolute path (as `Results.program`)."""
    sha256: str | None
    """The file's bytes' SHA-256 when the run started (None where the program has no file): says, when an
    artifact's key misses, that the file has changed since."""
    budget_key: str
    """`runtime.exec.store.stable_hash` of the `Budget` the run used: says whether the preset named ``budget``
    is still the one it ran with (a run may also be given a `Budget` object of its own)."""
    commit: str | None = None
    """The commit of the kprlang checkout that ran it (`runtime.study.plan.code_commit`; ``-dirty`` where
    tracked files differed from it); None from an installed wheel or in a file written before it was recorded."""


class Results(BaseModel):
    """A study's results.json (`SCHEMA_VERSION`; its JSON Schema: ``runtime/results.schema.json``)."""

    model_config = ConfigDict(frozen=True)

    schema_version: int = SCHEMA_VERSION
    """The layout this file follows; a results.json written before versions were recorded reads as 1."""
    program: str
    """The .kpr file the study ran, as an absolute path."""
    env: str
    budget: str
    seed: int
    """The first study seed."""
    seeds: tuple[int, ...]
    """Every study seed (replicate); `rows` hold each seed's rows."""
    device: str
    episodes: int
    fusion_data: str = "greedy"
    """How the fusion models' training states were collected (`kprlang.registry.FUSION_DATA`)."""
    ensemble_size: int
    """Members of the ensemble method (the budget's)."""
    random_return: float
    """The random policy's mean return, averaged over seeds."""
    rows: tuple[Row, ...]
    """One per (method, level, draw, attack, eps, target, seed)."""
    summary: tuple[Summary, ...]
    aggregates: tuple[Aggregate, ...]
    timings: dict[str, float]
    """Wall seconds per stage of this invocation (cached stages take ~0)."""
    recycled: dict[str, dict[str, str]] = {}
    """Per task whose policy the file recycles (not ``train``): where it comes from (`describe_origin`):
    a checkpoint's absolute path and SHA-256, a rule's or module's reference."""
    built: dict[str, int] = {}
    """Artifacts this invocation made, per kind (``policies``, ``fusion``, ``eval``); empty where every
    one was reused from the run directory."""
    training: dict[str, dict]
    """Per trained policy and fusion model: what it reached in training (return, accuracy, seconds)."""
    main_policy: tuple[str, ...] = ()
    """Where the budget selects the main policy among the main task's seeds (``select_main``): which
    one, and why, per study seed."""
    source: RunSource | None = None
    """What the run was made from (None in a results.json written before it was recorded)."""
    formulas: tuple[LevelFigures, ...] = ()
    """What each formula of each fitted KPR network did on held-out states (`kprlang.formulas`; none in a
    results.json written before they were measured)."""
    attack_protocol: dict = {}
    """How the evaluation attacked (`runtime.attacks.AttackSettings.record`): the protocol's name and
    version, and per attack its settings, random start and the loss it maximises; empty in a file written
    before it was recorded."""
    packages: dict[str, str] = {}
    """The installed version of kprlang and of each distribution it requires (`runtime.study.plan.installed_versions`);
    empty in a file written before they were recorded."""
    machine: dict[str, str]
    """Where the numbers were computed (`runtime.study.plan.describe_machine`): trained weights, and so
    every row, are bit-reproducible on one machine but may differ in the last bits between CPUs whose
    kernels round differently, so compare runs from different machines within their standard errors."""


def describe_origin(origin: dict[str, str] | None) -> str:
    """A recycled policy's origin in words (run.log, report.md)."""
    if origin is None:
        return "trained by this study"
    if origin["source"] == "checkpoint":
        return f"checkpoint {origin['path']} (sha256 {origin['sha256'][:16]})"
    return f"{origin['source']} {origin['ref']}"


def results_schema() -> dict:
    """The JSON Schema of results.json as runs write it (`Results`, serialisation mode), the text shipped
    as `SCHEMA_PATH` (a test holds the two in step: regenerate with ``python -m runtime.results``)."""
    schema = Results.model_json_schema(mode="serialization")
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema}


if __name__ == "__main__":
    import json

    from kprlang.files import write_text_atomic

    write_text_atomic(SCHEMA_PATH, json.dumps(results_schema(), indent=2, sort_keys=True) + "\n")
    print(f"wrote {SCHEMA_PATH}")
