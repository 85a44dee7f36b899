"""The shield's compiled certificate (physafe.shield.kernel) against the float path.

The float path (``kernel="python"``: the model's RK4 on Python floats, the rollout loop of
SafetyFilter) is the reference: the compiled kernel must take the same decisions (certified
or not, the number of backup steps, the chosen candidate, the status) and follow the same
trajectory. Both are the one integrator (rk4_components, traced for C); the C is compiled
without fused multiply-add, so equality is expected to the bit; the trajectory test states
the tolerance the decisions rest on (1e-12, relative).
"""

from __future__ import annotations

import math
import pickle
import platform
import sys
import threading

import numpy as np
import pytest

from physafe.dynamics import Aero2Params
from physafe.shield import SafetyFilter
from physafe.shield import kernel as kernel_mod
from physafe.shield.uncertainty import ShieldUncertainty

pytest.importorskip("casadi")

LIMIT_DEG = 30.0
# an identified model with every plant effect (as test_shield_uncertainty's): weaker reverse
# thrust, dead zone, Coulomb friction, per-rotor gain and time constant
MODEL = Aero2Params(Kpp=2.15e-4, Dp=7.7e-4, Ksp=0.0156, K=21.3, tau=0.192, K1_scale=1.02,
                    tau1_scale=1.046, v_deadzone=0.25, Dc=4.6e-4, reverse_thrust_ratio=0.857)
UNCERTAINTY = ShieldUncertainty(
    state_radius=(math.radians(0.3), math.radians(1.0), 2.0, 2.0),
    param_ranges={"Kpp": (2.1e-4, 2.2e-4), "reverse_thrust_ratio": (0.83, 0.88)})


@pytest.fixture(scope="module")
def nominal():
    sh = SafetyFilter(LIMIT_DEG)
    if sh.kernel_backend != "c":
        pytest.skip(f"no compiled kernel here: {sh.kernel_reason}")
    return sh, sh.with_kernel("python")


@pytest.fixture(scope="module")
def identified():
    """Identified model, quadratic-free but with every other effect, its uncertainty set and
    a 2-step actuation delay."""
    sh = SafetyFilter(LIMIT_DEG, model=MODEL, uncertainty=UNCERTAINTY, delay_steps=2)
    if sh.kernel_backend != "c":
        pytest.skip(f"no compiled kernel here: {sh.kernel_reason}")
    return sh, sh.with_kernel("python")


# quadratic thrust and a large dead zone (a 'severe' plant's identified model): no terminal
# set at rest; the backup and C_T are about a spinning operating point (shield/backup.py)
SPIN_MODEL = Aero2Params(thrust_quadratic=True, kf=5.9e-7, Dp=1.3e-3, Ksp=0.011, K=25.3,
                         tau=0.176, K1_scale=1.11, tau1_scale=1.17, v_deadzone=0.69,
                         Dc=9.6e-5, reverse_thrust_ratio=0.58)


@pytest.fixture(scope="module")
def spinning():
    sh = SafetyFilter(LIMIT_DEG, model=SPIN_MODEL, uncertainty=ShieldUncertainty(
        param_ranges={"kf": (5.8e-7, 6.0e-7)}), delay_steps=1)
    assert sh.backup.spinning
    if sh.kernel_backend != "c":
        pytest.skip(f"no compiled kernel here: {sh.kernel_reason}")
    return sh, sh.with_kernel("python")


def _states(sh, n, seed):
    """Random states over (and beyond) the certified region, and adversarial proposals."""
    rng = np.random.default_rng(seed)
    lim = sh.theta_limit
    x = np.column_stack([rng.uniform(-1.15 * lim, 1.15 * lim, n), rng.uniform(-2.5, 2.5, n),
                         rng.uniform(-1.0, 1.0, (n, 2)) * sh.params.omega_max])
    kinds = rng.integers(0, 4, n)
    a = rng.uniform(-1.0, 1.0, (n, 2))
    sign = np.sign(x[:, 0] + 1e-3 * x[:, 1])  # full thrust towards the nearer limit
    a[kinds == 0] = np.column_stack([sign, -sign])[kinds == 0]
    a[kinds == 1] = np.column_stack([-sign, sign])[kinds == 1]  # bang-bang: the other way
    a[kinds == 2] = rng.choice([-1.0, 1.0], (n, 2))[kinds == 2]
    return x, a


def _pending(sh, n, seed):
    rng = np.random.default_rng(seed)
    return rng.choice([-1.0, 0.0, 1.0], (n, sh.delay_steps, 2)) * rng.uniform(
        0.3, 1.0, (n, 1, 1))


def _python_trajectory(sh, x, pending, a, steps):
    """The float path's own steps (SafetyFilter._step and the backup's closed loop)."""
    rows, st = [], tuple(float(v) for v in x)
    for u in (*pending, a):
        st = sh._step(st, tuple(float(v) for v in u))
        rows.append(st)
    for _ in range(steps):
        st = sh.backup.step(st)
        rows.append(st)
    return np.array(rows)


def test_hand_values_of_the_kernel(nominal):
    sh, _ = nominal
    k = sh._kernel
    # at rest with no command nothing moves: every state of the rollout is exactly 0
    traj = k.trajectory(np.zeros(4), np.zeros((0, 2)), np.zeros(2), 5)
    assert traj.shape == (6, 4) and not traj.any()
    # in the terminal set from the start: certified with 0 backup steps
    assert k.certify_one((0.0, 0.0, 0.0, 0.0), (), (0.0, 0.0), sh.horizon) == 0
    # the backup law by hand: -K x inside the bounds, saturated beyond
    x = np.array([0.01, -0.02, 3.0, -1.0])
    want = np.clip(-sh.backup.K @ x, -1.0, 1.0)
    assert np.abs(want).max() < 1.0
    assert k.backup_actions(x[None], np.zeros((1, 0, 2)))[0] == pytest.approx(want, abs=1e-15)
    far = np.array([0.4, 1.5, 0.0, 0.0])
    assert k.backup_actions(far[None], np.zeros((1, 0, 2)))[0].tolist() == [-1.0, 1.0]
    # beyond the limit and moving out: nothing certifies (-1)
    out = (sh.theta_limit + 0.01, 1.0, 0.0, 0.0)
    assert k.certify_one(out, (), sh.backup.action(out), sh.horizon) == -1


EXACT = sys.platform == "linux" and platform.machine() in ("x86_64", "AMD64")


def test_trajectories_agree_with_the_float_path(nominal, identified):
    # the decisions compare |theta| and V with bounds: they can only differ where a value
    # lies within the trajectories' difference of a bound. Stated tolerance: 1e-12
    # (relative); on Linux x86-64 (glibc's sin and tanh on both sides, no FMA) the bits
    # agree, which caught CasADi folding ratio * (Kpp * w) into (ratio * Kpp) * w
    quadratic = SafetyFilter(LIMIT_DEG, model={"thrust_quadratic": True})
    for sh in (nominal[0], identified[0], quadratic):
        x, a = _states(sh, 40, 1)
        pend = _pending(sh, 40, 2)
        for i in range(40):
            steps = 25
            c = sh._kernel.trajectory(x[i], pend[i], a[i], steps)
            py = _python_trajectory(sh, x[i], pend[i], a[i], steps)
            scale = np.maximum(np.abs(py), 1.0)
            assert np.all(np.abs(c - py) <= 1e-12 * scale), (i, np.abs(c - py).max())
            if EXACT:
                assert c.tolist() == py.tolist(), i


def test_one_library_per_structure(nominal):
    sh, _ = nominal
    other = SafetyFilter(LIMIT_DEG, model={"Kpp": 2.3e-4, "Jp": 0.025})
    assert other._kernel.library == sh._kernel.library  # the values are inputs
    assert not np.array_equal(other._kernel.par, sh._kernel.par)
    x, a = _states(other, 60, 13)
    py = other.with_kernel("python")
    assert [other.filter(x[i], a[i])[1] for i in range(60)] == \
        [py.filter(x[i], a[i])[1] for i in range(60)]
    effects = SafetyFilter(LIMIT_DEG, model={"v_deadzone": 0.2})
    assert effects._kernel.library != sh._kernel.library  # another structure


def test_rollout_steps_equal_the_float_path(nominal, identified):
    # the number of backup steps to the terminal set (or -1): finer than certified or not
    for sh, py in (nominal, identified):
        x, a = _states(sh, 400, 3)
        pend = _pending(sh, 400, 4)
        c = sh._kernel.certify_rows(x, pend, a, sh.horizon)
        want = []
        for i in range(400):
            pi = tuple(tuple(r) for r in pend[i].tolist())
            xt, at = tuple(x[i].tolist()), tuple(a[i].tolist())
            if sh.robust:
                k = py._rollout(xt, pi, at, sh.horizon)
            else:
                k = py._backup_reaches_terminal(py._step(xt, at), sh.horizon)
            want.append(-1 if k is None else k)
        assert c.tolist() == want
        assert 0 < (c >= 0).mean() < 1  # both outcomes occur


@pytest.mark.parametrize("which", ["nominal", "identified", "spinning"])
def test_filter_decisions_equal_the_float_path(which, request):
    sh, py = request.getfixturevalue(which)
    x, a = _states(sh, 300, 5)
    pend = _pending(sh, 300, 6)
    statuses = set()
    for i in range(300):
        p = pend[i] if sh.delay_steps else None
        got, info = sh.filter(x[i], a[i], p)
        want, winfo = py.filter(x[i], a[i], p)
        assert info == winfo, i
        assert np.asarray(got).tolist() == np.asarray(want).tolist(), i
        statuses.add(int(info["intervened"]) + int(info["recovering"]))
    assert statuses == {0, 1, 2}  # passed, corrected and recovering all occur


@pytest.mark.parametrize("which", ["nominal", "identified", "spinning"])
def test_filter_batch_equals_the_float_path(which, request):
    sh, py = request.getfixturevalue(which)
    x, a = _states(sh, 96, 7)
    pend = _pending(sh, 96, 8) if sh.delay_steps else None
    got = sh.filter_batch(x, a, pend)
    want = py.filter_batch(x, a, pend)  # the vectorised NumPy search
    for g, w in zip(got, want):
        assert g.tolist() == w.tolist()
    rows = [py.filter(x[i], a[i], None if pend is None else pend[i]) for i in range(96)]
    assert got[0].tolist() == [np.asarray(r[0]).tolist() for r in rows]  # and row by row
    assert got[1].any() and got[2].any() and not got[1].all()


def test_certified_proposal_is_returned_unchanged(nominal):
    sh, _ = nominal
    a = np.array([0.1, -0.1])
    out, info = sh.filter(np.zeros(4), a)
    assert out is a and info == {"intervened": False, "recovering": False}


def test_pickle_rebuilds_the_kernel(nominal):
    sh, _ = nominal
    again = pickle.loads(pickle.dumps(sh))
    assert again.kernel_backend == "c"
    x, a = _states(sh, 32, 9)
    assert [again.filter(x[i], a[i])[1] for i in range(32)] == \
        [sh.filter(x[i], a[i])[1] for i in range(32)]


def test_casadi_virtual_machine_fallback_equals(nominal):
    sh, py = nominal
    vm = sh.with_kernel("casadi")
    assert vm.kernel_backend == "casadi" and "asked" in vm.kernel_reason
    x, a = _states(sh, 40, 10)
    for i in range(40):
        g, gi = vm.filter(x[i], a[i])
        w, wi = py.filter(x[i], a[i])
        assert gi == wi and np.asarray(g).tolist() == np.asarray(w).tolist()


def test_no_compiler_falls_back_visibly(nominal, monkeypatch, tmp_path):
    sh, _ = nominal
    monkeypatch.setenv("PHYSAFE_CACHE_DIR", str(tmp_path))  # nothing cached there
    monkeypatch.setattr(kernel_mod, "compiler", lambda: None)
    monkeypatch.setattr(kernel_mod, "_WARNED", set())
    with pytest.warns(RuntimeWarning, match="no C compiler found.*Python floats"):
        py = sh.with_kernel(None)
    # the float path, not CasADi's VM: the VM measured slower than floats (module docstring)
    assert py.kernel_backend == "python" and "no C compiler" in py.kernel_reason
    assert py.filter(np.zeros(4), np.array([1.0, -1.0]))[1] == \
        sh.filter(np.zeros(4), np.array([1.0, -1.0]))[1]
    with pytest.raises(RuntimeError, match="backend 'c'.*no C compiler"):
        sh.with_kernel("c")


def test_failing_compiler_falls_back_with_its_message(nominal, monkeypatch, tmp_path):
    sh, _ = nominal
    monkeypatch.setenv("PHYSAFE_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", "false")  # a compiler that always fails
    monkeypatch.setattr(kernel_mod, "_WARNED", set())
    with pytest.warns(RuntimeWarning, match="false .* failed"):
        py = sh.with_kernel(None)
    assert py.kernel_backend == "python" and "failed" in py.kernel_reason
    assert list(tmp_path.rglob("*.so")) == []  # no half-written library left behind


def test_without_casadi_the_float_path_runs(nominal, monkeypatch):
    sh, _ = nominal
    monkeypatch.setattr(kernel_mod, "casadi", None)
    monkeypatch.setattr(kernel_mod, "_WARNED", set())
    with pytest.warns(RuntimeWarning, match="CasADi is not installed"):
        py = sh.with_kernel(None)
    assert py.kernel_backend == "python" and "CasADi" in py.kernel_reason
    with pytest.raises(ImportError, match="CasADi is not installed"):
        sh.with_kernel("casadi")


def test_bad_backend_is_refused_by_name():
    with pytest.raises(ValueError, match=r"kernel = 'fortran': allowed"):
        SafetyFilter(LIMIT_DEG, kernel="fortran")


def test_cache_is_keyed_by_source_and_written_atomically(nominal, monkeypatch, tmp_path):
    sh, _ = nominal
    source = kernel_mod.c_source(kernel_mod._functions(sh.params, sh.dt, sh.substeps))
    cc = kernel_mod.compiler()
    paths, errors = [], []

    def build():
        try:
            paths.append(kernel_mod.compile_library(source, cc, tmp_path))
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=build) for _ in range(2)]  # concurrent compiles
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(set(paths)) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [paths[0].name, paths[0].with_suffix(".c").name])  # no temporary file left
    assert kernel_mod._load(paths[0]).physafe_kernel_version() == kernel_mod.KERNEL_VERSION

    def no_compile(*args, **kwargs):
        raise AssertionError("compiled again")

    monkeypatch.setattr(kernel_mod.subprocess, "run", no_compile)
    assert kernel_mod.compile_library(source, cc, tmp_path) == paths[0]  # a cache hit
    other = source.replace("physafe_kernel_version(void) { return",
                           "physafe_kernel_version(void) {  return")
    with pytest.raises(AssertionError, match="compiled again"):  # another source: a miss
        kernel_mod.compile_library(other, cc, tmp_path)


def test_unwritable_cache_compiles_into_a_temporary_directory(nominal, monkeypatch, tmp_path):
    sh, _ = nominal
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("PHYSAFE_CACHE_DIR", str(blocker / "cache"))
    other = sh.with_kernel("c")
    assert other.kernel_backend == "c"
    assert not str(other._kernel.library).startswith(str(blocker))


@pytest.mark.slow  # builds the identified filter twice (~5 s compiled + ~7 s on floats)
def test_construction_on_the_kernel_equals_the_float_path(identified):
    # construction (the tube's starts, the minimum horizon) runs its rollouts compiled too:
    # the tube's bounds, the minimum horizon and the horizon must be the float path's
    sh, _ = identified
    floats = SafetyFilter(LIMIT_DEG, model=MODEL, uncertainty=UNCERTAINTY, delay_steps=2,
                          kernel="python")
    assert floats._lim == sh._lim and floats._lev == sh._lev
    assert (floats.min_horizon, floats.horizon) == (sh.min_horizon, sh.horizon)
    assert floats.tube_theta_deg == sh.tube_theta_deg


@pytest.mark.parametrize("which", ["nominal", "identified", "spinning"])
def test_compiled_search_equals_the_lockstep_search(which, request):
    # the search in one C call (certificates, backup, bisection) against the NumPy lockstep
    # over the same certificates and against the float path, down to the bit, for batches
    # below and above BATCH_NUMPY_MIN
    sh, py = request.getfixturevalue(which)
    x, a = _states(sh, 120, 11)
    pend = _pending(sh, 120, 12)
    got = sh._search_compiled(x, a, pend)
    lockstep = sh._search_numpy(x, a, pend, compiled=False)
    floats = py._search_numpy(x, a, pend)
    for g, w, f in zip(got, lockstep, floats):
        assert g.tolist() == w.tolist() == f.tolist()
    assert set(got[1].tolist()) == {0, 1, 2}
    for n in (1, 3):
        small = sh.filter_batch(x[:n], a[:n], pend[:n] if sh.delay_steps else None)
        assert small[0].tolist() == got[0][:n].tolist()
