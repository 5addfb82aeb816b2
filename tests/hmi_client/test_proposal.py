"""The checks `hmi-client write --from` makes on a proposal document (hmi_client.proposal)."""

from __future__ import annotations

from typing import Any

from hmi_client import proposal

# held-out 4's step-test model, as a proposal carries its model
MODEL = {"k_pct_per_pct": 4.126, "tau_s": 221.38, "theta_s": 23.05, "tau2_s": 6.595}
RULES = {"bounds": {"kp": [0.0, 100.0], "ki": [0.0, 1.0], "kd": [0.0, 500.0]}, "max_ms": 2.6}


def _doc(kp: float, ki: float, kd: float) -> dict[str, Any]:
    return {"proposed": {"kp": kp, "ki": ki, "kd": kd}, "rules": RULES, "model": MODEL}


def test_a_tuning_within_the_rules_passes() -> None:
    assert proposal.violations(_doc(1.83, 0.00614, 28.7)) == []  # Ms 2.48 on the model


def test_a_tuning_unstable_on_the_model_is_named_so_whatever_its_peak_sensitivity() -> None:
    # its peak |S| is 2.56, under the limit; the closed loop on the model grows
    assert proposal.violations(_doc(3.781, 0.01056, 75.45)) == [
        "the proposal's tuning is unstable on the proposal's model"
    ]


def test_a_gain_outside_its_bounds_and_an_ms_over_the_limit_are_both_named() -> None:
    out = proposal.violations(_doc(1.83, 0.00614, 600.0))
    assert any(m.startswith("proposed.kd 600 is outside the bounds") for m in out)
    assert len(out) == 2
