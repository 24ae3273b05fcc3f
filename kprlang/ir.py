"""The compiler's output: a checked, lowered program that the runtime consumes.

Everything here is plain data (pydantic models; networkx graphs, built on first use). Nothing here imports torch, and the
runtime only ever reads these objects; it never looks at the syntax tree.

Formula graphs (paper section 3.1) are undirected `networkx.Graph`s whose nodes are consecutive ints
``0..n-1`` with two attributes:

* ``kind``: ``"task"`` (a leaf: the main task or an auxiliary task), ``"op"`` (a logical operator) or
  ``"state"`` (the state-feature node, linked to every other node; always the last node);
* ``name``: the task name for task nodes, the operator (``not``, ``and``, ``or``, ``implies``, ``iff``)
  for operator nodes, ``"state"`` for the state node.

Each operator node is linked to its operands; n-ary ``and``/``or`` chains are flattened into one node.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr

from kprlang import ast, registry
from kprlang.ast import Span
from kprlang.vocab import EnvVocab

if TYPE_CHECKING:
    import networkx as nx

Scalar = Union[bool, int, float, str]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, arbitrary_types_allowed=True)


class Event(_Frozen):
    """An environment event with its (checked) arguments, e.g. ``reach(color=orange)``."""

    name: str
    args: dict[str, Scalar] = Field(default_factory=dict)

    def __str__(self) -> str:
        inner = ", ".join(f"{k}={v}" for k, v in self.args.items())
        return f"{self.name}({inner})"


class RewardTerm(_Frozen):
    """``coef * event`` (the event's value: 1 when a flag event fires, its magnitude for a value
    event) or, with ``event`` None, a constant ``coef`` paid every step."""

    coef: float
    event: Event | None = None


class Reward(_Frozen):
    """A per-step reward ``r_t = sum_i coef_i * event_i(t)`` (constants included as event-less terms)."""

    terms: tuple[RewardTerm, ...]

    @property
    def constant(self) -> float:
        return sum(t.coef for t in self.terms if t.event is None)

    @property
    def event_terms(self) -> tuple[RewardTerm, ...]:
        return tuple(t for t in self.terms if t.event is not None)

    def __str__(self) -> str:
        parts = [f"{t.coef:+g}*{t.event}" if t.event else f"{t.coef:+g}" for t in self.terms]
        return " ".join(parts)


class TrainSource(_Frozen):
    """``train(learner, key=value, ...)``: learn the policy from the task's reward."""

    kind: Literal["train"] = "train"
    learner: str
    options: dict[str, Scalar] = Field(default_factory=dict)


class CheckpointSource(_Frozen):
    """``checkpoint("path")`` or ``checkpoint("path", arch = NAME)``; ``path`` is resolved against the .kpr
    file. The runtime reads the format from the file's content (`runtime.policy.foreign`): our own checkpoint
    (a state dict plus network spec), a Stable-Baselines3 ``.zip`` (DQN or PPO), or a bare state dict
    (``torch.save(model.state_dict())``, CleanRL's) whose architecture ``arch`` names."""

    kind: Literal["checkpoint"] = "checkpoint"
    path: Path
    arch: str | None = None
    """A `kprlang.registry.NETWORK_ARCHS` key, for a bare state dict; None: the file carries its architecture."""


class RuleSource(_Frozen):
    """``rule("module:function")``: a hand-written (possibly non-differentiable) callable."""

    kind: Literal["rule"] = "rule"
    module: str
    function: str


class ModuleSource(_Frozen):
    """``module("module:function")``: a user-built torch ``nn.Module`` that the factory ``function`` returns
    (imported and called at run time only, never by `kprc check`). Unlike a rule it is differentiable:
    attacks take gradients through it."""

    kind: Literal["module"] = "module"
    module: str
    function: str


PolicySource = Annotated[Union[TrainSource, CheckpointSource, RuleSource, ModuleSource], Field(discriminator="kind")]


class Task(_Frozen):
    name: str
    description: str
    reward: Reward | None
    policy: PolicySource
    is_main: bool = False
    span: Span


class Formula(_Frozen):
    """A named formula of a rule set, with its lowered graph (see the module docstring)."""

    name: str
    text: str
    tasks: tuple[str, ...]
    """The distinct task names the formula mentions, in order of first appearance."""
    span: Span
    _expr: ast.Formula | None = PrivateAttr(default=None)
    """Its checked syntax tree (set by the checker): what `graph` lowers."""

    @functools.cached_property
    def graph(self) -> nx.Graph:
        """The formula's graph, lowered on first use (`kprc check` never needs it, nor networkx)."""
        from kprlang.lower import to_graph

        return to_graph(self._expr)


class Sample(_Frozen):
    """How a sampled knowledge level is drawn: ``draws`` distinct subsets of ``formulas`` formulas of the
    rule set ``base`` (that mention ``tasks`` auxiliary tasks in all, when given), seeded by ``seed``."""

    base: str
    formulas: int
    tasks: int | None
    draws: int
    seed: int


class RuleSet(_Frozen):
    name: str
    formulas: tuple[Formula, ...]
    """Its formulas; a sampled level's: those of any of its draws, in the base's order."""
    tasks: tuple[str, ...]
    """The auxiliary tasks (main task excluded) its formulas mention, in declaration order."""
    span: Span
    sample: Sample | None = None
    """How a sampled level was drawn (`kprlang.levels`); None for a rule set written out."""
    draws: tuple[tuple[str, ...], ...] = ()
    """A sampled level's draws: the formula names of each, in the base's order."""
    draw: int | None = None
    """The index of this draw, for a rule set `drawn` from a sampled level."""

    @property
    def ident(self) -> str:
        """Its name, with the draw's index for a draw of a sampled level (``low-2``): artifact names."""
        return self.name if self.draw is None else f"{self.name}-{self.draw}"

    def drawn(self) -> tuple[RuleSet, ...]:
        """What a study evaluates for this level: the rule set itself, or one rule set per draw."""
        if self.sample is None:
            return (self,)
        out = []
        for i, names in enumerate(self.draws):
            chosen = set(names)
            formulas = tuple(f for f in self.formulas if f.name in chosen)
            used = {t for f in formulas for t in f.tasks}
            out.append(self.model_copy(update={"formulas": formulas, "tasks": tuple(t for t in self.tasks if t in used),
                                               "draws": (), "draw": i}))
        return tuple(out)


class EnvSpec(_Frozen):
    name: str
    gym_id: str
    params: dict[str, Scalar]
    n_actions: int
    action_meanings: tuple[str, ...]
    default_learner: str
    span: Span
    source: Literal["builtin", "file", "package"] = "builtin"
    """Where its vocabulary comes from: `kprlang.registry.ENVIRONMENTS`, the file's own `env` declaration,
    or an installed package's `kprlang.environments` entry point."""
    vocab: EnvVocab | None = None
    """The vocabulary of an environment from outside the package (``source`` file or package); None for a
    built-in one, which `kprlang.registry.ENVIRONMENTS` holds."""

    @property
    def vocabulary(self) -> EnvVocab:
        """Its vocabulary, wherever it comes from."""
        return self.vocab or registry.ENVIRONMENTS[self.name]


Budget = Literal[tuple(registry.BUDGETS)]  # type: ignore[valid-type]
Attack = Literal[tuple(registry.ATTACKS)]  # type: ignore[valid-type]
Method = Literal[registry.METHOD_NAMES]  # type: ignore[valid-type]
Target = Literal[tuple(registry.TARGETS)]  # type: ignore[valid-type]


class Experiment(_Frozen):
    """What ``kprc run`` evaluates. Defaults come from the environment's vocabulary entry."""

    eps: float
    eps_sweep: tuple[float, ...]
    attacks: tuple[Attack, ...]
    methods: tuple[Method, ...]
    targets: tuple[Target, ...]
    episodes: int | None
    """None: the budget's default (``paper`` uses the paper's episode count)."""
    budget: Budget
    seed: int
    seeds: tuple[int, ...] = ()
    """The study seeds the file names (each a whole replicate); empty: the budget's count from `seed`."""
    fusion_data: str = "greedy"
    """A `kprlang.registry.FUSION_DATA` key."""
    levels: tuple[str, ...]
    """The rule sets evaluated as knowledge levels, loosest first."""
    protocol: str = "paper"
    """A `kprlang.registry.ATTACK_PROTOCOLS` key: the evaluation attacks' settings."""


class Program(_Frozen):
    path: Path
    env: EnvSpec
    main: Task
    tasks: dict[str, Task]
    """Auxiliary tasks by name, in declaration order."""
    rule_sets: dict[str, RuleSet]
    experiment: Experiment
