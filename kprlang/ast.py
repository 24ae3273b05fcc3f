"""The syntax tree of a .kpr file, every node with its source span.

`kprlang.parser` builds these in one place (`parser._ToAst`); the checker reads them; nothing else
does. They are frozen slotted dataclasses rather than pydantic models (DESIGN.md said pydantic): a
20k-formula file makes ~250k nodes, and pydantic's `model_construct` alone cost more than the parse
(1.8 s of 7.7 s profiled at 10k formulas). The compiler's output, `kprlang.ir`, is pydantic.
"""

from __future__ import annotations

from dataclasses import MISSING, dataclass, fields
from typing import Union


def _node(cls):
    """A frozen slotted dataclass whose ``__init__`` stores the fields through their slots directly.

    A frozen dataclass's own ``__init__`` goes through ``object.__setattr__`` for every field, about
    1 us for a Span against 0.35 us here, and the parser makes some 25 nodes per task. Everything
    else (frozen, eq, hash, repr, ``replace``, the signature) is the dataclass's; it is asked for no
    ``__init__`` of its own (``init=False``), which would be compiled only to be replaced (10% of this
    module's import)."""
    cls = dataclass(frozen=True, slots=True, init=False)(cls)
    names = [f.name for f in fields(cls)]
    env: dict = {f"_set_{n}": getattr(cls, n).__set__ for n in names}  # the slots' member descriptors
    params = []
    for f in fields(cls):
        if f.default is not MISSING:
            env[f"_default_{f.name}"] = f.default
            params.append(f"{f.name}=_default_{f.name}")
        else:
            params.append(f.name)
    body = "".join(f"    _set_{n}(self, {n})\n" for n in names) or "    pass\n"
    exec(f"def __init__(self, {', '.join(params)}):\n{body}", env)  # noqa: S102 - our own field names
    env["__init__"].__qualname__ = f"{cls.__qualname__}.__init__"
    cls.__init__ = env["__init__"]
    return cls


@_node
class Span:
    """A source range, 1-based, ``end_col`` exclusive."""

    file: str
    line: int
    col: int
    end_line: int
    end_col: int


@_node
class Node:
    span: Span


@_node
class Name(Node):
    value: str


@_node
class Value(Node):
    """A literal: a bare name (``orange``, ``dqn``), a number or a quoted string (unquoted here)."""

    kind: str  # "name" | "number" | "string"
    value: Union[str, int, float]


@_node
class ListValue(Node):
    items: tuple[Value, ...]


@_node
class Setting(Node):
    key: Name
    value: Union[Value, ListValue]


@_node
class Arg(Node):
    """A call argument, ``name=value`` or positional (``name`` None)."""

    name: Union[Name, None]
    value: Value


@_node
class Call(Node):
    """``func(arg, key=value, ...)``: an event in a reward or a policy source."""

    func: Name
    args: tuple[Arg, ...]


@_node
class RewardTerm(Node):
    """``coef * event`` or a constant (``event`` None); ``coef`` carries the sign of the term."""

    coef: float
    event: Union[Call, None]


@_node
class Reward(Node):
    terms: tuple[RewardTerm, ...]


@_node
class Field(Node):
    """A task field, ``reward = ...`` or ``policy = ...`` (kept as a list so duplicates can be reported)."""

    key: Name
    value: Union[Reward, Call]


@_node
class TaskDecl(Node):
    is_main: bool
    name: Name
    description: str
    fields: tuple[Field, ...]


@_node
class EventParam(Node):
    """An argument of a declared event: ``zone = [center, left]`` (``values``) or ``n: int`` (``type``)."""

    name: Name
    type: Union[Name, None]
    values: Union[ListValue, None]


@_node
class EventDecl(Node):
    """``event NAME(params): kind "doc"`` in an `env` block: an event the environment reports."""

    name: Name
    params: tuple[EventParam, ...]
    kind: Union[Name, None]
    doc: Union[str, None]


@_node
class EnvDecl(Node):
    name: Name
    gym_id: Union[Value, None]
    settings: tuple[Setting, ...]
    events: tuple[EventDecl, ...] = ()
    """The `event` lines of an environment the file declares itself (empty for a known one)."""


@_node
class Var(Node):
    name: str


@_node
class Op(Node):
    """A logical operator: ``not`` (1 operand), ``and``/``or`` (n-ary, flattened), ``implies``/``iff`` (2)."""

    op: str
    args: tuple["Formula", ...]


Formula = Union[Var, Op]


@_node
class FormulaDecl(Node):
    name: Name
    expr: Formula


@_node
class RulesDecl(Node):
    name: Name
    formulas: tuple[FormulaDecl, ...]


@_node
class SubsetDecl(Node):
    """``rules low = high[r1, r9]``."""

    name: Name
    base: Name
    members: tuple[Name, ...]


@_node
class SampleDecl(Node):
    """``rules low = sample(high, formulas = 2, tasks = 4, draws = 5, seed = 0)``: ``draws`` random subsets."""

    name: Name
    call: Call


@_node
class ExperimentDecl(Node):
    settings: tuple[Setting, ...]


Decl = Union[EnvDecl, TaskDecl, RulesDecl, SubsetDecl, SampleDecl, ExperimentDecl]


@_node
class Comment(Node):
    """A ``# ...`` comment as the lexer saw it (never one inside a string); the span covers it all."""

    text: str
    """From the ``#`` to the end of the line."""
    own_line: bool
    """Nothing but blanks before it on its line."""


@_node
class File:
    path: str
    decls: tuple[Decl, ...]
    comments: tuple[Comment, ...] = ()
    """Every comment, in source order (for ``# noqa`` and ``# kprc: allow``)."""

