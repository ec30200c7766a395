"""Zenoh transport: real sessions on loopback, the plant and a garbage injector in subprocesses."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from _hostnet import free_port

from rt_ctrl.config import load_config
from rt_link.base import CTRL_STOPPING, PLANT_STOPPING, CmdMsg, StateMsg
from rt_link.zenoh_bus import ZenohPlantPort, open_controller, open_plant, open_router, open_session
from rt_link.zenoh_config import ZenohConfig

PEER = str(Path(__file__).with_name("_zenoh_peer.py"))
N = 2


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def spawn(mode: str, endpoint: str, robot: str = "arm") -> subprocess.Popen:
    return subprocess.Popen([sys.executable, PEER, mode, endpoint, robot, str(N)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen, timeout: float = 10.0) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def random_tau(rng: np.random.Generator, out: np.ndarray) -> None:
    """Finite values with varied bit patterns: wide exponents, signed zero, subnormals; |x| < 1000 (the
    plant echoes tau as q, which FramePolicy bounds at 1000 rad)."""
    out[:] = rng.uniform(-9.99, 9.99, N) * 10.0 ** rng.integers(-300, 2, N)
    if rng.random() < 0.1:
        out[0] = -0.0
    if rng.random() < 0.1:
        out[-1] = 5e-324


class LockStep:
    """The controller side of the echo protocol (tests/_zenoh_peer.py plant)."""

    def __init__(self, port, seed: int = 0) -> None:
        self.port = port
        self.rng = np.random.default_rng(seed)
        self.state, self.cmd = StateMsg(N), CmdMsg(N)
        self.rtt_ns: list[int] = []

    def start(self) -> None:
        assert self.port.wait_state(self.state, 15.0), "no first state from the plant"
        assert self.state.seq == 0
        assert self.port.wait_matching(5.0)

    def round(self, stop: bool = False) -> None:
        cmd, state = self.cmd, self.state
        cmd.seq += 1
        cmd.state_seq = state.seq
        cmd.t = cmd.seq * 1e-3
        cmd.flags = CTRL_STOPPING if stop else 0
        random_tau(self.rng, cmd.tau)
        prev = state.seq
        t0 = time.perf_counter_ns()
        self.port.send_cmd(cmd)
        assert self.port.wait_state(state, 5.0), f"no state after cmd {cmd.seq}"
        self.rtt_ns.append(time.perf_counter_ns() - t0)
        assert state.seq == prev + 1
        assert state.cmd_seq == cmd.seq
        assert state.q.tobytes() == cmd.tau.tobytes()  # bit-exact
        assert state.dq.tobytes() == (-cmd.tau).tobytes()
        assert state.t == cmd.t
        if stop:
            assert state.flags & PLANT_STOPPING

    def report(self, what: str) -> str:
        r = np.sort(np.array(self.rtt_ns)) / 1e3
        line = (f"{what}: {len(r)} round trips, p50 {np.percentile(r, 50):.0f} us, "
                f"p99 {np.percentile(r, 99):.0f} us, max {r[-1]:.0f} us")
        print(line)
        return line


def test_lockstep_round_trips_across_processes(endpoint: str) -> None:
    cfg = ZenohConfig(listen=[endpoint])
    with open_controller(cfg, N, stale_ns=10**9) as port:
        plant = spawn("plant", endpoint)
        try:
            ls = LockStep(port)
            ls.start()
            for _ in range(199):
                ls.round()
            ls.round(stop=True)
            plant_counts = finish(plant)
        finally:
            plant.kill()
        ls.report("zenoh loopback lock-step")
        c = port.counters
        assert c.accepted == 201 and c.total_rejected() == 0 and c.seq_gaps == 0 and c.foreign == 0
        assert plant_counts["accepted"] == 200
        assert sum(v for k, v in plant_counts.items() if k != "accepted") == 0


def test_garbage_from_a_third_process_is_counted_and_ignored(endpoint: str) -> None:
    cfg = ZenohConfig(listen=[endpoint])
    with open_controller(cfg, N, stale_ns=10**9) as port:
        plant = spawn("plant", endpoint)
        injector = None
        try:
            ls = LockStep(port, seed=1)
            ls.start()
            rounds = 0
            t_end = time.monotonic() + 20.0
            while rounds < 200 or injector is None or injector.poll() is None:
                ls.round()
                rounds += 1
                if rounds == 20:
                    injector = spawn("inject", endpoint)
                assert time.monotonic() < t_end
            sent = finish(injector)
            ls.round(stop=True)
            finish(plant)
        finally:
            plant.kill()
            if injector is not None:
                injector.kill()
        time.sleep(0.05)
        port.poll_state(StateMsg(N))  # count any straggler
        ls.report(f"lock-step with garbage ({rounds} rounds)")
        got = port.counters.as_dict()
        print("sent by kind:", sent)
        print("counted:", got)
        for kind, count in sent.items():
            assert got[kind] == count, kind
        assert got["accepted"] == rounds + 2
        assert got["seq_gaps"] == 0 and got["repeated"] == 0


def test_poll_wait_timeout_and_stamps(endpoint: str) -> None:
    cfg = ZenohConfig(listen=[endpoint])
    with open_controller(cfg, N) as ctrl, ZenohPlantPort(cfg, N, now=lambda: 123_456_789) as plant:
        assert plant.wait_matching(5.0)
        state, out = StateMsg(N), StateMsg(N)
        assert not ctrl.poll_state(out)
        for i in range(300):  # one at a time (a ring of 16 would drop a burst)
            state.seq = i
            plant.send_state(state)
            assert not ctrl.wait_state(out, 5.0) or out.seq == i
        # every frame arrived or is counted as lost (DROP congestion control may lose a few under load)
        c = ctrl.counters
        assert c.accepted + c.seq_gaps == 300 and c.accepted > 250 and c.total_rejected() == 0
        assert state.stamp_ns == out.stamp_ns == 123_456_789  # stamped at send with the port's clock
        for timeout in (0.02, 0.0, -1.0, float("nan")):
            assert not ctrl.wait_state(out, timeout)
        plant.stamp_on_send = False
        state.seq, state.stamp_ns = 300, 12345
        plant.send_state(state)
        assert ctrl.wait_state(out, 5.0) and out.seq == 300 and out.stamp_ns == 12345


@pytest.mark.perf
def test_poll_cost_and_wait_timeout_timing(endpoint: str) -> None:
    """Host timing (python -m pytest -m perf): the cost of a poll and how long a wait that times out takes."""
    cfg = ZenohConfig(listen=[endpoint])
    with open_controller(cfg, N) as ctrl, open_plant(cfg, N) as plant:
        assert plant.wait_matching(5.0)
        state, out = StateMsg(N), StateMsg(N)
        k = 20000
        t0 = time.perf_counter_ns()
        for _ in range(k):
            ctrl.poll_state(out)
        empty_us = (time.perf_counter_ns() - t0) / k / 1e3
        one = []
        for i in range(300):
            state.seq = i
            plant.send_state(state)
            time.sleep(0.002)
            for _ in range(500):  # on a loaded host the frame may still be on its way: poll again (bounded)
                t0 = time.perf_counter_ns()
                got = ctrl.poll_state(out)
                dt = time.perf_counter_ns() - t0
                if got:
                    one.append(dt)
                    break
                time.sleep(0.001)
        assert len(one) > 250
        one_us = np.median(one) / 1e3
        print(f"poll_state: empty {empty_us:.2f} us; one frame waiting, after 2 ms idle: {one_us:.2f} us (median)")
        for timeout in (0.02, 0.1):
            t0 = time.monotonic()
            assert not ctrl.wait_state(out, timeout)
            took = time.monotonic() - t0
            assert timeout <= took < timeout + 0.5


def test_matching_waits_for_the_other_side(endpoint: str) -> None:
    cfg = ZenohConfig(listen=[endpoint])
    with open_controller(cfg, N) as ctrl:
        assert not ctrl.wait_matching(0.1)
        with open_plant(cfg, N) as plant:
            assert plant.wait_matching(5.0)
            assert ctrl.wait_matching(5.0)


def test_close_while_another_thread_waits(endpoint: str) -> None:
    cfg = ZenohConfig(listen=[endpoint])
    ctrl = open_controller(cfg, N)
    result: list[bool] = []
    th = threading.Thread(target=lambda: result.append(ctrl.wait_state(StateMsg(N), 10.0)))
    th.start()
    time.sleep(0.1)
    ctrl.close()
    th.join(5.0)  # far less than the wait's 10 s: close() ended it
    assert not th.is_alive() and result == [False] and ctrl.closed
    ctrl.close()  # twice is fine
    assert not ctrl.poll_state(StateMsg(N)) and not ctrl.wait_state(StateMsg(N), 0.1)


def test_telemetry_and_event_publishers(endpoint: str) -> None:
    cfg = ZenohConfig(listen=[endpoint], robot="bench")
    with open_controller(cfg, N) as ctrl:
        obs = open_session(cfg, "observer")
        try:
            sub = obs.declare_subscriber("rt/bench/*", zenoh.handlers.FifoChannel(64))
            tel = ctrl.publisher("telemetry")
            ev = ctrl.publisher("event")
            deadline = time.monotonic() + 5.0
            while not (tel.matching() and ev.matching()):
                assert time.monotonic() < deadline
                time.sleep(0.001)
            tel.put(b"\x01\x02")
            ev.put(memoryview(b"event"))
            ctrl.publish_raw("rt/bench/telemetry", b"raw")
            got = []
            deadline = time.monotonic() + 5.0
            while len(got) < 3 and time.monotonic() < deadline:
                s = sub.try_recv()
                if s is None:
                    time.sleep(0.001)
                else:
                    got.append((str(s.key_expr), s.payload.to_bytes()))
            assert sorted(got) == sorted([("rt/bench/telemetry", b"\x01\x02"), ("rt/bench/event", b"event"),
                                          ("rt/bench/telemetry", b"raw")])
            sub.undeclare()
        finally:
            obs.close()


def test_through_a_router_in_client_mode() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([ep])
    try:
        cfg = ZenohConfig(mode="client", listen=[], connect=[ep])
        with open_controller(cfg, N) as ctrl, open_plant(cfg, N) as plant:
            assert ctrl.wait_matching(5.0) and plant.wait_matching(5.0)
            cmd, got = CmdMsg(N), CmdMsg(N)
            cmd.seq, cmd.tau[:] = 1, [1.5, -2.5]
            ctrl.send_cmd(cmd)
            assert plant.wait_cmd(got, 5.0)
            assert got.tau.tolist() == [1.5, -2.5] and got.seq == 1
    finally:
        router.close()


def test_config_from_the_project_config() -> None:
    # auth "auto" needs credentials (tests/test_zenoh_security.py); "none" is the plain bus
    cfg = ZenohConfig.from_config(load_config("paper-case1").with_values({"bus.zenoh.auth": "none"}))
    assert not cfg.authenticated
    assert cfg.mode == "peer" and cfg.robot == "arm" and cfg.listen == ["tcp/127.0.0.1:7447"]
    assert cfg.keys.state == "rt/arm/state" and cfg.keys.cmd == "rt/arm/cmd"
    assert cfg.endpoints("controller") == (["tcp/127.0.0.1:7447"], [])
    assert cfg.endpoints("plant") == ([], ["tcp/127.0.0.1:7447"])
    z = cfg.zenoh_config("plant")
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    assert json.loads(z.get_json("scouting/gossip/enabled")) is False
    assert json.loads(z.get_json("listen/endpoints")) == []  # the default would listen on all interfaces
    assert json.loads(z.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(z.get_json("mode")) == "peer"


def test_config_tls_keys_and_errors(tmp_path: Path) -> None:
    ca, cert, key = (str(tmp_path / f"a dir/{f}") for f in ("ca.pem", "cert.pem", "key.pem"))
    cfg = ZenohConfig.from_section({"listen": ["tls/127.0.0.1:9"], "tls_root_ca": ca, "tls_cert": cert,
                                    "tls_key": key}, robot="r2")
    z = cfg.zenoh_config("controller")
    tls = json.loads(z.get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == ca
    assert tls["listen_certificate"] == cert and tls["listen_private_key"] == key
    assert tls["connect_certificate"] == cert and tls["connect_private_key"] == key
    assert tls["enable_mtls"] is True
    for section, msg in (({"mode": "mesh"}, "mode"), ({"listen": "tcp/x:1"}, "listen"),
                         ({"tls_cert": cert}, "tls_cert"), ({"bogus": 1}, "bogus")):
        with pytest.raises(ValueError, match=msg):
            ZenohConfig.from_section(section)
    with pytest.raises(ValueError, match="robot"):
        ZenohConfig.from_section({}, robot="a/b")
    with pytest.raises(ValueError, match="client"):
        ZenohConfig(mode="client", listen=["tcp/127.0.0.1:9"]).endpoints("controller")


def make_certs(d: Path) -> tuple[str, dict[str, tuple[str, str]]]:
    """A CA (RSA, openssl) and a certificate for 127.0.0.1 signed by it per role: a PKI made without rt-ctrl."""
    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=rt-ctrl test CA")
    (d / "ext.cnf").write_text("subjectAltName=IP:127.0.0.1\n")
    out = {}
    for role in ("controller", "plant"):
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{role}.key", "-out", f"{role}.csr", "-subj",
            f"/CN=rtctrl-{role}")
        run("x509", "-req", "-in", f"{role}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out",
            f"{role}.pem", "-days", "2", "-extfile", "ext.cnf")
        out[role] = (str(d / f"{role}.pem"), str(d / f"{role}.key"))
    return str(d / "ca.pem"), out


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make certificates")
def test_tls_link_with_certificates_made_elsewhere(tmp_path: Path) -> None:
    ca, certs = make_certs(tmp_path)
    ep = f"tcp/127.0.0.1:{free_port()}"  # used as tls/ with credentials

    def cfg(role: str) -> ZenohConfig:
        return ZenohConfig(listen=[ep], tls_root_ca=ca, tls_cert=certs[role][0], tls_key=certs[role][1])

    assert cfg("plant").authenticated
    with open_controller(cfg("controller"), N) as ctrl, open_plant(cfg("plant"), N) as plant:
        assert plant.wait_matching(5.0)
        state, got = StateMsg(N), StateMsg(N)
        state.seq, state.q[:] = 3, [0.25, 0.5]
        plant.send_state(state)
        assert ctrl.wait_state(got, 5.0) and got.q.tolist() == [0.25, 0.5]
        links = list(ctrl.session.info.links())
        assert [str(link.src).split("/")[0] for link in links] == ["tls"], links
        assert [link.auth_identifier for link in links] == ["rtctrl-plant"]
