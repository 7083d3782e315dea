"""The Lagrange multiplier lambda of the planner objective, driven by a PID controller.

Owns :class:`PIDLagrangian`, the multiplier that weighs the STL robustness phi(tau) in eq. (4)
(and the shaped term of eq. (5)). The paper says only that "the Lagrangian multiplier lambda can
be dynamically updated for better performance [Stooke et al. 2020]"; this module implements that
reference: *Responsive Safety in Reinforcement Learning by PID Lagrangian Methods* (Stooke, Achiam
and Abbeel, ICML 2020), Algorithm 2, with the exponential smoothing and derivative delay of their
released code.
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["PIDLagrangian"]


def _check_non_negative(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return value


def _check_smoothing(name: str, value: float) -> float:
    value = float(value)
    if not 0.0 <= value < 1.0:
        raise ValueError(f"{name} is an EMA factor and must lie in [0, 1), got {value!r}")
    return value


class PIDLagrangian(nn.Module):
    """PID-controlled Lagrange multiplier (Stooke, Achiam and Abbeel 2020, Algorithm 2).

    At each call of :meth:`update` with the constraint cost ``J_C`` of the current batch (by
    default the loss's ``"violation"``, ``mean(relu(eps - phi(tau)))``), with ``d`` the
    ``threshold``:

    .. code-block:: text

        delta   = J_C - d
        I       = clip(I + Ki * delta, 0, ceiling)                    # integral, anti-windup at both ends
        P       = a_p * P + (1 - a_p) * delta                         # EMA of the error
        C       = a_d * C + (1 - a_d) * J_C                           # EMA of the cost
        D       = max(0, C - C_hist[-delay])                          # rise of the smoothed cost over `delay` updates
        lambda  = clip(Kp * P + I + Kd * D, floor=0, ceiling)

    Differences from the reference code, chosen so that the first updates are not transients of
    the bookkeeping: the EMAs start at the first observed value (not at 0), and ``D`` is 0 until
    ``delay`` earlier smoothed costs exist (the reference compares against zeros and kicks lambda
    up at start). ``I`` starts at ``initial_value`` so that lambda starts there and, with zero
    error, stays there.

    **When to call.** Once per planner update, after the optimiser step, with the cost of the
    batch that step used: ``loss.lagrangian.update(out["violation"])``. The loss itself never
    changes lambda (a forward pass has no side effect), so evaluating the loss twice, or on a
    validation batch, does not move the multiplier.

    **Fixed mode** (``fixed=True``, or pass a float as a loss's ``lagrangian=``): lambda stays at
    ``initial_value`` and :meth:`update` only records nothing and returns it; for ablations.

    The state (lambda, I, the EMAs, the delayed history, the update count) is kept in buffers, so
    it is part of the owning loss's ``state_dict`` and a checkpoint restores it.

    Args:
        kp, ki, kd: proportional, integral and derivative gains (>= 0).
        threshold: the cost limit ``d``; the constraint is ``J_C <= d``.
        initial_value: lambda (and I) before the first update.
        p_smoothing: EMA factor ``a_p`` in [0, 1) for the proportional error (0 = no smoothing).
        d_smoothing: EMA factor ``a_d`` in [0, 1) for the cost the derivative reads.
        delay: the derivative compares with the smoothed cost this many updates ago (>= 1).
        ceiling: optional upper bound on lambda (and on I); ``None`` = unbounded.
        fixed: keep lambda at ``initial_value``.

    Example:
        >>> pid = PIDLagrangian(kp=1.0, ki=0.5, kd=0.0, initial_value=1.0)
        >>> float(pid.value)
        1.0
        >>> round(float(pid.update(torch.tensor(0.2))), 4)   # I = 1 + 0.5 * 0.2, P = 0.2
        1.3
        >>> round(float(pid.update(0.0)), 4)                # I = 1.1, P = 0
        1.1
        >>> PIDLagrangian.constant(2.0).update(5.0).item()
        2.0
    """

    def __init__(
        self,
        kp: float = 1.0,
        ki: float = 0.1,
        kd: float = 0.0,
        *,
        threshold: float = 0.0,
        initial_value: float = 1.0,
        p_smoothing: float = 0.0,
        d_smoothing: float = 0.0,
        delay: int = 1,
        ceiling: float | None = None,
        fixed: bool = False,
    ) -> None:
        super().__init__()
        self.kp = _check_non_negative("kp", kp)
        self.ki = _check_non_negative("ki", ki)
        self.kd = _check_non_negative("kd", kd)
        self.threshold = float(threshold)
        if not math.isfinite(self.threshold):
            raise ValueError(f"threshold must be finite, got {threshold!r}")
        initial_value = _check_non_negative("initial_value", initial_value)
        self.p_smoothing = _check_smoothing("p_smoothing", p_smoothing)
        self.d_smoothing = _check_smoothing("d_smoothing", d_smoothing)
        if isinstance(delay, bool) or not isinstance(delay, int) or delay < 1:
            raise ValueError(f"delay must be an integer >= 1 (updates), got {delay!r}")
        self.delay = delay
        if ceiling is not None:
            ceiling = float(ceiling)
            if not ceiling >= initial_value:
                raise ValueError(
                    f"ceiling must be >= initial_value ({initial_value}), got {ceiling!r}"
                )
        self.ceiling = ceiling
        self.fixed = bool(fixed)
        self.initial_value = initial_value
        self.register_buffer("value", torch.tensor(initial_value))
        self.register_buffer("integral", torch.tensor(initial_value))
        self.register_buffer("error_smoothed", torch.tensor(0.0))
        self.register_buffer("cost_smoothed", torch.tensor(0.0))
        # Ring of the last `delay` smoothed costs; slot n % delay holds update n's value.
        self.register_buffer("cost_history", torch.zeros(delay))
        self.register_buffer("num_updates", torch.tensor(0, dtype=torch.long))

    @classmethod
    def constant(cls, value: float) -> "PIDLagrangian":
        """A fixed multiplier (fixed-lambda ablation): ``update`` never changes it."""
        return cls(kp=0.0, ki=0.0, kd=0.0, initial_value=value, fixed=True)

    def forward(self) -> torch.Tensor:
        """The current lambda (a detached scalar tensor)."""
        return self.value.detach().clone()

    def _clip(self, x: float) -> float:
        x = max(0.0, x)
        if self.ceiling is not None:
            x = min(self.ceiling, x)
        return x

    @torch.no_grad()
    def update(self, cost: torch.Tensor | float) -> torch.Tensor:
        """One PID step on the constraint cost of this planner update; returns the new lambda.

        ``cost`` is a scalar (a tensor with one element, or a float); a batch of per-plan costs
        is averaged first.
        """
        cost_tensor = torch.as_tensor(cost, dtype=torch.float32).detach()
        if cost_tensor.numel() == 0:
            raise ValueError("cost is empty: expected the constraint cost of a planner batch")
        cost_value = float(cost_tensor.float().mean())
        if not math.isfinite(cost_value):
            raise ValueError(f"cost must be finite, got {cost_value!r}")
        if self.fixed:
            return self.forward()
        n = int(self.num_updates)
        error = cost_value - self.threshold
        integral = self._clip(float(self.integral) + self.ki * error)
        if n == 0:
            error_smoothed, cost_smoothed = error, cost_value
        else:
            a_p, a_d = self.p_smoothing, self.d_smoothing
            error_smoothed = a_p * float(self.error_smoothed) + (1.0 - a_p) * error
            cost_smoothed = a_d * float(self.cost_smoothed) + (1.0 - a_d) * cost_value
        slot = n % self.delay
        if n >= self.delay:
            derivative = max(0.0, cost_smoothed - float(self.cost_history[slot]))
        else:
            derivative = 0.0
        value = self._clip(self.kp * error_smoothed + integral + self.kd * derivative)
        self.integral.fill_(integral)
        self.error_smoothed.fill_(error_smoothed)
        self.cost_smoothed.fill_(cost_smoothed)
        self.cost_history[slot] = cost_smoothed
        self.value.fill_(value)
        self.num_updates += 1
        return self.forward()

    def reset(self) -> None:
        """Back to the state before the first update."""
        self.value.fill_(self.initial_value)
        self.integral.fill_(self.initial_value)
        self.error_smoothed.zero_()
        self.cost_smoothed.zero_()
        self.cost_history.zero_()
        self.num_updates.zero_()

    def extra_repr(self) -> str:
        if self.fixed:
            return f"fixed={float(self.value)}"
        return (
            f"kp={self.kp}, ki={self.ki}, kd={self.kd}, threshold={self.threshold}, "
            f"p_smoothing={self.p_smoothing}, d_smoothing={self.d_smoothing}, delay={self.delay}, "
            f"ceiling={self.ceiling}, value={float(self.value):.4g}"
        )
