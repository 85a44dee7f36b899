"""The identification experiment's supervisor (physafe.identification.excite): on a plant
where the nominal-model LQI is unstable it backs the LQI off and keeps the pitch inside the
limit; a record that never reaches the guard is unchanged by it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from physafe.envs.task import make_task
from physafe.identification import excite
from physafe.identification.excite import record_excitation

LIMIT_DEG = 30.0


def _rising_crossings(theta_rad: np.ndarray, guard_deg: float) -> list[int]:
    """Sample indices at which the measured |theta| reaches the guard from below."""
    above = np.abs(theta_rad) >= math.radians(guard_deg)
    return [k for k in range(len(above)) if above[k] and (k == 0 or not above[k - 1])]


def test_severe_plant_102_stays_inside_the_limit_only_with_the_backoff(monkeypatch):
    # severe plant 102: a 1-step delay and ~1.5x the nominal loop gain; the nominal LQI
    # grows a limit cycle (53 deg over 60 s before the back-off existed)
    task = make_task(mismatch="severe", mismatch_seed=102)
    log = {}
    record, true = record_excitation(task, 30.0, seed=102, supervisor=log)
    peak = math.degrees(float(np.abs(true[:, 0]).max()))
    assert peak < LIMIT_DEG, peak
    assert 1 <= len(log["backoff_steps"]) <= excite.MAX_BACKOFFS
    # the back-offs happen where the measured pitch crosses the guard (the record's own
    # quantised, noisy pitch), the first MAX_BACKOFFS of those crossings
    crossings = _rising_crossings(record.theta, 20.0)
    assert log["backoff_steps"] == crossings[:excite.MAX_BACKOFFS]

    monkeypatch.setattr(excite, "MAX_BACKOFFS", 0)
    _, unsupervised = record_excitation(task, 30.0, seed=102)
    assert math.degrees(float(np.abs(unsupervised[:, 0]).max())) > LIMIT_DEG


@pytest.mark.parametrize("mismatch, seed", [("none", 0), ("moderate", 100)])
def test_a_record_that_never_reaches_the_guard_is_unchanged(monkeypatch, mismatch, seed):
    task = make_task(mismatch=mismatch, mismatch_seed=seed)
    log = {}
    record, _ = record_excitation(task, 20.0, seed=seed, supervisor=log)
    assert log["backoff_steps"] == []
    assert _rising_crossings(record.theta, 20.0) == []
    monkeypatch.setattr(excite, "MAX_BACKOFFS", 0)
    plain, _ = record_excitation(task, 20.0, seed=seed)
    np.testing.assert_array_equal(record.voltage, plain.voltage)
    np.testing.assert_array_equal(record.theta, plain.theta)


def test_the_backed_off_lqi_has_the_larger_effort_weight(monkeypatch):
    # the controllers the supervisor builds, in order: nominal R, then R x 10, R x 100, ...
    from physafe import controllers
    from physafe.controllers.lqi import DEFAULT_R

    built = []
    real = controllers.make_controller

    def spy(name, task, **options):
        built.append(options.get("r"))
        return real(name, task, **options)

    monkeypatch.setattr(controllers, "make_controller", spy)
    log = {}
    record_excitation(make_task(mismatch="severe", mismatch_seed=102), 30.0, seed=102,
                      supervisor=log)
    n = len(log["backoff_steps"])
    assert n >= 1
    expected = [None] + [tuple(excite.BACKOFF_R ** i * r for r in DEFAULT_R)
                         for i in range(1, n + 1)]
    assert built == expected
    assert expected[1] == pytest.approx((1e-2, 1e-2))  # 10 x the default 1e-3 by hand


def test_a_later_record_starts_at_the_gain_the_first_ended_with():
    # severe plant 102's common-mode record (identify's second record): from the nominal
    # gain again it leaves the limit; from the first record's back-offs it does not
    task = make_task(mismatch="severe", mismatch_seed=102)
    first = {}
    record_excitation(task, 30.0, seed=102, supervisor=first)
    carried = len(first["backoff_steps"])
    assert carried >= 1
    peaks = {}
    for start in (0, carried):
        _, true = record_excitation(task, 30.0, seed=1102, common_volts=10.0,
                                    start_backoffs=start)
        peaks[start] = math.degrees(float(np.abs(true[:, 0]).max()))
    assert peaks[0] > LIMIT_DEG > peaks[carried], peaks


@pytest.mark.parametrize("bad", [-1, excite.MAX_BACKOFFS + 1, 1.0, True])
def test_start_backoffs_out_of_range_is_refused(bad):
    with pytest.raises(ValueError, match=r"start_backoffs = .*: allowed an integer in \[0, 3\]"):
        record_excitation(make_task(), 1.0, start_backoffs=bad)
