"""Starting the nodes: ports from the config, the plant process, the recorder, and the runs."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rt_ctrl.config import Config, ConfigError
from rt_ctrl.rt import RateClock, RtSetup, StopFlag, restore_gc, setup_realtime
from rt_ctrl.sim import Run, build, build_plant
from rt_ctrl.transport.base import ControllerPort, PlantPort


class FanSink:
    """Several telemetry sinks as one (MCAP and Rerun in the same run)."""

    def __init__(self, sinks: list[Any]) -> None:
        self.sinks = sinks

    def write_rows(self, rows: np.ndarray) -> None:
        for s in self.sinks:
            s.write_rows(rows)

    def write_event(self, t: float, kind: str, joint: int = -1, detail: str = "", tick: int = 0) -> None:
        for s in self.sinks:
            s.write_event(t, kind, joint, detail, tick)

    def close(self) -> None:
        for s in self.sinks:
            s.close()


def _stale_ns(ms: float) -> int:
    return int(ms * 1e6)


def _port(cfg: Config, bus: str, role: str) -> Any:
    """Open one side's port on a bus that reaches other processes (zenoh or can)."""
    timeout_ms = cfg.safety.state_timeout_ms if role == "controller" else cfg.safety.command_timeout_ms
    if bus == "zenoh":
        from rt_ctrl.transport import zenoh_bus as mod

        config_cls: Any = mod.ZenohConfig
    elif bus == "can":
        from rt_ctrl.transport import can_bus as mod

        config_cls = mod.CanConfig
    else:
        raise ConfigError(f"bus {bus!r} has no {role} port across processes (use zenoh or can)")
    opener = mod.open_controller if role == "controller" else mod.open_plant
    try:
        bus_cfg = config_cls.from_config(cfg)
        return opener(bus_cfg, cfg.n, _stale_ns(timeout_ms))
    except ValueError as exc:  # a bus setting the transport refuses (endpoint, key, interface option)
        raise ConfigError(f"bus.{bus}: {exc}") from None


def controller_port(cfg: Config, bus: str) -> ControllerPort:
    """The controller's port on the configured bus (zenoh or can)."""
    return _port(cfg, bus, "controller")


def plant_port(cfg: Config, bus: str) -> PlantPort:
    """The plant's port on the configured bus (zenoh or can)."""
    return _port(cfg, bus, "plant")


def same_process_ports(cfg: Config, bus: str) -> tuple[ControllerPort, PlantPort]:
    """Both ports in this process (in-process link, or CAN on the `virtual` interface)."""
    if bus == "inproc":
        from rt_ctrl.transport.inproc import inproc_pair

        return inproc_pair(cfg.n)
    if bus == "can":
        from rt_ctrl.transport import can_bus

        cc = can_bus.CanConfig.from_config(cfg)
        return (can_bus.open_controller(cc, cfg.n, None), can_bus.open_plant(cc, cfg.n, None))
    raise ConfigError(f"bus {bus!r} cannot run both nodes in one process")


def plant_in_process(cfg: Config, bus: str) -> bool:
    """True when the plant must run in a thread of this process (inproc, or CAN `virtual`)."""
    return bus == "inproc" or (bus == "can" and cfg.section("bus.can")["interface"] == "virtual")


def rt_setup_for(cfg: Config, role: str) -> RtSetup:
    r = cfg.section("rt")
    if not r["enabled"]:
        return RtSetup(refused=["real-time setup disabled (rt.enabled = false)"])
    prio = r["priority"] if role == "ctrl" else r["plant_priority"]
    cpu = r["cpu"] if role == "ctrl" else r["plant_cpu"]
    if cpu >= (os.cpu_count() or 1):
        cpu = None
    return setup_realtime(priority=prio, cpu=cpu, lock_memory=r["lock_memory"], freeze_gc=r["freeze_gc"],
                          dma_latency=r["dma_latency"])


def clock_factory(cfg: Config):
    r = cfg.section("rt")
    return lambda rate: RateClock(rate, int(r["spin_us"] * 1e3), int(r["stall_periods"]))


# --- the plant node -----------------------------------------------------------------------------

def plant_node(cfg: Config, port: PlantPort, mode: str, log=None, stop: StopFlag | None = None,
               rt: bool = True) -> Any:
    """Run the plant node on `port` until the controller stops it; returns the PlantReport."""
    from plant_emulator import node

    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    plant = build_plant(cfg)
    if mode == "lockstep":
        return node.run_lockstep(plant, port, cfg.rate_hz, float(cfg.section("bus")["resend_ms"]),
                                 idle_timeout_s=float(cfg.section("run")["startup_timeout_s"]), log=log, stop=stop)
    setup = rt_setup_for(cfg, "plant") if rt else RtSetup()
    if rt:
        log("plant " + setup.report())
    try:
        return node.run_paced(plant, port, cfg.rate_hz, float(cfg.section("rt")["apply_phase"]),
                              cfg.safety.command_timeout_ms, np.array(cfg.safety.safe_torque),
                              clock_factory(cfg), log=log, stop=stop)
    finally:
        if rt:
            restore_gc()


def spawn_plant(cfg: Config, bus: str, mode: str) -> tuple[subprocess.Popen, Path]:
    """Start `rt-ctrl plant` in its own process with this run's resolved config."""
    fd, name = tempfile.mkstemp(prefix="rtctrl-", suffix=".toml")
    with os.fdopen(fd, "w") as fh:
        fh.write(cfg.to_toml())
    cmd = [sys.executable, "-m", "rt_ctrl.cli", "plant", "--config", name, "--bus", bus, "--mode", mode]
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL), Path(name)


def stop_process(p: subprocess.Popen, timeout: float = 3.0) -> int:
    try:
        return p.wait(timeout)
    except subprocess.TimeoutExpired:
        p.terminate()
        try:
            return p.wait(2.0)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait()


@dataclass
class BusRun:
    """What a run over a bus produced."""

    run: Run
    report: Any
    rows: np.ndarray | None
    counters: dict[str, int]
    plant_exit: int | None
    setup: RtSetup | None
    wall_s: float
    out: Path | None
    recorder: Any = None  # realtime_run with a Rerun web sink: the recorder, still serving
    serving: str = ""  # ... and the web viewer's URL ("" when nothing serves)
    viewer: Any = None  # lockstep_over_bus with a Rerun web sink: the sink itself, still serving

    def serve_until_stopped(self, poll_s: float = 0.1) -> None:
        """Keep the web viewer up until Ctrl-C / SIGTERM (or the recorder ends), then stop it."""
        rec, viewer, self.recorder, self.viewer, self.serving = self.recorder, self.viewer, None, None, ""
        if viewer is not None:  # in this process: the sink's own serve loop, then close
            try:
                viewer.serve()
            finally:
                viewer.close()
        if rec is None:
            return
        stop = StopFlag()  # the handlers only set a flag; the loop sleeps in short steps
        saved = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(ValueError):  # not the main thread: ends with the recorder
                saved[sig] = signal.signal(sig, stop)
        try:
            while not stop.flag and rec.alive:
                time.sleep(poll_s)
        except KeyboardInterrupt:
            pass
        finally:
            try:
                rec.stop(10.0, grace=0.0)
            finally:
                for sig, handler in saved.items():
                    signal.signal(sig, handler)


def _stop_nodes(proc: subprocess.Popen | None, th: threading.Thread | None, stop_plant: StopFlag,
                cport: ControllerPort, pport: PlantPort | None, tmp: Path | None) -> tuple[int | None, dict[str, int]]:
    """Stop the plant (process or thread), close both ports; returns (plant exit code, bus counters)."""
    plant_exit = stop_process(proc) if proc is not None else None
    if th is not None:
        stop_plant.flag = True
        th.join(2.0)
    counters = cport.counters.as_dict()
    cport.close()
    if pport is not None:
        pport.close()
    if tmp is not None:
        tmp.unlink(missing_ok=True)
    return plant_exit, counters


def _plant_thread(cfg: Config, port: PlantPort, mode: str, stop: StopFlag) -> threading.Thread:
    th = threading.Thread(target=plant_node, args=(cfg, port, mode), kwargs=dict(stop=stop, rt=False),
                          daemon=True, name="plant")
    th.start()
    return th


def lockstep_over_bus(cfg: Config, bus: str, out: Path | None, progress=None, spawn: bool = True,
                      rerun: dict[str, Any] | None = None) -> BusRun:
    """`rt-ctrl sim --bus`: the plant in its own process (or a thread for inproc / CAN virtual), lock-step."""
    from rt_ctrl.node import run_lockstep
    from telemetry.mcap_sink import McapSink

    run = build(cfg)
    t0 = time.perf_counter()
    proc = tmp = pport = None
    stop_plant = StopFlag()
    if plant_in_process(cfg, bus):
        cport, pport = same_process_ports(cfg, bus)
        th = _plant_thread(cfg, pport, "lockstep", stop_plant)
    else:
        cport = controller_port(cfg, bus)
        th = None
        if spawn:
            proc, tmp = spawn_plant(cfg, bus, "lockstep")
    meta = {"controller": cfg.controller.kind, "source": cfg.source, "mode": f"sim --bus {bus}"}
    parts: list[Any] = [McapSink(out, cfg.n, cfg.to_toml(), metadata=meta)] if out else []
    viewer = None
    if rerun is not None:
        from telemetry.rerun_sink import make_sink

        parts.append(make_sink(cfg.n, cfg.to_toml(), meta, **rerun))
        if parts[-1].mode == "web":
            viewer = parts[-1]  # kept serving after the run (BusRun.serve_until_stopped), like `sim`
    sink = FanSink(parts) if parts else None
    done = False
    try:
        rep, rows = run_lockstep(run, cport, sink, float(cfg.section("bus")["resend_ms"]),
                                 float(cfg.section("run")["startup_timeout_s"]), progress=progress)
        done = True
    finally:
        for part in parts:
            if part is viewer and done:
                part.finish()  # everything sent; still serving
            else:
                part.close()
        plant_exit, counters = _stop_nodes(proc, th, stop_plant, cport, pport, tmp)
    br = BusRun(run, rep, rows, counters, plant_exit, None, time.perf_counter() - t0, out)
    if viewer is not None:
        br.viewer, br.serving = viewer, viewer.url
    return br


def recorder_sinks(cfg: Config, extra: list[Any] | None = None) -> list[Any]:
    """The recorder's extra sinks from the config: Zenoh publishing (telemetry.publish), then `extra`."""
    sinks: list[Any] = []
    t = cfg.section("telemetry")
    if t["publish"]:
        sinks.append(("telemetry.zenoh_sink:make_sink",
                      {"robot": cfg.section("bus")["robot"], "listen": list(t["publish_listen"])}))
    return sinks + list(extra or [])


def realtime_run(cfg: Config, bus: str, out: Path | None, spawn: bool = True, log=None,
                 sinks: list[Any] | None = None) -> BusRun:
    """`rt-ctrl run` / `rt-ctrl ctrl`: the real-time loop; with spawn, the plant in its own process (paced).

    With a Rerun web sink among sinks, the recorder closes its files when the run ends and
    keeps the web viewer up: the BusRun then has `serving` (its URL) and `recorder`; call
    `serve_until_stopped()` (until Ctrl-C / SIGTERM) or `recorder.stop()`.
    """
    from rt_ctrl.node import run_realtime
    from telemetry.recorder import start_recorder
    from telemetry.ring import ShmRing

    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    run = build(cfg)
    t0 = time.perf_counter()
    proc = tmp = th = pport = None
    stop_plant = StopFlag()
    ring = ShmRing.create(cfg.n, capacity=int(cfg.section("telemetry")["ring_capacity"]))
    rec = None
    extra = _serving_specs(recorder_sinks(cfg, sinks))
    serves = any(isinstance(x, (tuple, list)) and x[1].get("keep_serving") for x in extra)
    scratch = None
    if out is None and extra:  # the recorder always writes MCAP; keep it only when asked
        fd, scratch = tempfile.mkstemp(prefix="rtctrl-", suffix=".mcap")
        os.close(fd)
    try:
        if out is not None or extra:
            try:
                rec = start_recorder(ring.name, str(out or scratch), cfg.n, cfg.to_toml(),
                                     {"controller": cfg.controller.kind, "source": cfg.source, "mode": "run",
                                      "bus": bus}, sinks=extra)
            except RuntimeError as exc:  # e.g. the Rerun viewer could not start: the recorder said why above
                raise ConfigError(f"{exc} (see the recorder's message above)") from None
        if plant_in_process(cfg, bus):
            if not spawn:
                raise ConfigError(f"rt-ctrl ctrl needs a bus that reaches another process, not {bus}")
            cport, pport = same_process_ports(cfg, bus)
            th = _plant_thread(cfg, pport, "paced", stop_plant)
        else:
            cport = controller_port(cfg, bus)
            if spawn:
                proc, tmp = spawn_plant(cfg, bus, "paced")
    except BaseException:
        ring.close()
        if rec is not None:
            rec.stop(5.0)
        raise
    setup = rt_setup_for(cfg, "ctrl")
    log("controller " + setup.report())
    r = cfg.section("rt")
    done = False
    serving = ""
    try:
        rep = run_realtime(run, cport, ring, spin_ns=int(r["spin_us"] * 1e3), stall_periods=int(r["stall_periods"]),
                           phase_ns=int(r["phase_us"] * 1e3), align=r["align"],
                           startup_timeout_s=float(cfg.section("run")["startup_timeout_s"]))
        done = "signal" not in rep.exit_reason  # Ctrl-C during the run ends the web viewer too
    finally:
        restore_gc()
        ring.close()
        if rec is not None:
            if done and serves:  # the ring is closed: the recorder closes its files, then keeps serving
                end = rec.wait_summary(30.0) or {}
                serving = str((end.get("serving") or [""])[0])
            if not serving:
                rec.stop(10.0)
        plant_exit, counters = _stop_nodes(proc, th, stop_plant, cport, pport, tmp)
        if scratch is not None:
            Path(scratch).unlink(missing_ok=True)
    return BusRun(run, rep, None, counters, plant_exit, setup, time.perf_counter() - t0, out,
                  recorder=rec if serving else None, serving=serving)


def _serving_specs(specs: list[Any]) -> list[Any]:
    """The recorder's Rerun web sinks keep serving after the run (BusRun.serve_until_stopped ends them)."""
    out: list[Any] = []
    for spec in specs:
        if (isinstance(spec, (tuple, list)) and spec[0] == "telemetry.rerun_sink:make_sink"
                and spec[1].get("mode") == "web"):
            spec = (spec[0], {**spec[1], "keep_serving": True})
        out.append(spec)
    return out
