"""dscrl.stl under hostile input (issue 29): deep nesting, non-ASCII digits, infinite states, fuzzing."""

import copy
import math
import pickle

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dscrl.stl import (
    MAX_DEPTH, Atom, CirclePredicate, F, FormulaTooDeepError, LinearPredicate, STLSyntaxError,
    Until, parse,
)

PREDICATES = {"A": CirclePredicate((0.0, 0.0), 0.5), "B": CirclePredicate((1.0, 0.0), 0.5),
              "L": LinearPredicate([1.0], 0.2, dims=(0,))}


# ----------------------------------------------------------------------------- nesting depth
def test_deep_prefix_operators_are_a_syntax_error_not_a_recursion_error():
    for text in ["F[0,1] " * 900 + "A", "~" * 5000 + "A", "X " * 2000 + "A", "(" * 5000 + "A" + ")" * 5000]:
        with pytest.raises(STLSyntaxError, match="nested too deeply") as caught:
            parse(text)
        assert caught.value.column > MAX_DEPTH  # the caret points at the level past the limit


def test_long_until_and_implies_chains_are_a_syntax_error():
    with pytest.raises(STLSyntaxError, match="nested too deeply.*Until"):
        parse("A U " * 150 + "A")
    with pytest.raises(STLSyntaxError, match="nested too deeply.*Implies"):
        parse("A -> " * 150 + "A")


def test_a_20000_deep_dsl_formula_is_refused_at_construction():
    phi = Atom("A")
    with pytest.raises(FormulaTooDeepError, match=f"depth {MAX_DEPTH + 1}.*MAX_DEPTH = {MAX_DEPTH}"):
        for _ in range(20_000):
            phi = F(phi, 0, 1)
    assert phi.depth == MAX_DEPTH  # the last formula built is the deepest allowed
    assert isinstance(FormulaTooDeepError("x"), ValueError)


def test_the_deepest_allowed_formula_prints_pickles_copies_and_evaluates():
    phi = Atom("A")
    for i in range(MAX_DEPTH):  # alternate operators so that printing needs parentheses
        phi = [lambda f: F(f, 0, 1), lambda f: f & "B", lambda f: Until(f, "B", 0, 2), lambda f: ~f][i % 4](phi)
    assert phi.depth == MAX_DEPTH
    assert parse(str(phi)) == phi
    assert pickle.loads(pickle.dumps(phi)) == phi
    assert copy.deepcopy(phi) == phi
    path = torch.zeros(3, 40, 2, requires_grad=True)
    rho = phi.robustness(path, predicates=PREDICATES)
    rho.sum().backward()
    assert torch.isfinite(rho).all() and torch.isfinite(path.grad).all()
    assert torch.isfinite(phi.robustness(path.detach(), semantics="sound", predicates=PREDICATES)).all()


def test_flat_conjunctions_are_one_level_whatever_their_size():
    phi = parse(" & ".join(["A"] * 5000))
    assert phi.depth == 1 and len(phi.children) == 5000


# ----------------------------------------------------------------------------- digits
@pytest.mark.parametrize("digit", ["\uff11", "\u0661", "\u06f1", "\u0967", "\U0001d7d9"])
def test_non_ascii_digits_are_refused_in_interval_bounds(digit):
    for text in [f"F[0,{digit}] A", f"G[{digit},5] A", f"A U[0,1{digit}] B"]:
        with pytest.raises(STLSyntaxError, match="non-ASCII digit") as caught:
            parse(text)
        assert caught.value.source_line[caught.value.column - 1] == digit
    assert parse("F[0,12] A") == F("A", 0, 12)


# ----------------------------------------------------------------------------- infinite states
SPECS = ["F A", "G A", "F[0,3] A & G ~B", "G[0,2](F[0,3] A)", "A U[0,4] B", "A U[1,4] B", "A U B",
         "L U[0,3] A", "F[1,2] ~L", "G ~L | F[2,3] A", "~(L U[1,3] ~A)", "F L", "G[0,3] F ~L", "X F[0,2] L"]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_infinite_states_give_the_exact_answer_under_smooth_semantics(dtype):
    path = torch.zeros(3, 8, 2, dtype=dtype)
    path[0, 3, 0] = math.inf
    path[1, :, 0] = torch.linspace(0, 1, 8)
    path[1, 5, 1] = -math.inf
    path[2, :, 0] = torch.linspace(-1, 2, 8)
    path[2, 6, 0] = -math.inf
    checked = 0
    for text in SPECS:
        phi = parse(text, predicates=PREDICATES)
        exact = phi.trace(path)
        assert not exact.isnan().any(), text
        for name in ("sound", "logsumexp"):
            leaf = path.clone().requires_grad_(True)
            smooth = phi.trace(leaf, semantics=name, temperature=10.0)
            assert not smooth.isnan().any(), (text, name)
            infinite = torch.isinf(exact)
            assert torch.equal(smooth[infinite], exact[infinite]), (text, name)
            assert torch.isfinite(smooth[~infinite]).all(), (text, name)
            checked += int(infinite.sum())
            if name == "sound":
                assert (smooth <= exact + 1e-4).all(), text
            smooth[~infinite].sum().backward()
            assert not leaf.grad[torch.isfinite(path)].isnan().any(), (text, name)
    assert checked > 20  # the specs do reach infinite answers


def test_plus_inf_in_a_path_matches_exact_under_sound_semantics():
    path = torch.zeros(1, 6, 2)
    path[0, 2, 0] = math.inf
    phi = parse("F L", predicates=PREDICATES)
    assert phi.robustness(path).item() == math.inf
    assert phi.robustness(path, semantics="sound").item() == math.inf


# ----------------------------------------------------------------------------- fuzzing
TOKENS = st.sampled_from(["A", "B", "goal_1", "true", "false", "F", "G", "X", "U", "~", "!", "&", "&&", "|",
                          "||", "->", "=>", "(", ")", "[", "]", ",", "0", "3", "12", "inf", "-", "1.5",
                          " ", "\n", "@", "\u00e9", "\uff11", "\u0661", "F[0,2] ", "G[1,inf] ", "(", "(",
                          "A U[0,3] ", " & ", " | "])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(text=st.one_of(st.text(max_size=3000), st.lists(TOKENS, max_size=1200).map("".join)))
def test_fuzzed_text_up_to_thousands_of_characters_parses_or_raises_syntax_error(text):
    try:
        phi = parse(text)
    except STLSyntaxError as error:
        assert 1 <= error.line and 1 <= error.column and "^" in str(error)
    else:
        assert parse(str(phi)) == phi
        assert phi.depth <= MAX_DEPTH


@settings(max_examples=40, deadline=None)
@given(ops=st.lists(st.sampled_from(["F[0,2] ", "G ", "~", "X ", "("]), min_size=0, max_size=400),
       tail=st.sampled_from(["A", "A & B", "A U[1,2] B"]))
def test_fuzzed_nesting_is_refused_past_the_limit_or_round_trips(ops, tail):
    text = "".join(ops) + tail + ")" * ops.count("(")
    try:
        phi = parse(text)
    except STLSyntaxError as error:
        assert "nested too deeply" in str(error)
        assert len(ops) > MAX_DEPTH
    else:
        assert parse(str(phi)) == phi and pickle.loads(pickle.dumps(phi)) == phi
