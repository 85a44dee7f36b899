"""A physics screen for the safety lookahead: which samples can violate within H steps?

For every sample it bounds ``|theta|`` over *all* admissible voltages
(``|V_i| <= v_max``, any value in every control step) for the H lookahead steps. Where the
bound stays inside the limit, the lookahead's ReLU term and its gradient are exactly zero
whatever the policy does, so the unroll can skip the sample without changing the loss or
its gradient. The bound does not depend on the policy: it is computed once per rollout.

Soundness (why a skipped sample cannot contribute). Consider one micro-step of the
integrator (:func:`~physafe.dynamics.model.rk4_components`, step s = dt / substeps)
from a state known up to radii ``|theta - th_c| <= r_th``, ``|q - q_c| <= r_q``,
``|w_i - w_ic| <= r_wi`` around a *centre* (th_c, q_c, w0c, w1c), with voltages
``|V_i| <= V = v_max``; the centre moves with V = 0.

* Rotors. ``w' = (K V - w) / tau`` is affine, so every RK4 stage value is exactly
  ``alpha_j w + (1 - alpha_j) K V`` with alpha_1 = 1, alpha_2 = 1 + z/2,
  alpha_3 = 1 + alpha_2 z/2, alpha_4 = 1 + alpha_3 z (z = -s/tau), and the step ends at
  ``a w + (1 - a) K V``, a = 1 + z (alpha_1 + 2 alpha_2 + 2 alpha_3 + alpha_4) / 6. Its
  centre (V = 0) is ``alpha_j w_c``, so a stage's rotor speed lies within
  ``rho_j = |alpha_j| r_w + |1 - alpha_j| K V`` of the centre's.
* Pitch. At a stage with radii (r_th, r_q) and rotor radii rho_0j, rho_1j the derivative
  ``theta' = q`` is within r_q of the centre's, and
  ``q' = (Dt (F(w0) - F(w1)) - Dp q - Ksp sin theta) / Jp`` within
  ``(Dt L (rho_0j + rho_1j) + Dp r_q + Ksp r_th) / Jp``: the thrust F is L-Lipschitz
  (linear thrust, any reverse-thrust ratio in [0, 1]: L = Kpp) and sin is 1-Lipschitz
  (triangle inequality). The next stage's state ``base + c_j k_j`` (c = s/2, s/2, s) is
  then within ``r + c_j r_k`` of the centre's, and the step's result
  ``base + s/6 (k_1 + 2 k_2 + 2 k_3 + k_4)`` within ``r + s/6 (r_k1 + 2 r_k2 + 2 r_k3 +
  r_k4)``. By induction over stages and micro-steps, starting from radius 0 at the sample's
  own state, the true state stays within these radii of the centre trajectory. The radii
  do not depend on the state: they are computed once per (model, dt, substeps, H).
* End stop. It acts only when theta reaches +/-theta_stop after a micro-step. If
  ``|th_c| + r_th < theta_stop`` after every micro-step, neither the centre nor any true
  trajectory reaches it, so the stop is the identity on both and the argument above holds
  unchanged. Samples where this fails are never skipped.
* Floating point. The argument is for exact arithmetic; a sample is skipped only if the
  bound stays ``MARGIN`` (1e-3 rad) inside theta_max at every control step. The float32
  unroll differs from exact arithmetic by far less (a first-order count: < 100 roundings
  of size 2^-24 * |theta| <= 6e-8 rad per micro-step, < 3e-4 rad over 40 micro-steps), and
  ReLU(|theta| / theta_max - 1) is exactly 0, with gradient exactly 0, for
  ``|theta| < theta_max``. Non-finite states are never skipped. The screen's own centre
  trajectory is float64 (eager, or compiled with the model's floats as constants and
  Inductor's default strict floating point, no fast-math contraction): it differs from
  exact arithmetic by ~1e-14 rad, far inside the margin.

Quadratic thrust (``thrust_quadratic``) has no global Lipschitz constant, and two rotors
that differ (``K1_scale``, ``tau1_scale`` != 1) or Coulomb friction (``Dc`` > 0) are not
covered by the argument above (a dead zone is: it only shrinks |V|): the screen then skips
nothing (every sample is unrolled, as without it).
"""

from __future__ import annotations

import torch

from physafe.dynamics import Aero2Params
from physafe.dynamics.model import TORCH_OPS, compile_with_fallback, rk4_components

MARGIN = 1e-3  # rad kept between the bound and theta_max (float rounding, see above)


def reach_radii(p: Aero2Params, dt: float, substeps: int, horizon: int) -> list[float]:
    """Radius of theta around the zero-voltage trajectory after each micro-step, rad.

    Returns ``horizon * substeps`` floats: the worst-case deviation of theta over all
    voltage sequences with ``|V_i| <= v_max`` (see the module docstring).
    """
    s = dt / substeps
    z = -s / p.tau
    alpha = [1.0]
    for c in (0.5, 0.5, 1.0):
        alpha.append(1.0 + c * z * alpha[-1])
    a = 1.0 + z * (alpha[0] + 2 * alpha[1] + 2 * alpha[2] + alpha[3]) / 6.0
    kv = p.K * p.v_max
    lip = p.Kpp  # |F(a) - F(b)| <= Kpp |a - b| for linear thrust, any reverse ratio <= 1
    r_th = r_q = r_w = 0.0  # both rotors share one radius (same equations, same bounds)
    out = []
    for _ in range(horizon * substeps):
        st_th, st_q = r_th, r_q  # stage 1 state = the micro-step's start
        k_th, k_q = [], []
        for j in range(4):
            rho = abs(alpha[j]) * r_w + abs(1.0 - alpha[j]) * kv
            k_th.append(st_q)
            k_q.append((p.Dt * lip * 2.0 * rho + p.Dp * st_q + p.Ksp * st_th) / p.Jp)
            if j < 3:
                c = s if j == 2 else 0.5 * s
                st_th, st_q = r_th + c * k_th[j], r_q + c * k_q[j]
        r_th = r_th + s / 6.0 * (k_th[0] + 2 * k_th[1] + 2 * k_th[2] + k_th[3])
        r_q = r_q + s / 6.0 * (k_q[0] + 2 * k_q[1] + 2 * k_q[2] + k_q[3])
        r_w = abs(a) * r_w + abs(1.0 - a) * kv
        out.append(r_th)
    return out


def centre_micro_step(p: Aero2Params, dt: float, substeps: int):
    """One RK4 micro-step of ``dt / substeps`` s, ``(theta, q, w0, w1, v0, v1) -> state``
    on (B,) tensors: the model's own :func:`~physafe.dynamics.model.rk4_components` with
    one substep (the screen's centre trajectory runs it with zero voltages)."""

    def micro_step(theta, q, w0, w1, v0, v1):
        return rk4_components((theta, q, w0, w1), (v0, v1), p, dt / substeps, 1, TORCH_OPS)

    return micro_step


def theta_bound(x0: torch.Tensor, p: Aero2Params, dt: float, substeps: int,
                horizon: int, radii: list[float] | None = None, micro_step=None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Upper bounds on |theta| over all admissible voltages, float64.

    x0: (B, 4) SI states. Returns (B, horizon) bounds at the control steps h = 1..H and
    (B,) the largest bound over every micro-step (for the end-stop condition).
    radii: :func:`reach_radii` of the same arguments, if already computed.
    micro_step: :func:`centre_micro_step` of the same arguments, possibly compiled;
    built (eager) if None.
    """
    x = x0.detach().to(torch.float64)
    zero = torch.zeros_like(x[:, 0])
    state = tuple(x[:, i].contiguous() for i in range(4))
    if radii is None:
        radii = reach_radii(p, dt, substeps, horizon)
    if micro_step is None:
        micro_step = centre_micro_step(p, dt, substeps)
    bounds, peak = [], None
    for n, r in enumerate(radii):
        state = micro_step(*state, zero, zero)
        b = state[0].abs() + r
        peak = b if peak is None else torch.maximum(peak, b)
        if (n + 1) % substeps == 0:
            bounds.append(b)
    return torch.stack(bounds, dim=1), peak


def screen_covers(p: Aero2Params) -> bool:
    """Whether the soundness argument covers model ``p`` (else the screen skips nothing)."""
    return not (p.thrust_quadratic or p.K1_scale != 1.0 or p.tau1_scale != 1.0
                or p.Dc != 0.0)


def make_screen(p: Aero2Params, dt: float, substeps: int, horizon: int, theta_max: float,
                compile: bool = False):
    """:func:`could_violate` for fixed arguments as a function ``x0 (B, 4) -> (B,) bool``,
    with the reach radii computed once. ``compile=True`` compiles one RK4 micro-step
    (float64, any B) and calls it H * substeps times: ~2.5 ms instead of ~6 ms per
    4096-sample rollout here (compiling the whole screen as one graph ran in 2 ms but took
    ~15 s to trace, even from the on-disk cache)."""
    if not screen_covers(p):
        # effects the proof does not cover (issue 9's plant effects in an identified
        # model): skip nothing rather than risk an unsound skip
        return lambda x0: torch.ones(x0.shape[0], dtype=torch.bool, device=x0.device)
    radii = reach_radii(p, dt, substeps, horizon)
    bound_stop = theta_max - MARGIN
    micro_step = centre_micro_step(p, dt, substeps)
    if compile:
        # floats specialised (constants, as in a static compile): the screen's bits decide
        # only which samples are unrolled. The loss is the same either way (a skipped
        # sample is an exact zero, and so is an unrolled one that cannot violate); the
        # gradient only up to float summation order if the two screens ever disagree on a
        # sample at the margin (they agreed on every sample of a 1M-step run, whose numbers
        # came out bit for bit the same as with the eager screen)
        micro_step = compile_with_fallback(micro_step, dynamic=True, specialize_float=True)

    def screen(x0: torch.Tensor) -> torch.Tensor:
        bounds, peak = theta_bound(x0, p, dt, substeps, horizon, radii, micro_step)
        safe = (bounds < bound_stop).all(dim=1) & (peak < p.theta_stop)
        return ~safe  # NaN compares False: never skipped

    return screen


def could_violate(x0: torch.Tensor, p: Aero2Params, dt: float, substeps: int, horizon: int,
                  theta_max: float) -> torch.Tensor:
    """(B,) bool: False only where no admissible voltage sequence brings |theta| above
    ``theta_max`` within ``horizon`` control steps (proof in the module docstring)."""
    return make_screen(p, dt, substeps, horizon, theta_max)(x0)
