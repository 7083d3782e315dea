"""The paper's task templates (section 5-A): Sequence, Cover, Branch, Loop and Signal.

Each returns a :class:`~dscrl.stl.formula.Formula` over region predicates given by name (or as
formulas / named predicates); pass ``avoid`` (a name, formula or named predicate) to append the
obstacle constraint ``& G[0,T] avoid`` (eq. 8). Each docstring shows the formula in the text
syntax, and ``parse`` of that text gives the same tree (checked by the doctests and the tests).
"""

from __future__ import annotations

import operator
from collections.abc import Sequence

from dscrl.stl.formula import And, Formula, Or, Until, _as_formula, check_interval, F, G
from dscrl.stl.predicates import Predicate

__all__ = ["sequence", "cover", "branch", "loop", "signal"]


def _horizon(T) -> int:
    if isinstance(T, bool):
        raise ValueError(f"horizon T must be a positive integer number of path steps, got {T!r}")
    try:
        T = operator.index(T)
    except TypeError:
        raise ValueError(f"horizon T must be a positive integer number of path steps, got {T!r}") from None
    if T < 1:
        raise ValueError(f"horizon T must be a positive integer number of path steps, got {T!r}")
    return T


def _regions(regions, what="regions") -> list[Formula]:
    if isinstance(regions, (str, Formula, Predicate)) or not isinstance(regions, Sequence):
        raise ValueError(f"{what} must be a list of region names or formulas, got {regions!r}")
    if not regions:
        raise ValueError(f"{what} must name at least one region, got an empty list")
    return [_as_formula(r) for r in regions]


def _all(parts):
    return parts[0] if len(parts) == 1 else And(*parts)


def _with_avoid(formula: Formula, avoid, T: int) -> Formula:
    if avoid is None:
        return formula
    if isinstance(avoid, Predicate) and not avoid.name:
        from dscrl.stl.formula import Atom

        avoid = Atom("avoid", avoid)
    parts = formula.children if type(formula) is And else (formula,)
    return And(*parts, G(_as_formula(avoid), 0, T))


def sequence(regions, T: int, avoid=None) -> Formula:
    """Sequence: ``AND_i F[t_i, t_{i+1}] phi_i`` with ``t_i = i T // N`` -- visit the N regions in
    order, the i-th within the i-th slice of the horizon.

    Example:
        >>> from dscrl.stl import parse
        >>> phi = sequence(["A", "B", "C"], 60, avoid="avoid")
        >>> str(phi)
        'F[0,20] A & F[20,40] B & F[40,60] C & G[0,60] avoid'
        >>> parse("F[0,20] A & F[20,40] B & F[40,60] C & G[0,60] avoid") == phi
        True
    """
    T, parts = _horizon(T), _regions(regions)
    bounds = [i * T // len(parts) for i in range(len(parts) + 1)]
    return _with_avoid(_all([F(p, bounds[i], bounds[i + 1]) for i, p in enumerate(parts)]), avoid, T)


def cover(regions, T: int, avoid=None) -> Formula:
    """Cover: ``AND_i F[0,T] phi_i`` -- visit every region, in any order.

    Example:
        >>> from dscrl.stl import parse
        >>> str(cover(["A", "B", "C"], 60, avoid="avoid"))
        'F[0,60] A & F[0,60] B & F[0,60] C & G[0,60] avoid'
        >>> parse("F[0,60] A & F[0,60] B & F[0,60] C & G[0,60] avoid") == cover(["A", "B", "C"], 60, "avoid")
        True
    """
    T, parts = _horizon(T), _regions(regions)
    return _with_avoid(_all([F(p, 0, T) for p in parts]), avoid, T)


def branch(pairs, T: int, avoid=None) -> Formula:
    """Branch: ``OR_i (F[0,T] phi_i & F[0,T] phi_{N/2+i})`` -- visit both regions of one branch.

    ``pairs`` is a list of ``(first, second)`` branches, or a flat list of N regions paired as
    in the paper (region i with region N/2 + i).

    Example:
        >>> from dscrl.stl import parse
        >>> phi = branch([("A", "C"), ("B", "D")], 60, avoid="avoid")
        >>> str(phi)
        '(F[0,60] A & F[0,60] C | F[0,60] B & F[0,60] D) & G[0,60] avoid'
        >>> parse("(F[0,60] A & F[0,60] C | F[0,60] B & F[0,60] D) & G[0,60] avoid") == phi
        True
    """
    T = _horizon(T)
    if isinstance(pairs, Sequence) and pairs and all(isinstance(p, (str, Formula, Predicate)) for p in pairs):
        if len(pairs) % 2:
            raise ValueError(f"a flat list of branch regions needs an even length, got {len(pairs)}: {pairs!r}")
        half = len(pairs) // 2
        pairs = [(pairs[i], pairs[half + i]) for i in range(half)]
    if not isinstance(pairs, Sequence) or not pairs:
        raise ValueError(f"pairs must be a non-empty list of (region, region) branches, got {pairs!r}")
    branches = []
    for pair in pairs:
        parts = _regions(pair, "each branch")
        branches.append(_all([F(p, 0, T) for p in parts]))
    body = branches[0] if len(branches) == 1 else Or(*branches)
    return _with_avoid(body, avoid, T)


def _loop_body(parts, T, M):
    if isinstance(M, bool) or not isinstance(M, int) or M < 1:
        raise ValueError(f"M (number of loops) must be a positive integer, got {M!r}")
    period = T // M
    check_interval(0, T - period)
    return G(_all([F(p, 0, period) for p in parts]), 0, T - period)


def loop(regions, T: int, M: int = 2, avoid=None) -> Formula:
    """Loop: ``G[0, T - T//M](AND_i F[0, T//M] phi_i)`` -- every window of ``T//M`` steps visits
    every region, so the path cycles through them about M times.

    Example:
        >>> from dscrl.stl import parse
        >>> phi = loop(["A", "B", "C"], 60, M=2, avoid="avoid")
        >>> str(phi)
        'G[0,30](F[0,30] A & F[0,30] B & F[0,30] C) & G[0,60] avoid'
        >>> parse("G[0,30](F[0,30] A & F[0,30] B & F[0,30] C) & G[0,60] avoid") == phi
        True
    """
    T, parts = _horizon(T), _regions(regions)
    return _with_avoid(_loop_body(parts, T, M), avoid, T)


def signal(regions, exit, final, T: int, M: int = 2, avoid=None) -> Formula:
    """Signal: ``G[0, T - T//M](AND_i F[0, T//M] phi_i) U[0,1] psi_1 & F[0,T] psi_2`` -- loop among
    the regions until the exit condition ``psi_1`` (``exit``, e.g. "visited the lower region
    twice") holds, and visit the ``final`` region ``psi_2`` within the horizon.

    Example:
        >>> from dscrl.stl import parse
        >>> phi = signal(["A", "B", "C"], "twice_C", "Y", 60, M=2)
        >>> str(phi)
        'G[0,30](F[0,30] A & F[0,30] B & F[0,30] C) U[0,1] twice_C & F[0,60] Y'
        >>> parse("G[0,30](F[0,30] A & F[0,30] B & F[0,30] C) U[0,1] twice_C & F[0,60] Y") == phi
        True
    """
    T, parts = _horizon(T), _regions(regions)
    body = And(Until(_loop_body(parts, T, M), _as_formula(exit), 0, 1), F(_as_formula(final), 0, T))
    return _with_avoid(body, avoid, T)
