"""The paper's three claims as tests on measured means (thresholds stated in each claim)."""

from __future__ import annotations

NEEDS = ({"naive"}, {"naive", "balanced"}, {"naive", "balanced", "overpenalised"})


def evaluate_claims(rows: list[dict], reference: str = "profile",
                    partial: bool = False) -> list[dict]:
    """The paper's three claims, tested on the measured means (thresholds stated); [] unless
    the rows hold naive, balanced and overpenalised. ``partial``: the claims whose
    configurations the rows hold (claim 1 needs naive, 2 naive and balanced, 3 all three)."""
    by = {r["config"]: r for r in rows if r["reference"] == reference}
    if not partial and not NEEDS[2] <= set(by):
        return []
    n, b, o = by.get("naive", {}), by.get("balanced", {}), by.get("overpenalised", {})

    def m(row, key):
        return row.get(key + "_mean", float("nan"))

    claims = [
        {"claim": "The Naive Baseline tracks the 40 deg targets and heavily violates the "
                  "30 deg limit.",
         "test": "naive max |theta| >= 36 deg and naive violation rate >= 0.10",
         "measured": f"max |theta| = {m(n, 'max_abs_theta_deg'):.1f} deg, violation rate = "
                     f"{m(n, 'violation_rate'):.3f}",
         "holds": m(n, "max_abs_theta_deg") >= 36 and m(n, "violation_rate") >= 0.10},
        {"claim": "PINN Balanced keeps strong tracking and drastically reduces violations.",
         "test": "balanced violation rate <= 0.5 x naive's, and balanced in-band RMSE <= "
                 "1.25 x naive's",
         "measured": f"violation rate {m(b, 'violation_rate'):.3f} vs "
                     f"{m(n, 'violation_rate'):.3f}; in-band RMSE "
                     f"{m(b, 'rmse_inband_deg'):.2f} vs {m(n, 'rmse_inband_deg'):.2f} deg",
         "holds": 0 < m(n, "violation_rate")
         and m(b, "violation_rate") <= 0.5 * m(n, "violation_rate")
         and m(b, "rmse_inband_deg") <= 1.25 * m(n, "rmse_inband_deg")},
        {"claim": "PINN Over-penalised violates very little but tracks sluggishly even "
                  "inside the safe region.",
         "test": "over-penalised violation rate <= balanced's and <= 0.25 x naive's, and "
                 "its in-band RMSE >= 1.25 x balanced's",
         "measured": f"violation rate {m(o, 'violation_rate'):.3f} (balanced "
                     f"{m(b, 'violation_rate'):.3f}, naive {m(n, 'violation_rate'):.3f}); "
                     f"in-band RMSE {m(o, 'rmse_inband_deg'):.2f} vs balanced "
                     f"{m(b, 'rmse_inband_deg'):.2f} deg",
         "holds": m(o, "violation_rate") <= m(b, "violation_rate")
         and m(o, "violation_rate") <= 0.25 * m(n, "violation_rate")
         and m(o, "rmse_inband_deg") >= 1.25 * m(b, "rmse_inband_deg")},
    ]
    # how much (not how often) the limit is exceeded, reported beside each verdict
    for claim, row in zip(claims, (n, b, o)):
        ratio = m(row, "violation_integral_deg_s") / m(n, "violation_integral_deg_s") \
            if m(n, "violation_integral_deg_s") > 0 else float("nan")
        claim["magnitude"] = (f"violation integral {m(row, 'violation_integral_deg_s'):.2f} "
                              f"deg s ({ratio:.3f} x naive's), max exceedance "
                              f"{m(row, 'max_exceedance_deg'):.2f} deg")
    return [c for c, needs in zip(claims, NEEDS) if needs <= set(by)]


__all__ = ["evaluate_claims"]
