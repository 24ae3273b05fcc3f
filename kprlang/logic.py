"""Propositional semantics of formulas as truth tables packed into Python ints.

Over variables ``v_0..v_{k-1}`` a formula's truth table is an int of ``2**k`` bits whose bit ``r`` is
the formula's value on row ``r``, where variable ``i`` is true on the rows whose bit ``i`` is set. The
logic lints (contradiction with the main task, tautology, equivalence, implication) are then a few
bitwise operations; the cost is ``O(2**k)`` bits per formula, so formulas over more than `MAX_VARS`
distinct tasks are not linted.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Sequence

from kprlang.ast import Formula, Var

MAX_VARS = 20


_COLUMN_BYTE = (b"\xaa", b"\xcc", b"\xf0")
"""The byte that repeats in the columns of variables 0, 1 and 2 (runs of 1, 2 and 4 rows: shorter
than a byte)."""


@lru_cache(maxsize=64)
def _column(i: int, k: int) -> int:
    """Bits of the rows on which variable ``i`` of ``k`` is true: runs of ``2**i`` false rows then
    ``2**i`` true ones, made as one ``bytes`` repetition (little-endian: row 0 is the lowest bit), so
    the cost is a copy of ``2**k / 8`` bytes (shifting a block into place once per period was
    quadratic: 1.9 s for one column of 20 variables)."""
    period = _COLUMN_BYTE[i] if i < 3 else bytes(1 << (i - 3)) + b"\xff" * (1 << (i - 3))
    repeats = max(1, (1 << k) // (8 * len(period)))
    return int.from_bytes(period * repeats, "little") & full(k)


def full(k: int) -> int:
    return (1 << (1 << k)) - 1


def table(expr: Formula, variables: tuple[str, ...]) -> int:
    """The truth table of ``expr`` over ``variables`` (which hold all its tasks). Iterative: a formula
    may nest as deep as its file is long. The cost is about ``size(expr) * 2**len(variables)`` bit
    operations (the checker keeps it within a budget)."""
    index = {v: i for i, v in enumerate(variables)}
    k = len(variables)
    everything = full(k)
    if isinstance(expr, Var):
        return _column(index[expr.name], k)
    stack: list[list] = [[expr, 0, None]]  # [op, operands done, value so far]
    while True:
        frame = stack[-1]
        e, i, acc = frame
        if i < len(e.args):
            arg = e.args[i]
            if not isinstance(arg, Var):
                stack.append([arg, 0, None])
                continue
            v = _column(index[arg.name], k)
        else:
            stack.pop()
            v = acc
            if not stack:
                return v
            frame = stack[-1]
            e, i, acc = frame
        frame[1] = i + 1
        frame[2] = _fold(e.op, i, acc, v, everything)


def _fold(op: str, i: int, acc: int | None, v: int, everything: int) -> int:
    """The value of an ``op`` node so far, after its operand ``i`` turned out ``v``."""
    if op == "not":
        return everything & ~v
    if op == "and":
        return v if i == 0 else acc & v
    if op == "or":
        return v if i == 0 else acc | v
    if i == 0:
        return v  # the left side of -> or <->, kept until the right one
    if op == "implies":
        return everything & (~acc | v)
    return everything & ~(acc ^ v)  # iff


def column(i: int, k: int) -> int:
    """The rows on which variable ``i`` of ``k`` is true (``_column``, masked to the ``2**k`` rows)."""
    return _column(i, k)


def restrict(t: int, variables: tuple[str, ...], name: str, value: bool) -> int:
    """The rows of ``t`` on which ``name`` has ``value`` (as a mask over the same rows)."""
    col = _column(variables.index(name), len(variables))
    return t & (col if value else full(len(variables)) & ~col)


def minimal_conflict(tables: Sequence[int], mask: int) -> list[int] | None:
    """The indices (ascending) of a minimal set of ``tables`` whose conjunction within ``mask`` is empty:
    leave any one out and the rest hold together somewhere in ``mask``; None where all of them do.

    Each round ANDs ``mask``, the tables kept so far and the candidates in order until the conjunction
    empties: the candidate that emptied it is needed (the ones before it hold with the kept ones), so it
    is kept and only the candidates before it stay candidates. The kept tables and the candidates never
    hold together; the rounds end when the kept ones alone do not. Cost: ``n`` ANDs of ``2**k`` bits
    a round, one round per table kept (n tables over k variables)."""
    t = mask
    for x in tables:
        t &= x
    if t:
        return None
    kept: list[int] = []
    base, candidates = mask, list(range(len(tables)))
    while base:
        t = base
        for pos, i in enumerate(candidates):
            t &= tables[i]
            if not t:
                kept.append(i)
                base &= tables[i]
                candidates = candidates[:pos]
                break
    return sorted(kept)


def implies(a: int, b: int) -> bool:
    """Whether table ``a`` entails table ``b`` (both over the same variables): no row of ``a`` is
    outside ``b`` (``a`` holds no bit past its rows, so nothing needs masking)."""
    return a & ~b == 0
