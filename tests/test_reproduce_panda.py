"""tools/reproduce_panda.py, short: its JSON's structure, the page and figures it writes, and what the 7-DOF
reproduction claims on a 3 s run — the recommended law holds the Panda's envelope in the ideal and the
real-time run's timing, TPPC with the paper's k = 2 does not."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

pytest.importorskip("pinocchio")
pytest.importorskip("matplotlib")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import reproduce_panda  # noqa: E402

RUN_KEYS = {"robot", "case", "timing", "controller", "kind", "k", "envelope_held", "max_s_over_omega",
            "max_s_over_omega_after_tf", "worst_joint", "worst_ratio", "max_abs_e_after_tf", "rms_e_after_tf",
            "bound_e", "e_within_bound", "max_abs_tau", "effort", "saturated_ms", "first_singularity_t", "fault_t",
            "fault_cause", "divergence", "joint_limit_events", "plant_nonfinite", "nan_torques"}


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("panda")
    stdout = out / "stdout.json"
    real = sys.stdout
    with stdout.open("w") as f:
        sys.stdout = f
        try:
            rc = reproduce_panda.main(["--quick", "--duration", "3", "--json", "--out-dir", str(out)])
        finally:
            sys.stdout = real
    assert rc == 0
    return json.loads(stdout.read_text()), out


def _run(doc: dict, timing: str, controller: str) -> dict:
    return next(r for r in doc["runs"] if (r["case"], r["timing"], r["controller"]) == ("preset", timing, controller))


def test_the_json_has_every_run_and_every_joint(quick: tuple[dict, Path]) -> None:
    doc, _ = quick
    assert doc["duration"] == 3.0
    assert {(r["timing"], r["controller"]) for r in doc["runs"]} == {
        (t, c) for t in ("ideal", "run") for c in reproduce_panda.CONTROLLERS}
    for r in doc["runs"]:
        assert set(r) >= RUN_KEYS, RUN_KEYS - set(r)
        assert r["robot"] == "panda" and r["ticks"] == 3000
        for key in ("max_s_over_omega", "max_abs_e_after_tf", "max_abs_tau", "effort", "bound_e"):
            assert len(r[key]) == 7, key
        assert r["effort"] == [87.0] * 4 + [12.0] * 3
        assert all(t <= e + 1e-9 for t, e in zip(r["max_abs_tau"], r["effort"]))  # the safety clip holds
    p = doc["robots"]["panda"]
    assert p["joints"] == 7 and p["property1_alpha"] > max(p["alpha"][:6])
    # the rule's k is K_max·ω_Tf² per joint, and the run used it
    rule = _run(doc, "run", "tppc k=rule")
    assert rule["k"] == pytest.approx([g * w * w for g, w in zip(p["gain_max"], p["omega_tf"])])
    assert _run(doc, "run", "tppc k=2")["k"] == [2.0] * 7


def test_recommended_holds_and_tppc_with_the_papers_k_does_not(quick: tuple[dict, Path]) -> None:
    doc, _ = quick
    for timing in ("ideal", "run"):
        rec = _run(doc, timing, "recommended")
        assert rec["envelope_held"] and rec["e_within_bound"], (timing, rec["max_s_over_omega"])
        assert rec["first_singularity_t"] is None and rec["fault_t"] is None
        assert max(rec["max_s_over_omega"]) < 0.95
        bad = _run(doc, timing, "tppc k=2")
        assert not bad["envelope_held"] and bad["worst_ratio"] > 10.0
        assert bad["fault_t"] is not None and bad["fault_t"] < 3.0  # latched: the safe torque took over
        assert bad["nan_torques"] == 0


def test_it_writes_the_page_and_the_figures(quick: tuple[dict, Path]) -> None:
    _, out = quick
    page = (out / "panda.md").read_text()
    assert "python tools/reproduce_panda.py --duration 3 --quick" in page
    assert "| preset | run | recommended | yes |" in page
    assert "| preset | run | tppc k=2 | **no** |" in page
    for name in ("tracking", "error", "envelope", "torque", "tppc_vs_recommended"):
        png = out / f"panda_{name}.png"
        assert png.stat().st_size > 20_000, png
        assert f"({png.name})" in page
    assert "/work" + "/" not in page
