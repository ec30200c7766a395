"""One side of a lock-step CAN run, as its own process (driven by tests/test_can.py).

    python tests/_can_peer.py ctrl|plant|garbage --interface udp_multicast --channel 239.74.163.2 ...

Prints one JSON line {"ready": true} once its bus is open, then (plant and garbage) waits for a
line on stdin before starting, and prints one JSON line with its results at the end. The plant
sends states with known values (q_j = sin(0.01 seq + j), dq_j = 20 cos(0.01 seq + j)); the
controller checks them and answers tau_j = 100 q_j - 7 dq_j, which the plant checks in turn.
The garbage peer sends frames on the rt-ctrl IDs that must all be rejected, plus unknown IDs and
datagrams that are no CAN frame at all.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import sys
import time

import can
import numpy as np

from rt_ctrl.transport import can_bus as cb
from rt_ctrl.transport.base import PLANT_STOPPING, CmdMsg, StateMsg


def expected_state(seq: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    x = 0.01 * seq + np.arange(n)
    return np.sin(x), 20.0 * np.cos(x)


def expected_tau(q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    return 100.0 * q - 7.0 * dq


def emit(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def config(a: argparse.Namespace) -> cb.CanConfig:
    return cb.CanConfig(interface=a.interface, channel=a.channel, fd=a.fd, port=a.port)


def pct(xs: list[float], p: float) -> float:
    return float(np.percentile(np.array(xs), p)) if xs else math.nan


def run_ctrl(a: argparse.Namespace) -> dict:
    port = cb.open_controller(config(a), a.n, stale_ns=int(a.stale_ms * 1e6))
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
    port = cb.open_plant(config(a), a.n, stale_ns=int(a.stale_ms * 1e6))
    emit({"ready": True})
    sys.stdin.readline()
    st, cmd = StateMsg(a.n), CmdMsg(a.n)
    rtt: list[float] = []
    timeouts = wrong_ack = 0
    max_tau_err = 0.0
    last_cmd = -1
    try:
        for i in range(a.rounds):
            st.seq = i
            st.t = i * 1e-3
            st.q[:], st.dq[:] = expected_state(i, a.n)
            st.cmd_seq = last_cmd
            st.stamp_ns = time.monotonic_ns()
            t0 = time.perf_counter()
            port.send_state(st)
            if not port.wait_cmd(cmd, 1.0):
                timeouts += 1
                continue
            rtt.append(time.perf_counter() - t0)
            wrong_ack += cmd.state_seq != i
            last_cmd = cmd.seq
            # the controller saw q, dq after quantisation; tau is checked against what it computed
            # from the exact values, so allow the propagated state LSBs plus the torque LSB
            max_tau_err = max(max_tau_err, float(np.abs(cmd.tau - expected_tau(st.q, st.dq)).max()))
        st.seq = a.rounds
        st.flags = PLANT_STOPPING
        for _ in range(3):
            port.send_state(st)
            time.sleep(0.01)
    finally:
        port.close()
    return {"role": "plant", "rounds": a.rounds, "replies": len(rtt), "timeouts": timeouts,
            "wrong_ack": wrong_ack, "max_tau_err": max_tau_err, "rtt_p50_us": pct(rtt, 50) * 1e6,
            "rtt_p99_us": pct(rtt, 99) * 1e6, "counters": port.counters.as_dict()}


def valid_frame(aid: int) -> bytes:
    """A frame with a correct CRC for `aid` (cycle counter 3)."""
    if aid in (cb.ID_STATE_HEAD, cb.ID_CMD_HEAD):
        return cb.pack_head(aid, 3, 0, 0, 0)
    if cb.ID_STATE_J0 <= aid < cb.ID_STATE_J0 + cb.MAX_JOINTS:
        return cb.pack_state_joint(aid, 3, aid - cb.ID_STATE_J0, 1, 2)
    return cb.pack_cmd_joint(aid, 3, aid - cb.ID_CMD_J0, 1)


def run_garbage(a: argparse.Namespace) -> dict:
    bus = cb.open_bus(config(a))
    raw = None
    if a.interface == "udp_multicast":
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    emit({"ready": True})
    sys.stdin.readline()
    sent = {"corrupt": 0, "short": 0, "foreign": 0, "joints": 0, "undecodable": 0}
    ids = (cb.ID_STATE_HEAD, cb.ID_STATE_J0, cb.ID_STATE_J0 + 1, cb.ID_CMD_HEAD, cb.ID_CMD_J0, cb.ID_CMD_J0 + 1)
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
                ("joints", can.Message(arbitration_id=cb.ID_STATE_J0 + 6, is_extended_id=False,
                                       data=cb.pack_state_joint(cb.ID_STATE_J0 + 6, 3, 6, 0, 0))),
                ("joints", can.Message(arbitration_id=cb.ID_CMD_J0 + 6, is_extended_id=False,
                                       data=cb.pack_cmd_joint(cb.ID_CMD_J0 + 6, 3, 6, 0))),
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


def run_leakcheck(a: argparse.Namespace) -> dict:
    """Send frames with loopback_only on, in a namespace whose routes lead out through `a.dev`."""
    stats = f"/sys/class/net/{a.dev}/statistics/tx_packets"
    with open(stats) as f:
        before = int(f.read())
    tx = cb.open_bus(config(a))
    rx = cb.open_bus(config(a))
    try:
        for i in range(a.rounds):
            tx.send(can.Message(arbitration_id=cb.ID_STATE_HEAD, data=bytes(8), is_extended_id=False))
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
    ap.add_argument("role", choices=["ctrl", "plant", "garbage", "leakcheck"])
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
    a = ap.parse_args()
    res = {"ctrl": run_ctrl, "plant": run_plant, "garbage": run_garbage, "leakcheck": run_leakcheck}[a.role](a)
    emit(res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
