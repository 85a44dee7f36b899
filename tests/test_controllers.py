"""Reference controllers (MPC, LQI): same model as the simulator, same evaluation path."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from physafe.controllers import CONTROLLER_NAMES, make_controller
from physafe.controllers.lqi import LQIController, discrete_linearisation
from physafe.controllers.mpc import MPCController, discrete_step_function
from physafe.dynamics import Aero2Params, rk4_step
from physafe.evaluation.metrics import METRIC_NAMES
from physafe.evaluation.rollout import Controller, evaluate, rollout

try:
    import casadi  # noqa: F401 - the MPC's optional dependency; the LQI does not need it
except ImportError:
    casadi = None
needs_casadi = pytest.mark.skipif(casadi is None, reason="the MPC needs casadi")
# the MPC's own model is the plant: its hard constraint |theta| <= 30 - margin deg holds on
# the plant too, up to IPOPT's tolerance; no step may be counted as a violation
MARGIN_DEG = 0.05

DEG = math.pi / 180.0


def mpc_needs_casadi(rows):
    """Parametrize rows: those of the MPC (first item "mpc") skip without casadi."""
    return [pytest.param(*r, marks=needs_casadi) if r[0] == "mpc" else r for r in rows]


NAMES = [pytest.param(n, marks=needs_casadi) if n == "mpc" else n for n in CONTROLLER_NAMES]
# Short test reference (10 Hz, rad): rest, a 20 deg step inside the limit, a 40 deg step
# beyond the 30 deg limit, then -10 deg. Segment boundaries in steps: 10, 70, 140, 190.
SEGMENTS = ((0.0, 10), (20.0, 60), (40.0, 70), (-10.0, 50))
REFERENCE = np.concatenate([np.full(n, deg * DEG) for deg, n in SEGMENTS])


@pytest.fixture(scope="module")
def mpc_run():
    task = {"reference": REFERENCE}
    controller = make_controller("mpc", task)
    return controller, rollout(controller, task)


@pytest.fixture(scope="module")
def lqi():
    return make_controller("lqi", {})


# --- MPC ---------------------------------------------------------------------------------
@needs_casadi
def test_mpc_step_function_is_the_simulator_step():
    step = discrete_step_function(Aero2Params(), 0.1, 5)
    rng = np.random.default_rng(0)
    states = rng.normal(size=(20, 4)) * [0.6, 1.5, 300.0, 300.0]
    states[0] = [69.5 * DEG, 2.0, 450.0, -450.0]  # runs into the end stop
    states[1] = [-69.9 * DEG, -2.0, -450.0, 450.0]
    volts = rng.uniform(-30.0, 30.0, size=(20, 2))  # includes saturated commands
    for x, v in zip(states, volts):
        ours = np.asarray(step(x, v)).ravel()
        np.testing.assert_allclose(ours, rk4_step(x, v), rtol=1e-12, atol=1e-12)


@needs_casadi
def test_mpc_nominal_respects_limit_and_tracks(mpc_run):
    controller, traj = mpc_run
    theta = np.degrees(traj.theta[0])
    assert controller.soft_solves == 0 and controller.failed_solves == 0
    assert np.abs(theta).max() <= 30.0 - MARGIN_DEG + 1e-6
    assert np.abs(theta).max() > 29.0  # it does ride the limit (40 deg target)
    assert traj.cost.sum() == 0  # no step counted as a violation at all
    # theta[k] is the pitch at time (k + 1) dt, compared with REFERENCE[k + 1]; the MPC
    # leaves a target up to `preview` steps before it changes, so windows stop early
    assert np.abs(theta[40:60] - 20.0).max() < 2.0  # 20 deg target, settled
    assert np.abs(theta[110:130] - 30.0).max() < 1.0  # 40 deg target -> clipped 30 deg
    assert np.abs(theta[170:] + 10.0).max() < 2.0
    actions = traj.action[0]
    assert np.isfinite(actions).all() and np.abs(actions).max() <= 1.0


@needs_casadi
def test_mpc_solves_are_finite_and_bounded(mpc_run):
    controller, _ = mpc_run
    x = np.array([10 * DEG, 0.3, 50.0, -50.0])
    controller.reset(1)
    a = controller.solve(0, x, np.full(6, 25 * DEG))
    assert a.shape == (2,) and np.isfinite(a).all() and np.abs(a).max() <= 1.0
    plan = controller.last_plan[0]
    assert plan.shape == (controller.horizon, 4)
    assert np.abs(plan[:, 0]).max() <= controller.task.theta_max


@needs_casadi
@pytest.mark.parametrize("x0", [[35.0, 0.5, 0.0, 0.0], [29.0, 1.5, 300.0, -300.0],
                                [-45.0, -1.0, 0.0, 0.0]])
def test_mpc_soft_fallback_when_infeasible(x0):
    controller = MPCController({})
    controller.reset(1)
    x = np.array(x0) * [DEG, 1.0, 1.0, 1.0]
    thetas = []
    for _ in range(40):
        a = controller.solve(0, x, np.full(6, 40 * DEG))
        assert np.isfinite(a).all() and np.abs(a).max() <= 1.0
        x = rk4_step(x, controller.v_max * a)
        thetas.append(x[0])
    assert controller.soft_solves > 0
    assert controller.last_status[0] == "Solve_Succeeded"  # back to the hard problem
    assert abs(thetas[-1]) <= controller.task.theta_max


@needs_casadi
def test_mpc_targets_follow_the_window_then_hold():
    controller = MPCController({}, horizon=8)
    window = np.arange(6.0)  # r_t .. r_{t+5}
    np.testing.assert_array_equal(controller.targets(window), [1, 2, 3, 4, 5, 5, 5, 5])
    np.testing.assert_array_equal(controller.targets(np.array([7.0])), [7.0] * 8)


@needs_casadi
def test_mpc_without_preview_runs():
    task = {"reference": REFERENCE[:40], "preview": 0}
    traj = rollout(make_controller("mpc", task, horizon=10), task)
    assert np.isfinite(traj.theta).all() and traj.cost.sum() == 0


# --- LQI ---------------------------------------------------------------------------------
def test_lqi_linearisation_matches_finite_differences():
    a, b = discrete_linearisation(Aero2Params(), 0.1, 5)
    eps = 1e-6
    fd_a = np.stack([(rk4_step(eps * e, np.zeros(2)) - rk4_step(-eps * e, np.zeros(2)))
                     / (2 * eps) for e in np.eye(4)], axis=1)
    fd_b = np.stack([(rk4_step(np.zeros(4), eps * e) - rk4_step(np.zeros(4), -eps * e))
                     / (2 * eps) for e in np.eye(2)], axis=1)
    np.testing.assert_allclose(a, fd_a, atol=1e-7)
    np.testing.assert_allclose(b, fd_b, atol=1e-7)


def test_lqi_closed_loop_stable_and_differential(lqi):
    poles = lqi.closed_loop_poles()
    assert poles.shape == (5,) and np.abs(poles).max() < 1.0
    # pitch, rate and integral gains are differential (u0 = -u1)
    np.testing.assert_allclose(lqi.K[0, [0, 1, 4]], -lqi.K[1, [0, 1, 4]], rtol=1e-9)


def test_lqi_feedforward_is_an_equilibrium(lqi):
    r = np.array([-40.0, 0.0, 20.0, 40.0]) * DEG
    x_ss, u_ss = lqi.steady_state(r)
    for x, u in zip(x_ss, u_ss):
        np.testing.assert_allclose(rk4_step(x, u), x, atol=1e-4)  # grid interpolation
        assert u[0] == -u[1]


def test_lqi_zero_steady_state_error(lqi):
    ref = np.concatenate([np.zeros(10), np.full(150, 20 * DEG)])
    traj = rollout(lqi, {"reference": ref})
    theta = np.degrees(traj.theta[0])
    assert np.abs(theta[110:] - 20.0).max() < 0.1  # after 10 s at the target
    assert np.isfinite(traj.action).all() and np.abs(traj.action).max() <= 1.0


def test_lqi_zero_error_on_mismatched_plant():
    """The integrator removes the error left by a wrong model (feedforward from nominal)."""
    plant = {"reference": np.concatenate([np.zeros(10), np.full(200, 20 * DEG)]),
             "params": {"Ksp": 0.013, "Kpp": 2.84e-4}}
    controller = LQIController(plant, model_params=Aero2Params())
    theta = np.degrees(rollout(controller, plant).theta[0])
    assert np.abs(theta[170:] - 20.0).max() < 0.1


def test_lqi_on_an_identified_model_with_every_effect():
    """A model with a dead zone, quadratic and weaker reverse thrust (as identify writes for
    severe plants) has no input gain at rest: the LQI is designed on its linear copy
    (design_model: the secant thrust gain kf x omega_max / 2, averaged over forward and
    reverse), and on that very plant the integrator holds a 20 deg step."""
    from physafe.controllers.lqi import design_model

    model = Aero2Params(thrust_quadratic=True, kf=8.7e-7, v_deadzone=0.3,
                        reverse_thrust_ratio=0.7, Dc=1e-4)
    design = design_model(model)
    assert design.Kpp == pytest.approx(8.7e-7 * 0.5 * model.omega_max * 0.85, rel=1e-12)
    assert not design.thrust_quadratic and design.v_deadzone == 0.0 and design.Dc == 0.0
    assert design_model(Aero2Params()) == Aero2Params()  # no effect: the model itself
    plant = {"reference": np.concatenate([np.zeros(10), np.full(250, 20 * DEG)]),
             "params": model}
    controller = LQIController(plant, model_params=model)
    np.testing.assert_array_equal(controller.K, LQIController(plant, model_params=design).K)
    theta = np.degrees(rollout(controller, plant).theta[0])
    assert np.abs(theta[200:] - 20.0).max() < 0.5


def test_lqi_ignores_the_constraint(lqi):
    ref = np.concatenate([np.zeros(5), np.full(100, 40 * DEG)])
    theta = np.degrees(rollout(lqi, {"reference": ref}).theta[0])
    assert abs(theta[-1] - 40.0) < 0.1


def test_lqi_anti_windup_freezes_integrator_in_large_transients():
    controller = LQIController({})
    controller.reset(1)
    state = torch.tensor([[0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    window = torch.full((1, 6), 40 * DEG, dtype=torch.float64)
    a = controller.act(None, state, window)
    assert torch.all(a.abs() <= 1.0) and controller.z[0] == 0.0
    free = LQIController({}, anti_windup=False)
    free.reset(1)
    free.act(None, state, window)
    assert free.z[0] == pytest.approx(-0.1 * 40 * DEG)


# --- both, through the policy evaluation path --------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_controllers_run_through_evaluate(name):
    task = {"episode_seconds": 6.0, "hold_seconds": (2.0, 3.0)}
    controller = make_controller(name, task)
    assert isinstance(controller, Controller)
    metrics, traj = evaluate(controller, task, reference="steps", episodes=2)
    assert set(METRIC_NAMES) <= set(metrics) and metrics["episodes"] == 2
    assert traj.theta.shape == (2, 60)
    assert all(math.isfinite(metrics[k]) for k in METRIC_NAMES)
    if name == "mpc":
        assert metrics["max_exceedance_deg"] == 0.0 and metrics["violation_rate"] == 0.0
        assert metrics["max_abs_theta_deg"] <= 30.0 - MARGIN_DEG + 1e-6


# --- bad input -----------------------------------------------------------------------------
def test_unknown_controller_name():
    with pytest.raises(ValueError, match=r"unknown controller 'pid'.*\['mpc', 'lqi'\]"):
        make_controller("pid", {})


@pytest.mark.parametrize(("name", "options", "match"), mpc_needs_casadi([
    ("mpc", {"horizon": 0}, r"horizon = 0: must be an integer in \[1, 200\]"),
    ("mpc", {"horizon": -3}, r"horizon = -3"),
    ("mpc", {"horizon": 2.5}, r"horizon = 2.5"),
    ("mpc", {"horizon": True}, r"horizon = True"),
    ("mpc", {"q_theta": 0.0}, r"q_theta = 0.0: allowed range \(0.0, inf\)"),
    ("mpc", {"r_delta": -1.0}, r"r_delta = -1.0: allowed range \[0.0, inf\)"),
    ("mpc", {"q_rate": float("nan")}, r"q_rate = nan"),
    ("mpc", {"margin_deg": 30.0}, r"margin_deg = 30.0: allowed range \[0.0, 30.0\)"),
    ("mpc", {"max_iter": 0}, r"max_iter = 0"),
    ("mpc", {"horizons": 10}, r"unknown MPC option\(s\) \['horizons'\]; allowed"),
    ("mpc", {"model_params": 3}, r"model_params = 3"),
    ("lqi", {"q": (1.0, 1.0, 1.0)}, r"q has shape \(3,\): expected \(5,\) diagonal or \(5, 5\)"),
    ("lqi", {"q": np.ones((4, 4))}, r"q has shape \(4, 4\)"),
    ("lqi", {"q": (1.0, 1.0, 1.0, 1.0, -1.0)}, r"q must be positive semidefinite"),
    ("lqi", {"r": (1.0, 0.0)}, r"r must be positive definite"),
    ("lqi", {"r": [[1.0, 2.0], [0.0, 1.0]]}, r"r must be symmetric"),
    ("lqi", {"r": "big"}, r"r = 'big'"),
    ("lqi", {"integral_limit": 0.0}, r"integral_limit = 0.0: allowed range \(0.0, inf\)"),
    ("lqi", {"integral_band_deg": -1.0}, r"integral_band_deg = -1.0"),
    ("lqi", {"feedforward": "yes"}, r"feedforward = 'yes': must be True or False"),
    ("lqi", {"gain": 1.0}, r"unknown LQI option\(s\) \['gain'\]; allowed"),
]))
def test_bad_options_are_refused(name, options, match):
    with pytest.raises(ValueError, match=match):
        make_controller(name, {}, **options)


def test_lqi_unstabilisable_weights_refused():
    # without an integral weight the integrator pole stays at 1: refused, not returned
    with pytest.raises(ValueError, match=r"does not stabilise.*largest \|pole\| = 1.0"):
        make_controller("lqi", {}, q=(40.0, 10.0, 0.0, 0.0, 0.0))


@pytest.mark.parametrize("name", NAMES)
def test_act_refuses_bad_shapes_and_values(name):
    controller = make_controller(name, {}, **({"horizon": 5} if name == "mpc" else {}))
    controller.reset(2)
    state = torch.zeros(2, 4, dtype=torch.float64)
    window = torch.zeros(2, 6, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"state has shape \(3, 4\): expected \(2, 4\)"):
        controller.act(None, torch.zeros(3, 4), window)
    with pytest.raises(ValueError, match=r"window has shape \(2,\)"):
        controller.act(None, state, torch.zeros(2))
    bad = state.clone()
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN or infinite"):
        controller.act(None, bad, window)
    with pytest.raises(ValueError, match=r"num_envs = 0"):
        controller.reset(0)
    out = controller.act(None, state, window)
    assert out.shape == (2, 2) and torch.isfinite(out).all()
