"""The lock-step simulation models the loop it stands for: command timing (`plant.apply_phase`,
`plant.delay_periods`) and the measurement model (`plant.noise_*`, `plant.encoder_bits`), each
checked against an independent reference loop; the paced plant node against the lock-step sim;
the config keys; the CLI reproducing the real-time run's envelope result."""

from __future__ import annotations

import gc
import math
import re
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest
from _sim_clock import SimTime, rate_clock

from plant_emulator.disturbance import Disturbance
from plant_emulator.node import run_paced
from plant_emulator.plant import Plant
from plant_emulator.sensor import Sensor, filter_gain
from rt_ctrl.config import DEFAULTS, ConfigError, load_config
from rt_ctrl.launch import lockstep_over_bus
from rt_ctrl.sim import build, build_plant, simulate
from rt_link.base import PLANT_STOPPING, CmdMsg
from rt_link.rt import StopFlag

DT = 1e-3
FIELDS = ("t", "q", "dq", "q_ref", "dq_ref", "s", "omega", "psi", "xi", "eps", "tau")


def reference_loop(cfg, ticks: int, phase: float = 0.0, delay: int = 0, sensor: Sensor | None = None) -> dict:
    """The lock-step loop written out by hand around a bare Plant (no timing, no sensor of its own):
    command history in a list, `Plant.step` (ideal) or `Plant.step_latched` (phase > 0)."""
    run = build(cfg)
    p0 = run.plant
    plant = Plant(p0.model, p0.dist, p0.q0, p0.dq0, p0.substeps)
    ctrl, ref, n = run.ctrl, run.ref, cfg.n
    ctrl.reset()
    tau = np.zeros(n)
    zero = np.zeros(n)
    hist: list[np.ndarray] = []
    out: dict[str, list] = {k: [] for k in ("q", "dq", "tau", "s", "q_true", "applied")}
    for i in range(ticks):
        t = i * DT
        if sensor is not None:
            sensor.measure(plant.q, plant.dq)
            qm, dqm = sensor.q.copy(), sensor.dq.copy()
        else:
            qm, dqm = plant.q.copy(), plant.dq.copy()
        q_d, dq_d = ref.at(t)
        ctrl.step(t, qm, dqm, q_d.copy(), dq_d.copy(), tau)
        hist.append(tau.copy())
        after = hist[i - delay] if i - delay >= 0 else zero
        before = hist[i - delay - 1] if i - delay - 1 >= 0 else zero
        out["q"].append(qm)
        out["dq"].append(dqm)
        out["tau"].append(tau.copy())
        out["s"].append(ctrl.s.copy())
        out["q_true"].append(plant.q.copy())
        if phase == 0.0:
            plant.step(t, DT, after.copy())
        else:
            plant.step_latched(t, DT, before.copy(), after.copy(), phase)
        out["applied"].append(plant.tau_applied.copy())
    return {k: np.array(v) for k, v in out.items()}


def assert_rows_equal(rows: np.ndarray, ref: dict) -> None:
    for f in ("q", "dq", "tau", "s"):
        np.testing.assert_array_equal(rows[f], ref[f], err_msg=f)


# -- timing ----------------------------------------------------------------------------------


def test_presets_keep_ideal_timing_and_the_default_models_the_run() -> None:
    for preset in ("paper-case1", "paper-case2", "paper-case1-literal"):
        p = load_config(preset).section("plant")
        assert p["apply_phase"] == 0.0 and p["delay_periods"] == 0, preset
    assert DEFAULTS["plant"]["apply_phase"] == DEFAULTS["rt"]["apply_phase"] == 0.7
    assert DEFAULTS["plant"]["delay_periods"] == 0 and DEFAULTS["plant"]["encoder_bits"] == 0
    run = build(load_config("paper-case1"))
    assert run.plant._ideal and run.plant.sensor is None
    assert run.plant.q_meas is run.plant.q  # the controller sees the true state itself


def test_ideal_timing_is_bit_identical_to_the_plain_zoh_loop() -> None:
    cfg = load_config("paper-case2", duration=2.0)
    res = simulate(build(cfg))
    assert_rows_equal(res.rows, reference_loop(load_config("paper-case2", duration=2.0), 2000))


@pytest.mark.parametrize("phase,delay", [(0.7, 0), (0.3, 0), (0.0, 1), (0.0, 2), (0.7, 2)])
def test_phase_and_delay_match_the_reference_loop(phase: float, delay: int) -> None:
    sets = [f"plant.apply_phase={phase}", f"plant.delay_periods={delay}"]
    run = build(load_config("paper-case1", sets, duration=1.5))
    assert not run.plant._ideal
    res = simulate(run)
    ref = reference_loop(load_config("paper-case1", sets, duration=1.5), 1500, phase, delay)
    assert_rows_equal(res.rows, ref)
    # and it is a different run from the ideal one
    ideal = simulate(build(load_config("paper-case1", duration=1.5)))
    assert not np.array_equal(ideal.rows["tau"], res.rows["tau"])


def test_simulate_twice_resets_the_command_path() -> None:
    run = build(load_config("paper-case1", ["plant.apply_phase=0.7", "plant.delay_periods=3"], duration=0.5))
    a, b = simulate(run), simulate(run)
    assert a.rows.tobytes() == b.rows.tobytes()


def _open_loop(delay: int, phase: float, m: int = 400):
    rng = np.random.default_rng(3)
    taus = rng.uniform(-20.0, 20.0, size=(m, 2))
    dist = Disturbance.make("paper", 2, [])
    mod = build_plant(load_config("paper-case1")).model
    a = Plant(mod, dist, [0.4, 0.4], [0.0, 0.0], 10, apply_phase=phase, delay_periods=delay)
    b = Plant(mod, dist, [0.4, 0.4], [0.0, 0.0], 10)
    return taus, a, b


@pytest.mark.parametrize("delay", [1, 2, 5])
def test_delay_shifts_the_applied_torque_by_whole_ticks(delay: int) -> None:
    taus, a, b = _open_loop(delay, 0.0)
    zero = np.zeros(2)
    for i, tau in enumerate(taus):
        a.advance(i * DT, DT, tau.copy())
        want = taus[i - delay] if i >= delay else zero
        assert list(a.tau_applied) == list(want), i  # the command of tick i - D, zero before
        b.step(i * DT, DT, want.copy())
        assert list(a.q) == list(b.q) and list(a.dq) == list(b.dq), i


def test_phase_holds_the_previous_command_until_the_latch() -> None:
    taus, a, b = _open_loop(1, 0.7)
    zero = np.zeros(2)
    for i, tau in enumerate(taus):
        a.advance(i * DT, DT, tau.copy())
        after = taus[i - 1] if i >= 1 else zero
        before = taus[i - 2] if i >= 2 else zero
        b.step_latched(i * DT, DT, before.copy(), after.copy(), 0.7)
        assert list(a.q) == list(b.q) and list(a.dq) == list(b.dq), i
    # the latch really splits the period: not the same as applying `after` over the whole period
    c = Plant(b.model, b.dist, [0.4, 0.4], [0.0, 0.0], 10)
    c.step(0.0, DT, np.array([10.0, 10.0]))
    d = Plant(b.model, b.dist, [0.4, 0.4], [0.0, 0.0], 10)
    d.step_latched(0.0, DT, np.zeros(2), np.array([10.0, 10.0]), 0.7)
    assert list(c.dq) != list(d.dq)


def test_a_small_phase_still_splits_the_period() -> None:
    # round(10 · 0.04) = 0 substeps before the latch would drop the phase: at least one is taken
    mod = build_plant(load_config("paper-case1")).model
    dist = Disturbance.make("paper", 2, [])
    a = Plant(mod, dist, [0.4, 0.4], [0.0, 0.0], 10)
    b = Plant(mod, dist, [0.4, 0.4], [0.0, 0.0], 10)
    a.step_latched(0.0, DT, np.zeros(2), np.array([10.0, 10.0]), 0.04)
    b.step(0.0, DT, np.array([10.0, 10.0]))
    assert list(a.dq) != list(b.dq)


def test_advance_and_measure_allocate_nothing() -> None:
    dist = Disturbance.make("paper", 2, [])
    mod = build_plant(load_config("paper-case1")).model
    sensor = Sensor(2, DT, 1e-4, 1e-3, encoder_bits=18, velocity_filter_hz=200.0, seed=1)
    p = Plant(mod, dist, [0.4, 0.4], [0.0, 0.0], 10, apply_phase=0.7, delay_periods=2, sensor=sensor)
    tau = np.array([10.0, -4.0])
    ts = (np.arange(10_200) * DT).tolist()
    for t in ts[:200]:
        p.measure()
        p.advance(t, DT, tau)
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for t in ts[200:]:
            p.measure()
            p.advance(t, DT, tau)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after - before < 1024, f"{after - before} bytes over 10,000 periods"


# -- the measurement model -------------------------------------------------------------------


def _samples(sensor: Sensor, m: int, q=(0.3, -0.2), dq=(0.1, 0.5)) -> tuple[np.ndarray, np.ndarray]:
    q, dq = np.array(q), np.array(dq)
    Q, V = np.zeros((m, 2)), np.zeros((m, 2))
    for k in range(m):
        sensor.measure(q, dq)
        Q[k], V[k] = sensor.q, sensor.dq
    return Q, V


def test_noise_is_seeded_and_has_the_configured_deviation() -> None:
    sig_q, sig_dq = np.array([1e-3, 2e-4]), np.array([0.01, 0.05])
    a = Sensor(2, DT, sig_q, sig_dq, seed=11)
    Qa, Va = _samples(a, 20_000)
    Qb, Vb = _samples(Sensor(2, DT, sig_q, sig_dq, seed=11), 20_000)
    assert Qa.tobytes() == Qb.tobytes() and Va.tobytes() == Vb.tobytes()
    Qc, _ = _samples(Sensor(2, DT, sig_q, sig_dq, seed=12), 100)
    assert not np.array_equal(Qa[:100], Qc)
    a.reset()
    Qr, Vr = _samples(a, 100)
    assert Qr.tobytes() == Qa[:100].tobytes() and Vr.tobytes() == Va[:100].tobytes()
    eq, ev = Qa - [0.3, -0.2], Va - [0.1, 0.5]
    np.testing.assert_allclose(eq.std(axis=0), sig_q, rtol=0.05)
    np.testing.assert_allclose(ev.std(axis=0), sig_dq, rtol=0.05)
    assert (np.abs(eq.mean(axis=0)) < 5 * sig_q / math.sqrt(20_000)).all()
    assert (np.abs(ev.mean(axis=0)) < 5 * sig_dq / math.sqrt(20_000)).all()
    assert abs(np.corrcoef(eq[:, 0], ev[:, 0])[0, 1]) < 0.05  # independent draws


def test_encoder_quantizes_to_its_step_and_filters_the_difference_velocity() -> None:
    bits, v, fc = 12, 0.5, 200.0
    step = 2 * math.pi / 2**bits
    sen = Sensor(2, DT, encoder_bits=bits, velocity_filter_hz=fc)
    m = 3000
    q_true = 0.1 + v * DT * np.arange(m)
    Q, V = np.zeros(m), np.zeros(m)
    for k in range(m):
        sen.measure(np.array([q_true[k], 0.2]), np.array([v, 0.0]))
        Q[k], V[k] = sen.q[0], sen.dq[0]
    counts = Q / step
    assert np.abs(counts - np.round(counts)).max() < 1e-9  # on the encoder grid
    assert np.abs(Q - q_true).max() <= step / 2 * (1 + 1e-9)
    assert set(np.round(np.diff(Q) / step).astype(int)) == {0, 1}  # one count at a time: steps of 2π/2^bits
    assert V[0] == v  # the filter starts settled on the true velocity
    # the filter is v_f += a·((q_k − q_{k−1})/dt − v_f), a = 1 − exp(−2π f_c dt)
    a = 1 - math.exp(-2 * math.pi * fc * DT)
    assert filter_gain(fc, DT) == a
    vf = v
    for k in range(1, m):
        vf += a * ((Q[k] - Q[k - 1]) / DT - vf)
        assert abs(V[k] - vf) < 1e-9
    assert abs(V[m // 2:].mean() - v) < 0.02 * v
    # f_c = 0: the raw difference, in whole counts per period
    raw = Sensor(1, DT, encoder_bits=bits, velocity_filter_hz=0.0)
    got = []
    for k in range(200):
        raw.measure(np.array([q_true[k]]), np.array([v]))
        got.append(raw.dq[0])
    assert set(np.round(np.array(got[1:]) * DT / step).astype(int)) <= {0, 1}


def test_the_controller_and_the_rows_see_the_measurement_the_plant_integrates_the_truth() -> None:
    sets = ["plant.noise_q=2e-5", "plant.noise_dq=[1e-3, 2e-3]", "plant.encoder_bits=20", "plant.noise_seed=5",
            "plant.apply_phase=0.7"]
    run = build(load_config("paper-case1", sets, duration=1.0))
    res = simulate(run)
    cfg = load_config("paper-case1", sets, duration=1.0)
    sensor = Sensor(2, DT, 2e-5, [1e-3, 2e-3], encoder_bits=20, velocity_filter_hz=200.0, seed=5)
    ref = reference_loop(cfg, 1000, 0.7, 0, sensor)
    assert_rows_equal(res.rows, ref)
    step = 2 * math.pi / 2**20
    counts = res.rows["q"] / step
    assert np.abs(counts - np.round(counts)).max() < 1e-6  # the rows hold the measured q
    assert not np.array_equal(res.rows["q"], ref["q_true"])
    assert np.abs(res.rows["q"] - ref["q_true"]).max() < 10 * 2e-5 + step
    # seeded: the same run again is the same, another seed is another run
    assert simulate(run).rows.tobytes() == res.rows.tobytes()
    other = simulate(build(load_config("paper-case1", [*sets, "plant.noise_seed=6"], duration=1.0)))
    assert not np.array_equal(other.rows["q"], res.rows["q"])


# -- the plant node: lock-step over a bus, and the paced plant of `run` --------------------------


def test_lockstep_plant_node_has_the_same_timing_and_sensor_as_simulate() -> None:
    sets = ["plant.apply_phase=0.7", "plant.delay_periods=1", "plant.noise_q=1e-5", "plant.encoder_bits=18"]
    br = lockstep_over_bus(load_config("paper-case1", sets, duration=1.0), "inproc", None)
    ref = simulate(build(load_config("paper-case1", sets, duration=1.0))).rows
    assert br.rows is not None and len(br.rows) == 1000
    for f in FIELDS:
        assert np.array_equal(br.rows[f], ref[f]), f


class _ControllerInTime:
    """A plant port whose controller answers every state before the latch (a perfect bus)."""

    def __init__(self, run) -> None:
        self.run = run
        self.cmd = CmdMsg(run.cfg.n)
        self.fresh = False
        self.rows: list = []
        run.ctrl.reset()

    def send_state(self, st) -> None:
        if st.flags & PLANT_STOPPING:
            return
        q_d, dq_d = self.run.ref.at(st.t)
        self.run.ctrl.step(st.t, st.q, st.dq, q_d.copy(), dq_d.copy(), self.cmd.tau)
        self.cmd.seq = st.seq
        self.cmd.state_seq = st.seq
        self.cmd.flags = 0
        self.fresh = True
        self.rows.append((st.q.copy(), st.dq.copy(), self.cmd.tau.copy()))

    def poll_cmd(self, out: CmdMsg) -> bool:
        if not self.fresh:
            return False
        out.tau[:] = self.cmd.tau
        out.seq, out.state_seq, out.flags = self.cmd.seq, self.cmd.state_seq, self.cmd.flags
        self.fresh = False
        return True


@pytest.mark.parametrize("extra", [[], ["plant.noise_q=1e-5", "plant.noise_dq=1e-3", "plant.encoder_bits=20"]])
def test_sim_with_the_runs_latch_predicts_the_paced_plant_exactly(extra: list[str]) -> None:
    # `run` latches at rt.apply_phase whatever plant.apply_phase says (the preset's 0.0 here);
    # `sim --set plant.apply_phase=0.7` is then the paced plant whose commands all arrive in time
    cfg = load_config("paper-case1", extra, duration=1.0)
    assert cfg.section("plant")["apply_phase"] == 0.0 and cfg.section("rt")["apply_phase"] == 0.7
    run = build(cfg)
    port = _ControllerInTime(run)
    sim = SimTime()  # the paced loop's periods back to back, on simulated time
    rep = run_paced(build_plant(cfg), port, cfg.rate_hz, float(cfg.section("rt")["apply_phase"]), 1000.0,
                    np.zeros(2), lambda rate: rate_clock(rate, sim), max_periods=1000, log=lambda m: None,
                    stop=StopFlag())
    assert rep.commands == 1000 and rep.late_commands == 0 and rep.watchdog_trips == 0
    sim = simulate(build(load_config("paper-case1", [*extra, "plant.apply_phase=0.7"], duration=1.0))).rows
    q, dq, tau = (np.array([r[j] for r in port.rows]) for j in range(3))
    np.testing.assert_array_equal(q, sim["q"])
    np.testing.assert_array_equal(dq, sim["dq"])
    np.testing.assert_array_equal(tau, sim["tau"])
    ideal = simulate(build(load_config("paper-case1", extra, duration=1.0))).rows
    assert not np.array_equal(tau, ideal["tau"])


# -- config --------------------------------------------------------------------------------


@pytest.mark.parametrize("setting,words", [
    ("plant.delay_periods=101", "0-100"), ("plant.delay_periods=-1", "integer"),
    ("plant.delay_periods=1.5", "integer"), ("plant.apply_phase=1.0", "[0, 1)"),
    ("rt.apply_phase=1.5", "rt.apply_phase"), ("plant.apply_phase=-0.1", ">= 0"),
    ("plant.noise_q=-1e-3", ">= 0"), ("plant.noise_dq=[0.1, -0.1]", ">= 0"), ("plant.noise_q=[1, 2, 3]", "per joint"),
    ("plant.encoder_bits=4", "8-32"), ("plant.encoder_bits=33", "8-32"), ("plant.velocity_filter_hz=-5", ">= 0"),
    ("plant.noise_seed=-1", "integer"), ("plant.noise_seed=1.5", "integer"),
])
def test_bad_timing_and_sensor_values_are_one_line_errors(setting: str, words: str) -> None:
    with pytest.raises(ConfigError) as e:
        load_config("paper-case1", [setting])
    msg = str(e.value)
    assert "\n" not in msg and words in msg and setting.split("=")[0] in msg, msg


def test_good_values_load() -> None:
    cfg = load_config("paper-case1", ["plant.delay_periods=100", "plant.encoder_bits=8", "plant.encoder_bits=32",
                                      "plant.apply_phase=0.999", "plant.noise_q=[0, 1e-3]", "plant.noise_seed=123"])
    p = build_plant(cfg)
    assert p.delay_periods == 100 and p.sensor is not None and p.sensor.bits == 32
    assert list(p.sensor.sig_q) == [0.0, 1e-3] and p.sensor.seed == 123


# -- the CLI: sim with the run's timing shows what `rt-ctrl run` shows -------------------------------


def _max_ratio(out: str) -> list[float]:
    m = re.search(r"max \|s\|/omega per joint: ([0-9.]+) ([0-9.]+)", out)
    assert m, out
    return [float(m.group(1)), float(m.group(2))]


def test_cli_sim_with_the_runs_latch_reproduces_the_runs_envelope_violation() -> None:
    # With the earlier NF-PPC-ED defaults (no margin, gain cap 1/(alpha dt)) the real-time run of
    # paper-case1 left the envelope by a hair (max |s|/omega about 1.001-1.005); the ideal-timing sim
    # did not. The sim with the run's latch reproduces that, and the current defaults (margin 0.1,
    # a delay-derived cap) hold it with either timing.
    base = [sys.executable, "-m", "rt_ctrl.cli", "sim", "--preset", "paper-case1", "--duration", "3", "--no-log"]
    old = ["--set", "controller.margin=0", "--set", f"controller.gain_max={1000.0 / 0.197}"]
    ideal = subprocess.run([*base, *old], capture_output=True, text=True, timeout=120)
    late = subprocess.run([*base, *old, "--set", "plant.apply_phase=0.7"], capture_output=True, text=True,
                          timeout=120)
    now = subprocess.run([*base, "--set", "plant.apply_phase=0.7"], capture_output=True, text=True, timeout=120)
    # the exit status is the verdict: the late timing with the old gains violates (1)
    assert ideal.returncode == 0 and late.returncode == 1 and now.returncode == 0, ideal.stderr + late.stderr
    assert max(_max_ratio(ideal.stdout)) < 1.0 and "held" in ideal.stdout
    r = _max_ratio(late.stdout)
    assert max(r) > 1.0 and "VIOLATED" in late.stdout, late.stdout
    assert max(r) < 1.01  # a hair, as in the run
    assert max(_max_ratio(now.stdout)) < 0.95 and "held" in now.stdout, now.stdout
