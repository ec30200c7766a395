"""tools/robustness.py: its cells measure what they say (real simulations, short)."""

from __future__ import annotations

import robustness as rb


def test_every_controller_gets_every_axis() -> None:
    jobs = rb.jobs(quick=True)
    for kind in rb.KINDS:
        labels = {label.split(":", 1)[0] for k, label, _ in jobs if k == kind}
        assert {"delay", "rate", "limit", "noise", "payload", "lambda"} <= labels, (kind, labels)
    assert any(label.startswith("target:") for _, label, _ in jobs)


def test_a_cell_reports_the_envelope_burst_and_torque() -> None:
    c = rb.evaluate("recommended", ["plant.apply_phase=0.7"])
    assert c["margin"] < 0.98 and c["e_bound_ok"] and not c["singular"] and not c["divergence"]
    assert 0 < c["burst_peak_e"] < 0.01 and c["recovery_s"] < 0.05
    assert c["tau_rms"] > 0 and c["tau_tv"] > 0
    assert rb._verdict(c) == "held"


def test_a_failing_cell_is_reported_as_failing() -> None:
    # pd with four times the cap and two periods of delay: the sampled loop is unstable
    c = rb.evaluate("pd", ["plant.apply_phase=0.0", "plant.delay_periods=2", *rb.gain_set("pd", 4.0)])
    assert rb._verdict(c) != "held" and c["margin"] > 1.0


def test_payload_changes_the_arm_but_not_ctcs_model() -> None:
    from rt_ctrl.config import load_config
    from rt_ctrl.sim import build

    run = build(load_config("paper-case1", ["plant.mass_scale=[1.0, 2.0]"], "ctc"))
    assert run.cfg.controller.model["m"] == [0.5, 1.5]  # nominal
    nominal = build(load_config("paper-case1", [], "ctc")).plant.model.params
    assert not (run.plant.model.params == nominal).all()
