"""The paper's task templates (section 5-A): text forms, parse equality, hand-made paths."""

import doctest

import pytest
import torch

from dscrl.stl import CirclePredicate, SDFPredicate, parse, templates
from dscrl.stl.templates import branch, cover, loop, sequence, signal

# Regions on a line, 1 m apart; a path is a list of region names (or "-" for in between).
CENTRES = {"A": (0.0, 0.0), "B": (1.0, 0.0), "C": (2.0, 0.0), "D": (3.0, 0.0), "Y": (4.0, 0.0)}
REGIONS = {name: CirclePredicate(c, 0.2) for name, c in CENTRES.items()}
FREE = SDFPredicate(lambda p: torch.ones(p.shape[:2], dtype=p.dtype))
BLOCKED_AT_B = SDFPredicate(lambda p: (p - torch.tensor([1.0, 0.0], dtype=p.dtype)).norm(dim=-1) - 0.3)


def path_through(*stops):
    xy = [[CENTRES[s][0], CENTRES[s][1]] if s != "-" else [CENTRES["A"][0] + 0.5, 1.0] for s in stops]
    return torch.tensor([xy], dtype=torch.float64)


def rho(phi, path, avoid=FREE):
    return phi.robustness(path, predicates={**REGIONS, "avoid": avoid}).item()


def test_template_docstrings_run_and_show_parseable_text():
    results = doctest.testmod(templates)
    assert results.attempted >= 10 and results.failed == 0


@pytest.mark.parametrize("phi", [
    sequence(["A", "B", "C"], 60, avoid="avoid"), cover(["A", "B"], 10), branch(["A", "B", "C", "D"], 9),
    loop(["A", "B", "C"], 12, M=3, avoid="avoid"), signal(["A", "B", "C"], "D", "Y", 20),
])
def test_parse_of_the_printed_template_gives_the_same_tree(phi):
    assert parse(str(phi)) == phi


def test_sequence_requires_the_order():
    phi = sequence(["A", "B", "C"], 6)  # F[0,2] A & F[2,4] B & F[4,6] C
    assert str(phi) == "F[0,2] A & F[2,4] B & F[4,6] C"
    assert rho(phi, path_through("A", "A", "B", "B", "C", "C", "C")) > 0
    assert rho(phi, path_through("C", "C", "B", "B", "A", "A", "A")) < 0


def test_cover_requires_every_region_in_any_order():
    phi = cover(["A", "B", "C"], 4)
    assert rho(phi, path_through("C", "-", "A", "-", "B")) > 0
    assert rho(phi, path_through("C", "-", "A", "-", "A")) < 0


def test_branch_accepts_either_branch_but_not_a_mix():
    phi = branch([("A", "C"), ("B", "D")], 4)
    assert rho(phi, path_through("A", "-", "C", "-", "-")) > 0
    assert rho(phi, path_through("-", "D", "-", "B", "-")) > 0
    assert rho(phi, path_through("A", "-", "D", "-", "-")) < 0
    flat = branch(["A", "B", "C", "D"], 4)  # the paper's pairing: (1, 3) and (2, 4)
    assert flat == phi


def test_loop_requires_every_window_to_visit_every_region():
    phi = loop(["A", "B", "C"], 8, M=2)  # G[0,4](F[0,4] A & F[0,4] B & F[0,4] C)
    assert str(phi) == "G[0,4](F[0,4] A & F[0,4] B & F[0,4] C)"
    assert rho(phi, path_through("A", "B", "C", "A", "B", "C", "A", "B", "C")) > 0
    # one round then staying at C: the later windows miss A and B
    assert rho(phi, path_through("A", "B", "C", "C", "C", "C", "C", "C", "C")) < 0


def test_signal_loops_until_the_exit_then_visits_the_final_region():
    phi = signal(["A", "B"], "C", "Y", 8, M=2)  # G[0,4](F[0,4] A & F[0,4] B) U[0,1] C & F[0,8] Y
    loop_then_final = path_through("C", "A", "B", "A", "B", "A", "B", "A", "Y")
    assert rho(phi, loop_then_final) > 0
    no_final = path_through("C", "A", "B", "A", "B", "A", "B", "A", "B")
    assert rho(phi, no_final) < 0
    no_exit = path_through("A", "A", "B", "A", "B", "A", "B", "A", "Y")
    assert rho(phi, no_exit) < 0


def test_avoid_adds_always_avoid_over_the_horizon():
    phi = cover(["A", "C"], 4, avoid="avoid")
    assert str(phi).endswith("& G[0,4] avoid")
    through_b = path_through("A", "B", "C", "C", "C")
    assert rho(phi, through_b, FREE) > 0
    assert rho(phi, through_b, BLOCKED_AT_B) < 0
    named = cover(["A"], 4, avoid=FREE)  # an unnamed predicate becomes the atom "avoid", bound
    assert str(named) == "F[0,4] A & G[0,4] avoid" and named.bound_predicates()["avoid"] is FREE


def test_templates_refuse_bad_arguments():
    with pytest.raises(ValueError, match="horizon T must be a positive integer"):
        cover(["A"], 0)
    with pytest.raises(ValueError, match="at least one region"):
        sequence([], 10)
    with pytest.raises(ValueError, match="list of region names"):
        cover("AB", 10)
    with pytest.raises(ValueError, match="even length"):
        branch(["A", "B", "C"], 10)
    with pytest.raises(ValueError, match="M \\(number of loops\\)"):
        loop(["A"], 10, M=0)
