"""The syntax tree of a .kpr file: frozen pydantic models, every node with its source span.

`kprlang.parser` builds these from the Lark parse tree in one place (`parser._ToAst`); the checker
reads them; nothing else does.
"""

from __future__ import annotations

from typing import Union

from pydantic import BaseModel, ConfigDict


class Span(BaseModel):
    """A source range, 1-based, ``end_col`` exclusive."""

    model_config = ConfigDict(frozen=True)

    file: str
    line: int
    col: int
    end_line: int
    end_col: int


class Node(BaseModel):
    model_config = ConfigDict(frozen=True)

    span: Span


class Name(Node):
    value: str


class Value(Node):
    """A literal: a bare name (``orange``, ``dqn``), a number or a quoted string (unquoted here)."""

    kind: str  # "name" | "number" | "string"
    value: Union[str, int, float]


class ListValue(Node):
    items: tuple[Value, ...]


class Setting(Node):
    key: Name
    value: Union[Value, ListValue]


class Arg(Node):
    """A call argument, ``name=value`` or positional (``name`` None)."""

    name: Union[Name, None]
    value: Value


class Call(Node):
    """``func(arg, key=value, ...)``: an event in a reward or a policy source."""

    func: Name
    args: tuple[Arg, ...]


class RewardTerm(Node):
    """``coef * event`` or a constant (``event`` None); ``coef`` carries the sign of the term."""

    coef: float
    event: Union[Call, None]


class Reward(Node):
    terms: tuple[RewardTerm, ...]


class Field(Node):
    """A task field, ``reward = ...`` or ``policy = ...`` (kept as a list so duplicates can be reported)."""

    key: Name
    value: Union[Reward, Call]


class TaskDecl(Node):
    is_main: bool
    name: Name
    description: str
    fields: tuple[Field, ...]


class EnvDecl(Node):
    name: Name
    gym_id: Union[Value, None]
    settings: tuple[Setting, ...]


class Var(Node):
    name: str


class Op(Node):
    """A logical operator: ``not`` (1 operand), ``and``/``or`` (n-ary, flattened), ``implies``/``iff`` (2)."""

    op: str
    args: tuple["Formula", ...]


Formula = Union[Var, Op]


class FormulaDecl(Node):
    name: Name
    expr: Formula


class RulesDecl(Node):
    name: Name
    formulas: tuple[FormulaDecl, ...]


class SubsetDecl(Node):
    """``rules low = high[r1, r9]``."""

    name: Name
    base: Name
    members: tuple[Name, ...]


class ExperimentDecl(Node):
    settings: tuple[Setting, ...]


Decl = Union[EnvDecl, TaskDecl, RulesDecl, SubsetDecl, ExperimentDecl]


class File(BaseModel):
    model_config = ConfigDict(frozen=True)

    path: str
    decls: tuple[Decl, ...]


Op.model_rebuild()
