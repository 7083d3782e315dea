"""The STL formula tree (eq. 1), its Python DSL, its text printer and its robustness (eqs. 2-3).

Grammar (paper eq. 1)::

    phi := true | false | A | ~phi | phi & psi | phi | psi | phi -> psi
         | X phi | F[a,b] phi | G[a,b] phi | phi U[a,b] psi

One small immutable class per operator. Two front ends build the same tree: the DSL here
(``F(A, 0, 10) & G("avoid")``, operators ``&``, ``|``, ``~``, ``>>`` for implies, methods
``.eventually(a, b)``, ``.always(a, b)``, ``.until(other, a, b)``, ``.next()``) and the text
syntax of :func:`dscrl.stl.parse`; ``str(phi)`` prints the text syntax and
``parse(str(phi)) == phi``. Equality and hashing are structural over the syntax (operators,
intervals, predicate *names*); which predicate object a name is bound to is not part of it.

Robustness (:meth:`Formula.trace`, :meth:`Formula.robustness`) compiles the tree once to negation
normal form with constants folded away, then evaluates it with a
:class:`~dscrl.stl.semantics.Semantics` (exact, logsumexp or sound) on a whole batch of paths
``[B, T+1, d]`` at once. Time is integer path steps; intervals are inclusive; a window that runs
past the end of the path is cut at the end (see :mod:`dscrl.stl.semantics` and ``docs/stl.md``).
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping

import torch

from dscrl.stl.predicates import Predicate
from dscrl.stl.semantics import Semantics, resolve_semantics

__all__ = [
    "Formula", "Atom", "Constant", "TRUE", "FALSE", "Not", "And", "Or", "Implies", "Next",
    "Eventually", "Always", "Until", "F", "G", "X", "U", "UnboundPredicateError", "check_interval",
    "MAX_DEPTH", "FormulaTooDeepError",
]

# Deepest operator nesting a formula may have (an atom or constant has depth 0, an operator one
# more than its deepest operand). Printing, pickling, equality, evaluation and the parser walk
# the tree recursively, a few Python frames per level; 100 levels keep them well inside Python's
# default recursion limit (1000) wherever they are called from. n-ary And / Or are one level
# whatever their number of operands, so a flat conjunction of 10,000 atoms is depth 1.
MAX_DEPTH = 100

# Printing precedence, loosest first.
_PREC_IMPLIES, _PREC_OR, _PREC_AND, _PREC_UNTIL, _PREC_UNARY, _PREC_ATOM = 1, 2, 3, 4, 5, 6


class FormulaTooDeepError(ValueError):
    """A formula would nest operators deeper than :data:`MAX_DEPTH` (refused at construction)."""


class UnboundPredicateError(KeyError):
    """A formula names a predicate that is bound neither in the tree nor in ``predicates=``."""

    def __str__(self):
        return str(self.args[0]) if self.args else ""


def check_interval(a, b) -> tuple[int, int | None]:
    """Validate an interval of integer path steps ``[a, b]``; ``b=None`` (or ``inf``) = unbounded.

    Raises ``ValueError`` naming the bad bound and what was expected.
    """

    def step(value, which):
        if isinstance(value, bool):
            raise ValueError(f"interval bound {which}={value!r} must be an integer number of path steps")
        if isinstance(value, float) and value.is_integer():
            return int(value)
        try:
            return operator.index(value)
        except TypeError:
            raise ValueError(
                f"interval bound {which}={value!r} must be an integer number of path steps "
                "(STL time here is path steps, not seconds)"
            ) from None

    a = step(a, "a")
    if a < 0:
        raise ValueError(f"interval [{a}, {b}] has a negative lower bound: bounds are path steps >= 0")
    if b is None or (isinstance(b, float) and b == math.inf):
        return a, None
    b = step(b, "b")
    if b < a:
        raise ValueError(f"interval [{a}, {b}] is empty: the lower bound must not exceed the upper bound")
    return a, b


def _interval_text(a: int, b: int | None) -> str:
    if a == 0 and b is None:
        return ""
    return f"[{a},{'inf' if b is None else b}]"


def _as_formula(value) -> Formula:
    if isinstance(value, Formula):
        return value
    if isinstance(value, str):
        return Atom(value)
    if isinstance(value, bool):
        return TRUE if value else FALSE
    if isinstance(value, Predicate):
        if not value.name:
            raise ValueError(
                f"{value!r} has no name: wrap it as Atom('A', predicate) so the formula can print it"
            )
        return Atom(value.name, value)
    raise TypeError(f"expected an STL formula, a predicate name or a named Predicate, got {value!r}")


class Formula:
    """Base of the STL formula tree. Immutable; equality and hash are structural."""

    __slots__ = ("_hash", "_nnf_cache", "_depth", "_names_cache")
    children: tuple = ()

    @property
    def depth(self) -> int:
        """Operator nesting depth: 0 for an atom or a constant, else 1 + the deepest operand's."""
        return getattr(self, "_depth", 0)

    # ----- structure
    def _fields(self) -> tuple:
        return ()

    def _key(self) -> tuple:
        return (type(self).__name__, self._fields(), tuple(c._key() for c in self.children))

    def __eq__(self, other):
        if not isinstance(other, Formula):
            return NotImplemented
        return self is other or self._key() == other._key()

    def __hash__(self):
        try:
            return self._hash
        except AttributeError:
            value = hash(self._key())
            object.__setattr__(self, "_hash", value)
            return value

    def __setattr__(self, name, value):
        raise AttributeError(f"{type(self).__name__} is immutable")

    def _set(self, **fields):
        children = fields.get("children")
        if children is not None:
            depth = 1 + max(c.depth for c in children)
            if depth > MAX_DEPTH:
                raise FormulaTooDeepError(
                    f"formula nested too deeply: {type(self).__name__} would make operator depth {depth}, "
                    f"more than the limit MAX_DEPTH = {MAX_DEPTH} (use n-ary And/Or, which count as "
                    "one level, or split the spec)"
                )
            object.__setattr__(self, "_depth", depth)
        for name, value in fields.items():
            object.__setattr__(self, name, value)

    def _args(self) -> tuple:
        return self.children

    def __reduce__(self):
        # Immutable slotted objects: pickle and deepcopy rebuild through the constructor.
        return type(self), self._args()

    _precedence = _PREC_ATOM

    def __str__(self):
        return self._text()

    def __repr__(self):
        return f"parse({self._text()!r})"

    def _wrap(self, child: Formula, tighter_than: int) -> str:
        text = child._text()
        return f"({text})" if child._precedence <= tighter_than else text

    def _text(self) -> str:  # pragma: no cover - abstract
        raise NotImplementedError

    def _rebuild(self, children: tuple) -> Formula:
        return self

    # ----- DSL
    def __and__(self, other):
        left = self.children if type(self) is And else (self,)
        return And(*left, _as_formula(other))

    def __rand__(self, other):
        return And(_as_formula(other), self)

    def __or__(self, other):
        left = self.children if type(self) is Or else (self,)
        return Or(*left, _as_formula(other))

    def __ror__(self, other):
        return Or(_as_formula(other), self)

    def __invert__(self):
        return Not(self)

    def __rshift__(self, other):
        return Implies(self, _as_formula(other))

    def __rrshift__(self, other):
        return Implies(_as_formula(other), self)

    def eventually(self, a=0, b=None) -> Formula:
        return Eventually(self, a, b)

    def always(self, a=0, b=None) -> Formula:
        return Always(self, a, b)

    def until(self, other, a=0, b=None) -> Formula:
        return Until(self, _as_formula(other), a, b)

    def next(self) -> Formula:
        return Next(self)

    # ----- names and binding
    def atoms(self) -> set[str]:
        """The set of predicate names in the tree."""
        found = set()
        for node in self._walk():
            if isinstance(node, Atom):
                found.add(node.name)
        return found

    def _walk(self):
        yield self
        for child in self.children:
            yield from child._walk()

    def bound_predicates(self) -> dict[str, Predicate]:
        """Name -> predicate for every atom bound in the tree."""
        bound: dict[str, Predicate] = {}
        for node in self._walk():
            if isinstance(node, Atom) and node.predicate is not None:
                known = bound.setdefault(node.name, node.predicate)
                if known is not node.predicate:
                    raise ValueError(
                        f"predicate name {node.name!r} is bound to two different predicates: "
                        f"{known!r} and {node.predicate!r}"
                    )
        return bound

    def bind(self, predicates: Mapping[str, Predicate]) -> Formula:
        """A new tree in which the atoms named in ``predicates`` are bound to those predicates."""
        _check_predicates(predicates)
        return self._bind(predicates)

    def _bind(self, predicates):
        return self._rebuild(tuple(c._bind(predicates) for c in self.children))

    @property
    def horizon(self) -> float:
        """Steps after t the robustness at t may read (``inf`` if an interval is unbounded)."""
        return max((c.horizon for c in self.children), default=0)

    # ----- robustness
    def trace(self, path: torch.Tensor, semantics: str | Semantics | None = None,
              temperature: float | None = None,
              predicates: Mapping[str, Predicate] | None = None) -> torch.Tensor:
        """Robustness trace ``[B, T+1]`` of ``path [B, T+1, d]``: entry ``t`` is ``rho(path, phi, t)``.

        ``semantics`` is ``"exact"``, ``"logsumexp"``, ``"sound"``, ``"agm"``, ``"dgmsr"`` or
        ``"cumulative"``, or a :class:`~dscrl.stl.semantics.Semantics` carrying parameters such as
        D-GMSR's ``p`` and ``eps`` (default: the innermost :func:`dscrl.stl.semantics` context,
        else exact); ``temperature`` sets the smoothing of logsumexp and sound; ``predicates``
        binds (or re-binds) names for this call only.

        Example:
            >>> import torch
            >>> from dscrl.stl import F, CirclePredicate
            >>> phi = F("A", 0, 2)
            >>> path = torch.tensor([[[1.0, 0.0], [0.5, 0.0], [0.0, 0.0], [0.0, 0.0]]])
            >>> phi.trace(path, predicates={"A": CirclePredicate((0.0, 0.0), 0.25)}).tolist()
            [[0.25, 0.25, 0.25, 0.25]]
        """
        return self._run(path, semantics, temperature, predicates, need=None)

    def robustness(self, path: torch.Tensor, semantics: str | Semantics | None = None,
                   temperature: float | None = None,
                   predicates: Mapping[str, Predicate] | None = None) -> torch.Tensor:
        """Robustness ``[B]`` of each path at step 0: ``> 0`` iff the path satisfies phi (eq. 3,
        exact semantics; with ``"sound"``, ``> 0`` still proves satisfaction).

        Example:
            >>> import torch
            >>> from dscrl.stl import parse, CirclePredicate
            >>> phi = parse("F[0,3] A", predicates={"A": CirclePredicate((1.0, 0.0), 0.2)})
            >>> path = torch.stack([torch.linspace(0, 1, 4), torch.zeros(4)], -1)[None]
            >>> round(phi.robustness(path).item(), 6)
            0.2
        """
        return self._run(path, semantics, temperature, predicates, need=0)[:, 0]

    def _run(self, path, semantics, temperature, predicates, need):
        path = _check_path(path)
        chosen = resolve_semantics(semantics, temperature)
        table = self._predicate_table(predicates)
        traces: dict[str, torch.Tensor] = {}
        layout: list[torch.Tensor] = []
        columnwise = len(table) > 1 and all(getattr(p, "columnwise", False) for p in table.values())

        def predicate_trace(name):
            if name not in traces:
                traces[name] = table[name](_states(path, layout) if columnwise else path)
            return traces[name]

        def predicate_key(name):  # Predicate.monotone_key on the same layout, or None
            key = getattr(table[name], "monotone_key", None)
            return None if key is None else key(_states(path, layout) if columnwise else path)

        node = self._nnf()
        horizon = path.shape[1] - 1
        if node[0] == "const":
            value = math.inf if node[1] else -math.inf
            return torch.full(path.shape[:2], value, dtype=path.dtype, device=path.device)
        need = horizon if need is None else need
        if chosen.exact:
            from dscrl.stl._exact import exact_selection

            return exact_selection(node, predicate_trace, path, need, _evaluate, chosen, table, predicate_key)
        return chosen.readout(_evaluate(node, chosen, predicate_trace, need, horizon))

    def _bound_and_atoms(self):
        # Both are fixed by the (immutable) tree: walked once, not on every evaluation.
        try:
            return self._names_cache
        except AttributeError:
            names = (self.bound_predicates(), frozenset(self.atoms()))
            object.__setattr__(self, "_names_cache", names)
            return names

    def _predicate_table(self, predicates):
        bound, atoms = self._bound_and_atoms()
        table = dict(bound)
        if predicates is not None:
            _check_predicates(predicates)
            table.update(predicates)
        missing = sorted(atoms - set(table))
        if missing:
            known = sorted(table)
            raise UnboundPredicateError(
                f"no predicate bound to {', '.join(map(repr, missing))}; known names: "
                f"{', '.join(map(repr, known)) if known else '(none)'} -- bind them with "
                "parse(..., predicates={...}), phi.bind({...}) or robustness(..., predicates={...})"
            )
        return table

    def _nnf(self):
        try:
            return self._nnf_cache
        except AttributeError:
            node = _to_nnf(self, False)
            object.__setattr__(self, "_nnf_cache", node)
            return node

    # ----- diagnostics
    def explain(self, path: torch.Tensor, predicates: Mapping[str, Predicate] | None = None,
                max_depth: int = 32) -> str:
        """Which subformula decides the exact robustness of one path, and at which step.

        Follows the chain of arg-min / arg-max from the root at step 0 down to a predicate and
        returns it as text, one line per operator.

        Example:
            >>> import torch
            >>> from dscrl.stl import parse, CirclePredicate
            >>> phi = parse("F[0,3] A", predicates={"A": CirclePredicate((1.0, 0.0), 0.2)})
            >>> path = torch.stack([torch.linspace(0, 1, 4), torch.zeros(4)], -1)[None]
            >>> print(phi.explain(path))
            robustness +0.2000: satisfied
            F[0,3] A at step 0 = +0.2000: max over steps 0..3, attained at step 3
              A at step 3 = +0.2000: predicate
        """
        path = _check_path(path)
        if path.shape[0] != 1:
            raise ValueError(f"explain reads one path: pass path[i:i+1], got a batch of {path.shape[0]}")
        from dscrl.stl._explain import explain_path

        return explain_path(self, path, self._predicate_table(predicates), max_depth)


def _check_predicates(predicates):
    if not isinstance(predicates, Mapping):
        raise ValueError(f"predicates must be a mapping from names to Predicate objects, got {predicates!r}")
    for name, predicate in predicates.items():
        if not callable(predicate):
            raise ValueError(f"predicate {name!r} must be a Predicate (callable path -> trace), got {predicate!r}")


def _states(path, cache):
    """``path`` with each state dimension stored contiguously (the same values, laid out
    ``[d, B, T+1]`` in memory), made once per evaluation when every predicate is ``columnwise``
    (elementwise arithmetic on single state columns, so its values do not depend on the layout):
    such predicates read ``path[..., i]`` several times over, and a strided column is several
    times slower to read than a contiguous one."""
    if not cache:
        small = 1 < path.shape[-1] <= 16 and path.stride(-1) == 1
        cache.append(path.permute(2, 0, 1).contiguous().permute(1, 2, 0) if small else path)
    return cache[0]


def _check_path(path):
    if not isinstance(path, torch.Tensor):
        raise ValueError(f"path must be a torch tensor [B, T+1, d], got {type(path).__name__}")
    if path.dim() != 3:
        hint = " (add a batch dim: path[None])" if path.dim() == 2 else ""
        raise ValueError(f"path must have shape [B, T+1, d], got {tuple(path.shape)}{hint}")
    if not path.is_floating_point():
        raise ValueError(f"path must be a floating point tensor, got dtype {path.dtype}")
    if path.shape[1] == 0:
        raise ValueError(f"path must have at least one step (T+1 >= 1), got {tuple(path.shape)}")
    return path


class Atom(Formula):
    """A named predicate, optionally bound to a :class:`Predicate`."""

    __slots__ = ("name", "predicate")

    def __init__(self, name: str, predicate: Predicate | None = None):
        from dscrl.stl.parser import check_name

        check_name(name)
        if predicate is not None and not callable(predicate):
            raise ValueError(f"predicate for {name!r} must be a Predicate, got {predicate!r}")
        self._set(name=name, predicate=predicate)

    def _fields(self):
        return (self.name,)

    def _args(self):
        return (self.name, self.predicate)

    def _text(self):
        return self.name

    def _bind(self, predicates):
        return Atom(self.name, predicates[self.name]) if self.name in predicates else self


class Constant(Formula):
    """``true`` (robustness ``+inf``) or ``false`` (``-inf``)."""

    __slots__ = ("value",)

    def __init__(self, value: bool):
        self._set(value=bool(value))

    def _fields(self):
        return (self.value,)

    def _args(self):
        return (self.value,)

    def _text(self):
        return "true" if self.value else "false"


TRUE = Constant(True)
FALSE = Constant(False)


class Not(Formula):
    __slots__ = ("children",)
    _precedence = _PREC_UNARY

    def __init__(self, child):
        self._set(children=(_as_formula(child),))

    @property
    def child(self):
        return self.children[0]

    def _text(self):
        return "~" + self._wrap(self.child, _PREC_UNARY - 1)

    def _rebuild(self, children):
        return Not(*children)


class _NAry(Formula):
    __slots__ = ("children",)
    _symbol = ""

    def __init__(self, *children):
        if len(children) == 1 and not isinstance(children[0], (Formula, str, Predicate)):
            children = tuple(children[0])
        if len(children) < 2:
            raise ValueError(f"{type(self).__name__} needs at least two operands, got {len(children)}")
        self._set(children=tuple(_as_formula(c) for c in children))

    def _text(self):
        return f" {self._symbol} ".join(self._wrap(c, self._precedence) for c in self.children)

    def _rebuild(self, children):
        return type(self)(*children)


class And(_NAry):
    """Conjunction of two or more formulas (min)."""

    __slots__ = ()
    _precedence = _PREC_AND
    _symbol = "&"


class Or(_NAry):
    """Disjunction of two or more formulas (max)."""

    __slots__ = ()
    _precedence = _PREC_OR
    _symbol = "|"


class Implies(Formula):
    """``left -> right``, i.e. ``~left | right``."""

    __slots__ = ("children",)
    _precedence = _PREC_IMPLIES

    def __init__(self, left, right):
        self._set(children=(_as_formula(left), _as_formula(right)))

    def _text(self):
        left, right = self.children
        return f"{self._wrap(left, _PREC_IMPLIES)} -> {self._wrap(right, _PREC_IMPLIES - 1)}"

    def _rebuild(self, children):
        return Implies(*children)


class Next(Formula):
    """``X phi``: phi at the next step (the final step for the last one)."""

    __slots__ = ("children",)
    _precedence = _PREC_UNARY

    def __init__(self, child):
        self._set(children=(_as_formula(child),))

    @property
    def child(self):
        return self.children[0]

    def _text(self):
        return "X " + self._wrap(self.child, _PREC_UNARY - 1)

    def _rebuild(self, children):
        return Next(*children)

    @property
    def horizon(self):
        return 1 + self.child.horizon


class _Temporal(Formula):
    __slots__ = ("children", "a", "b")
    _precedence = _PREC_UNARY
    _symbol = ""

    def __init__(self, child, a=0, b=None):
        a, b = check_interval(a, b)
        self._set(children=(_as_formula(child),), a=a, b=b)

    @property
    def child(self):
        return self.children[0]

    @property
    def interval(self) -> tuple[int, int | None]:
        return self.a, self.b

    def _fields(self):
        return (self.a, self.b)

    def _args(self):
        return (self.child, self.a, self.b)

    def _text(self):
        interval = _interval_text(self.a, self.b)
        body = self._wrap(self.child, _PREC_UNARY - 1)
        sep = "" if body.startswith("(") and interval else " "
        return f"{self._symbol}{interval}{sep}{body}"

    def _rebuild(self, children):
        return type(self)(children[0], self.a, self.b)

    @property
    def horizon(self):
        return (math.inf if self.b is None else self.b) + self.child.horizon


class Eventually(_Temporal):
    """``F[a,b] phi`` (eventually): max over the window ``[t+a, t+b]``."""

    __slots__ = ()
    _symbol = "F"


class Always(_Temporal):
    """``G[a,b] phi`` (globally, eq. 2): min over the window ``[t+a, t+b]``."""

    __slots__ = ()
    _symbol = "G"


class Until(Formula):
    """``left U[a,b] right``: right holds at some ``t'`` in ``[t+a, t+b]`` and left holds on
    ``[t, t')``. Robustness ``max_{t'} min(right(t'), min_{t <= s < t'} left(s))``."""

    __slots__ = ("children", "a", "b")
    _precedence = _PREC_UNTIL

    def __init__(self, left, right, a=0, b=None):
        a, b = check_interval(a, b)
        self._set(children=(_as_formula(left), _as_formula(right)), a=a, b=b)

    @property
    def interval(self):
        return self.a, self.b

    def _fields(self):
        return (self.a, self.b)

    def _args(self):
        return (*self.children, self.a, self.b)

    def _text(self):
        left, right = self.children
        return f"{self._wrap(left, _PREC_UNTIL)} U{_interval_text(self.a, self.b)} {self._wrap(right, _PREC_UNTIL)}"

    def _rebuild(self, children):
        return Until(children[0], children[1], self.a, self.b)

    @property
    def horizon(self):
        return (math.inf if self.b is None else self.b) + max(c.horizon for c in self.children)


# ----- DSL functions
def F(phi, a=0, b=None) -> Formula:
    """Eventually ``F[a,b] phi``; ``b=None`` runs to the end of the path."""
    return Eventually(phi, a, b)


def G(phi, a=0, b=None) -> Formula:
    """Globally ``G[a,b] phi``; ``b=None`` runs to the end of the path."""
    return Always(phi, a, b)


def X(phi) -> Formula:
    """Next ``X phi``."""
    return Next(phi)


def U(phi, psi, a=0, b=None) -> Formula:
    """``phi U[a,b] psi``."""
    return Until(phi, psi, a, b)


# ----- negation normal form with constants folded. Nodes are tuples:
# ("pred", name, negated) ("const", bool) ("comb", op, children) ("next", child)
# ("win", op, a, b, child) ("until", release, a, b, left, right)
def _const(node):
    return node[1] if node[0] == "const" else None


def _fold_comb(op, children):
    # op "min" = and, "max" = or. Absorbing constant: false for min, true for max.
    absorbing = op == "max"
    kept = []
    for child in children:
        value = _const(child)
        if value is None:
            kept.append(child)
        elif value == absorbing:
            return ("const", absorbing)
    if not kept:
        return ("const", not absorbing)
    return kept[0] if len(kept) == 1 else ("comb", op, tuple(kept))


def _fold_window(op, a, b, child):
    if _const(child) is not None:
        return child
    return ("win", op, a, b, child)


def _fold_until(release, a, b, left, right):
    # Until: outer max, inner min; Release is its dual with true/false swapped.
    top, bottom = (False, True) if release else (True, False)  # neutral of inner / absorbing
    outer, inner = ("min", "max") if release else ("max", "min")
    lv, rv = _const(left), _const(right)
    if rv is not None:
        if rv == top:  # right always holds: only the prefix before t+a matters
            return ("const", top) if a == 0 else _fold_window(inner, 0, a - 1, left)
        return ("const", bottom)
    if lv is not None:
        if lv == top:
            return ("win", outer, a, b, right)
        return right if a == 0 else ("const", bottom)
    return ("until", release, a, b, left, right)


def _to_nnf(node: Formula, negated: bool):
    if isinstance(node, Constant):
        return ("const", node.value != negated)
    if isinstance(node, Atom):
        return ("pred", node.name, negated)
    if isinstance(node, Not):
        return _to_nnf(node.child, not negated)
    if isinstance(node, (And, Or)):
        op = "min" if isinstance(node, And) != negated else "max"
        return _fold_comb(op, [_to_nnf(c, negated) for c in node.children])
    if isinstance(node, Implies):
        left, right = node.children
        if negated:  # ~(l -> r) = l & ~r
            return _fold_comb("min", [_to_nnf(left, False), _to_nnf(right, True)])
        return _fold_comb("max", [_to_nnf(left, True), _to_nnf(right, False)])
    if isinstance(node, Next):
        child = _to_nnf(node.child, negated)
        return child if _const(child) is not None else ("next", child)
    if isinstance(node, (Eventually, Always)):
        op = "max" if isinstance(node, Eventually) != negated else "min"
        return _fold_window(op, node.a, node.b, _to_nnf(node.child, negated))
    if isinstance(node, Until):
        left, right = node.children
        return _fold_until(negated, node.a, node.b, _to_nnf(left, negated), _to_nnf(right, negated))
    raise TypeError(f"unknown formula node {node!r}")


def _evaluate(node, sem: Semantics, predicate_trace, need: int, horizon: int,
              record: dict | None = None, keys=None) -> torch.Tensor:
    """Trace of an NNF node on steps ``0..need`` (``[B, need + 1]``).

    Only the steps a parent reads are computed: ``robustness`` asks the root for step 0 alone,
    a window ``[a, b]`` asks its child for ``need + b`` steps. A child trace cut short this way
    is never read past its end (every window it serves ends before it), so the end-of-path
    rules apply only to traces that reach the real final step ``horizon``. ``record``, if given,
    receives every node's trace by ``id(node)`` (exact backtracking reads them). ``keys``
    (exact semantics only), if given, maps a predicate name to its
    :meth:`~dscrl.stl.predicates.Predicate.monotone_key` or ``None``: a window over a keyed
    predicate is then taken over the key (see :func:`_keyed_window`).
    """
    out = _evaluate_node(node, sem, predicate_trace, need, horizon, record, keys)
    if record is not None:
        record[id(node)] = out
    return out


_OTHER_OP = {"max": "min", "min": "max"}


def _window_of(sem, child, op, a, b, need):
    """``op`` over the window ``[t+a, t+b]`` of ``child`` for ``t = 0..need``."""
    if need == 0:  # one window: a plain reduction (the final step alone if it starts past T)
        if a >= child.shape[-1]:
            last = child[..., -1:]
            return sem.temporal_reduce(last, op).unsqueeze(-1) if sem.mean_based else last
        return sem.temporal_reduce(child[..., a:None if b is None else b + 1], op).unsqueeze(-1)
    return sem.window(child, a, b, op, out_len=need + 1)


def _keyed_window(node, sem, keyed, need, child_need, record):
    """An exact window over a predicate whose value is ``value_of(key)``, non-increasing in the
    key: ``max_t value_of(k_t) = value_of(min_t k_t)`` (and min alike), the same number bit for
    bit since ``value_of`` is monotone in floating point too. The window is then taken over
    the cheaper key, and ``value_of`` applied to its ``need + 1`` outputs only (a circle's square
    root on a few steps instead of every step). A negated predicate ``-value_of(k)`` flips the
    op back. ``record`` gets the key trace for the predicate node and ``(key window, op over
    keys)`` under ``("key", id(node))`` (exact backtracking matches keys)."""
    _, op, a, b, child_node = node
    key, value_of = keyed
    if key.shape[-1] > child_need + 1:
        key = key[..., :child_need + 1]
    key_op = op if child_node[2] else _OTHER_OP[op]
    out_key = _window_of(sem, key, key_op, a, b, need)
    if record is not None:
        record[id(child_node)] = key
        record[("key", id(node))] = (out_key, key_op)
    value = value_of(out_key)
    return -value if child_node[2] else value


def _evaluate_node(node, sem, predicate_trace, need, horizon, record, keys=None):
    kind = node[0]
    if kind == "pred":
        trace = predicate_trace(node[1])
        if trace.shape[-1] > need + 1:
            trace = trace[..., :need + 1]
        trace = -trace if node[2] else trace
        return sem.leaf(trace) if sem.mean_based else trace
    if kind == "comb":
        return sem.combine([_evaluate(c, sem, predicate_trace, need, horizon, record, keys) for c in node[2]],
                           node[1])
    if kind == "next":
        child = _evaluate(node[1], sem, predicate_trace, min(need + 1, horizon), horizon, record, keys)
        if sem.mean_based:
            from dscrl.stl._means import shift

            return shift(child, 1, need + 1)
        return sem.window(child, 1, 1, "max", out_len=need + 1)
    if kind == "win":
        _, op, a, b, child_node = node
        child_need = horizon if b is None else min(need + b, horizon)
        if keys is not None and child_node[0] == "pred":
            keyed = keys(child_node[1])
            if keyed is not None:
                return _keyed_window(node, sem, keyed, need, child_need, record)
        child = _evaluate(child_node, sem, predicate_trace, child_need, horizon, record, keys)
        return _window_of(sem, child, op, a, b, need)
    if kind == "until":
        _, release, a, b, left, right = node
        child_need = horizon if b is None else min(need + b, horizon)
        return sem.until(_evaluate(left, sem, predicate_trace, child_need, horizon, record, keys),
                         _evaluate(right, sem, predicate_trace, child_need, horizon, record, keys),
                         a, b, release=release, out_len=need + 1)
    raise AssertionError(f"constant {node!r} below the root")  # folded away by _to_nnf
