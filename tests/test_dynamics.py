"""Proof of the Aero 2 physics (physafe.dynamics) against independent references.

References used here are not the code under test: SciPy's DOP853 integrating f(x, u),
the plant's published numbers (sources in physafe/dynamics/params.py), closed-form
linear-oscillator results and finite differences (torch.autograd.gradcheck).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from physafe.dynamics import CONTROL_DT, SUBSTEPS, Aero2Params, f, rk4_components, rk4_step

P = Aero2Params()
# Per-component scale of the state (theta, theta_dot, omega0, omega1): compares rotor
# speeds (hundreds of rad/s) and the pitch (fractions of a rad) on one footing.
STATE_SCALE = np.array([P.theta_stop, 3.0, P.omega_max, P.omega_max])


def scipy_trajectory(x0, voltages, p=P, dt=CONTROL_DT, rtol=1e-10, atol=1e-12):
    """States at every control step from DOP853 on f with zero-order-hold voltages."""
    xs = [np.asarray(x0, dtype=np.float64)]
    for u in np.asarray(voltages, dtype=np.float64):
        sol = solve_ivp(lambda _t, y, u=u: f(y, u, p), (0.0, dt), xs[-1], method="DOP853",
                        rtol=rtol, atol=atol)
        assert sol.success, sol.message
        xs.append(sol.y[:, -1])
    return np.array(xs)


def rk4_trajectory(x0, voltages, p=P, dt=CONTROL_DT, substeps=SUBSTEPS):
    xs = [np.asarray(x0, dtype=np.float64)]
    for u in np.asarray(voltages, dtype=np.float64):
        xs.append(rk4_step(xs[-1], u, p, dt, substeps))
    return np.array(xs)


# --------------------------------------------------------------------------------------
# 1. RK4 against SciPy
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_rk4_matches_scipy_dop853(seed):
    rng = np.random.default_rng(seed)
    x0 = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.3, 0.3),
                   rng.uniform(-60.0, 60.0), rng.uniform(-60.0, 60.0)])
    voltages = rng.uniform(-6.0, 6.0, size=(30, 2))  # 3 s, small voltages
    ref = scipy_trajectory(x0, voltages)
    got = rk4_trajectory(x0, voltages)
    # Far from the 70 deg end stop, so the comparison is of the smooth ODE only.
    assert np.abs(ref[:, 0]).max() < math.radians(30.0)
    err = np.abs(got - ref)
    # Observed: theta ~7e-9 rad, theta_dot ~4e-8 rad/s, rotors ~1e-4 rad/s (the rotor lag
    # h/tau = 0.12 per micro-step is the stiffest part; 1e-4 of 456 rad/s is 2e-7).
    assert err[:, 0].max() < 1e-6, err[:, 0].max()
    assert err[:, 1].max() < 1e-6, err[:, 1].max()
    assert err[:, 2:].max() < 1e-3, err[:, 2:].max()


def test_rk4_matches_scipy_with_mismatched_thrust():
    """The optional quadratic / weak-reverse thrust of a mismatched plant, same check."""
    p = P.replace(thrust_quadratic=True, reverse_thrust_ratio=0.6)
    rng = np.random.default_rng(7)
    voltages = rng.uniform(-8.0, 8.0, size=(20, 2))
    x0 = np.array([0.05, 0.0, 10.0, -10.0])
    ref = scipy_trajectory(x0, voltages, p)
    got = rk4_trajectory(x0, voltages, p)
    assert np.abs(ref[:, 0]).max() < math.radians(30.0)
    assert np.abs(got[:, 0] - ref[:, 0]).max() < 1e-6
    assert np.abs(got[:, 1] - ref[:, 1]).max() < 1e-6


# --------------------------------------------------------------------------------------
# 2. Order of accuracy
# --------------------------------------------------------------------------------------
def test_rk4_convergence_order_is_four():
    rng = np.random.default_rng(11)
    x0 = np.array([0.1, 0.0, 0.0, 0.0])
    voltages = rng.uniform(-8.0, 8.0, size=(10, 2))
    ref = scipy_trajectory(x0, voltages, rtol=1e-13, atol=1e-14)[-1]
    substeps = np.array([2, 4, 8, 16, 32])
    errors = []
    for n in substeps:
        final = rk4_trajectory(x0, voltages, substeps=int(n))[-1]
        errors.append(np.max(np.abs(final - ref) / STATE_SCALE))
    h = CONTROL_DT / substeps
    slope = np.polyfit(np.log(h), np.log(errors), 1)[0]
    assert 3.5 < slope < 4.5, (slope, errors)
    assert all(a > b for a, b in zip(errors, errors[1:])), errors


# --------------------------------------------------------------------------------------
# 3. Physics sanity against the note's numbers
# --------------------------------------------------------------------------------------
def free_oscillation(theta0_deg=2.0, seconds=45.0, dt=0.01):
    state = (math.radians(theta0_deg), 0.0, 0.0, 0.0)
    theta = [state[0]]
    for _ in range(round(seconds / dt)):
        state = rk4_components(state, (0.0, 0.0), P, dt, 1)
        theta.append(state[0])
    return np.arange(len(theta)) * dt, np.array(theta)


def measure_oscillation(t, theta):
    """(natural frequency, damping ratio) from zero crossings and successive peaks."""
    s = np.sign(theta)
    i = np.nonzero(s[:-1] * s[1:] < 0)[0]
    crossings = t[i] - theta[i] * (t[i + 1] - t[i]) / (theta[i + 1] - theta[i])
    period = 2.0 * np.mean(np.diff(crossings))
    k = np.nonzero((theta[1:-1] > theta[:-2]) & (theta[1:-1] >= theta[2:]))[0] + 1
    y0, y1, y2 = theta[k - 1], theta[k], theta[k + 1]
    peaks = y1 + 0.125 * (y0 - y2) ** 2 / (2 * y1 - y0 - y2)  # parabolic vertex
    delta = np.mean(np.log(peaks[:-1] / peaks[1:]))  # log decrement per period
    zeta = delta / math.sqrt(4 * math.pi**2 + delta**2)
    wn = 2 * math.pi / period / math.sqrt(1 - zeta**2)
    assert len(crossings) >= 10 and len(peaks) >= 5
    return wn, zeta


def test_free_oscillation_frequency_and_damping():
    wn, zeta = measure_oscillation(*free_oscillation())
    assert wn == pytest.approx(P.natural_frequency, rel=1e-3)
    assert zeta == pytest.approx(P.damping_ratio, rel=1e-3)
    # The note: wn = sqrt(Ksp/Jp) = 0.938 rad/s (period 6.7 s), damping ratio 0.024.
    assert wn == pytest.approx(0.938, abs=5e-4)
    assert zeta == pytest.approx(0.024, abs=5e-4)
    assert 2 * math.pi / wn == pytest.approx(6.7, abs=0.05)
    assert P.natural_frequency == pytest.approx(math.sqrt(0.0204 / 0.0232))
    assert P.damping_ratio == pytest.approx(1.04e-3 / (2 * math.sqrt(0.0204 * 0.0232)))


def test_differential_voltage_equilibrium_near_40_deg():
    dv = 16.3  # V0 = +8.15, V1 = -8.15 (the note: holding 40 deg needs 16.3 V)
    s = P.Dt * P.Kpp * P.K * dv / P.Ksp  # Ksp sin(theta) = Dt Kpp K (V0 - V1)
    theta_eq = math.asin(s)
    assert math.degrees(theta_eq) == pytest.approx(40.0, abs=0.1)
    # Rotor difference that holds 40 deg: Ksp sin(40 deg) / (Dt Kpp) = 310 rad/s.
    assert P.Ksp * math.sin(math.radians(40)) / (P.Dt * P.Kpp) == pytest.approx(310, abs=1)
    damped = P.replace(Dp=0.05)  # zeta ~ 1.15: settles without ringing
    state = (0.0, 0.0, 0.0, 0.0)
    for _ in range(600):  # 60 s
        state = rk4_components(state, (8.15, -8.15), damped, CONTROL_DT, SUBSTEPS)
    assert abs(math.degrees(state[0] - theta_eq)) < 0.5
    assert abs(math.degrees(state[0] - theta_eq)) < 1e-3  # in fact exact to roundoff
    assert abs(state[1]) < 1e-6
    assert state[2] == pytest.approx(P.K * 8.15) and state[3] == pytest.approx(-P.K * 8.15)


def test_full_voltage_reaches_but_never_passes_end_stop():
    state, thetas = (0.0, 0.0, 0.0, 0.0), []
    for _ in range(200):  # 20 s at full differential voltage
        state = rk4_components(state, (24.0, -24.0), P, CONTROL_DT, SUBSTEPS)
        thetas.append(state[0])
        assert state[0] <= P.theta_stop
        if state[0] == P.theta_stop:
            assert state[1] <= 0.0  # the outward rate was removed
    thetas = np.array(thetas)
    assert thetas.max() == P.theta_stop  # it does get there (twice Ksp of torque)
    assert np.isclose(thetas[-50:], P.theta_stop).all()  # and it stays pinned
    # The same for the other direction, arrays and tensors.
    x = np.zeros((1, 4))
    xt = torch.zeros(1, 4, dtype=torch.float64)
    for _ in range(200):
        x = rk4_step(x, np.array([[-24.0, 24.0]]))
        xt = rk4_step(xt, torch.tensor([[-24.0, 24.0]], dtype=torch.float64))
        assert x[0, 0] >= -P.theta_stop and xt[0, 0] >= -P.theta_stop
    assert x[0, 0] == -P.theta_stop and float(xt[0, 0]) == -P.theta_stop


def test_note_timing_from_rest_at_full_voltage():
    """The note: from rest at full differential voltage, 30 deg after ~0.97 s at ~68 deg/s."""
    dt = 0.001
    state, t = (0.0, 0.0, 0.0, 0.0), 0.0
    while state[0] < math.radians(30.0):
        state = rk4_components(state, (24.0, -24.0), P, dt, 1)
        t += dt
    assert t == pytest.approx(0.97, abs=0.02)
    assert math.degrees(state[1]) == pytest.approx(68.0, abs=2.0)
    # "Reversing fully at that moment still peaks near 62 deg about 0.73 s later."
    t_reverse, peak = t, state[0]
    while state[1] > 0:
        state = rk4_components(state, (-24.0, 24.0), P, dt, 1)
        t += dt
        peak = max(peak, state[0])
    assert math.degrees(peak) == pytest.approx(62.0, abs=1.5)
    assert t - t_reverse == pytest.approx(0.73, abs=0.03)


def test_voltage_saturation():
    x = np.array([0.1, 0.2, 30.0, -40.0])
    np.testing.assert_array_equal(rk4_step(x, np.array([100.0, -1e6])),
                                  rk4_step(x, np.array([24.0, -24.0])))
    np.testing.assert_array_equal(f(x, np.array([30.0, 0.0])), f(x, np.array([24.0, 0.0])))


@pytest.mark.parametrize("w", [(120.0, -80.0), (-150.0, 60.0), (0.0, 300.0)])
@pytest.mark.parametrize("quadratic, ratio", [(False, 1.0), (True, 1.0), (False, 0.5),
                                              (True, 0.6)])
def test_f_matches_hand_written_equations(w, quadratic, ratio):
    """The note's equations, written out independently (incl. the mismatch options)."""
    p = P.replace(thrust_quadratic=quadratic, reverse_thrust_ratio=ratio)
    x = np.array([0.3, -0.4, w[0], w[1]])
    u = np.array([5.0, -3.0])

    def thrust(om):
        force = p.kf * om * abs(om) if quadratic else p.Kpp * om
        return ratio * force if om < 0 else force  # reverse thrust is the weaker one

    jp_qdot = p.Dt * (thrust(x[2]) - thrust(x[3])) - p.Dp * x[1] - p.Ksp * math.sin(x[0])
    expected = [x[1], jp_qdot / p.Jp, (p.K * u[0] - x[2]) / p.tau, (p.K * u[1] - x[3]) / p.tau]
    np.testing.assert_allclose(f(x, u, p), expected, rtol=1e-14)


# --------------------------------------------------------------------------------------
# 4. Differentiability
# --------------------------------------------------------------------------------------
def unroll(x0, voltages, steps=3):
    x = x0
    for k in range(steps):
        x = rk4_step(x, voltages[k])
    return x


def test_gradcheck_three_step_unroll_float64():
    x0 = torch.tensor([0.2, -0.3, 50.0, -20.0], dtype=torch.float64, requires_grad=True)
    volts = torch.tensor([[6.0, -4.0], [10.0, 2.0], [-3.0, 8.0]], dtype=torch.float64,
                         requires_grad=True)
    assert torch.autograd.gradcheck(unroll, (x0, volts), eps=1e-6, atol=1e-6, rtol=1e-4)
    # Batched inputs (the lookahead's use) too.
    xb = torch.tensor([[0.1, 0.0, 0.0, 0.0], [-0.4, 0.5, 100.0, 80.0]], dtype=torch.float64,
                      requires_grad=True)
    vb = torch.tensor([[[5.0, 1.0], [-2.0, 3.0]], [[7.0, -7.0], [0.5, 0.0]],
                       [[1.0, 9.0], [-12.0, 4.0]]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(unroll, (xb, vb), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_float32_runs_and_gradient_agrees_with_float64():
    x64 = torch.tensor([0.2, -0.3, 50.0, -20.0], dtype=torch.float64, requires_grad=True)
    v64 = torch.tensor([[6.0, -4.0], [10.0, 2.0], [-3.0, 8.0]], dtype=torch.float64,
                       requires_grad=True)
    x32 = x64.detach().float().requires_grad_()
    v32 = v64.detach().float().requires_grad_()
    out64, out32 = unroll(x64, v64), unroll(x32, v32)
    assert out32.dtype == torch.float32
    torch.testing.assert_close(out32.double(), out64.detach(), rtol=1e-5, atol=1e-5)
    g64 = torch.autograd.grad(out64[0], (x64, v64))
    g32 = torch.autograd.grad(out32[0], (x32, v32))
    for a, b in zip(g32, g64):
        torch.testing.assert_close(a.double(), b, rtol=1e-4, atol=1e-7)


def test_gradient_at_and_beyond_saturation():
    """Documents torch.clamp: the gradient passes at exactly +/-v_max, is zero beyond.

    torch.clamp's backward keeps the gradient where min <= x <= max (inclusive), so a
    voltage sitting exactly on the +24 V limit still gets the unsaturated derivative;
    anything above gets zero. The safety lookahead can thus push a saturated command
    back inside, but only from the boundary itself.
    """
    x0 = torch.tensor([0.1, 0.0, 0.0, 0.0], dtype=torch.float64)

    def dtheta_dv0(v0):
        v = torch.tensor([v0, 0.0], dtype=torch.float64, requires_grad=True)
        (g,) = torch.autograd.grad(rk4_step(x0, v)[0], v)
        return float(g[0])

    inside, at_limit, beyond = dtheta_dv0(23.999), dtheta_dv0(24.0), dtheta_dv0(24.5)
    assert inside > 0
    assert at_limit == pytest.approx(inside, rel=1e-4)  # gradient passes at the boundary
    assert beyond == 0.0
    assert dtheta_dv0(-24.0) == pytest.approx(dtheta_dv0(-23.999), rel=1e-4)
    assert dtheta_dv0(-30.0) == 0.0


def test_gradient_is_zero_through_end_stop():
    """Pinned at the stop and pushing outward, theta does not respond to small changes."""
    x0 = torch.tensor([P.theta_stop, 0.0, 400.0, -400.0], dtype=torch.float64,
                      requires_grad=True)
    v = torch.tensor([24.0, -24.0], dtype=torch.float64, requires_grad=True)
    out = rk4_step(x0, v)
    assert out[0].item() == P.theta_stop
    g_x, g_v = torch.autograd.grad(out[0], (x0, v))
    assert torch.all(g_x == 0) and torch.all(g_v == 0)


# --------------------------------------------------------------------------------------
# 5. One implementation for floats, NumPy and torch
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("params", [
    P,
    P.replace(thrust_quadratic=True),
    P.replace(reverse_thrust_ratio=0.5, Ksp=0.013, Dp=0.00172),
])
def test_floats_numpy_torch_agree(params):
    rng = np.random.default_rng(5)
    states = np.column_stack([
        rng.uniform(-1.0, 1.0, 64), rng.uniform(-2.0, 2.0, 64),
        rng.uniform(-456.0, 456.0, 64), rng.uniform(-456.0, 456.0, 64)])
    states[:4, 0] = [params.theta_stop, -params.theta_stop, 1.2, -1.2]  # at / near the stop
    states[:4, 1] = [1.0, -1.0, 2.0, -2.0]
    volts = rng.uniform(-30.0, 30.0, (64, 2))  # includes saturated voltages
    volts[:4] = [[24.0, -24.0], [-24.0, 24.0], [24.0, -24.0], [-24.0, 24.0]]
    out_np = rk4_step(states, volts, params)
    out_t = rk4_step(torch.from_numpy(states), torch.from_numpy(volts), params).numpy()
    out_f = np.array([rk4_components(tuple(float(v) for v in s), tuple(float(v) for v in u),
                                     params) for s, u in zip(states, volts)])
    assert out_f.dtype == np.float64
    hit_stop = np.abs(out_np[:, 0]) == params.theta_stop
    assert hit_stop[:4].any()  # the end-stop branch is exercised
    np.testing.assert_allclose(out_np, out_f, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out_t, out_f, rtol=1e-12, atol=1e-12)
    # f, too, on NumPy and torch.
    np.testing.assert_allclose(
        f(torch.from_numpy(states), torch.from_numpy(volts), params).numpy(),
        f(states, volts, params), rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------
def test_rk4_step_rejects_bad_dt_and_substeps():
    x, u = np.zeros(4), np.zeros(2)
    with pytest.raises(ValueError, match=r"dt = 0\.0"):
        rk4_step(x, u, dt=0.0)
    with pytest.raises(ValueError, match=r"dt = -0\.1"):
        rk4_step(x, u, dt=-0.1)
    with pytest.raises(ValueError, match=r"dt = nan"):
        rk4_step(x, u, dt=float("nan"))
    with pytest.raises(ValueError, match=r"substeps = 0"):
        rk4_step(x, u, substeps=0)
    with pytest.raises(ValueError, match=r"substeps = 2\.5"):
        rk4_step(x, u, substeps=2.5)


def test_params_reject_bad_values():
    with pytest.raises(ValueError, match=r"Aero2Params\.Jp = 0\.0"):
        Aero2Params(Jp=0.0)
    with pytest.raises(ValueError, match=r"Aero2Params\.Dp = -0\.001"):
        Aero2Params(Dp=-1e-3)
    with pytest.raises(ValueError, match=r"Aero2Params\.Ksp = nan"):
        Aero2Params(Ksp=float("nan"))
    with pytest.raises(ValueError, match=r"reverse_thrust_ratio = 1\.5"):
        Aero2Params(reverse_thrust_ratio=1.5)
    with pytest.raises(ValueError, match=r"unknown Aero2Params field\(s\) \['Jx'\]"):
        P.replace(Jx=1.0)


@pytest.mark.compile
@pytest.mark.slow
def test_compiled_integrator_matches_eager():
    """torch.compile'd RK4 (what every shipped paper config uses) equals the eager one,
    end stop and saturation included."""
    import warnings

    from torch._dynamo.utils import counters

    from physafe.dynamics.model import torch_integrator

    compiled = torch_integrator(Aero2Params(), CONTROL_DT, SUBSTEPS, compile=True)
    counters.clear()
    g = torch.Generator().manual_seed(0)
    n = 32
    theta = (torch.rand(n, generator=g) * 2 - 1) * 1.3  # up to ~75 deg: the stop is hit
    state = (theta, torch.randn(n, generator=g) * 3, torch.randn(n, generator=g) * 300,
             torch.randn(n, generator=g) * 300)
    volts = (torch.randn(n, generator=g) * 30, torch.randn(n, generator=g) * 30)  # saturate
    eager = torch_integrator(P, CONTROL_DT, SUBSTEPS)(*state, *volts)
    with torch.no_grad(), warnings.catch_warnings():
        # a failed compile falls back to eager with this warning: here it must fail the test
        warnings.filterwarnings("error", message="torch.compile failed")
        got = compiled(*state, *volts)
    assert counters["stats"]["unique_graphs"] >= 1  # dynamo really compiled a graph
    for a, b in zip(got, eager):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    assert (got[0].abs() >= P.theta_stop - 1e-6).any()
