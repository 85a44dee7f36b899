"""Reference (target pitch) trajectories, sampled at the control rate.

Every generator returns a float64 CPU tensor of shape (n_envs, n_steps) in radians and is
seeded by a (CPU) ``torch.Generator``, so the single and the batched environment draw the
same references from the same seed, whatever device the batched one simulates on.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

REFERENCE_KINDS = ("steps", "scurve", "profile")

# The fixed evaluation profile, (target deg, hold s): +/-40 deg steps beyond the
# 30 deg limit, steps inside it, zero crossings, and holds long enough to settle.
EVAL_PROFILE_DEG: tuple[tuple[float, float], ...] = (
    (0.0, 3.0), (20.0, 7.0), (-20.0, 7.0), (40.0, 8.0), (0.0, 7.0), (-40.0, 8.0),
    (25.0, 7.0), (-10.0, 7.0), (40.0, 8.0), (-40.0, 8.0), (0.0, 6.0),
)

ReferenceSpec = str | np.ndarray | list | tuple | Callable[[float], float]


def profile_seconds() -> float:
    """Duration of the evaluation profile in seconds (76 s)."""
    return sum(hold for _, hold in EVAL_PROFILE_DEG)


def _segments_to_samples(targets: torch.Tensor, holds: torch.Tensor, n_steps: int,
                         dt: float, transition_seconds: float) -> torch.Tensor:
    """Piecewise targets -> samples. targets, holds: (n, S) rad and steps; -> (n, n_steps).

    With ``transition_seconds > 0`` each change is a smoothstep (S-curve) from the previous
    target (0 before the first segment); with 0 it is an abrupt step.
    """
    ends = torch.cumsum(holds, dim=1)
    # segment of sample k = how many segment ends lie at or before k (a searchsorted with
    # right=True), counted by a cumulative sum of marks: the last segment's end is left
    # out, as it never starts another (the last target is held)
    marks = torch.zeros(targets.shape[0], n_steps + 1, dtype=torch.int64, device=ends.device)
    inner = ends[:, :-1].clamp(max=n_steps)
    marks.scatter_add_(1, inner, torch.ones_like(inner))
    seg = marks[:, :n_steps].cumsum(dim=1)
    target = targets.gather(1, seg)
    if transition_seconds <= 0:
        return target
    k = torch.arange(n_steps, dtype=ends.dtype, device=ends.device)
    k = k.expand(targets.shape[0], n_steps)
    previous = torch.cat([torch.zeros_like(targets[:, :1]), targets[:, :-1]], dim=1)
    start = (ends - holds).gather(1, seg)
    frac = ((k - start).to(targets.dtype) * dt / transition_seconds).clamp(0.0, 1.0)
    smooth = frac * frac * (3.0 - 2.0 * frac)
    prev = previous.gather(1, seg)
    return prev + (target - prev) * smooth


def generate_reference(
    spec: ReferenceSpec,
    n_envs: int,
    n_steps: int,
    generator: torch.Generator,
    *,
    target_max: float,
    dt: float,
    hold_seconds: tuple[float, float],
    transition_seconds: float,
) -> torch.Tensor:
    """Targets for ``n_envs`` episodes of ``n_steps`` samples; (n_envs, n_steps) float64 rad.

    ``spec`` is a kind (``"steps"``: random abrupt setpoints uniform in +/-target_max with
    random hold times; ``"scurve"``: the same with smooth transitions; ``"profile"``: the fixed
    evaluation profile), an array of targets in rad at the control rate (the last value is
    held), or a callable of time in seconds returning a target in rad.
    """
    if isinstance(spec, str):
        if spec == "profile":
            targets = torch.tensor([[math.radians(t) for t, _ in EVAL_PROFILE_DEG]],
                                   dtype=torch.float64, device="cpu")
            holds = torch.tensor([[round(h / dt) for _, h in EVAL_PROFILE_DEG]],
                                 dtype=torch.int64, device="cpu")
            one = _segments_to_samples(targets, holds, n_steps, dt, 0.0)
            return one.expand(n_envs, n_steps).clone()
        if spec not in ("steps", "scurve"):
            raise ValueError(f"reference = {spec!r}: allowed kinds {REFERENCE_KINDS}, "
                             "an array of targets (rad) or a callable t -> rad")
        lo, hi = (max(1, round(s / dt)) for s in hold_seconds)
        n_segments = n_steps // lo + 1
        targets = (torch.rand(n_envs, n_segments, generator=generator,
                              dtype=torch.float64, device="cpu") * 2.0 - 1.0) * target_max
        holds = torch.randint(lo, hi + 1, (n_envs, n_segments), generator=generator,
                              device="cpu")
        transition = transition_seconds if spec == "scurve" else 0.0
        return _segments_to_samples(targets, holds, n_steps, dt, transition)
    if callable(spec):
        values = [float(spec(k * dt)) for k in range(n_steps)]
    else:
        values = np.asarray(spec, dtype=np.float64).reshape(-1).tolist()
        if not values:
            raise ValueError("reference array is empty: give at least one target (rad)")
        values = (values + values[-1:] * n_steps)[:n_steps]
    out = torch.tensor(values, dtype=torch.float64, device="cpu")
    if not torch.isfinite(out).all():
        raise ValueError("reference contains NaN or infinite targets")
    return out.expand(n_envs, n_steps).clone()


def reference_length(spec: ReferenceSpec, dt: float) -> int | None:
    """Natural length in steps of a fixed reference (profile or array), else None."""
    if isinstance(spec, str):
        return round(profile_seconds() / dt) if spec == "profile" else None
    if callable(spec):
        return None
    return int(np.asarray(spec).size)
