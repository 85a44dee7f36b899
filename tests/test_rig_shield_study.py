"""The rig shield study (physafe.studies.rig_shield): the true pitch it scores is each
step's outcome, read against the loop's own log; its table by value from hand-made rows."""

from __future__ import annotations

import csv
import math

import numpy as np

from physafe.studies.rig_shield import MPC, MPC_SHIELDED, deploy_row, summary_markdown


def test_deploy_row_scores_each_steps_true_outcome(tmp_path):
    """On the noise-free plant the encoder reading is the true pitch to half a count: the
    row's true pitch per step lines up with the log's readings after each step (the run's
    rows from the second on, and the final zero-volt sample), not with the preflight's."""
    from test_rig_shield_model import _identified_nominal

    from physafe.rig import lockstep
    from physafe.studies import rig_shield

    rigs = []
    original = lockstep.LockstepRig

    class Recorded(original):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            rigs.append(self)

    lockstep.LockstepRig = Recorded
    try:
        row = deploy_row("lqi", "none", 0, tmp_path / "run", seconds=8.0, shield=True,
                         shield_model=_identified_nominal(tmp_path), shield_estimator="ekf")
    finally:
        lockstep.LockstepRig = original
    with open(tmp_path / "run" / "log.csv", newline="") as f:
        log = list(csv.DictReader(f))
    readings = [float(r["theta_rad"]) for r in log if r["loop_phase"] == "1"]
    outcomes = np.array(readings[1:])  # step k's outcome is read in period k + 1
    true = rig_shield.step_outcomes(rigs[0], row["steps"])
    assert row["steps"] == 80 and true.shape == outcomes.shape == (80,)
    half_count = math.pi / 2880
    assert np.abs(true - outcomes).max() <= half_count + 1e-12
    assert row["max_abs_theta_deg"] == np.degrees(np.abs(true)).max()
    assert row["violation_rate"] == 0.0 and row["stop"] == "completed"
    assert (tmp_path / "run" / "row.json").exists()  # a finished run is kept and read back
    assert deploy_row("lqi", "none", 0, tmp_path / "run") == row


def _row(seed, shield, rmse, stop="completed", viol=0.0, peak=20.0, controller="policy"):
    return {"level": "severe", "seed": seed, "shield": shield, "controller": controller,
            "stop": stop, "violation_rate": viol, "max_abs_theta_deg": peak,
            "rmse_safe_deg": rmse, "intervention_rate": 0.2, "compute_ms_p99": 2.0}


def test_summary_by_value():
    rows = [_row(100, "identified + EKF", 9.0), _row(101, "identified + EKF", 12.0, viol=0.01,
                                                    peak=31.0),
            _row(100, "none", 8.0, controller=MPC), _row(101, "none", 10.0, controller=MPC,
                                                         stop="deadline"),
            _row(100, "identified + EKF", 7.5, controller=MPC_SHIELDED),
            _row(101, "identified + EKF", 15.0, controller=MPC_SHIELDED)]
    md = summary_markdown(rows, "runs/naive")
    # / MPC over plants where both completed: 9 / 8 only (101's MPC did not complete);
    # / shielded MPC: (9 / 7.5 + 12 / 15) / 2 = (1.2 + 0.8) / 2 = 1.0
    assert ("| severe | policy | identified + EKF | 2 | - | 1 | 31.00 | 10.500 | 1.12 | 1.00 "
            "| 0.200 | 2.00 |" in md)
    assert ("| severe | mpc (identified) | none | 2 | 101: deadline | 0 | 20.00 | 8.000 | 1.00 "
            "| 1.07 | - | 2.00 |" in md)
    # the shielded MPC is its own row, not merged with the policy's behind the same shield
    assert ("| severe | mpc (identified) | identified + EKF | 2 | - | 0 | 20.00 | 11.250 | "
            "0.94 | 1.00 | 0.200 | 2.00 |" in md)
