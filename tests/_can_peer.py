"""One side of a lock-step CAN run, as its own process (driven by tests/test_can.py).

    python tests/_can_peer.py ctrl|plant|garbage|attack --interface udp_multicast --channel 239.74.163.2 ...

Prints one JSON line {"ready": true} once its bus is open, then (plant, garbage and attack) waits
for a line on stdin before starting, and prints one JSON line with its results at the end. The
plant sends states with known values (q_j = sin(0.01 seq + j), dq_j = 20 cos(0.01 seq + j)); the
controller checks them and answers tau_j = 100 q_j - 7 dq_j, which the plant checks in turn.
The garbage peer sends frames on the rt-ctrl IDs that must all be rejected, plus unknown IDs and
datagrams that are no CAN frame at all. The attack peer is a third party on a SecOC-secured bus
(without the key): forged, replayed, stale, bit-flipped and truncated frames, forged stop frames,
huge sequence numbers and absurd values; it reports what each receiver must have counted.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import select
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))  # also when run as a peer script
import _hostnet  # noqa: E402
from _hostnet import NetnsUnavailableError, ip  # noqa: E402, F401 - for the tests

from rt_link import can_bus as cb  # noqa: E402
from rt_link import can_wire as cw  # noqa: E402
from rt_link.base import CTRL_STOPPING, PLANT_STOPPING, CmdMsg, FramePolicy, StateMsg

# --- helpers for the tests that start these peers ---------------------------------------------------


@contextlib.contextmanager
def private_netns() -> Iterator[str]:
    """A private network namespace with multicast on its loopback only; deleted afterwards."""
    with _hostnet.private_netns("rtctrl-test") as name:
        yield name


class Peers:
    """Peer processes (this script) inside a network namespace; each prints {"ready": true} first."""

    def __init__(self, ns: str) -> None:
        self.ns = ns
        self.procs: list[subprocess.Popen] = []

    def start(self, *args: str) -> subprocess.Popen:
        p = subprocess.Popen(["ip", "netns", "exec", self.ns, sys.executable, str(Path(__file__)), *args],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.procs.append(p)
        line = p.stdout.readline() if p.stdout is not None else ""
        if not line:
            raise AssertionError(f"peer {args[0]} died: {p.stderr.read() if p.stderr else ''}")
        assert json.loads(line) == {"ready": True}
        return p

    @staticmethod
    def go(*ps: subprocess.Popen) -> None:
        for p in ps:
            assert p.stdin is not None
            p.stdin.write("go\n")
            p.stdin.flush()

    @staticmethod
    def result(p: subprocess.Popen) -> dict:
        out, err = p.communicate(timeout=30)
        assert p.returncode == 0, err
        return json.loads(out.strip().splitlines()[-1])

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait(5)


def need_msgpack() -> str:
    """'' if python-can's udp_multicast can run here, else why not."""
    try:
        import msgpack  # noqa: F401
    except ImportError:
        return "python-can's udp_multicast needs msgpack: install python-can[multicast]"
    return ""


# --- the peers ---------------------------------------------------------------------------------------


def expected_state(seq: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    x = 0.01 * seq + np.arange(n)
    return np.sin(x), 20.0 * np.cos(x)


def expected_tau(q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    return 100.0 * q - 7.0 * dq


def emit(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def config(a: argparse.Namespace) -> cb.CanConfig:
    return cb.CanConfig(interface=a.interface, channel=a.channel, fd=a.fd, port=a.port, secoc=bool(a.secoc_key),
                        secoc_key=a.secoc_key, secoc_window_ms=a.secoc_window_ms)


def policy(a: argparse.Namespace) -> FramePolicy:
    return FramePolicy(run_id=a.run_id)


def big_receive_buffer(bus: can.BusABC, size: int = 1 << 22) -> None:
    """udp_multicast: a larger socket receive buffer, so that a flood does not drop our peer's datagrams
    while this process waits for the CPU (a busy 2-core host); best effort."""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is not None:
        for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
            if opt is not None:
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, opt, size)
                    return


def stdin_has_line() -> bool:
    return bool(select.select([sys.stdin], [], [], 0)[0])


def pct(xs: list[float], p: float) -> float:
    return float(np.percentile(np.array(xs), p)) if xs else math.nan


def run_ctrl(a: argparse.Namespace) -> dict:
    port = cb.open_controller(config(a), a.n, stale_ns=int(a.stale_ms * 1e6), policy=policy(a))
    big_receive_buffer(port.bus)
    emit({"ready": True})
    st, cmd = StateMsg(a.n), CmdMsg(a.n)
    answered = 0
    max_q_err = max_dq_err = 0.0
    bad_seq = 0
    deadline = time.monotonic() + a.timeout
    try:
        while time.monotonic() < deadline:
            if not port.wait_state(st, 0.5):
                continue
            if st.flags & PLANT_STOPPING:
                break
            q, dq = expected_state(st.seq, a.n)
            max_q_err = max(max_q_err, float(np.abs(st.q - q).max()))
            max_dq_err = max(max_dq_err, float(np.abs(st.dq - dq).max()))
            bad_seq += st.cmd_seq != answered - 1  # the plant applied our previous command
            cmd.seq = answered
            cmd.state_seq = st.seq
            cmd.t = st.t
            cmd.stamp_ns = time.monotonic_ns()
            cmd.tau[:] = expected_tau(st.q, st.dq)
            port.send_cmd(cmd)
            answered += 1
    finally:
        port.close()
    return {"role": "ctrl", "answered": answered, "max_q_err": max_q_err, "max_dq_err": max_dq_err,
            "bad_cmd_seq": bad_seq, "counters": port.counters.as_dict()}


def run_plant(a: argparse.Namespace) -> dict:
    port = cb.open_plant(config(a), a.n, stale_ns=int(a.stale_ms * 1e6), policy=policy(a))
    big_receive_buffer(port.bus)
    emit({"ready": True})
    sys.stdin.readline()
    st, cmd = StateMsg(a.n), CmdMsg(a.n)
    rtt: list[float] = []
    timeouts = wrong_ack = stop_seen = 0
    max_tau_err = 0.0
    last_cmd = -1
    i = 0
    try:
        while i < a.rounds or (a.until_stdin and not stdin_has_line()):  # --until-stdin: also until told to stop
            i += 1
            k = i - 1
            st.seq = k
            st.t = k * 1e-3
            st.q[:], st.dq[:] = expected_state(k, a.n)
            st.cmd_seq = last_cmd
            st.stamp_ns = time.monotonic_ns()
            t0 = time.perf_counter()
            port.send_state(st)
            if not port.wait_cmd(cmd, 1.0):
                timeouts += 1
                continue
            rtt.append(time.perf_counter() - t0)
            if cmd.flags & CTRL_STOPPING:  # our controller never sends one: it would be a forged stop taken
                stop_seen += 1
                break
            wrong_ack += cmd.state_seq != k
            last_cmd = cmd.seq
            # the controller saw q, dq after quantisation; tau is checked against what it computed
            # from the exact values, so allow the propagated state LSBs plus the torque LSB
            max_tau_err = max(max_tau_err, float(np.abs(cmd.tau - expected_tau(st.q, st.dq)).max()))
        st.seq = i
        st.flags = PLANT_STOPPING
        for _ in range(3):
            port.send_state(st)
            time.sleep(0.01)
    finally:
        port.close()
    return {"role": "plant", "rounds": i, "replies": len(rtt), "timeouts": timeouts, "stop_seen": stop_seen,
            "wrong_ack": wrong_ack, "max_tau_err": max_tau_err, "rtt_p50_us": pct(rtt, 50) * 1e6,
            "rtt_p99_us": pct(rtt, 99) * 1e6, "counters": port.counters.as_dict()}


def valid_frame(aid: int) -> bytes:
    """A frame with a correct CRC for `aid` (cycle counter 3)."""
    if aid in (cw.ID_STATE_HEAD, cw.ID_CMD_HEAD):
        return cw.pack_head(aid, 3, 0, 0, 0)
    if cw.ID_STATE_J0 <= aid < cw.ID_STATE_J0 + cw.MAX_JOINTS:
        return cw.pack_state_joint(aid, 3, aid - cw.ID_STATE_J0, 1, 2)
    return cw.pack_cmd_joint(aid, 3, aid - cw.ID_CMD_J0, 1)


def run_garbage(a: argparse.Namespace) -> dict:
    bus = cb.open_bus(config(a))
    raw = None
    if a.interface == "udp_multicast":
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    emit({"ready": True})
    sys.stdin.readline()
    sent = {"corrupt": 0, "short": 0, "foreign": 0, "joints": 0, "undecodable": 0}
    ids = (cw.ID_STATE_HEAD, cw.ID_STATE_J0, cw.ID_STATE_J0 + 1, cw.ID_CMD_HEAD, cw.ID_CMD_J0, cw.ID_CMD_J0 + 1)
    end = time.monotonic() + a.seconds
    k = 0
    try:
        while time.monotonic() < end:
            aid = ids[k % len(ids)]
            good = valid_frame(aid)
            bad = bytes((good[0] ^ 0x5A,)) + good[1:]
            frames = [
                ("corrupt", can.Message(arbitration_id=aid, data=bad, is_extended_id=False)),
                ("short", can.Message(arbitration_id=aid, data=good[:5], is_extended_id=False)),
                ("foreign", can.Message(arbitration_id=0x7E0 + k % 8, data=bytes(8), is_extended_id=False)),
                ("joints", can.Message(arbitration_id=cw.ID_STATE_J0 + 6, is_extended_id=False,
                                       data=cw.pack_state_joint(cw.ID_STATE_J0 + 6, 3, 6, 0, 0))),
                ("joints", can.Message(arbitration_id=cw.ID_CMD_J0 + 6, is_extended_id=False,
                                       data=cw.pack_cmd_joint(cw.ID_CMD_J0 + 6, 3, 6, 0))),
            ]
            for kind, m in frames:
                bus.send(m)
                sent[kind] += 1
            if raw is not None:
                raw.sendto(b"not a python-can frame", (a.channel, a.port))
                sent["undecodable"] += 1
            k += 1
            time.sleep(0.0005)
    finally:
        bus.shutdown()
        if raw is not None:
            raw.close()
    return {"role": "garbage", "sent": sent}


SEC_IDS = {cw.ID_STATE_SEC64: "state", cw.ID_CMD_SEC64: "cmd"}


def forged_secured(kind: str, seq: int, flags: int = 0, values: float = 0.5, fv_shift_us: int = 0,
                   run_id: int = 0) -> bytes:
    """A secured frame of the right shape under a key the attacker made up (so the MAC is wrong)."""
    tx = cb._Tx(kind, 2, fd=True, run_id=run_id, key=os.urandom(16),
                clock=lambda: time.time_ns() + fv_shift_us * 1000)
    v = [values, -values]
    return bytes(tx.encode(seq, seq * 1e-3, seq, flags, v, v if kind == "state" else None, 0)[0].data)


def run_attack(a: argparse.Namespace) -> dict:
    """A third party on a SecOC bus, without the key; returns what each direction's receiver must count."""
    bus = cb.open_bus(cb.CanConfig(interface=a.interface, channel=a.channel, fd=True, port=a.port))
    emit({"ready": True})
    sys.stdin.readline()
    want = {d: {"auth": 0, "stale": 0, "replay": 0, "short": 0} for d in ("state", "cmd")}
    own: set[bytes] = set()  # what we sent ourselves (udp_multicast loops it back to us)
    latest: dict[str, bytes] = {}  # the newest authentic frame seen per direction
    old: dict[str, list[tuple[float, bytes]]] = {"state": [], "cmd": []}  # authentic frames to replay when stale
    ids = {"state": cw.ID_STATE_SEC64, "cmd": cw.ID_CMD_SEC64}
    stop_flag = {"state": PLANT_STOPPING, "cmd": CTRL_STOPPING}

    def send(kind: str, aid: int, data: bytes, counted_as: str | None) -> None:
        own.add(data)
        bus.send(can.Message(arbitration_id=aid, data=data, is_extended_id=False, is_fd=True))
        if counted_as is not None:
            want[kind][counted_as] += 1

    def sniff(until: float) -> None:
        while True:
            m = bus.recv(max(0.0, until - time.monotonic()))
            if m is None:
                return
            kind = SEC_IDS.get(m.arbitration_id)
            data = bytes(m.data)
            if kind is not None and data not in own and len(data) == cw.FD_LEN:
                latest[kind] = data
                if len(old[kind]) < 20:
                    old[kind].append((time.monotonic(), data))
            if time.monotonic() >= until:
                return

    t0 = time.monotonic()
    sniff(t0 + 0.05)
    end = t0 + a.seconds
    k = 0
    while time.monotonic() < end:
        for kind in ("state", "cmd"):
            aid = ids[kind]
            send(kind, aid, forged_secured(kind, k, run_id=a.run_id), "auth")  # fresh, plausible, wrong key
            send(kind, aid, forged_secured(kind, k + 1, stop_flag[kind], run_id=a.run_id), "auth")  # forged stop
            send(kind, aid, forged_secured(kind, 2**32 - 1, run_id=a.run_id), "auth")  # huge sequence number
            send(kind, aid, forged_secured(kind, k + 2, values=1e300, run_id=a.run_id), "auth")  # absurd values
            send(kind, aid, forged_secured(kind, k + 3, fv_shift_us=-10_000_000, run_id=a.run_id), "stale")
            # unauthenticated frames that a plain FD or classic port would take (sound CRC, our run id)
            plain = cb._Tx(kind, 2, fd=True, run_id=a.run_id).encode(k, 0.0, -1, stop_flag[kind], [0.1, 0.1],
                                                                      [0.0, 0.0] if kind == "state" else None, 0)[0]
            send(kind, plain.arbitration_id, bytes(plain.data), "auth")
            head = cw.ID_STATE_HEAD if kind == "state" else cw.ID_CMD_HEAD
            msg = can.Message(arbitration_id=head, data=cw.pack_head(head, k, 0, 0, stop_flag[kind], a.run_id),
                              is_extended_id=False)
            bus.send(msg)
            want[kind]["auth"] += 1
            if kind in latest:
                real = latest[kind]
                send(kind, aid, real, None)  # replayed authentic frame, a few ms old
                want[kind]["replay"] += 1
                flipped = bytearray(real)
                flipped[25] ^= 0x01  # one bit of a value
                send(kind, aid, bytes(flipped), "auth")
                flipped = bytearray(real)
                flipped[2] |= stop_flag[kind]  # an authentic frame turned into a stop frame
                if bytes(flipped) != real:
                    send(kind, aid, bytes(flipped), "auth")
                send(kind, aid, real[:32], "short")
            now = time.monotonic()
            while old[kind] and now - old[kind][0][0] > 2.0 * a.secoc_window_ms * 1e-3:
                send(kind, aid, old[kind].pop(0)[1], "stale")  # authentic but older than the window
        k += 4
        sniff(time.monotonic() + 0.002)
    bus.shutdown()
    return {"role": "attack", "want": want, "sniffed": sorted(latest)}


def run_leakcheck(a: argparse.Namespace) -> dict:
    """Send frames with loopback_only on, in a namespace whose routes lead out through `a.dev`."""
    stats = f"/sys/class/net/{a.dev}/statistics/tx_packets"
    with open(stats) as f:
        before = int(f.read())
    tx = cb.open_bus(config(a))
    rx = cb.open_bus(config(a))
    try:
        for i in range(a.rounds):
            tx.send(can.Message(arbitration_id=cw.ID_STATE_HEAD, data=bytes(8), is_extended_id=False))
            if i % 50 == 0:
                time.sleep(0.001)
        got = 0
        while rx.recv(0.2) is not None:
            got += 1
    finally:
        tx.shutdown()
        rx.shutdown()
    with open(stats) as f:
        after = int(f.read())
    return {"role": "leakcheck", "sent": a.rounds, "received": got, "dev_tx_packets": after - before}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("role", choices=["ctrl", "plant", "garbage", "attack", "leakcheck"])
    ap.add_argument("--interface", default="udp_multicast")
    ap.add_argument("--channel", default=cb.UDP_DEFAULT_GROUP)
    ap.add_argument("--port", type=int, default=43113)
    ap.add_argument("--fd", action="store_true")
    ap.add_argument("--n", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=1000)
    ap.add_argument("--seconds", type=float, default=0.3)
    ap.add_argument("--stale-ms", type=float, default=500.0)
    ap.add_argument("--timeout", type=float, default=20.0)
    ap.add_argument("--dev", default="veth0")
    ap.add_argument("--run-id", type=int, default=0)
    ap.add_argument("--secoc-key", default="", help="key file: SecOC on (needs --fd)")
    ap.add_argument("--secoc-window-ms", type=float, default=cw.SECOC_WINDOW_MS)
    ap.add_argument("--until-stdin", action="store_true", help="plant: go on past --rounds until a line on stdin")
    a = ap.parse_args()
    res = {"ctrl": run_ctrl, "plant": run_plant, "garbage": run_garbage, "attack": run_attack,
           "leakcheck": run_leakcheck}[a.role](a)
    emit(res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
