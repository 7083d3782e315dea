"""Text syntax of dscrl.stl: round trip, DSL equivalence, errors a person can act on, fuzzing."""

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dscrl.stl import (
    FALSE, TRUE, Always, And, Atom, CirclePredicate, Eventually, F, G, Implies, Next, Not, Or,
    STLSyntaxError, U, Until, X, parse,
)

NAMES = ["A", "B", "goal_1", "avoid", "x2"]


def intervals():
    return st.integers(0, 30).flatmap(
        lambda a: st.tuples(st.just(a), st.one_of(st.none(), st.integers(a, a + 40))))


def formulas():
    leaves = st.one_of(st.sampled_from([Atom(n) for n in NAMES]), st.sampled_from([TRUE, FALSE]))

    def extend(children):
        return st.one_of(
            children.map(Not),
            st.lists(children, min_size=2, max_size=4).map(lambda cs: And(*cs)),
            st.lists(children, min_size=2, max_size=4).map(lambda cs: Or(*cs)),
            st.tuples(children, children).map(lambda p: Implies(*p)),
            children.map(Next),
            st.tuples(children, intervals()).map(lambda p: Eventually(p[0], *p[1])),
            st.tuples(children, intervals()).map(lambda p: Always(p[0], *p[1])),
            st.tuples(children, children, intervals()).map(lambda p: Until(p[0], p[1], *p[2])),
        )

    return st.recursive(leaves, extend, max_leaves=12)


@settings(max_examples=200, deadline=None)
@given(phi=formulas())
def test_parse_of_str_gives_back_an_equal_tree(phi):
    text = str(phi)
    again = parse(text)
    assert again == phi, text
    assert hash(again) == hash(phi)
    assert str(again) == text


TOKENS = st.sampled_from(["A", "B", "avoid", "true", "false", "F", "G", "X", "U", "~", "!", "&", "&&",
                          "|", "||", "->", "=>", "(", ")", "[", "]", ",", "0", "3", "12", "inf",
                          "-", "1.5", " ", "\n", "@", "é", "#"])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(text=st.one_of(st.text(max_size=40), st.lists(TOKENS, max_size=25).map("".join)))
def test_any_string_parses_or_raises_stl_syntax_error(text):
    try:
        phi = parse(text)
    except STLSyntaxError as error:
        assert 1 <= error.line and 1 <= error.column
        assert "^" in str(error)
    else:
        assert parse(str(phi)) == phi


def test_deep_nesting_is_a_syntax_error_not_a_recursion_error():
    with pytest.raises(STLSyntaxError, match="nested too deeply"):
        parse("(" * 5000 + "A" + ")" * 5000)


def test_dsl_and_text_build_the_same_tree():
    a, b, c = Atom("A"), Atom("B"), Atom("C")
    assert F("A", 0, 10) & G("avoid") == parse("F[0,10] A & G avoid")
    assert a.eventually(2, 5) | b.always() == parse("F[2,5] A | G B")
    assert (a >> ~b) == parse("A -> ~B") == parse("A => !B")
    assert a.until(b, 1, 3) == U(a, b, 1, 3) == parse("A U[1,3] B")
    assert X(a).next() == parse("X X A")
    assert a & b & c == parse("A & B & C") == And(a, b, c)
    assert (a & b) | c == parse("A & B | C")
    assert parse("G[0,66](F[0,33] A & F[0,33] B & F[0,33] C) & G avoid") == \
        G(F(a, 0, 33) & F(b, 0, 33) & F(c, 0, 33), 0, 66) & G("avoid")
    assert parse("true") == TRUE and parse("false") == FALSE
    assert parse("F[2,inf] A") == F("A", 2) and str(F("A", 2)) == "F[2,inf] A"
    assert str(F("A")) == "F A"


def test_precedence_and_associativity():
    assert parse("A -> B -> C") == Implies(Atom("A"), Implies(Atom("B"), Atom("C")))
    assert parse("F A U B") == Until(F("A"), Atom("B"))
    assert parse("A U B U C") == Until(Until(Atom("A"), Atom("B")), Atom("C"))
    assert parse("A & B U C") == And(Atom("A"), Until(Atom("B"), Atom("C")))
    assert parse("(A & B) & C") == And(And(Atom("A"), Atom("B")), Atom("C"))
    assert parse("~A & B") == And(Not(Atom("A")), Atom("B"))
    assert parse("A\n&\tB") == parse("A & B")


def test_syntax_error_points_at_the_mistake():
    with pytest.raises(STLSyntaxError) as info:
        parse("F[0,10] A &\nG[3,1] B")
    error = info.value
    assert (error.line, error.column) == (2, 2)
    assert "empty" in error.message and "lower bound" in error.message
    lines = str(error).splitlines()
    assert lines[-2].strip() == "G[3,1] B" and lines[-1].index("^") == lines[-2].index("[")

    with pytest.raises(STLSyntaxError) as info:
        parse("A & & B")
    assert info.value.column == 5 and "expected a predicate name" in info.value.message


@pytest.mark.parametrize("text, message", [
    ("F[-1,3] A", "non-negative"),
    ("F[1.5,3] A", "integer"),
    ("F[inf,3] A", "lower bound of an interval must be finite"),
    ("F[1 3] A", "expected ','"),
    ("F[1,3 A", "expected ']'"),
    ("(A & B", "expected ')'"),
    ("A B", "after a complete formula"),
    ("", "empty formula"),
    ("   ", "empty formula"),
    ("A & 3", "numbers only appear in intervals"),
    ("F", "expected a predicate name"),
    ("A $ B", "unexpected character"),
    ("inf", "interval bound"),
])
def test_bad_specs_are_refused_with_the_reason(text, message):
    with pytest.raises(STLSyntaxError) as info:
        parse(text)
    assert message in info.value.message


def test_unknown_predicate_lists_the_known_names():
    known = {"A": CirclePredicate((0, 0), 0.2), "B": CirclePredicate((1, 0), 0.2)}
    with pytest.raises(STLSyntaxError, match=r"unknown predicate 'C'; known names: 'A', 'B'") as info:
        parse("F A & G C", predicates=known, allow_unbound=False)
    assert info.value.column == 9
    phi = parse("F A & G C", predicates=known)  # late binding allowed by default
    assert phi.atoms() == {"A", "C"} and set(phi.bound_predicates()) == {"A"}


def test_dsl_refuses_bad_intervals_and_names():
    with pytest.raises(ValueError, match="empty"):
        F("A", 5, 2)
    with pytest.raises(ValueError, match="negative"):
        G("A", -1, 2)
    with pytest.raises(ValueError, match="integer number of path steps"):
        F("A", 0, 2.5)
    with pytest.raises(ValueError, match="reserved"):
        Atom("F")
    with pytest.raises(ValueError, match="must match"):
        Atom("my region")
    with pytest.raises(ValueError, match="at least two"):
        And(Atom("A"))
    with pytest.raises(TypeError, match="expected an STL formula"):
        F(3.0)


def test_formulas_are_immutable_and_hashable():
    phi = parse("F[0,3] A & B")
    with pytest.raises(AttributeError):
        phi.children = ()
    assert len({phi, parse("F[0,3] A & B"), parse("F[0,4] A & B")}) == 2
    assert parse("F[0,3] A") != parse("G[0,3] A")
    assert repr(phi) == "parse('F[0,3] A & B')"


@settings(max_examples=50, deadline=None)
@given(phi=formulas())
def test_formulas_survive_pickle_and_deepcopy(phi):
    import copy
    import pickle

    assert pickle.loads(pickle.dumps(phi)) == phi
    assert copy.deepcopy(phi) == phi
