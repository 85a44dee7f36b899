"""The backup about a spinning operating point (physafe.shield.backup): the point by hand and
as an equilibrium of the model, the fallback only where the at-rest set fails, C_T's
invariance on fresh samples, and a shield on such a model holding full thrust."""

from __future__ import annotations

import math

import numpy as np
import pytest

from physafe.dynamics import Aero2Params, f, rk4_step
from physafe.shield import SafetyFilter
from physafe.shield.backup import BackupController, spinning_point

LIMIT = math.radians(29.9)
# a 'severe' plant's identified model: quadratic thrust, 0.69 V dead zone, weak reverse
SPIN_MODEL = Aero2Params(thrust_quadratic=True, kf=5.9e-7, Dp=1.3e-3, Ksp=0.011, K=25.3,
                         tau=0.176, K1_scale=1.11, tau1_scale=1.17, v_deadzone=0.69,
                         Dc=9.6e-5, reverse_thrust_ratio=0.58)


def test_spinning_point_by_hand():
    p = Aero2Params(K=20.0, v_max=24.0, v_deadzone=1.0, K1_scale=1.1)
    x, a, a_lo = spinning_point(p)
    # a_lo = (1 + 0.5) / 24; a0 = a_lo + 0.5 (1 - a_lo) = 0.53125; w = 20 (0.53125 * 24 - 1)
    assert a_lo == pytest.approx(1.5 / 24)
    assert a[0] == pytest.approx(0.53125)
    assert x.tolist() == pytest.approx([0.0, 0.0, 235.0, 235.0])
    # rotor 1: (1 + 235 / 22) / 24
    assert a[1] == pytest.approx((1.0 + 235.0 / 22.0) / 24.0)
    # an equilibrium of the model's own equations (both rotors at 235 rad/s: no torque)
    assert np.abs(f(x, a * p.v_max, p)).max() < 1e-9


def test_at_rest_fails_and_the_spinning_set_is_invariant():
    with pytest.raises(RuntimeError, match="no invariant terminal set"):
        BackupController(SPIN_MODEL, LIMIT, 0.1, 5, spin=False)
    b = BackupController(SPIN_MODEL, LIMIT, 0.1, 5)
    assert b.spinning
    x_eq, a_eq, a_lo = spinning_point(SPIN_MODEL)
    assert b.action(tuple(x_eq)) == pytest.approx(tuple(a_eq), abs=1e-12)
    # fresh samples of C_T (not the construction's), stepped by the model's own rk4_step on
    # the scalar backup: each stays in C_T, and every command stays in [a_lo, 1]
    rng = np.random.default_rng(12345)
    chol = np.linalg.cholesky(np.linalg.inv(b.P))
    kept = 0
    for _ in range(300):
        y = chol @ rng.normal(size=4)
        y *= math.sqrt(b.level) * rng.uniform(0.0, 1.0) ** 0.25 / math.sqrt(y @ b.P @ y)
        x = tuple(x_eq + y)
        assert b.in_terminal(x)
        a = b.action(x)
        assert min(a) >= a_lo - 1e-12 and max(a) <= 1.0
        nxt = rk4_step(np.array(x), np.array(a) * SPIN_MODEL.v_max, SPIN_MODEL)
        kept += b.in_terminal(tuple(nxt))
        assert abs(nxt[0]) <= LIMIT
    assert kept == 300


def test_a_model_with_a_set_at_rest_keeps_it():
    mild = Aero2Params(v_deadzone=0.15, reverse_thrust_ratio=0.93, Dc=1e-4)
    default, rest = (BackupController(mild, LIMIT, 0.1, 5, spin=s) for s in (None, False))
    assert not default.spinning and default._k0 is None and default._c is None
    assert default.K.tolist() == rest.K.tolist() and default.level == rest.level
    assert not BackupController(Aero2Params(), LIMIT, 0.1, 5).spinning


def test_shield_on_the_spinning_model_holds_full_thrust():
    sh = SafetyFilter(30.0, model=SPIN_MODEL)
    assert sh.backup.spinning
    x, peak, changed = np.zeros(4), 0.0, 0
    for _ in range(150):  # full differential thrust towards +30 deg, on the model itself
        a, info = sh.filter(x, (1.0, -1.0))
        changed += info["intervened"]
        x = rk4_step(x, np.asarray(a) * SPIN_MODEL.v_max, SPIN_MODEL)
        peak = max(peak, abs(x[0]))
    assert peak <= sh.theta_limit
    assert peak > math.radians(20.0)  # the bar is let near the limit, not frozen at 0
    assert 0 < changed < 150
