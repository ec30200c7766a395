"""Helper processes for the cross-process Zenoh tests (run with sys.executable).

plant   ENDPOINT ROBOT N [CREDS ROLE]: a lock-step echo plant. Each accepted command is answered by a
        state with q = tau, dq = -tau, t = cmd.t, flags = cmd.flags, cmd_seq = cmd.seq and the next seq;
        it stops after a command flagged CTRL_STOPPING and prints its counters as JSON. With CREDS (a
        directory of rt_link.zenoh_security credentials) it uses ROLE's certificate.
inject  ENDPOINT ROBOT N: a third process that publishes garbage on rt/ROBOT/state, paced, and
        prints as JSON how many frames of each expected rejection kind it sent.
forge   ENDPOINT ROBOT N CA CERT KEY SECONDS: an attacker that dials ENDPOINT as given (tls/ or tcp/) with
        the files given ("-" for none; no access control of its own) and, for SECONDS, puts forged valid
        frames (huge seq, stop flags, wild values) on rt/ROBOT/state and rt/ROBOT/cmd, with deletes, one
        per millisecond; prints as JSON how many it put and the most peers its session ever had.
"""

from __future__ import annotations

import json
import sys
import time
import zlib
from pathlib import Path

import numpy as np

from rt_link.base import CTRL_STOPPING, PLANT_STOPPING, CmdMsg, StateMsg
from rt_link.codec import VERSION, CmdCodec, StateCodec
from rt_link.zenoh_bus import ZenohConfig, open_plant, open_session
from rt_link.zenoh_security import load_credentials


def run_plant(endpoint: str, robot: str, n: int, creds: str = "", role: str = "plant") -> int:
    """Echo commands as states until told to stop."""
    files = load_credentials(Path(creds)).for_role(role) if creds else {}
    cfg = ZenohConfig(listen=[endpoint], robot=robot, **files)
    port = open_plant(cfg, n)
    try:
        if not port.wait_matching(10.0):
            print("plant: no controller", file=sys.stderr)
            return 1
        state, cmd = StateMsg(n), CmdMsg(n)
        state.seq = 0
        port.send_state(state)
        while True:
            if not port.wait_cmd(cmd, 10.0):
                print("plant: commands stopped", file=sys.stderr)
                return 1
            state.q[:] = cmd.tau
            np.negative(cmd.tau, out=state.dq)
            state.t = cmd.t
            state.cmd_seq = cmd.seq
            state.seq += 1
            state.flags = cmd.flags
            if cmd.flags & CTRL_STOPPING:
                state.flags |= PLANT_STOPPING
                port.send_state(state)
                break
            port.send_state(state)
        print(json.dumps(port.counters.as_dict()), flush=True)
        time.sleep(0.05)  # let the last state leave before the session closes
        return 0
    finally:
        port.close()


def garbage(n: int, rng: np.random.Generator) -> list[tuple[str, bytes]]:
    """(expected kind, payload) pairs of everything the injector sends."""
    codec = StateCodec(n)
    size = codec.size
    out: list[tuple[str, bytes]] = []

    def frame(seq: int, stamp_ns: int | None = None, q: float = 0.5, joints: int = n) -> bytes:
        c = codec if joints == n else StateCodec(joints)
        m = StateMsg(joints)
        m.q[:] = q
        m.seq = seq
        m.stamp_ns = time.monotonic_ns() if stamp_ns is None else stamp_ns
        return bytes(c.encode(m))

    for _ in range(6):  # random bytes, never our magic, never our length
        length = int(rng.integers(1, 3 * size))
        if length == size:
            length += 1
        out.append(("foreign", b"junk" + rng.bytes(length)))
    out.append(("foreign", b"hello, is anybody there?"))
    for k in (8, 20, size - 1):  # truncated
        out.append(("short", frame(10**6)[:k]))
    out.append(("short", frame(10**6) + b"\0\0"))  # too long
    for bit in (0, 8 * 40 + 3, 8 * size - 1):  # bad magic, payload bit, CRC bit
        raw = bytearray(frame(10**6))
        raw[bit // 8] ^= 1 << (bit % 8)
        out.append(("corrupt", bytes(raw)))
    for _ in range(3):  # a valid frame of another joint count
        out.append(("joints", frame(10**6, joints=n + 1)))
    raw = bytearray(frame(10**6))  # the next version, CRC fixed up
    raw[4] = VERSION + 1
    raw[-4:] = zlib.crc32(raw[:-4]).to_bytes(4, "little")
    out.append(("version", bytes(raw)))
    for _ in range(2):
        out.append(("nonfinite", frame(10**6, q=float("nan"))))
    out.append(("nonfinite", frame(10**6, q=float("inf"))))
    for _ in range(3):  # a frame from long ago (a huge seq: would be accepted if not stale)
        out.append(("stale", frame(10**6, stamp_ns=max(0, time.monotonic_ns() - 10**10))))
    for seq in (0, 1, 2, 3):  # replays of the plant's first states
        out.append(("out_of_order", frame(seq)))
    return out


def run_inject(endpoint: str, robot: str, n: int) -> int:
    """Publish the garbage on the state key, one frame per millisecond."""
    cfg = ZenohConfig(listen=[endpoint], robot=robot)
    session = open_session(cfg, "observer")
    try:
        pub = session.declare_publisher(cfg.keys.state)
        deadline = time.monotonic() + 10.0
        while not pub.matching_status.matching:
            if time.monotonic() > deadline:
                return 1
            time.sleep(0.001)
        rng = np.random.default_rng(7)
        sent: dict[str, int] = {}
        items = garbage(n, rng)
        order = rng.permutation(len(items))
        for i in order:
            kind, payload = items[i]
            pub.put(payload)
            sent[kind] = sent.get(kind, 0) + 1
            time.sleep(0.001)
        print(json.dumps(sent), flush=True)
        time.sleep(0.05)
        pub.undeclare()
        return 0
    finally:
        session.close()


def forged(n: int) -> list[tuple[str, bytes]]:
    """(key suffix, payload): valid frames (right CRC) an attacker would like a node to accept."""
    sc, cc = StateCodec(n), CmdCodec(n)
    out: list[tuple[str, bytes]] = []
    for seq, flags, value in ((2**63, 0, 100.0), (2**64 - 1, PLANT_STOPPING, 1e300), (5, PLANT_STOPPING, 0.0)):
        s = StateMsg(n)
        s.seq, s.flags, s.stamp_ns, s.cmd_seq = seq, flags, time.monotonic_ns(), min(seq, 2**63 - 1)
        s.q[:] = value
        out.append(("state", bytes(sc.encode(s))))
        c = CmdMsg(n)
        c.seq, c.flags, c.stamp_ns, c.state_seq = seq, CTRL_STOPPING if flags else 0, time.monotonic_ns(), 0
        c.tau[:] = value
        out.append(("cmd", bytes(cc.encode(c))))
    return out


def run_forge(endpoint: str, robot: str, n: int, ca: str, cert: str, key: str, seconds: float) -> int:
    """Dial as told and put forged frames on both keys for `seconds`."""
    files = {k: v for k, v in (("tls_root_ca", ca), ("tls_cert", cert), ("tls_key", key)) if v != "-"}
    cfg = ZenohConfig(auth="none", listen=[endpoint], robot=robot, **files)
    session = open_session(cfg, "observer")
    try:
        pubs = {what: session.declare_publisher(f"rt/{robot}/{what}") for what in ("state", "cmd")}
        items = forged(n)
        put = peers = 0
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            what, payload = items[put % len(items)]
            pubs[what].put(payload)
            if put % 10 == 0:
                pubs[what].delete()
            put += 1
            if put % 50 == 0:
                peers = max(peers, len(list(session.info.peers_zid())))
            time.sleep(0.001)
        print(json.dumps({"put": put, "peers": peers}), flush=True)
        return 0
    finally:
        session.close()


def main(argv: list[str]) -> int:
    what, endpoint, robot, n = argv[0], argv[1], argv[2], int(argv[3])
    if what == "plant":
        return run_plant(endpoint, robot, n, *argv[4:6])
    if what == "inject":
        return run_inject(endpoint, robot, n)
    if what == "forge":
        return run_forge(endpoint, robot, n, argv[4], argv[5], argv[6], float(argv[7]))
    raise SystemExit(f"unknown mode {what}")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
