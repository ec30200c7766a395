"""Which CAN bus carries how many joints at which rate: the worst-case load of one control period.

For classic CAN at 1 Mbit/s, CAN FD at 1/5 and 1/8 Mbit/s (arbitration/data), SecOC (CAN FD at 1/5
Mbit/s) and CAN FD without a bit-rate switch: the load at --rate of one state and one command
(rt_link.can_wire.bus_load: worst-case bit stuffing, interframe space included), the highest rate
each bus can carry, and the most joints it carries at --rate (under 100 % and under 80 %). The
Markdown table is the one in docs/can.md ("Bus load").

    python tools/can_load.py [--rate HZ] [--json]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import _script  # noqa: E402

from rt_link import can_wire as cw  # noqa: E402

# (name in the table, format, bit rate, data bit rate; 0 = no bit-rate switch)
BUSES = (("classic CAN, 1 Mbit/s", "classic", 1_000_000, 0),
         ("CAN FD, 1/5 Mbit/s", "fd", 1_000_000, 5_000_000),
         ("CAN FD, 1/8 Mbit/s", "fd", 1_000_000, 8_000_000),
         ("SecOC (CAN FD, 1/5 Mbit/s)", "secoc", 1_000_000, 5_000_000),
         ("CAN FD, 1 Mbit/s, no bit-rate switch", "fd", 1_000_000, 0))
JOINTS = (2, 6, 7, 8)  # the paper's arm, UR5, Franka Panda, the most any format carries


def most_joints(fmt: str, bitrate: int, data_bitrate: int, rate_hz: float, limit: float) -> int:
    """The most joints (0..MAX_JOINTS) whose load at rate_hz is at most `limit`."""
    fit = [n for n in range(1, cw.MAX_JOINTS + 1) if cw.bus_load(n, rate_hz, bitrate, fmt, data_bitrate).load <= limit]
    return max(fit, default=0)


def rows(rate_hz: float) -> list[dict[str, Any]]:
    """One record per bus: its loads and highest rates for JOINTS, and the most joints it carries."""
    out = []
    for name, fmt, br, dbr in BUSES:
        loads = {n: cw.bus_load(n, rate_hz, br, fmt, dbr) for n in JOINTS}
        out.append({"bus": name, "format": fmt, "bitrate": br, "data_bitrate": dbr or br,
                    "frames": {n: ld.frames for n, ld in loads.items()},
                    "busy_us": {n: round(ld.busy_s * 1e6, 1) for n, ld in loads.items()},
                    "load": {n: round(ld.load, 4) for n, ld in loads.items()},
                    "max_rate_hz": {n: int(ld.max_rate_hz) for n, ld in loads.items()},
                    "most_joints": most_joints(fmt, br, dbr, rate_hz, 1.0),
                    "most_joints_80": most_joints(fmt, br, dbr, rate_hz, cw.LOAD_WARN)})
    return out


def markdown(rate_hz: float) -> list[str]:
    """The table of docs/can.md: load at rate_hz and highest rate, per bus and joint count."""
    head = " | ".join(f"n = {n}" for n in JOINTS)
    lines = [f"| bus | frames a period (n = {', '.join(map(str, JOINTS))}) | {head} | joints at {rate_hz:g} Hz "
             "(≤ 100 % / ≤ 80 %) |", "|---|---|" + "---|" * len(JOINTS) + "---|"]
    for r in rows(rate_hz):
        frames = ", ".join(str(r["frames"][n]) for n in JOINTS)
        cells = " | ".join(f"{100 * r['load'][n]:.0f} % · {r['max_rate_hz'][n]} Hz" for n in JOINTS)
        lines.append(f"| {r['bus']} | {frames} | {cells} | {r['most_joints']} / {r['most_joints_80']} |")
    return lines


def main() -> int:
    ap = _script.parser(__doc__)
    ap.add_argument("--rate", type=float, default=1000.0, help="control rate, Hz (default 1000)")
    a = ap.parse_args()
    if not 0 < a.rate < float("inf"):
        ap.error(f"--rate must be a positive number of Hz, got {a.rate}")
    if a.json:
        print(json.dumps({"rate_hz": a.rate, "buses": rows(a.rate)}, indent=1))
    else:
        print("\n".join(markdown(a.rate)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
