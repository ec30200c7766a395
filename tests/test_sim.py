"""Lock-step simulation of the paper's cases (rt_ctrl.sim, telemetry.metrics), and the MCAP log
written by `rt-ctrl sim`, read back with the plain mcap reader."""

from __future__ import annotations

import contextlib
import gc
import itertools
import math
import os
import shutil
import subprocess
import sys
import tracemalloc
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from test_mcap import classes_from_file_schema

from plant_emulator.plant import Plant
from rt_ctrl.config import load_config
from rt_ctrl.envelope import omega
from rt_ctrl.law import step_kernel
from rt_ctrl.reference import reference_kernel
from rt_ctrl.sim import SimResult, build, simulate
from rt_ctrl.tap import RowBlock, tap_ring, tap_row
from rt_ctrl.tick import NO_EVENTS, Tick
from telemetry import events, metrics
from telemetry.ring import ShmRing

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

T_BURST, W_BURST = 12.0, 0.05  # the paper-case2 preset's burst
BOUND = 0.03 / 20.0  # ω_Tf / Λ


def _run(preset: str, kind: str):
    cfg = load_config(preset, controller=kind)
    run = build(cfg)
    return run, simulate(run)


@pytest.fixture(scope="module")
def sims() -> dict:
    cache: dict = {}

    def get(preset: str, kind: str):
        if (preset, kind) not in cache:
            cache[preset, kind] = _run(preset, kind)
        return cache[preset, kind]

    return get


def no_nan_torque(res: SimResult) -> None:
    assert res.rows is not None
    assert np.isfinite(res.rows["tau"]).all()


# -- case 1 ----------------------------------------------------------------------------------


def test_tppc_holds_envelope_case1(sims) -> None:
    run, res = sims("paper-case1", "tppc")
    rows = res.rows
    assert len(rows) == 20_000 and res.ticks == 20_000
    env = metrics.envelope(rows)
    assert env["held"], env["violations"][:3]
    assert np.all(np.abs(rows["s"]) < rows["omega"])
    assert not metrics.singularities(rows) and not rows["singular"].any()
    assert not res.fault and res.singular_ticks == 0
    assert not [e for e in res.events if e.kind in ("singularity", "fault")]
    assert not rows["shifting"].any() and np.all(rows["psi"] == 1.0)
    no_nan_torque(res)


def test_literal_nfppc_fails_case1_visibly(sims) -> None:
    run, res = sims("paper-case1", "nfppc")
    rows = res.rows
    sing = metrics.singularities(rows)
    assert sing, "the literal law is expected to lose the envelope in case 1"
    ev_sing = [e for e in res.events if e.kind == "singularity"]
    assert ev_sing and all(e.joint in (0, 1) and math.isfinite(e.t) for e in ev_sing)
    assert [(e.t, e.joint) for e in ev_sing] == [(d["t"], d["joint"]) for d in sing]
    assert all(rows["s"][e.tick, e.joint] == e.s and rows["omega"][e.tick, e.joint] == e.omega for e in ev_sing)
    assert rows["singular"].any()
    # fault latched: one fault event, by the divergence watchdog (|s| > 10 ω for 50 ms: s has left
    # while θ = ψs is still inside) before the first singularity; safe torque (0) from there on
    faults = [e for e in res.events if isinstance(e, events.Fault)]
    div = [e for e in res.events if isinstance(e, events.Divergence)]
    assert len(faults) == 1 and len(div) == 1 and faults[0].tick == div[0].tick
    assert faults[0].cause == events.CAUSE_DIVERGENCE and faults[0].t < sing[0]["t"]
    assert div[0].reason == "ratio" and div[0].value > div[0].limit == run.cfg.safety.divergence_ratio
    assert div[0].ticks == run.cfg.safety.divergence_ticks and div[0].duration_ms == pytest.approx(div[0].ticks)
    assert res.fault and run.ctrl.fault
    i0 = faults[0].tick
    assert np.all(rows["tau"][i0:] == 0.0)
    assert np.any(rows["tau"][:i0] != 0.0)
    no_nan_torque(res)
    # the mechanism: a shift window opened first and ψ went (nearly) to zero before the failure
    first_shift = min(e.t for e in res.events if e.kind == "shift_start")
    assert first_shift < sing[0]["t"] < 2.0  # early, before t_f
    assert rows["psi"][:i0].min() < 0.05
    assert not metrics.envelope(rows)["held"]


def test_nfppc_ed_holds_envelope_and_tracks_case1(sims) -> None:
    run, res = sims("paper-case1", "recommended")
    assert run.ctrl.kind == "nfppc-ed"
    rows = res.rows
    assert np.all(np.abs(rows["s"]) < rows["omega"])
    assert metrics.envelope(rows)["held"]
    assert not metrics.singularities(rows) and not res.fault
    trk = metrics.tracking(rows, 2.0)
    for i in range(2):
        assert trk["max_abs_e_after_tf"][i] <= BOUND
    after = rows["t"] >= 2.0
    assert np.all(np.abs(rows["q"][after] - rows["q_ref"][after]) <= BOUND)
    no_nan_torque(res)


def test_nfppc_windows_logged_as_events(sims) -> None:
    """Every shift window the controller opened appears as a shift_start event (re-opened
    windows included)."""
    run, res = sims("paper-case1", "nfppc")
    for i in range(2):
        starts = [e for e in res.events if isinstance(e, events.Shift) and e.start and e.joint == i]
        assert len(starts) == int(run.ctrl.windows[i]), (i, len(starts), run.ctrl.windows[i])
        assert [e.window for e in starts] == list(range(1, len(starts) + 1))  # each window numbered in turn
        ends = [e for e in res.events if isinstance(e, events.Shift) and not e.start and e.joint == i]
        assert all(e.window >= 1 for e in ends)


# -- case 2 ----------------------------------------------------------------------------------


def test_tppc_breaks_on_case2_burst(sims) -> None:
    run, res = sims("paper-case2", "tppc")
    rows = res.rows
    sing = metrics.singularities(rows)
    assert sing
    assert sing[0]["t"] >= T_BURST
    assert sing[0]["t"] < T_BURST + W_BURST + 0.5
    assert not rows["singular"][rows["t"] < T_BURST].any()
    assert res.fault
    assert [e.kind for e in res.events].count("fault") == 1
    no_nan_torque(res)
    ok, _, singular = metrics.survives(rows, T_BURST, T_BURST + W_BURST, 0.5)
    assert singular and not ok


def test_nfppc_ed_survives_case2_burst(sims) -> None:
    run, res = sims("paper-case2", "nfppc-ed")
    rows = res.rows
    assert not metrics.singularities(rows) and not rows["singular"].any() and not res.fault
    ok, rec, singular = metrics.survives(rows, T_BURST, T_BURST + W_BURST, 0.5)
    assert ok and not singular
    assert rec <= 0.5
    m = rows["t"] >= T_BURST + W_BURST + 0.5
    assert np.all(np.abs(rows["s"][m]) < rows["omega"][m])
    # before the burst it held the envelope, as in case 1
    pre = rows["t"] < T_BURST
    assert np.all(np.abs(rows["s"][pre]) < rows["omega"][pre])
    # the burst really pushed it: the error left the (unshifted) envelope or had to be shifted
    burst = (rows["t"] >= T_BURST) & (rows["t"] < T_BURST + W_BURST + 0.1)
    assert rows["shifting"][burst].any()
    no_nan_torque(res)


def test_case2_matches_case1_before_the_burst(sims) -> None:
    _, a = sims("paper-case1", "nfppc-ed")
    _, b = sims("paper-case2", "nfppc-ed")
    n = int(T_BURST * 1000)
    for f in ("q", "dq", "s", "tau", "psi"):
        np.testing.assert_array_equal(a.rows[f][:n], b.rows[f][:n], err_msg=f)
    assert not np.array_equal(a.rows["q"][n + 10], b.rows["q"][n + 10])


# -- sampling semantics (docs/architecture.md) ------------------------------------------------------


def test_rows_hold_state_at_t_and_zoh_torque(sims) -> None:
    run, res = sims("paper-case2", "nfppc-ed")
    rows = res.rows
    dt = 1e-3
    assert np.array_equal(rows["tick"], np.arange(len(rows)))
    np.testing.assert_array_equal(rows["t"], np.arange(len(rows)) * dt)
    np.testing.assert_array_equal(rows["q"][0], run.plant.q0)
    p = run.plant
    for i in (0, 1, 777, 11_999, 12_010, 12_030, 19_998):
        probe = Plant(p.model, p.dist, rows["q"][i], rows["dq"][i], p.substeps)
        probe.step(float(rows["t"][i]), dt, rows["tau"][i].copy())
        np.testing.assert_array_equal(probe.q, rows["q"][i + 1], err_msg=str(i))
        np.testing.assert_array_equal(probe.dq, rows["dq"][i + 1], err_msg=str(i))
    for i in (0, 500, 1999, 2000, 15_000):
        w = [omega(float(rows["t"][i]), run.cfg.controller.omega0[j], 0.03, 2.0)[0] for j in range(2)]
        assert list(rows["omega"][i]) == w
    s = (rows["dq"] - rows["dq_ref"]) + 20.0 * (rows["q"] - rows["q_ref"])
    np.testing.assert_allclose(rows["s"], s, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rows["q_ref"][:, 0], 0.8 * np.cos(rows["t"]), atol=1e-15)
    np.testing.assert_allclose(rows["q_ref"][:, 1], 0.8 * np.sin(rows["t"]), atol=1e-15)


def test_simulate_is_deterministic() -> None:
    run = build(load_config("paper-case2", controller="nfppc-ed"))
    a = simulate(run, stop=2000)
    b = simulate(run, stop=2000)
    assert a.rows.tobytes() == b.rows.tobytes()
    assert a.events == b.events


# The most memory above its level before that ordinary ticks may hold at any moment (bytes; the peak over 2800 of
# them, not their net growth). It is numba's, not the tick's: a call of a compiled kernel unboxes each array argument
# into a record (an NRT meminfo, ~48 B) that lives for the call, so the peak is the largest call's: 576 B measured
# (block) and 624 B (ring: tap_ring has 10 arrays), the same every tick and gone when the call returns. Anything the
# tick keeps fails this (one 16-byte block a tick: 45 kB), and so does an object it makes and frees of about 1 kB or
# more; a smaller one made outside the kernels (a copy of q: ~130 B; np.empty(64): 624 B) passes, hidden under the
# kernels' records. What the kernels allocate (an array, even one freed in the same tick) is counted exactly
# instead, by nrt_allocations: nothing but those records.
TICK_PEAK_BYTES = 1024


@contextlib.contextmanager
def nrt_allocations() -> Iterator[list[int]]:
    """The allocations numba's runtime makes inside the block (its statistics switched on for it): [count]."""
    from numba.core.runtime import _nrt_python, rtsys  # the switch is what NUMBA_NRT_STATS=1 turns on at start

    was = _nrt_python.memsys_stats_enabled()
    _nrt_python.memsys_enable_stats()
    got = [0]
    try:
        before = rtsys.get_allocation_stats().alloc
        yield got
        got[0] = rtsys.get_allocation_stats().alloc - before
    finally:
        if not was:
            _nrt_python.memsys_disable_stats()


def array_arguments(*kernels: Any) -> int:
    """The array arguments of one call of each compiled kernel: the NRT records a call unboxes, and all it may
    allocate."""
    from numba.core import types

    counts = set()
    for sigs in itertools.product(*(k.nopython_signatures for k in kernels)):
        counts.add(sum(isinstance(a, types.Array) for sig in sigs for a in sig.args))
    (n,) = counts  # the same for every signature compiled
    return n


@pytest.mark.parametrize("into", ["block", "ring"])
def test_an_ordinary_tick_allocates_nothing(into: str) -> None:
    """The one tick of every driver (rt_ctrl.tick.Tick: reference, law, tap, events) on ticks without events: at
    no moment does it hold more than numba's argument records (TICK_PEAK_BYTES), and its kernels allocate no more
    than those records: no array of their own, not even one freed within the tick."""
    run = build(load_config("paper-case1", controller="tppc", duration=3.0))
    rows = simulate(run).rows  # the states of a run without events, replayed into a fresh tick
    run.ctrl.reset()
    ring = ShmRing.create(run.cfg.n, capacity=64) if into == "ring" else None
    try:
        tick = Tick(run, block=RowBlock(run.cfg.n, 64) if into == "block" else None, ring=ring)
        # every argument made before the measurement: the loop itself allocates nothing
        states = [(t, k, q, dq) for t, k, q, dq in zip(rows["t"].tolist(), range(len(rows)), rows["q"], rows["dq"])]
        warm, measured = states[:200], states[200:3000]

        def ticks(part: list[tuple[float, int, np.ndarray, np.ndarray]]) -> None:
            for t, k, q, dq in part:
                tick.law(t, q, dq)
                assert tick.tap(t, k, q, dq, 1, 2, 3) is NO_EVENTS
                tick.count = 0  # the block's cursor back to row 0 (a full ring drops and counts the row)

        ticks(warm)
        gc.collect()
        with nrt_allocations() as kernel:
            tracemalloc.start()
            try:
                ticks(warm)  # traced once before the peak is taken
                tracemalloc.reset_peak()
                before = tracemalloc.get_traced_memory()[0]
                ticks(measured)
                after, peak = tracemalloc.get_traced_memory()
            finally:
                tracemalloc.stop()
    finally:
        if ring is not None:
            ring.close()
    assert peak - before <= TICK_PEAK_BYTES, f"{peak - before} bytes held at once over 2800 ticks"
    assert after - before < 1024, f"{after - before} bytes kept over 2800 ticks"  # one byte a tick would be 2800
    per_tick = array_arguments(reference_kernel, step_kernel, tap_row if into == "block" else tap_ring)
    n = len(warm) + len(measured)
    assert kernel[0] == per_tick * n, f"{kernel[0] / n} NRT allocations a tick, {per_tick} array arguments"
    assert np.array_equal(tick.tau, rows["tau"][2999])  # the replayed tick computed what the run did


# -- the MCAP log written by the CLI ----------------------------------------------------------


def _rt_ctrl() -> str:
    b = Path(sys.executable).parent / "rt-ctrl"
    path = str(b) if b.exists() else shutil.which("rt-ctrl")
    assert path
    return path


def test_cli_sim_writes_mcap_readable_by_plain_reader(tmp_path) -> None:
    out = tmp_path / "X.mcap"
    proc = subprocess.run(
        [_rt_ctrl(), "sim", "--preset", "paper-case1", "--out", str(out), "--duration", "2", "--quiet"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ),
    )
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert out.stat().st_size > 0

    with out.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {ch.topic: ch for ch in summary.channels.values()}
        assert {"/telemetry", "/events"} <= set(topics)
        counts = summary.statistics.channel_message_counts
        assert counts[topics["/telemetry"].id] == 2000
        assert counts.get(topics["/events"].id, 0) >= 1
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        tel, text, typed = [], [], []
        classes: dict = {}
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            if schema.name not in classes:
                classes[schema.name] = classes_from_file_schema(schema.data, schema.name)
            msg = classes[schema.name].FromString(message.data)
            if channel.topic == "/telemetry":
                tel.append((message, msg))
            elif channel.topic == "/events":
                text.append((message, msg))
            else:
                assert channel.topic.startswith("/event/"), channel.topic
                typed.append((channel.topic, msg))

    # the resolved config, as TOML
    assert "config" in meta and "toml" in meta["config"]
    logged = tomllib.loads(meta["config"]["toml"])
    cfg = load_config("paper-case1", duration=2.0)
    run = build(cfg)
    assert logged == tomllib.loads(cfg.to_toml())
    assert logged["controller"]["omega0"] == pytest.approx([16.03, 14.43])
    assert logged["run"]["duration"] == 2.0

    # /telemetry: 2000 ticks, t = tick / 1000, and the same numbers as an in-process run
    assert len(tel) == 2000
    ticks = [m.tick for _, m in tel]
    assert ticks == list(range(2000))
    assert all(abs(m.t - m.tick * 1e-3) < 1e-12 for _, m in tel)
    assert all(msg.log_time == round(m.t * 1e9) for msg, m in tel)
    res = simulate(run)
    for k in (0, 1, 999, 1999):
        m = tel[k][1]
        assert m.n_joints == 2
        assert list(m.q) == list(res.rows["q"][k])
        assert list(m.tau) == list(res.rows["tau"][k])
        assert list(m.omega) == list(res.rows["omega"][k])
        assert list(m.singular) == [False, False]
    assert list(tel[0][1].omega) == pytest.approx([16.03, 14.43])

    # /events: decodable, with the run's shift windows; /event/<topic>: the same records, field by field
    kinds = [m.kind for _, m in text]
    assert kinds
    starts = [(m.t, m.joint) for _, m in text if m.kind == "shift_start"]
    assert starts == [(e.t, e.joint) for e in res.events if e.kind == "shift_start"]
    assert all(m.joint in (-1, 0, 1) for _, m in text)
    shifts = [(m.t, m.tick, m.joint, m.window, m.s, m.omega, m.start) for topic, m in typed if topic == "/event/shift"]
    assert shifts == [(e.t, e.tick, e.joint, e.window, e.s, e.omega, e.start) for e in res.events
                      if isinstance(e, events.Shift)]
