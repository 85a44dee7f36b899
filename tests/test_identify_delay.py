"""``physafe identify --delays``: the integer actuation delay of a simulated plant."""

from __future__ import annotations

import json

import numpy as np
import pytest

from physafe.cli import main
from physafe.envs.task import make_task
from physafe.identification.data import write_csv
from physafe.identification.delay import identify_with_delay, shifted
from physafe.identification.excite import record_excitation
from physafe.identification.fit import DEFAULT_FIT


def test_shifted_aligns_state_with_the_delayed_command():
    task = make_task()
    record, _ = record_excitation(task, 2.0, seed=1, noise=False)
    s = shifted(record, 2)
    assert s.samples == record.samples - 2
    np.testing.assert_array_equal(s.theta, record.theta[2:])
    np.testing.assert_array_equal(s.voltage, record.voltage[:-2])  # command t drives t + 2
    assert shifted(record, 0) is record
    with pytest.raises(ValueError, match="delay 20 steps"):
        shifted(record, 20)
    with pytest.raises(ValueError, match=r"delays = \(0, 0\)"):
        identify_with_delay([record], DEFAULT_FIT, (0, 0))


@pytest.mark.slow
@pytest.mark.parametrize("true_delay, noise", [(1, False), (2, True)])
def test_delay_of_a_simulated_plant_is_found(true_delay, noise):
    # a plant (+4 % gain, slower rotors) that applies each command k steps late; noise:
    # encoder quantisation and 1 rad/s on the rotor speeds
    task = make_task(params={"K": 19.8, "tau": 0.175}, delay_steps=true_delay)
    record, _ = record_excitation(task, 20.0, seed=3, noise=noise)
    candidates = (0, 1, 2) if true_delay == 1 else (1, 2, 3)
    best, fit, rows = identify_with_delay([record], ("K", "tau", "Kpp", "Ksp"), candidates)
    assert best == true_delay
    scores = {r["delay_steps"]: r["score"] for r in rows}
    others = min(v for k, v in scores.items() if k != true_delay)
    assert scores[true_delay] < (0.1 if noise else 0.01) * others
    assert fit.estimate["K"] == pytest.approx(19.8, rel=0.01)  # the aligned fit is right
    assert fit.estimate["tau"] == pytest.approx(0.175, rel=0.01)


@pytest.mark.slow
def test_identify_cli_reports_no_delay_on_a_prompt_plant(tmp_path):
    record, _ = record_excitation(make_task(), 15.0, seed=4, noise=False)
    write_csv(tmp_path / "rec.csv", [record])
    out = tmp_path / "id"
    assert main(["identify", "--data", str(tmp_path / "rec.csv"), "--out", str(out),
                 "--fit", "K,tau,Kpp,Ksp", "--delays", "0,1"]) == 0
    fit = json.loads((out / "fit.json").read_text())
    assert fit["delay_steps"] == 0 and [r["delay_steps"] for r in fit["delay_scan"]] == [0, 1]
    assert "Actuation delay: **0 control step(s)**" in (out / "report.md").read_text()
    assert main(["identify", "--data", str(tmp_path / "rec.csv"), "--out", str(out),
                 "--delays", "0,x"]) == 2
