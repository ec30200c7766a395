"""Bad input is one line and exit 2, and a run's exit status is its verdict (docs/cli.md, docs/config.md "Bounds").

In-process: every bound of rt_ctrl.config, at the bound (accepted) and past it (one ConfigError line),
the endpoint and key-chunk syntax, the bounded config reads, the verdict and failure rules of the
command line. Through the real `rt-ctrl` script: ports in use, `--out`/`--force` (the old log is never
lost), a controller with no plant, the exit status of sim, sim --bus, run and an interrupted run
against `rt-ctrl audit` of the same log, and `rt-ctrl certs`.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest
from _hostnet import free_port
from _procs import rt_ctrl, run_cli

from rt_ctrl import cli
from rt_ctrl.config import (
    MAX_TICKS,
    ConfigError,
    check_key_chunk,
    check_realtime,
    load_config,
    parse_endpoint,
    read_config_file,
)
from rt_link.base import BusError
from telemetry.mcap_read import LogError, read_log

# Lines a command may print before it fails that are no part of the error: the controller's set-up report,
# the launcher's note when it cleaned up after a killed run (another test's, on a shared machine),
# and a CAN bus-load warning (a real bus's worst case above 80 %).
INFO = ("controller rt setup", "  refused", "rt-ctrl: removed what killed runs left behind", "rt-ctrl: warning: CAN:")


def one_error_line(r: subprocess.CompletedProcess, code: int = 2, prefix: str = "rt-ctrl: error:") -> str:
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == code, (r.returncode, r.stderr, r.stdout)
    lines = [x for x in r.stderr.strip().splitlines() if not x.startswith(INFO)]
    assert len(lines) == 1 and lines[0].startswith(prefix), r.stderr
    return lines[0]


def md5(p: Path) -> str:
    return hashlib.md5(p.read_bytes()).hexdigest()


def verdict_of(text: str, label: str = "verdict:") -> str:
    """'HELD (exit 0)' from a summary's '  verdict: ...' line or the audit's '  VERDICT     ...' line."""
    m = re.search(rf"^\s*{label}\s+(.*)$", text, flags=re.M)
    assert m, text
    return m.group(1).strip()


# -- every bound, in process ---------------------------------------------------------------------

# override -> words the one line must contain past the bound, besides the key itself
PAST: dict[str, list[str]] = {
    "run.rate_hz=20001": ["20000 Hz"],
    "run.rate_hz=1e7": ["out of bounds"],
    "run.rate_hz=0.5": ["1-20000"],
    "run.duration=10001": ["ticks", "cap of 1e+07"],
    "run.startup_timeout_s=3601": ["3600"],
    "rt.phase_us=1e9": ["1e+06"],
    "rt.spin_us=1e6": ["1e+06"],
    "rt.priority=100": ["1-99"],
    "rt.plant_priority=0": [],
    "plant.substeps=1001": ["1-1000"],
    "plant.substeps=1000000000": [],
    "telemetry.ring_capacity=15": ["16-1048576"],
    "telemetry.ring_capacity=1000000000000": [],
    "plant.q0=1e300": ["safety.max_abs_q"],
    "plant.q0=[0.4, 1000.5]": ["1000"],
    "plant.dq0=-10001": ["safety.max_abs_dq"],
    "reference.radius=1000.5": ["max_abs_q"],
    "reference.target=-2000": ["max_abs_q"],
    'reference.offset=[999.0, 0.0]': ["offset + amplitude", "joint 0"],  # with amplitude 2 below
    "reference.freq_hz=501": ["half the rate"],
    "safety.torque_limit=2e6": ["max_abs_tau"],
    "safety.safe_torque=[0.0, -2e6]": ["max_abs_tau"],
    "safety.state_timeout_ms=60001": ["60000"],
    "safety.command_timeout_ms=1e9": [],
    "safety.orphan_hold_s=61": ["60"],
    "bus.can.secoc_window_ms=60001": ["60000", "32 bits"],
    "bus.resend_ms=1e300": [],
    "bus.run_id=9223372036854775808": ["64 bits"],
    "bus.max_seq_jump=4294967297": ["2^32"],
    "controller.k=1e-300": ["1e-12"],
    "controller.omega0=1e15": ["1e+12"],
    "controller.lambda=1e300": [],
    "controller.alpha=1e-13": [],
    "plant.noise_seed=99999999999999999999": ["64 bits"],
    "run.duration=1" + "0" * 400: ["..."],  # a TOML integer too large for a float, cut in the line
    "plant.q0=[1" + "0" * 400 + ", 0.0]": [],
    "bus.robot=a/b": ["key chunk"],
    "bus.robot=*": [],
    'bus.robot=""': [],
    'bus.robot="a b"': [],
    "bus.robot=@arm": [],
    'bus.zenoh.listen=["garbage"]': ["garbage", "protocol"],
    'bus.zenoh.listen=["tcp/127.0.0.1:99999"]': ["1-65535"],
    'bus.zenoh.listen=["tcp/127.0.0.1:0"]': ["1-65535"],
    'bus.zenoh.connect=["tcp/300.1.1.1:7447"]': ["IPv4"],
    'bus.zenoh.connect=["tcp/::1:7447"]': ["brackets"],
    'bus.zenoh.connect=["tcp/127.0.0.1"]': ["host:port"],
    'bus.zenoh.connect=["carrier-pigeon/10.0.0.2:7447"]': ["protocol"],
    'telemetry.publish_listen=["tcp/bad_host!:7448"]': ["host name"],
}
EXTRA = {'reference.offset=[999.0, 0.0]': ["reference.amplitude=2.0", 'reference.kind="sine"']}

# at the bound: accepted
AT = ["run.rate_hz=20000", "run.rate_hz=1", "run.duration=10000", "rt.phase_us=999999", "plant.substeps=1000",
      "telemetry.ring_capacity=16", "telemetry.ring_capacity=1048576", "plant.q0=[1000.0, -1000.0]",
      "plant.dq0=10000.0", "reference.freq_hz=500", "safety.torque_limit=1e6", "safety.orphan_hold_s=60",
      "bus.can.secoc_window_ms=60000",
      "bus.run_id=9223372036854775807", "bus.max_seq_jump=4294967296", "run.startup_timeout_s=3600",
      "bus.robot=arm-2_left.v1", 'bus.zenoh.listen=["tcp/[::1]:7447", "udp/localhost:65535"]',
      'bus.zenoh.connect=["tls/ctrl-host.example:7447#iface=lo", "unixsock-stream//tmp/rtctrl.sock"]']


@pytest.mark.parametrize("item", list(PAST))
def test_past_each_bound_is_one_configerror_line(item: str) -> None:
    with pytest.raises(ConfigError) as ei:
        load_config("paper-case1", [item, *EXTRA.get(item, [])], duration=1.0 if "duration" not in item else None)
    msg = str(ei.value)
    assert "\n" not in msg
    for w in [item.split("=", 1)[0], *PAST[item]]:
        assert w in msg, (w, msg)


@pytest.mark.parametrize("item", AT)
def test_at_each_bound_is_accepted(item: str) -> None:
    cfg = load_config("paper-case1", [item])
    assert cfg.duration * cfg.rate_hz <= MAX_TICKS


def test_the_tick_cap_catches_a_huge_duration_option() -> None:
    with pytest.raises(ConfigError, match=r"1e\+12 s × 1000 Hz = 1e\+15 ticks, above the cap"):
        load_config("paper-case1", duration=1e12)
    load_config("paper-case1", ["run.rate_hz=2000"], duration=MAX_TICKS / 2000)  # exactly the cap


def test_phase_and_spin_below_one_period_for_real_time_only() -> None:
    cfg = load_config("paper-case1", ["run.rate_hz=5000"])  # the defaults 250 µs and 80 µs: sim is fine
    with pytest.raises(ConfigError, match=r"rt.phase_us = 250 µs .* less than one period, 200 µs at 5000 Hz"):
        check_realtime(cfg)
    check_realtime(load_config("paper-case1", ["run.rate_hz=5000", "rt.phase_us=199.9"]))
    with pytest.raises(ConfigError, match=r"rt.spin_us = 80 µs .* 50 µs at 20000 Hz"):
        check_realtime(load_config("paper-case1", ["run.rate_hz=20000", "rt.phase_us=10"]))
    with pytest.raises(ConfigError, match="rt.phase_us = 1000 µs"):
        check_realtime(load_config("paper-case1", ["rt.phase_us=1000"]))  # exactly one period is refused
    check_realtime(load_config("paper-case1"))


def test_endpoint_syntax() -> None:
    assert parse_endpoint("tcp/127.0.0.1:7447", "x") == ("tcp", "127.0.0.1", 7447)
    assert parse_endpoint("tls/[::1]:1#iface=lo", "x") == ("tls", "::1", 1)
    assert parse_endpoint("quic/ctrl-host:7447?rel=1", "x") == ("quic", "ctrl-host", 7447)
    assert parse_endpoint("unixsock-stream//tmp/s", "x") == ("unixsock-stream", "/tmp/s", None)
    for bad in ("", "tcp", "tcp/", "tcp/:7447", "tcp/host:", "tcp/host:-1", "tcp/host:65536", "tcp/host:7447x",
                "tcp/1.2.3.256:1", "tcp/[zz]:1", "tcp/[::1]", "tcp/a..b:1", "tcp/a b:1", "TCP/h:1", "tcp/h:1\n",
                "x" * 600, 7447):
        with pytest.raises(ConfigError, match="^config: name: "):
            parse_endpoint(bad, "name")


def test_key_chunk_syntax() -> None:
    assert check_key_chunk("arm", "bus.robot") == "arm"
    for bad in ("", "a/b", "a*", "a$b", "a?", "a#", "@a", "a b", "a\tb", "x" * 129, 3):
        with pytest.raises(ConfigError, match="bus.robot"):
            check_key_chunk(bad, "bus.robot")


# -- bounded config reads --------------------------------------------------------------------------

def test_config_reads_are_bounded_and_never_block(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    sock_path = tmp_path / "s.toml"
    with socket.socket(socket.AF_UNIX) as s:
        s.bind(str(sock_path))
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * (1 << 20) + "\n")
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b'[run]\n# caf\xe9\n')
    link = tmp_path / "zero.toml"
    link.symlink_to("/dev/zero")
    ok = tmp_path / "ok.toml"
    ok.write_text("[run]\nduration = 0.5 # é\n")
    cases = {fifo: "is a FIFO", "/dev/zero": "is a character device", link: "is a character device",
             tmp_path: "is a directory", sock_path: "is a socket", big: "at most 1 MiB",
             latin: "not a text file (not UTF-8 at byte 11)", tmp_path / "none.toml": "file not found"}
    result: dict[str, str] = {}

    def read_all() -> None:  # in a thread: a read that blocked would leave `result` short, not hang the test
        for path in cases:
            try:
                read_config_file(str(path))
                result[str(path)] = "read"
            except ConfigError as exc:
                result[str(path)] = str(exc)

    th = threading.Thread(target=read_all, daemon=True)
    th.start()
    th.join(60.0)  # a guard against a hang, not a timing figure
    assert not th.is_alive(), f"a config read blocked; done: {result}"
    for path, words in cases.items():
        assert words in result[str(path)], (path, result[str(path)])
        assert "\n" not in result[str(path)]
    assert load_config(str(ok)).duration == 0.5


# -- the command line's rules, in process -------------------------------------------------------

def test_verdict_rules() -> None:
    held = {"verdict": "held", "verdict_detail": "", "exit_code": 0, "problems": []}
    bad = {"verdict": "violated", "verdict_detail": "loop only: 1 interval after host stalls", "exit_code": 1,
           "problems": ["envelope: ...", "loop: 2 overrun(s)", "a", "b"]}
    assert cli.verdict(held, []) == (0, "  verdict: HELD (exit 0)")
    code, text = cli.verdict(bad, [])
    lines = text.splitlines()
    assert code == 1 and lines[-1] == "  verdict: VIOLATED (loop only: 1 interval after host stalls) (exit 1)"
    assert lines[:3] == ["  problem: envelope: ...", "  problem: loop: 2 overrun(s)", "  problem: a"]
    assert "1 more" in lines[3]
    code, text = cli.verdict(held, ["recorder killed by SIGKILL"])
    assert code == 1 and text.endswith("verdict: FAULT (1 run fault; the log alone audits HELD) (exit 1)")
    code, text = cli.verdict(bad, ["x", "y"])
    assert code == 1 and "loop only: 1 interval after host stalls; 2 run faults" in text
    assert cli.verdict(held, [], interrupted=True)[1].endswith("INTERRUPTED (what ran: HELD) (exit 130)")
    assert cli.verdict(bad, ["x"], interrupted=True)[0] == 130
    code, text = cli.verdict(None, [], loop_only=[])
    assert code == 0 and "HELD (no log: the envelope is not checked)" in text
    code, text = cli.verdict(None, [], loop_only=["loop: 1 overrun(s)"])
    assert code == 1 and "VIOLATED (1 problem in the loop's report; no log" in text
    assert cli.verdict(None, [])[0] == 1  # a log without rows: nothing ran


def test_failures_are_one_line_with_their_exit_status() -> None:
    from rt_ctrl.node import NodeError

    assert cli.failure(ConfigError("config: x")) == (2, "rt-ctrl: error: config: x")
    assert cli.failure(BusError("zenoh: cannot\nopen")) == (2, "rt-ctrl: error: zenoh: cannot open")
    assert cli.failure(NodeError("no state from the plant within 1 s")) == (
        1, "rt-ctrl: fault: no state from the plant within 1 s")
    assert cli.failure(OSError(28, "No space left on device", "x.mcap")) == (
        1, "rt-ctrl: fault: No space left on device (x.mcap)")
    code, line = cli.failure(ZeroDivisionError("division by zero"))
    assert code == 70 and line.startswith("rt-ctrl: internal error: ZeroDivisionError: division by zero")


# -- through the real command line ---------------------------------------------------------------

def test_a_listen_port_in_use_is_one_line_before_anything_runs(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        listen = f'bus.zenoh.listen=["tcp/127.0.0.1:{port}"]'
        for args in (["run", "--out", "x.mcap"], ["sim", "--bus", "zenoh", "--out", "x.mcap"],
                     ["ctrl", "--no-log"]):
            line = one_error_line(run_cli([*args, "--quiet", "--duration", "0.2", "--set", listen], tmp_path))
            assert f"port {port} is already in use" in line and "bus.zenoh.listen" in line
        line = one_error_line(run_cli(["router", "--listen", f"tcp/127.0.0.1:{port}"], tmp_path))
        assert "--listen" in line and "in use" in line
        line = one_error_line(run_cli(["run", "--no-log", "--duration", "0.2", "--set", "telemetry.publish=true",
                                       "--set", f'bus.zenoh.listen=["tcp/127.0.0.1:{free_port()}"]',
                                       "--set", f'telemetry.publish_listen=["tcp/127.0.0.1:{port}"]'], tmp_path))
        assert "telemetry.publish_listen" in line and "in use" in line
    assert not any(tmp_path.iterdir())  # nothing logged, nothing reserved
    line = one_error_line(run_cli(["run", "--no-log", "--set", 'bus.zenoh.listen=["tcp/192.0.2.1:7447"]'], tmp_path))
    assert "cannot listen there" in line


def test_out_refuses_an_existing_log_and_force_never_loses_it(tmp_path: Path) -> None:
    log = tmp_path / "run.mcap"
    r = run_cli(["sim", "--quiet", "--duration", "0.2", "--out", str(log)], tmp_path)
    assert r.returncode == 0, r.stderr
    before = md5(log)
    for cmd in (["sim"], ["run"], ["ctrl"], ["record", "--wait", "1"]):  # refused before anything runs
        line = one_error_line(run_cli([*cmd, "--out", str(log)], tmp_path))
        assert f"--out {log} exists" in line and "--force" in line and md5(log) == before
    # --force, then a failure found only as the bus opens (after the config, the ports, the interface):
    # the old log is put back, bit for bit, and nothing else is left in the directory
    nocan = ["--bus", "can", "--set", "bus.can.interface=socketcan", "--set", "bus.can.channel=rtctrl-nocan0"]
    for cmd in (["sim"], ["run"]):
        line = one_error_line(run_cli([*cmd, "--quiet", "--duration", "0.2", "--out", str(log), "--force", *nocan],
                                      tmp_path))
        assert "CAN" in line and md5(log) == before
        assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]
    # ... and without --force a new path that such a failure created is removed again
    one_error_line(run_cli(["run", "--quiet", "--duration", "0.2", "--out", "new.mcap", *nocan], tmp_path))
    assert not (tmp_path / "new.mcap").exists()
    # --force on a run that runs replaces the log
    r = run_cli(["sim", "--quiet", "--duration", "0.3", "--out", str(log), "--force"], tmp_path)
    assert r.returncode == 0 and "300 ticks" in r.stdout and md5(log) != before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]
    line = one_error_line(run_cli(["sim", "--quiet", "--duration", "0.1", "--out", str(tmp_path), "--force"],
                                  tmp_path))
    assert "is a directory" in line


def test_rrd_refuses_an_existing_recording_unless_forced(tmp_path: Path) -> None:
    rrd = tmp_path / "old.rrd"
    rrd.write_bytes(b"an earlier recording")
    for cmd in (["sim"], ["run"]):  # refused before anything runs: no log either
        line = one_error_line(run_cli([*cmd, "--quiet", "--duration", "0.1", "--out", "new.mcap", "--rerun", "save",
                                       "--rrd", str(rrd)], tmp_path))
        assert f"--rrd {rrd} exists" in line and "--force" in line
        assert sorted(p.name for p in tmp_path.iterdir()) == ["old.rrd"] and rrd.read_bytes() == b"an earlier recording"
    r = run_cli(["sim", "--quiet", "--duration", "0.1", "--no-log", "--rerun", "save", "--rrd", str(rrd), "--force"],
                tmp_path)
    assert r.returncode == 0, r.stderr
    assert rrd.read_bytes()[:4] == b"RRF2"  # a Rerun recording now


def test_the_default_log_path_is_always_new(tmp_path: Path) -> None:
    p = tmp_path / "runs" / "20260101-000000-paper-case1-tppc.mcap"
    assert cli._fresh(p) == p
    p.parent.mkdir()
    p.write_bytes(b"x")
    assert cli._fresh(p).name == "20260101-000000-paper-case1-tppc-2.mcap"
    cli._fresh(p).write_bytes(b"y")
    assert cli._fresh(p).name == "20260101-000000-paper-case1-tppc-3.mcap"


def test_ctrl_without_a_plant_is_a_fault_line_and_leaves_no_log(tmp_path: Path) -> None:
    r = run_cli(["ctrl", "--quiet", "--duration", "1", "--out", "c.mcap", "--set", "run.startup_timeout_s=0.5",
                 "--set", "bus.zenoh.auth=none", "--set", f'bus.zenoh.listen=["tcp/127.0.0.1:{free_port()}"]'],
                tmp_path)
    assert "Traceback" not in r.stderr and r.returncode == 1, r.stderr
    faults = [x for x in r.stderr.splitlines() if x.startswith("rt-ctrl: fault:")]
    assert len(faults) == 1 and "no state from the plant within 0.5 s" in faults[0], r.stderr
    assert not (tmp_path / "c.mcap").exists()


def test_sim_exit_status_is_the_audits_verdict_on_the_same_log(tmp_path: Path) -> None:
    for args, code, word in ((["--duration", "0.5"], 0, "HELD"),
                             (["--controller", "nfppc", "--duration", "1.5"], 1, "VIOLATED"),
                             (["--controller", "nfppc", "--duration", "1.5", "--bus", "can"], 1, "VIOLATED")):
        out = tmp_path / f"{word}-{len(args)}.mcap"
        r = run_cli(["sim", "--quiet", "--out", str(out), *args], tmp_path)
        assert "Traceback" not in r.stderr and r.returncode == code, (args, r.returncode, r.stderr)
        v = verdict_of(r.stdout)
        assert r.stdout.rstrip().splitlines()[-1].strip().startswith("verdict:")  # the summary's last line
        assert v.startswith(word) and v.endswith(f"(exit {code})"), v
        a = run_cli(["audit", str(out)], tmp_path)
        assert a.returncode == code and verdict_of(a.stdout, "VERDICT") == v, (a.stdout, v)
        n = run_cli(["sim", "--quiet", "--no-log", *args], tmp_path)  # in memory: the same rules, the same verdict
        assert n.returncode == code and verdict_of(n.stdout) == v, n.stdout


def test_run_exit_status_agrees_with_the_audit_of_its_log(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    r = run_cli(["run", "--quiet", "--duration", "1", "--out", str(out), "--set", "safety.state_timeout_ms=1000",
                 "--set", "safety.command_timeout_ms=1000",
                 "--set", f'bus.zenoh.listen=["tcp/127.0.0.1:{free_port()}"]'], tmp_path)
    assert "Traceback" not in r.stderr and r.returncode in (0, 1), r.stderr
    v = verdict_of(r.stdout)
    assert v.endswith(f"(exit {r.returncode})")
    a = run_cli(["audit", str(out)], tmp_path)
    if "run fault" in v:  # a fault the log cannot show (the plant's or the recorder's end): said on stderr
        assert r.returncode == 1 and "rt-ctrl: fault:" in r.stderr and a.returncode in (0, 1)
    else:  # by content: a host stall can make either verdict; run and audit must agree on it
        assert a.returncode == r.returncode and verdict_of(a.stdout, "VERDICT") == v, (a.stdout, r.stdout)


def rows_once_written(log: Path, proc: subprocess.Popen, guard_s: float = 60.0) -> int:
    """The number of rows in the log a running command writes, once there are any (read as a cut file);
    the guard only stops a hang."""
    end = time.monotonic() + guard_s
    while time.monotonic() < end and proc.poll() is None:
        with contextlib.suppress(LogError, OSError):  # no file yet, or no whole chunk in it yet
            n = len(read_log(log).rows)
            if n:
                return n
        time.sleep(0.05)
    raise AssertionError(f"no rows in {log} (exit {proc.poll()})")


def test_an_interrupted_run_exits_130(tmp_path: Path) -> None:
    log = tmp_path / "int.mcap"
    p = subprocess.Popen([rt_ctrl(), "run", "--quiet", "--out", str(log), "--duration", "60",
                          "--set", f'bus.zenoh.listen=["tcp/127.0.0.1:{free_port()}"]',
                          "--set", "safety.state_timeout_ms=1000", "--set", "safety.command_timeout_ms=1000"],
                         cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen = rows_once_written(log, p)  # the loop has ticked (before it, SIGINT is a fault: nothing ran)
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, (p.returncode, err)
    assert "Traceback" not in err
    v = verdict_of(out)
    assert v.startswith("INTERRUPTED (what ran: ") and v.endswith("(exit 130)"), v
    assert len(read_log(log).rows) >= seen  # the log is closed with every row it had


def test_certs_command(tmp_path: Path) -> None:
    d = tmp_path / "certs"
    r = run_cli(["certs", str(d), "--days", "2", "--host", "ctrl-host"], tmp_path)
    if "not available" in r.stderr:
        pytest.skip("rt_link.zenoh_security is not in this tree")
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in d.iterdir())
    assert "ca.pem" in names and "controller.pem" in names and "plant.key" in names, names
    assert (d.stat().st_mode & 0o777) == 0o700 and ((d / "plant.key").stat().st_mode & 0o777) == 0o600
    line = one_error_line(run_cli(["certs", str(d)], tmp_path))
    assert "--force" in line
    before = (d / "ca.pem").read_bytes()
    assert run_cli(["certs", str(d), "--force"], tmp_path).returncode == 0
    assert (d / "ca.pem").read_bytes() != before
    assert "--days" in one_error_line(run_cli(["certs", str(tmp_path / "e"), "--days", "0"], tmp_path))


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("unshare") is None, reason="needs root and unshare(1) for a "
                    "private tmpfs")
def test_sim_onto_a_full_disk_is_one_fault_line_and_the_log_reads(tmp_path: Path) -> None:
    mnt = tmp_path / "full"
    mnt.mkdir()
    log = mnt / "a.mcap"
    script = (f"mount -t tmpfs -o size=200k tmpfs {mnt} && {rt_ctrl()} sim --quiet --duration 5 --out {log}; "
              f"echo rc=$?; {rt_ctrl()} audit {log} --json > {tmp_path}/audit.json; echo audit=$?")
    r = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, timeout=120)
    assert "Traceback" not in r.stderr and "rc=1" in r.stdout, (r.stdout, r.stderr)
    lines = [x for x in r.stderr.strip().splitlines() if x.startswith("rt-ctrl")]
    assert len(lines) == 1 and lines[0].startswith("rt-ctrl: fault: cannot write the log") and "No space" in lines[0]
    import json

    rep = json.loads((tmp_path / "audit.json").read_text())
    assert rep["truncated"] and 0 < rep["ticks"] < 5000  # what was written before the disk filled
