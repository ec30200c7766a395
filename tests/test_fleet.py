"""The fleet file and `rt-ctrl fleet`: bad files are one line and exit 2; the plan gives every robot its own keys,
run id and certificates, every node client mode behind a router; `rt-ctrl audit` of several logs reports per robot."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest
from _procs import run_cli

from rt_ctrl import fleet as fl
from rt_ctrl.config import ConfigError

REPO = Path(__file__).resolve().parent.parent
LOCAL = REPO / "examples" / "fleet-local.toml"
THREE = REPO / "examples" / "fleet-3hosts.toml"


def write(tmp_path: Path, text: str, name: str = "fleet.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


ROBOT = '[[robot]]\nname = "a"\npreset = "paper-case1"\n'
BAD = {
    "no-robot": ("[fleet]\nduration = 1.0\n", "at least one [[robot]]"),
    "unknown-table": ("[fleets]\n" + ROBOT, "unknown table"),
    "unknown-key": ('[fleet]\nspeed = 2\n' + ROBOT, "unknown key(s) speed"),
    "robot-unknown-key": (ROBOT + 'colour = "red"\n', "unknown key(s) colour"),
    "duplicate-robot": (ROBOT + ROBOT, "given twice: a"),
    "bad-robot-name": ('[[robot]]\nname = "a/b"\npreset = "paper-case1"\n', "robot name"),
    "role-like-name": ('[[robot]]\nname = "x-plant"\npreset = "paper-case1"\n', "certificate role"),
    "no-source": ('[[robot]]\nname = "a"\n', "one of preset or config"),
    "both-sources": (ROBOT + 'config = "x.toml"\n', "one of preset or config"),
    "bad-duration": ("[fleet]\nduration = -1\n" + ROBOT, "fleet.duration"),
    "unknown-host": (ROBOT + 'host = "mars"\n', "not one of the hosts"),
    "no-router": ('[[host]]\nname = "h1"\naddress = "10.0.0.1"\n' + ROBOT, "no host has a router"),
    "multi-host-no-certs": ('[[host]]\nname = "h1"\naddress = "10.0.0.1"\nrouter_port = 7450\n' + ROBOT,
                            "needs fleet.certs"),
    "bad-set": (ROBOT + 'set = ["run.duration"]\n', "key=value"),
    "not-toml": ("[[robot]\nname=", "not valid TOML"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_fleet_file_is_one_line(tmp_path: Path, case: str) -> None:
    text, words = BAD[case]
    with pytest.raises(ConfigError, match=None) as ei:
        fl.load_fleet(write(tmp_path, text))
    assert words in str(ei.value) and "\n" not in str(ei.value)


def test_bad_robot_config_is_refused_naming_the_robot(tmp_path: Path) -> None:
    f = fl.load_fleet(write(tmp_path, ROBOT + 'set = ["controller.k=-1"]\n'))
    with pytest.raises(ConfigError, match="robot a: .*controller.k"):
        fl.check_robots(f)
    f = fl.load_fleet(write(tmp_path, ROBOT + 'set = ["bus.kind=\\"can\\""]\n'))
    with pytest.raises(ConfigError, match="robot a: a fleet runs over Zenoh"):
        fl.check_robots(f)


def test_cli_bad_fleet_exit_2(tmp_path: Path) -> None:
    r = run_cli(["fleet", str(write(tmp_path, "[fleet]\n"))], tmp_path)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "at least one [[robot]]" in r.stderr
    r = run_cli(["fleet", str(tmp_path / "missing.toml")], tmp_path)
    assert r.returncode == 2 and "no such file" in r.stderr
    r = run_cli(["fleet", str(LOCAL), "--host", "mars"], tmp_path)
    assert r.returncode == 2 and "not one of the file's hosts" in r.stderr


def _args(p: fl.Proc) -> dict[str, str]:
    """The --set keys of a planned command."""
    out: dict[str, str] = {}
    for i, x in enumerate(p.args):
        if x == "--set":
            k, v = p.args[i + 1].split("=", 1)
            out[k] = v
    return out


def test_plan_isolates_every_robot() -> None:
    f = fl.load_fleet(THREE)
    ids = fl.shared_run_ids(f)
    assert len(set(ids.values())) == 4 and all(i % 2 == 1 and 0 < i < 2**63 for i in ids.values())
    assert ids == fl.shared_run_ids(fl.load_fleet(THREE))  # every host derives the same ids
    procs = fl.plan(f, Path("/c"), ids)
    routers = [p for p in procs if p.role == "router"]
    assert [p.host for p in routers] == ["ctrl1", "ctrl2", "plants"]
    # each router dials the ones before it; each serves the whole fleet's robots (its access control)
    assert _args(routers[2])["bus.zenoh.connect"] == json.dumps(["tcp/10.231.0.1:7450", "tcp/10.231.0.2:7450"])
    assert all(p.args.count("--robot") == 4 for p in routers)
    for r in f.robots:
        ctrl = next(p for p in procs if p.role == "controller" and p.robot == r.name)
        plant = next(p for p in procs if p.role == "plant" and p.robot == r.name)
        c, q = _args(ctrl), _args(plant)
        assert ctrl.host == r.host and plant.host == "plants"
        assert c["bus.robot"] == q["bus.robot"] == json.dumps(r.name)
        assert c["bus.run_id"] == q["bus.run_id"] == str(ids[r.name])
        assert c["bus.zenoh.mode"] == q["bus.zenoh.mode"] == '"client"'  # peer mode would bypass the routers
        assert c["bus.zenoh.tls_cert"] == json.dumps(f"/c/{r.name}-controller.pem")
        assert q["bus.zenoh.tls_cert"] == json.dumps(f"/c/{r.name}-plant.pem")
        own = f.host(r.host).router
        assert c["bus.zenoh.connect"] == c["telemetry.publish_connect"] == json.dumps([own])
        assert ctrl.args[ctrl.args.index("--out") + 1] == f"runs/fleet-3hosts/{r.name}.mcap"
    rec = next(p for p in procs if p.role == "recorder")
    assert rec.host == "plants" and rec.args.count("--robot") == 4
    # start order on a host: router, recorder, plants, controllers
    order = [p.role for p in procs if p.host == "plants"]
    assert order == ["router", "recorder", "plant", "plant", "plant", "plant"]


def test_print_gives_every_hosts_commands(tmp_path: Path) -> None:
    r = run_cli(["fleet", str(THREE)], tmp_path)
    assert r.returncode == 0, r.stderr
    lines = [x for x in r.stdout.splitlines() if x.startswith("rt-ctrl ")]
    assert lines[0].startswith("rt-ctrl certs ") and "--fleet" in lines[0]
    kinds = [shlex.split(x)[1] for x in lines[1:]]
    assert kinds.count("router") == 3 and kinds.count("ctrl") == 4 and kinds.count("plant") == 4
    assert kinds.count("record") == 1
    assert "several hosts" in r.stderr
    local = run_cli(["fleet", str(LOCAL), "--print"], tmp_path)
    assert local.returncode == 0 and local.stdout.count("rt-ctrl ctrl ") == 2


def test_refuses_to_overwrite_logs(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "left.mcap").write_bytes(b"logged")
    r = run_cli(["fleet", str(LOCAL), "--out-dir", str(out), "--duration", "1"], tmp_path)
    assert r.returncode == 2 and "already in" in r.stderr
    assert (out / "left.mcap").read_bytes() == b"logged"


def test_audit_of_several_logs_reports_per_robot(tmp_path: Path) -> None:
    data = REPO / "tests" / "data"
    r = run_cli(["audit", str(data / "paper_case1_2s.mcap"), str(data / "old_sim_nfppc_250hz.mcap"), "--json"],
                tmp_path)
    rep = json.loads(r.stdout)
    assert r.returncode == 1 and rep["verdict"] == "violated"
    assert [v["verdict"] for v in rep["robots"].values()] == ["held", "violated"]
    text = run_cli(["audit", str(data / "paper_case1_2s.mcap"), str(tmp_path / "none.mcap")], tmp_path)
    assert text.returncode == 2 and "unreadable" in text.stdout and "held" in text.stdout
