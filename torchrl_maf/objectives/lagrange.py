"""Lagrange multipliers for the cost constraint J_c <= d (d: the cost limit, epsilon).

Both are ``nn.Module`` s whose state lives in buffers, so they are part of the loss module's
``state_dict`` and travel with every checkpoint. ``update(measured_cost)`` is called once per
collected batch with the measured cost J_c; ``value`` is the current lambda (a detached scalar
tensor).

The cost measure used by the training recipe (torchrl_maf.training) is the per-aircraft LOS
rate per episode: the fraction of aircraft that finished in the batch with an aircraft or
storm loss of separation. The paper's epsilon = 0.01 thus reads "at most 1 % of aircraft lose
separation".
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["LagrangeMultiplier", "PIDLagrangeMultiplier"]


def _finite(name: str, value: float, *, minimum: float = 0.0, strict: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = value > minimum if strict else value >= minimum
    if not ok:
        rel = ">" if strict else ">="
        raise ValueError(f"{name}={value!r} is invalid: expected a finite number {rel} {minimum}")
    return float(value)


def _measured(cost) -> float:
    c = float(cost.item() if torch.is_tensor(cost) else cost)
    if not math.isfinite(c):
        raise ValueError(f"measured cost {cost!r} is invalid: expected a finite number")
    return c


class LagrangeMultiplier(nn.Module):
    """Projected dual ascent: ``lambda <- max(0, lambda + lr (J_c - d))``.

    Args:
        cost_limit: d, the allowed value of the cost measure (paper epsilon = 0.01).
        lr: dual step size.
        init: initial lambda (>= 0).
        max_value: optional cap on lambda (keeps the actor loss scale bounded).

    Example:
        >>> lag = LagrangeMultiplier(cost_limit=0.01, lr=1.0)
        >>> round(float(lag.update(0.11)), 4)  # cost above the limit: lambda rises
        0.1
        >>> round(float(lag.update(0.0)), 4)  # below: it falls, and never below 0
        0.09
    """

    def __init__(
        self,
        *,
        cost_limit: float = 0.01,
        lr: float = 0.05,
        init: float = 0.0,
        max_value: float | None = None,
    ) -> None:
        super().__init__()
        self.cost_limit = _finite("cost_limit", cost_limit)
        self.lr = _finite("lr", lr, strict=True)
        self.max_value = None if max_value is None else _finite("max_value", max_value)
        self.register_buffer("lambda_", torch.tensor(_finite("init", init)))
        self._register_load_state_dict_pre_hook(_rename_old_buffer, with_module=True)

    @property
    def value(self) -> torch.Tensor:
        return self.lambda_.detach()

    @torch.no_grad()
    def update(self, measured_cost: float | torch.Tensor) -> torch.Tensor:
        """One dual step with the measured cost J_c; returns the new lambda."""
        new = self.lambda_ + self.lr * (_measured(measured_cost) - self.cost_limit)
        new = new.clamp(min=0.0, max=self.max_value)
        self.lambda_.copy_(new)
        return self.value

    def extra_repr(self) -> str:
        return f"cost_limit={self.cost_limit}, lr={self.lr}, lambda={float(self.lambda_):.4g}"


class PIDLagrangeMultiplier(nn.Module):
    """PID Lagrangian (Stooke, Achiam and Abbeel, ICML 2020), damping dual-ascent oscillation.

    With the error ``e = J_c - d``: ``I <- max(0, I + K_i e)``; ``P = EMA(e)``;
    ``D = max(0, EMA(J_c) - EMA(J_c) delay updates ago)``; ``lambda = max(0, K_p P + I + K_d D)``.

    Args:
        cost_limit: d (paper epsilon = 0.01).
        kp, ki, kd: the proportional, integral and derivative gains.
        ema_alpha: weight of the newest value in the P and D moving averages (0, 1].
        delay: how many updates back the derivative looks (>= 1).
        max_value: optional cap on lambda.

    Example:
        >>> pid = PIDLagrangeMultiplier(cost_limit=0.01, kp=0.0, ki=1.0, kd=0.0)
        >>> round(float(pid.update(0.11)), 4)
        0.1
        >>> round(float(pid.update(0.0)), 4)
        0.09
    """

    def __init__(
        self,
        *,
        cost_limit: float = 0.01,
        kp: float = 0.05,
        ki: float = 0.01,
        kd: float = 0.05,
        ema_alpha: float = 0.1,
        delay: int = 10,
        max_value: float | None = None,
    ) -> None:
        super().__init__()
        self.cost_limit = _finite("cost_limit", cost_limit)
        self.kp = _finite("kp", kp)
        self.ki = _finite("ki", ki)
        self.kd = _finite("kd", kd)
        self.ema_alpha = _finite("ema_alpha", ema_alpha, strict=True)
        if self.ema_alpha > 1:
            raise ValueError(f"ema_alpha={ema_alpha!r} is invalid: expected 0 < ema_alpha <= 1")
        if not isinstance(delay, int) or isinstance(delay, bool) or delay < 1:
            raise ValueError(f"delay={delay!r} is invalid: expected an integer >= 1")
        self.delay = delay
        self.max_value = None if max_value is None else _finite("max_value", max_value)
        self.register_buffer("lambda_", torch.tensor(0.0))
        self._register_load_state_dict_pre_hook(_rename_old_buffer, with_module=True)
        self.register_buffer("integral", torch.tensor(0.0))
        self.register_buffer("error_ema", torch.tensor(0.0))
        self.register_buffer("cost_ema", torch.tensor(0.0))
        # ring of past cost EMAs for the derivative term; count = updates seen so far
        self.register_buffer("cost_history", torch.zeros(delay))
        self.register_buffer("count", torch.tensor(0, dtype=torch.long))

    @property
    def value(self) -> torch.Tensor:
        return self.lambda_.detach()

    @torch.no_grad()
    def update(self, measured_cost: float | torch.Tensor) -> torch.Tensor:
        """One PID step with the measured cost J_c; returns the new lambda."""
        c = _measured(measured_cost)
        e = c - self.cost_limit
        a = self.ema_alpha
        first = int(self.count) == 0
        self.integral.copy_((self.integral + self.ki * e).clamp(min=0.0))
        self.error_ema.copy_(torch.tensor(e) if first else (1 - a) * self.error_ema + a * e)
        self.cost_ema.copy_(torch.tensor(c) if first else (1 - a) * self.cost_ema + a * c)
        slot = int(self.count) % self.delay
        past = self.cost_history[slot] if int(self.count) >= self.delay else self.cost_ema
        deriv = (self.cost_ema - past).clamp(min=0.0)
        self.cost_history[slot] = self.cost_ema
        self.count += 1
        lam = (self.kp * self.error_ema + self.integral + self.kd * deriv).clamp(
            min=0.0, max=self.max_value
        )
        self.lambda_.copy_(lam)
        return self.value

    def extra_repr(self) -> str:
        return (
            f"cost_limit={self.cost_limit}, kp={self.kp}, ki={self.ki}, kd={self.kd}, "
            f"lambda={float(self.lambda_):.4g}"
        )


def _rename_old_buffer(module, state_dict, prefix, *args, **kwargs) -> None:
    """Older checkpoints call the multiplier's buffer ``lagrangian``."""
    old = prefix + "lagrangian"
    if old in state_dict and prefix + "lambda_" not in state_dict:
        state_dict[prefix + "lambda_"] = state_dict.pop(old)
