"""PIDLagrangian against hand-computed updates (Stooke, Achiam and Abbeel 2020, Algorithm 2)."""

import pytest
import torch

from dscrl.losses import PIDLagrangian


def test_pid_matches_hand_computed_sequence_with_smoothing_and_delay():
    pid = PIDLagrangian(kp=0.5, ki=0.25, kd=2.0, threshold=0.1, initial_value=1.0,
                        p_smoothing=0.5, d_smoothing=0.5, delay=2)
    # By hand, per update n (cost c, error e = c - 0.1):
    #  n0 c=.5 e=.4 : I=1+.25*.4=1.1   P=.4 (first)         C=.5 (first)      D=0 (no history)   l=.2+1.1=1.3
    #  n1 c=.3 e=.2 : I=1.15           P=.5*.4+.5*.2=.3     C=.4              D=0 (1 < delay)    l=.15+1.15=1.3
    #  n2 c=.9 e=.8 : I=1.35           P=.55                C=.65             D=.65-C0=.15       l=.275+1.35+.3=1.925
    #  n3 c=0 e=-.1 : I=1.325          P=.225               C=.325            D=max(0,.325-.4)=0 l=.1125+1.325=1.4375
    #  n4 c=0 e=-.1 : I=1.3            P=.0625              C=.1625           D=max(0,.1625-.65)=0 l=.03125+1.3=1.33125
    expected = [1.3, 1.3, 1.925, 1.4375, 1.33125]
    got = [float(pid.update(c)) for c in [0.5, 0.3, 0.9, 0.0, 0.0]]
    assert got == pytest.approx(expected, abs=1e-6)
    assert float(pid.integral) == pytest.approx(1.3, abs=1e-6)
    assert int(pid.num_updates) == 5


def test_pid_derivative_with_delay_one_reads_previous_smoothed_cost():
    pid = PIDLagrangian(kp=0.0, ki=0.0, kd=1.0, initial_value=0.0, delay=1)
    # No P, no I: lambda = max(0, c_n - c_{n-1}) exactly.
    got = [float(pid.update(c)) for c in [0.2, 0.5, 0.4, 1.0]]
    assert got == pytest.approx([0.0, 0.3, 0.0, 0.6], abs=1e-6)


def test_pid_floor_at_zero_and_integral_does_not_wind_below_zero():
    pid = PIDLagrangian(kp=1.0, ki=1.0, kd=0.0, threshold=0.5, initial_value=0.2)
    assert float(pid.update(0.0)) == 0.0      # I = max(0, .2 - .5) = 0, P = -.5 -> floor 0
    assert float(pid.integral) == 0.0
    assert float(pid.update(0.0)) == 0.0      # would be -1.5 without the floor on I and lambda
    # Recovery is immediate because I was held at 0: I = .25, P = .25.
    assert float(pid.update(0.75)) == pytest.approx(0.5)


def test_pid_ceiling_caps_lambda_and_integral():
    pid = PIDLagrangian(kp=1.0, ki=1.0, initial_value=1.0, ceiling=1.5)
    assert float(pid.update(3.0)) == 1.5
    assert float(pid.integral) == 1.5
    assert float(pid.update(-1.0)) == pytest.approx(0.0)   # I = .5, P = -1 -> 0, not 1.5 - 1


def test_pid_fixed_mode_never_moves():
    for pid in (PIDLagrangian.constant(0.7), PIDLagrangian(kp=5.0, initial_value=0.7, fixed=True)):
        for cost in (10.0, -3.0, 0.0):
            assert float(pid.update(cost)) == pytest.approx(0.7)
        assert int(pid.num_updates) == 0


def test_pid_state_survives_state_dict_round_trip():
    config = dict(kp=0.3, ki=0.2, kd=0.5, p_smoothing=0.8, d_smoothing=0.6, delay=3)
    pid = PIDLagrangian(**config)
    for cost in [0.4, 0.1, 0.7, 0.9]:
        pid.update(cost)
    restored = PIDLagrangian(**config)
    restored.load_state_dict(pid.state_dict())
    assert float(restored.value) == float(pid.value)
    assert [float(restored.update(c)) for c in [0.2, 0.8, 0.3]] == \
        [float(pid.update(c)) for c in [0.2, 0.8, 0.3]]


def test_pid_averages_a_batch_of_costs():
    a, b = PIDLagrangian(kp=1.0, ki=0.5), PIDLagrangian(kp=1.0, ki=0.5)
    assert float(a.update(torch.tensor([0.1, 0.3, 0.8]))) == pytest.approx(float(b.update(0.4)))


@pytest.mark.parametrize("kwargs, word", [
    (dict(kp=-1.0), "kp"),
    (dict(p_smoothing=1.0), "p_smoothing"),
    (dict(delay=0), "delay"),
    (dict(initial_value=2.0, ceiling=1.0), "ceiling"),
])
def test_pid_rejects_bad_settings_by_name(kwargs, word):
    with pytest.raises(ValueError, match=word):
        PIDLagrangian(**kwargs)


def test_pid_rejects_non_finite_cost():
    with pytest.raises(ValueError, match="finite"):
        PIDLagrangian().update(float("nan"))
