"""Exact Until / Release by composed clamps (:mod:`dscrl.stl._until`) against the direct formula
(one gather of every window), and the sources exact backtracking reads from it."""

import random

import torch

from dscrl.stl import _until
from dscrl.stl.semantics import _EXACT


def _cases(count, seed=0):
    rng = random.Random(seed)
    torch.manual_seed(seed)
    for _ in range(count):
        horizon = rng.randint(0, 40)
        shape = (rng.randint(1, 3), horizon + 1)
        left, right = torch.randn(shape), torch.randn(shape)
        if rng.random() < 0.3:  # ties: integer values
            left, right = left.round(), right.round()
        a = rng.randint(0, horizon + 3)
        b = None if rng.random() < 0.2 else a + rng.randint(0, horizon + 3)
        yield left, right, a, b, rng.random() < 0.5, (None if rng.random() < 0.5 else rng.randint(1, horizon + 1))


def test_clamp_windows_give_the_direct_formula_bit_for_bit():
    for left, right, a, b, release, out_len in _cases(300):
        direct = _EXACT._until_by_gather(left, right, a, b, release, out_len)
        clamps = _until.until_exact(left, right, a, b, release, out_len, _EXACT.window)
        assert torch.equal(direct, clamps), (left.shape, a, b, release, out_len)


def test_sources_name_a_sample_equal_to_the_robustness_at_every_step():
    for left, right, a, b, release, _ in _cases(200, seed=1):
        length = left.shape[-1]
        codes = _until.until_sources(left, right, a, b, release)
        from_right = right.gather(-1, codes.clamp(max=length - 1))
        from_left = left.gather(-1, (codes - length).clamp(min=0, max=length - 1))
        picked = torch.where(codes < length, from_right, from_left)
        assert torch.equal(picked, _EXACT._until_by_gather(left, right, a, b, release, None)), (a, b, release)


def test_long_unbounded_until_takes_the_clamp_path_and_agrees():
    torch.manual_seed(2)
    left, right = torch.randn(4, 2001), torch.randn(4, 2001)
    out = _EXACT.until(left, right, 3, None)
    assert out.shape == (4, 2001)
    assert torch.equal(out, _EXACT._until_by_gather(left, right, 3, None, False, None))
