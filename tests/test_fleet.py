"""The fleet file and `rt-ctrl fleet`: bad files are one line and exit 2; the plan gives every robot its own keys,
run id and certificates, every node client mode behind a router; `rt-ctrl audit` of several logs reports per robot."""

from __future__ import annotations

import json
import os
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
    for key in ('bus.kind="can"', 'bus.zenoh.mode="peer"', "bus.run_id=7", 'telemetry.publish_connect=[]'):
        with pytest.raises(ConfigError, match=f"robot a: set {key.split('=')[0]}: the fleet sets it"):
            fl.load_fleet(write(tmp_path, ROBOT + f"set = [{json.dumps(key)}]\n"))
    f = fl.load_fleet(write(tmp_path, ROBOT + 'preset = "ur5"\n'.replace("preset", "controller")))
    with pytest.raises(ConfigError, match="robot a: .*controller"):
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
    ids = fl.shared_run_ids(f, "t1")
    assert len(set(ids.values())) == 4 and all(i % 2 == 1 and 0 < i < 2**63 for i in ids.values())
    assert ids == fl.shared_run_ids(fl.load_fleet(THREE), "t1")  # every host derives the same ids
    assert not set(ids.values()) & set(fl.shared_run_ids(f, "t2").values())  # a new run: new ids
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


def _fleet_processes(marker: str) -> list[str]:
    """Processes whose command line names this test's directory (none may outlive the fleet)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if marker in cmd:
                out.append(cmd)
    return out


def _log_meta(path: Path) -> dict[str, str]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "rtctrl":
                return dict(m.metadata)
    return {}


def test_local_fleet_end_to_end(tmp_path: Path) -> None:
    """Two arms on this host through one authenticated router, one recorder: each robot its own keys, run id and
    log; the recorder's copy of each is complete; nothing is left running."""
    out = tmp_path / "out"
    r = run_cli(["fleet", str(LOCAL), "--duration", "3", "--out-dir", out, "--quiet"], tmp_path, timeout=180)
    assert r.returncode in (0, 1), r.stderr  # 1: this VM's loop overruns count against a run (docs/realtime.md)
    res = json.loads((out / "fleet.json").read_text())
    assert set(res["robots"]) == {"left", "right"}
    assert res["services"] == {"router": 0, "recorder": 0}
    ids = set()
    for name, x in res["robots"].items():
        assert x["plant_exit"] == 0 and x["controller_exit"] in (0, 1)  # the plant was stopped by its controller
        assert x["log"]["ticks"] > 700 and x["recorder_complete"] is True, x  # 3 s at 250 Hz, less overruns
        assert x["log"]["control_violations"] == 0, x["log"]  # 2 arms at 250 Hz hold here (docs/fleet.md)
        meta = _log_meta(out / f"{name}.mcap")
        assert meta["bus_robot"] == name and meta["mode"] == "run"
        ids.add(meta["run_id"])
        rec = _log_meta(out / "recorder" / f"{name}.mcap")
        assert rec["bus_robot"] == name
        from telemetry.mcap_read import read_log

        own, copy = read_log(out / f"{name}.mcap"), read_log(out / "recorder" / f"{name}.mcap")
        assert copy.config_toml == own.config_toml and f'robot = "{name}"' in copy.config_toml
    assert len(ids) == 2  # a frame of one robot is refused by the other's checks
    assert "left" in r.stdout and "right" in r.stdout
    audit = run_cli(["audit", out / "recorder", "--json"], tmp_path)
    assert set(json.loads(audit.stdout)["robots"]) == {"left", "right"}
    _nothing_left(res, out)


def _nothing_left(res: dict, out: Path) -> None:
    """None of the fleet's processes, nor the controllers' recorder processes (their ring names the controller's
    pid), nor anything naming the output directory is still running."""
    pids = res["pids"]
    assert len(pids) == 6 or len(pids) == 5  # router, (recorder), 2 plants, 2 controllers
    alive = [k for k, pid in pids.items() if Path(f"/proc/{pid}").exists() and "zombie" not in _status(pid)]
    assert not alive, alive
    rings = [f"rtctrl-{pid}-" for k, pid in pids.items() if k.endswith("controller")]
    left = [c for c in _fleet_processes(str(out))] + [c for r in rings for c in _fleet_processes(r)]
    assert not left, left


def _status(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return "zombie"


def test_killing_one_controller_stops_only_its_robot(tmp_path: Path) -> None:
    """SIGKILL of robot left's controller: its plant holds the safe torque, then leaves (orphaned); right goes on
    to its duration and its log has every tick."""
    import signal
    import subprocess
    import time

    from _procs import rt_ctrl

    out = tmp_path / "out"
    fleet = write(tmp_path, LOCAL.read_text().replace("record = true", "record = false"))
    p = subprocess.Popen([rt_ctrl(), "fleet", str(fleet), "--duration", "6", "--out-dir", str(out), "--quiet"],
                         cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    victim = None
    logs = [out / "logs" / f"{r}-controller.log" for r in ("left", "right")]
    for _ in range(600):  # each controller says its real-time setup just before its loop starts
        victim = next((c for c in _fleet_processes(str(out / "left.mcap")) if " ctrl " in c), None)
        if victim and all(f.exists() and "controller rt setup" in f.read_text() for f in logs):
            break
        time.sleep(0.1)
    time.sleep(1.5)
    pids = [int(d.name) for d in Path("/proc").iterdir() if d.name.isdigit() and _cmd(d) == victim]
    assert pids, "left's controller was not found"
    for pid in pids:
        os.kill(pid, signal.SIGKILL)
    stdout, stderr = p.communicate(timeout=120)
    res = json.loads((out / "fleet.json").read_text())
    left, right = res["robots"]["left"], res["robots"]["right"]
    assert left["controller_exit"] == -signal.SIGKILL and left["plant_exit"] == 1  # the plant was orphaned
    assert right["plant_exit"] == 0 and right["log"]["ticks"] + _skipped(out / "right.mcap") >= 6 * 250 - 1
    plant_log = (out / "logs" / "left-plant.log").read_text()
    assert "controller gone" in plant_log and "watchdog" in plant_log
    assert p.returncode == 1
    _nothing_left(res, out)


def _cmd(d: Path) -> str:
    try:
        return (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _skipped(path: Path) -> int:
    from telemetry.audit import audit

    return int(audit(path)["loop"]["skipped"] or 0)


def test_one_shared_router_serves_hosts_without_one(tmp_path: Path) -> None:
    """A host without a router: its nodes dial the first host that has one; that host runs only the router
    (and the recorder), and --print gives each host only its own processes' certificate files."""
    text = ('[fleet]\ncerts = "c"\nrecord_host = "hub"\n'
            '[[host]]\nname = "hub"\naddress = "10.0.0.1"\nrouter_port = 7450\n'
            '[[host]]\nname = "h2"\naddress = "10.0.0.2"\n'
            '[[robot]]\nname = "a"\npreset = "fleet-250"\nhost = "h2"\n')
    f = fl.load_fleet(write(tmp_path, text))
    procs = fl.plan(f, Path("/c"), fl.shared_run_ids(f, "t"))
    assert [(p.role, p.host) for p in procs] == [("router", "hub"), ("recorder", "hub"), ("plant", "h2"),
                                                ("controller", "h2")]
    for p in procs[2:]:
        assert _args(p)["bus.zenoh.connect"] == json.dumps(["tcp/10.0.0.1:7450"])
    assert fl.host_files(procs, "hub") == ["ca.pem", "router.pem", "router.key", "observer.pem", "observer.key"]
    assert fl.host_files(procs, "h2") == ["ca.pem", "a-plant.pem", "a-plant.key", "a-controller.pem",
                                          "a-controller.key"]
    r = run_cli(["fleet", str(tmp_path / "fleet.toml"), "--print"], tmp_path)
    assert r.returncode == 0 and "--run " in r.stdout and "a-controller.key" in r.stdout
    r = run_cli(["fleet", str(tmp_path / "fleet.toml"), "--host", "h2"], tmp_path)
    assert r.returncode == 2 and "--run TAG" in r.stderr
