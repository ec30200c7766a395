"""The smallest real fleet across hosts (tools/fleet_net.py): two network namespaces, controllers on one and
plants on the other, a router on each, two robots at 250 Hz (fleet-250), and the controller host's router killed
for 0.5 s with safety.on_state_loss = "resume".

Needs root and iproute2 (skips with the reason otherwise). Checked: both logs are whole and held up to the cut,
the plants ran on the other host (their logs and exits are that host's), both plants' watchdogs tripped and
their commands came back, both controllers logged the state loss and ran to their duration. Counts and events
only, never wall-clock limits.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import fleet_net
import pytest
from _hostnet import NetnsUnavailableError, hosts

FLEET = """
[fleet]
duration = 6.0
record = false
certs = "certs"

[[host]]
name = "ctrl"
address = "10.231.0.1"
router_port = 7450

[[host]]
name = "plants"
address = "10.231.0.2"
router_port = 7450

[[robot]]
name = "a1"
preset = "fleet-250"
host = "ctrl"
plant_host = "plants"

[[robot]]
name = "a2"
preset = "fleet-250"
host = "ctrl"
plant_host = "plants"
"""
# a 0.5 s router kill is a 3-4 s outage (the router's start, then the dialling back-off with TLS): room for it
RESUME = ['safety.on_state_loss="resume"', "safety.resume_within_s=6", "safety.orphan_hold_s=7"]


def _netns_or_skip() -> None:
    try:
        with hosts(["probe"]):
            pass
    except NetnsUnavailableError as exc:
        pytest.skip(f"no network namespaces here: {exc}")


@pytest.fixture(scope="module")
def cut(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    _netns_or_skip()
    d = tmp_path_factory.mktemp("fleet_net")
    (d / "fleet.toml").write_text(FLEET)
    out = d / "out"
    argv = [str(d / "fleet.toml"), "--out-dir", str(out), "--json", "--kill-router", "ctrl", "--at", "1.5",
            "--for", "0.5", *(x for s in RESUME for x in ("--set", s))]
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = fleet_net.main(argv)
    assert code == 0
    return json.loads(buf.getvalue())


def test_addresses_not_in_file_order_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "f.toml").write_text(FLEET.replace("10.231.0.2", "10.231.0.7"))
    assert fleet_net.main([str(tmp_path / "f.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "plants = 10.231.0.7 (here 10.231.0.2)" in err[0]


def test_fleet_copy_points_at_its_certs_and_absolute_configs(tmp_path: Path) -> None:
    data = {"fleet": {"certs": "c"}, "robot": [{"name": "a", "config": "a.toml"}, {"name": "b", "preset": "fleet-250"}]}
    p = fleet_net.fleet_copy(data, tmp_path / "base", tmp_path, ["x.y=1"], False)
    got = fleet_net.tomllib.loads(p.read_text())
    assert got["fleet"] == {"certs": str(tmp_path / "certs"), "record": False}
    assert got["robot"][0]["config"] == str((tmp_path / "base" / "a.toml").resolve())
    assert got["robot"][0]["set"] == got["robot"][1]["set"] == ["x.y=1"]
    assert data["fleet"]["certs"] == "c"  # the caller's tables are not touched


def test_plants_ran_on_the_other_host(cut: dict[str, Any]) -> None:
    out = Path(cut["out_dir"])
    ctrl = json.loads((out / "ctrl" / "fleet.json").read_text())["robots"]
    plants = json.loads((out / "plants" / "fleet.json").read_text())["robots"]
    for r in ("a1", "a2"):
        assert ctrl[r]["plant_exit"] is None and ctrl[r]["controller_exit"] is not None
        assert plants[r]["controller_exit"] is None and plants[r]["plant_exit"] == 0
        assert (out / "plants" / "logs" / f"{r}-plant.log").exists()
        assert not (out / "ctrl" / "logs" / f"{r}-plant.log").exists()
    assert cut["hosts"] == {"ctrl": cut["hosts"]["ctrl"], "plants": 0}


def test_logs_held_and_whole_up_to_the_cut(cut: dict[str, Any]) -> None:
    for r in ("a1", "a2"):
        log = cut["robots"][r]["log"]
        # held up to the cut; after the resume the restarted envelope may be left (docs/fleet.md, "Faults")
        assert not [v for v in log["violations"] if v["t"] < log["cut_t"]], log["violations"]
        assert log["dropped_rows"] == 0
        assert log["cut_t"] is not None and log["t_last"] >= log["cut_t"]
        # before the cut, at most the odd overrun or host stall: under 10 % of the ticks missing
        missing = sum(n for t, n in log["gaps"] if t < log["cut_t"])
        assert missing < 0.1 * log["cut_t"] * log["rate_hz"]


def test_both_plants_tripped_and_their_commands_came_back(cut: dict[str, Any]) -> None:
    for r in ("a1", "a2"):
        p = cut["robots"][r]["plant"]
        assert p["watchdog_trips"] >= 1 and len(p["trips"]) == p["watchdog_trips"]
        assert all(t["limit_ms"] == 100.0 and t["no_command_ms"] >= 100.0 for t in p["trips"])
        assert len(p["back_t"]) >= 1 and p["back_t"][0] > p["trips"][0]["t"]
        assert p["end"] == "controller stopped"


def test_both_controllers_lost_the_states_and_resumed(cut: dict[str, Any]) -> None:
    out = Path(cut["out_dir"])
    for r in ("a1", "a2"):
        log = cut["robots"][r]["log"]
        starts = [x for x in log["state_losses"] if x["start"]]
        # the cut's loss (a host stall of 100 ms or more before it is a loss of its own, resumed too)
        assert [x for x in starts if x["t"] >= log["cut_t"]], (starts, log["cut_t"])
        assert len([x for x in log["state_losses"] if not x["start"]]) == len(starts)  # each one resumed
        assert not [f for f in log["faults"] if f["kind"] == "fault"]  # no state-timeout fault: it resumed
        text = (out / "ctrl" / "logs" / f"{r}-controller.log").read_text()
        assert "exit: duration reached" in text
    ends = {r: [x for x in cut["robots"][r]["log"]["state_losses"] if not x["start"]] for r in ("a1", "a2")}
    assert all(ends.values()), ends  # the log goes on after the resume (the loop beats the ring meanwhile)
    for r in ("a1", "a2"):
        assert not [p for p in cut["robots"][r]["log"]["problems"] if "producer_stale" in p]
