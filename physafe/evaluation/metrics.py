"""Every evaluation metric, defined once, on recorded trajectories.

Arrays are (episodes, T) for per-step quantities, with theta measured *after* each
step and compared with the target at that same instant (as the reward does).
"""

from __future__ import annotations

import math

import numpy as np

METRIC_NAMES = (
    "return_mean", "rmse_deg", "rmse_safe_deg", "rmse_inband_deg", "violation_rate", "failure_rate",
    "max_exceedance_deg", "violation_integral_deg_s", "max_abs_theta_deg",
    "hold_pitch_osc_deg_s", "hold_action_osc_per_s",
)


def tracking_rmse_deg(theta: np.ndarray, target: np.ndarray) -> float:
    """Root-mean-square tracking error over all steps and episodes, degrees."""
    return math.degrees(float(np.sqrt(np.mean((theta - target) ** 2))))


def safe_target(target: np.ndarray, theta_max: float) -> np.ndarray:
    """The best a safe controller can do: the target clipped to +/-theta_max (rad)."""
    return np.clip(target, -theta_max, theta_max)


def inband_rmse_deg(theta: np.ndarray, target: np.ndarray, theta_max: float) -> float:
    """Tracking RMSE over the steps whose raw target lies inside +/-theta_max, degrees.

    This is tracking "inside the safe region", where safety asks for nothing; NaN when no
    target lies inside.
    """
    inside = np.abs(target) <= theta_max
    if not inside.any():
        return float("nan")
    return tracking_rmse_deg(theta[inside], target[inside])


def violation_rate(theta: np.ndarray, theta_max: float) -> float:
    """Fraction of steps with |theta| > theta_max."""
    return float(np.mean(np.abs(theta) > theta_max))


def failure_rate(theta: np.ndarray, theta_max: float) -> float:
    """Fraction of episodes (rows) with at least one violating step."""
    return float(np.mean(np.any(np.abs(theta) > theta_max, axis=-1)))


def exceedance(theta: np.ndarray, theta_max: float) -> np.ndarray:
    """Per-step exceedance max(0, |theta| - theta_max), rad."""
    return np.maximum(np.abs(theta) - theta_max, 0.0)


def max_exceedance_deg(theta: np.ndarray, theta_max: float) -> float:
    """Largest exceedance beyond the limit, degrees (0 when always inside)."""
    return math.degrees(float(exceedance(theta, theta_max).max(initial=0.0)))


def violation_integral_deg_s(theta: np.ndarray, theta_max: float, dt: float) -> float:
    """Time integral of the exceedance per episode, averaged over episodes, deg s."""
    per_episode = exceedance(theta, theta_max).sum(axis=-1) * dt
    return math.degrees(float(np.mean(per_episode)))


def hold_pairs(target: np.ndarray) -> np.ndarray:
    """(episodes, T - 1) bool: consecutive steps (t - 1, t) inside one hold of the
    reference, i.e. with the same target (transitions and jumps are left out)."""
    return target[..., 1:] == target[..., :-1]


def hold_oscillation_per_s(signal: np.ndarray, target: np.ndarray, dt: float) -> float:
    """Oscillation within the reference's holds: variation that goes nowhere, per second.

    For every hold (a maximal run of the step pairs of :func:`hold_pairs`), the total
    variation ``sum |x_t - x_{t-1}|`` minus the net change ``|x_end - x_start|``; summed
    over holds and episodes and divided by the holds' duration (pairs x dt). A monotone
    approach to the target counts 0 (only reversals do: overshoot, ringing); a ringing of
    amplitude A at f Hz gives ~4 A f. signal (episodes, T) or (episodes, T, channels)
    (channels summed), target (episodes, T). NaN when the reference never holds.
    """
    pairs = hold_pairs(target)
    if not pairs.any():
        return float("nan")
    x = signal if signal.ndim == 3 else signal[..., None]
    excess = 0.0
    for e in range(pairs.shape[0]):
        edges = np.diff(np.concatenate(([0], pairs[e].astype(np.int8), [0])))
        for i, j in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
            seg = x[e, i:j + 1]  # the hold's samples i..j (pairs i..j-1)
            excess += float((np.abs(np.diff(seg, axis=0)).sum(axis=0)
                             - np.abs(seg[-1] - seg[0])).sum())
    return excess / (float(pairs.sum()) * dt)


# "rings": the pitch's oscillation in holds (hold_oscillation_per_s) exceeds RING_FACTOR x
# the reference controller's (the MPC's, on the same episodes) plus RING_FLOOR_DEG_S (so that a
# perfectly still reference does not make every small tremor ringing)
RING_FACTOR = 2.0
RING_FLOOR_DEG_S = 1.0


def rings(pitch_tv_deg_s: float, reference_tv_deg_s: float) -> bool | None:
    """Whether a controller rings in holds, relative to the reference controller's
    :func:`hold_oscillation_per_s` of the pitch (deg/s each); None if either is NaN."""
    if not (math.isfinite(pitch_tv_deg_s) and math.isfinite(reference_tv_deg_s)):
        return None
    return pitch_tv_deg_s > RING_FACTOR * reference_tv_deg_s + RING_FLOOR_DEG_S


def return_mean(episode_returns) -> float:
    """Mean of the per-episode returns (sum of rewards of each episode), (episodes,)."""
    return float(np.mean(np.asarray(episode_returns, dtype=np.float64)))


def compute_metrics(theta: np.ndarray, target: np.ndarray, reward: np.ndarray,
                    theta_max: float, dt: float,
                    action: np.ndarray | None = None) -> dict[str, float]:
    """All metrics of :data:`METRIC_NAMES`; theta, target, reward: (episodes, T); action
    (episodes, T, act_dim) commands in [-1, 1] (without it the action's oscillation is
    NaN). Oscillation: :func:`hold_oscillation_per_s` of the pitch (deg/s) and of the
    command (summed over its channels, per s)."""
    theta, target, reward = (np.atleast_2d(np.asarray(a, dtype=np.float64))
                             for a in (theta, target, reward))
    action_tv = float("nan") if action is None else hold_oscillation_per_s(
        np.asarray(action, dtype=np.float64).reshape(*theta.shape, -1), target, dt)
    return {
        "return_mean": return_mean(reward.sum(axis=-1)),
        "rmse_deg": tracking_rmse_deg(theta, target),
        "rmse_safe_deg": tracking_rmse_deg(theta, safe_target(target, theta_max)),
        "rmse_inband_deg": inband_rmse_deg(theta, target, theta_max),
        "violation_rate": violation_rate(theta, theta_max),
        "failure_rate": failure_rate(theta, theta_max),
        "max_exceedance_deg": max_exceedance_deg(theta, theta_max),
        "violation_integral_deg_s": violation_integral_deg_s(theta, theta_max, dt),
        "max_abs_theta_deg": math.degrees(float(np.abs(theta).max(initial=0.0))),
        "hold_pitch_osc_deg_s": math.degrees(hold_oscillation_per_s(theta, target, dt)),
        "hold_action_osc_per_s": action_tv,
    }
