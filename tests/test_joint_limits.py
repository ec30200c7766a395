"""A URDF robot's joint position limits: a JointLimit record when a measured q leaves them (and when it comes
back), in the MCAP log as its own typed topic, and a problem in the audit. The paper's arm has no limits."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pinocchio")

from rt_ctrl.config import load_config  # noqa: E402
from rt_ctrl.launch import mcap_spec, open_sinks, run_metadata  # noqa: E402
from rt_ctrl.run import build  # noqa: E402
from rt_ctrl.safety import joint_limit_changes  # noqa: E402
from rt_ctrl.sim import simulate  # noqa: E402
from telemetry import events  # noqa: E402
from telemetry.audit import audit  # noqa: E402

# the Panda near the upper limit of joint 3 (-0.0698 rad), pushed over it by a step of torque
NEAR = [0.0, -0.785, 0.0, -0.10, 0.0, 1.571, 0.785]
PUSH = ["run.duration=1.0", f"plant.q0={NEAR}", "reference.kind=\"setpoint\"", f"reference.target={NEAR}",
        "disturbance.burst=[{t0 = 0.3, width = 0.2, shape = \"step\", amplitude = [0, 0, 0, -20.0, 0, 0, 0]}]"]


def test_joint_limit_changes_counts_crossings_both_ways() -> None:
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    outside = np.zeros(2)
    assert joint_limit_changes(np.array([0.0, 0.5]), lo, hi, outside) == 0
    assert joint_limit_changes(np.array([1.5, 0.5]), lo, hi, outside) == 1 and list(outside) == [1.0, 0.0]
    assert joint_limit_changes(np.array([1.6, -1.2]), lo, hi, outside) == 1 and list(outside) == [1.0, 1.0]
    assert joint_limit_changes(np.array([0.0, 0.0]), lo, hi, outside) == 2 and list(outside) == [0.0, 0.0]


def test_a_push_past_the_limit_is_a_joint_limit_record_and_an_audit_problem(tmp_path: Path) -> None:
    cfg = load_config("panda", PUSH)
    run = build(cfg)
    out = tmp_path / "push.mcap"
    sink = open_sinks(mcap_spec(out), cfg.n, cfg.to_toml(), run_metadata(cfg, "sim"))
    res = simulate(run, sink)
    sink.close()
    lims = [e for e in res.events if isinstance(e, events.JointLimit)]
    assert lims and lims[0].start and lims[0].joint == 3 and lims[0].q > lims[0].upper
    assert lims[0].t >= 0.3  # not before the push
    q3 = res.rows["q"][:, 3]
    first_out = int(np.argmax(q3 > run.limits[1][3]))
    assert res.rows["tick"][first_out] == lims[0].tick  # the record's tick is the first row beyond the limit
    rep = audit(out)
    assert rep["joint_limits"] and rep["joint_limits"][0]["joint"] == 3
    assert any(p.startswith("joint limits:") for p in rep["problems"]) and rep["exit_code"] == 1
    assert rep["event_counts"].get("joint_limit", 0) == len([e for e in lims if e.start])


def test_the_preset_stays_inside_its_limits_and_the_paper_arm_has_none() -> None:
    run = build(load_config("panda", ["run.duration=2.0"]))
    res = simulate(run)
    assert not [e for e in res.events if isinstance(e, events.JointLimit)]
    lo, hi = run.limits
    assert np.all(res.rows["q"] >= lo) and np.all(res.rows["q"] <= hi)
    assert build(load_config("paper-case1", ["run.duration=0.1"])).limits is None
