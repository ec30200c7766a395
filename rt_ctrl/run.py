"""Building a run from a Config: the plant, the reference and a ready controller (`Run`, `build`).

Every driver (the in-process simulation, the lock-step node, the real-time node) starts from
the same `Run`; the plant in it is what `rt-ctrl sim` integrates and what the plant node runs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant_emulator.disturbance import Disturbance
from plant_emulator.models import Model, paper_2dof
from plant_emulator.plant import Plant
from plant_emulator.sensor import Sensor
from rt_ctrl import arm
from rt_ctrl import reference as refmod
from rt_ctrl.config import Config, ConfigError, broadcast, load_config
from rt_ctrl.envelope import omega0_auto
from rt_ctrl.law import Controller, make_controller, sliding_error


def build_sensor(cfg: Config) -> Sensor:
    """The measurement model of cfg's `plant.noise_*`, `encoder_bits`, `velocity_filter_hz` (sampled every period)."""
    p = cfg.section("plant")
    return Sensor(cfg.n, 1.0 / cfg.rate_hz, cfg.joints("plant", "noise_q"), cfg.joints("plant", "noise_dq"),
                  int(p["encoder_bits"]), float(p["velocity_filter_hz"]), int(p["noise_seed"]))


def build_model(cfg: Config) -> Model:
    """The true arm of cfg: the nominal (what a model-based controller knows) with plant.mass_scale applied.

    The paper's arm scales its masses m; a URDF robot each link's mass and rotational inertia.
    """
    p = cfg.section("plant")
    scale = cfg.joints("plant", "mass_scale")
    if arm.is_robot(p["model"]):
        try:
            return arm.robot_model(p["model"], cfg.joints("plant", "friction"), cfg.joints("plant", "viscous"),
                                   float(p["g"]), scale, bool(p["gravity_comp"]))
        except arm.RobotError as exc:
            raise ConfigError(f"config: plant.model = {p['model']}: {exc}") from None
    true_m = [m * f for m, f in zip(cfg.joints("plant", "m"), scale)]
    return paper_2dof(m=true_m, l=cfg.joints("plant", "l"), J=cfg.joints("plant", "J"),
                      g=float(p["g"]), friction=cfg.joints("plant", "friction"))


def robot_metadata(cfg: Config) -> dict[str, str]:
    """What a log records of a URDF robot (plant_emulator.robots.Robot.metadata); {} for the paper's arm."""
    model = cfg.section("plant")["model"]
    return arm.robot(model).metadata() if arm.is_robot(model) else {}


def build_plant(cfg: Config) -> Plant:
    """The plant of cfg, with its lock-step timing (`apply_phase`, `delay_periods`) and its sensor."""
    p = cfg.section("plant")
    n = cfg.n
    model = build_model(cfg)
    d = cfg.section("disturbance")
    bursts = [dict(b, amplitude=broadcast(b["amplitude"], n, f"disturbance.burst[{j}].amplitude"))
              for j, b in enumerate(d["burst"])]
    dist = Disturbance.make(d["base"], n, bursts)
    lim = cfg.joints("plant", "torque_limit") if p["torque_limit"] != [] else None
    return Plant(model, dist, cfg.joints("plant", "q0"), cfg.joints("plant", "dq0"), int(p["substeps"]), lim,
                 apply_phase=float(p["apply_phase"]), delay_periods=int(p["delay_periods"]),
                 sensor=build_sensor(cfg))


def build_reference(cfg: Config) -> refmod.Reference:
    """The reference trajectory of cfg's `[reference]` section."""
    r = cfg.section("reference")
    n = cfg.n
    if r["kind"] == "paper-circle":
        return refmod.paper_circle(n, float(r["radius"]))
    if r["kind"] == "setpoint":
        return refmod.setpoint(cfg.joints("reference", "target"))
    return refmod.sine(cfg.joints("reference", "offset"), cfg.joints("reference", "amplitude"),
                       cfg.joints("reference", "freq_hz"), cfg.joints("reference", "phase"))


def resolve(cfg: Config, plant: Plant, ref: refmod.Reference) -> None:
    """Resolve omega0 = "auto" from s(0) and refuse a start outside the envelope."""
    q_d, dq_d = ref.at(0.0)
    c = cfg.controller
    s0 = [sliding_error(plant.q0[i], plant.dq0[i], q_d[i], dq_d[i], c.lam[i])[2] for i in range(cfg.n)]
    if cfg.omega0_auto:
        c.omega0 = [omega0_auto(s0[i], c.omega_tf[i]) for i in range(cfg.n)]
        cfg.notes.append("omega0 = auto -> " + ", ".join(f"{w:.4g}" for w in c.omega0))
    assert isinstance(c.omega0, list)
    for i in range(cfg.n):
        if not abs(s0[i]) < c.omega0[i]:
            raise ConfigError(
                f"start outside the envelope on joint {i}: s(0) = {s0[i]:.4g} but omega(0) = "
                f"{c.omega0[i]:.4g} (Remark 5 needs |s(0)| < omega(0)); set controller.omega0 = \"auto\" "
                f"or start nearer the reference")
        if c.omega0[i] < c.omega_tf[i] or (c.omega0[i] == c.omega_tf[i] and not cfg.omega0_auto):
            raise ConfigError(f"config: controller.omega0 must exceed omega_tf on joint {i}")


@dataclass
class Run:
    """The parts of one run, built and resolved from a Config.

    Attributes
    ----------
    cfg : Config
        The validated config (omega0 = "auto" resolved, see `resolve`).
    plant : Plant
        The arm, with its lock-step timing and sensor (what the in-process simulation and the plant node run).
    ref : Reference
        The reference trajectory q_d(t), q̇_d(t) (rad, rad/s); its buffers `q_d`, `dq_d` hold the last evaluation.
    ctrl : Controller
        The control law with its safety layer, ready (reset).
    dt : float
        The control period, s (1 / `run.rate_hz`).
    ticks : int
        Ticks of the run: round(`run.duration` · `run.rate_hz`).
    limits : tuple of ndarray, optional
        A URDF robot's joint position limits (lower, upper), rad; None for the paper's arm.
    """

    cfg: Config
    plant: Plant
    ref: refmod.Reference
    ctrl: Controller
    dt: float
    ticks: int
    limits: tuple[np.ndarray, np.ndarray] | None = None


def build(cfg: Config) -> Run:
    """Plant, reference and a ready controller for a config.

    Parameters
    ----------
    cfg : Config
        A validated config; omega0 = "auto" is resolved in it (from s(0), `resolve`).

    Returns
    -------
    Run
        With dt = 1 / rate_hz (s) and ticks = round(duration · rate_hz).

    Raises
    ------
    ConfigError
        The start is outside the envelope (|s(0)| >= ω(0) on a joint), or omega0 does not exceed omega_tf.
    """
    plant = build_plant(cfg)
    ref = build_reference(cfg)
    resolve(cfg, plant, ref)
    ctrl = make_controller(cfg.controller, cfg.n, cfg.safety)
    dt = 1.0 / cfg.rate_hz
    ticks = int(round(cfg.duration * cfg.rate_hz))
    model = cfg.section("plant")["model"]
    lim = arm.limits(model) if arm.is_robot(model) else None
    return Run(cfg, plant, ref, ctrl, dt, ticks, None if lim is None else (lim.lower.copy(), lim.upper.copy()))


def build_controller(cfg: Config | str) -> Controller:
    """A ready Controller from a whole config (or a preset name or TOML path).

    Parameters
    ----------
    cfg : Config or str
        A config, or a preset name or TOML path loaded with `load_config`.

    Returns
    -------
    Controller
        omega0 = "auto" is resolved from the plant's q(0), q̇(0) (rad, rad/s) and the reference at t = 0 s.

    Raises
    ------
    ConfigError
        A start outside the envelope, as in `build`.
    """
    if isinstance(cfg, str):
        cfg = load_config(cfg)
    return build(cfg).ctrl
