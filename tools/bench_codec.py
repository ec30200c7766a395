"""Benchmark of the frame codec: per-frame cost of encode and of receive (check + sequence rules + load).

For n = 2 and n = 7 joints: state and command frames, encoded into the codec's buffer and fed
through `Receiver.feed` (the path every port takes), each timed as the mean over --frames
frames, best of --repeat rounds (gc off): without and with the age rule (`feed_aged`: stale_ns
set, the receiver reads CLOCK_MONOTONIC per frame). Also a rejected frame (one flipped bit:
"corrupt") and, with the policy API, an implausible one (a value beyond the default bounds).

    python tools/bench_codec.py [--frames N] [--repeat R] [--json]
"""

from __future__ import annotations

import argparse
import gc
import inspect
import json
import sys
import time
from functools import partial
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rt_link.base import CmdMsg, StateMsg  # noqa: E402
from rt_link.codec import CmdCodec, FrameChecker, Receiver, StateCodec  # noqa: E402


def _has_policy() -> bool:
    return "policy" in inspect.signature(StateCodec.__init__).parameters


def _best(fn: Any, k: int, repeat: int) -> float:
    """Best mean of `repeat` rounds of fn(k), µs per call."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter_ns()
        fn(k)
        best = min(best, (time.perf_counter_ns() - t0) / k / 1e3)
    return best


def bench(n: int, k: int, repeat: int) -> dict[str, float]:
    """Per-frame µs of encode and feed for both frame kinds with n joints."""
    res: dict[str, float] = {}
    for name, codec_cls, msg_cls in (("state", StateCodec, StateMsg), ("cmd", CmdCodec, CmdMsg)):
        tx = codec_cls(n)
        msg = msg_cls(n)
        for a in ((msg.q, msg.dq) if name == "state" else (msg.tau,)):
            a[:] = [0.1 * (i + 1) for i in range(n)]
        msg.seq, msg.stamp_ns, msg.t = 0, 1, 0.0
        frames = []
        for i in range(k):
            msg.seq = i
            frames.append(bytes(tx.encode(msg)))
        bad = bytearray(frames[0])
        bad[len(bad) // 2] ^= 1
        bad_b = bytes(bad)
        (msg.q if name == "state" else msg.tau)[0] = 1e9  # beyond the default bounds
        huge = bytes(tx.encode(msg))
        out = msg_cls(n)

        def enc(m: int, tx: Any = tx, msg: Any = msg) -> None:
            for _ in range(m):
                tx.encode(msg)

        def feed(m: int, frames: list[bytes] = frames, out: Any = out, codec_cls: Any = codec_cls,
                 stale_ns: int | None = None) -> None:
            rx = Receiver(codec_cls(n), FrameChecker(n, stale_ns))
            for i in range(m):
                rx.feed(frames[i], out)
            if rx.counters.accepted != m:
                raise RuntimeError(f"bench_codec: {m - rx.counters.accepted} of {m} sound frames refused")

        def reject(m: int, out: Any = out, codec_cls: Any = codec_cls, bad_b: bytes = bad_b) -> None:
            rx = Receiver(codec_cls(n), FrameChecker(n, None))
            for _ in range(m):
                rx.feed(bad_b, out)

        res[f"{name}_encode_us"] = _best(enc, k, repeat)
        res[f"{name}_feed_us"] = _best(feed, k, repeat)
        res[f"{name}_feed_aged_us"] = _best(partial(feed, stale_ns=10**10), k, repeat)  # + the age rule
        res[f"{name}_reject_corrupt_us"] = _best(reject, k, repeat)
        if _has_policy():
            res[f"{name}_reject_implausible_us"] = _best(partial(reject, bad_b=huge), k, repeat)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000, help="frames per round (default 100000)")
    ap.add_argument("--repeat", type=int, default=5, help="rounds; the best mean is reported (default 5)")
    ap.add_argument("--json", action="store_true", help="print JSON")
    a = ap.parse_args()
    if a.frames < 1 or a.repeat < 1:
        print("bench_codec: --frames and --repeat must be >= 1", file=sys.stderr)
        return 2
    gc.collect()
    gc.disable()
    doc = {"python": sys.version.split()[0], "policy_api": _has_policy(),
           "n": {str(n): bench(n, a.frames, a.repeat) for n in (2, 7)}}
    gc.enable()
    if a.json:
        print(json.dumps(doc, indent=1))
        return 0
    print(f"frame codec, µs per frame (best mean of {a.repeat} × {a.frames}); policy API: {doc['policy_api']}")
    for n, r in doc["n"].items():
        print(f"  n = {n}: " + "  ".join(f"{k[:-3]} {v:.3f}" for k, v in r.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
