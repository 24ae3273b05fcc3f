"""Propositional semantics of formulas as truth tables packed into Python ints.

Over variables ``v_0..v_{k-1}`` a formula's truth table is an int of ``2**k`` bits whose bit ``r`` is
the formula's value on row ``r``, where variable ``i`` is true on the rows whose bit ``i`` is set. The
logic lints (contradiction with the main task, tautology, equivalence, implication) are then a few
bitwise operations; the cost is ``O(2**k)`` bits per formula, so formulas over more than `MAX_VARS`
distinct tasks are not linted.
"""

from __future__ import annotations

from functools import lru_cache

from kprlang.ast import Formula, Var

MAX_VARS = 20


@lru_cache(maxsize=64)
def _column(i: int, k: int) -> int:
    """Bits of the rows on which variable ``i`` of ``k`` is true."""
    block = ((1 << (1 << i)) - 1) << (1 << i)  # 2^i zeros then 2^i ones
    period = 1 << (i + 1)
    col = 0
    for start in range(0, 1 << k, period):
        col |= block << start
    return col


def full(k: int) -> int:
    return (1 << (1 << k)) - 1


def table(expr: Formula, variables: tuple[str, ...]) -> int:
    index = {v: i for i, v in enumerate(variables)}
    return _ev(expr, index, len(variables), full(len(variables)))


def _ev(e: Formula, index: dict[str, int], k: int, everything: int) -> int:
    # a module function, not a closure calling itself: that would be a reference cycle per call
    if isinstance(e, Var):
        return _column(index[e.name], k)
    vals = [_ev(a, index, k, everything) for a in e.args]
    if e.op == "not":
        return everything & ~vals[0]
    if e.op == "and":
        out = everything
        for v in vals:
            out &= v
        return out
    if e.op == "or":
        out = 0
        for v in vals:
            out |= v
        return out
    if e.op == "implies":
        return everything & (~vals[0] | vals[1])
    return everything & ~(vals[0] ^ vals[1])  # iff


def restrict(t: int, variables: tuple[str, ...], name: str, value: bool) -> int:
    """The rows of ``t`` on which ``name`` has ``value`` (as a mask over the same rows)."""
    col = _column(variables.index(name), len(variables))
    return t & (col if value else full(len(variables)) & ~col)


def implies(a: int, b: int, k: int) -> bool:
    """Whether table ``a`` entails table ``b`` (both over the same ``k`` variables)."""
    return a & ~b & full(k) == 0
