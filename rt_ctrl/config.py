"""Configuration: TOML files and presets, `--set` overrides, validation, resolution.

Every bad input raises ConfigError with one line naming what is wrong.
"""

from __future__ import annotations

import copy
import ipaddress
import math
import os
import re
import stat
import sys
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from rt_ctrl import arm, joints
from rt_ctrl.kinds import KIND_HELP, canonical_kind

PRESET_HELP = {
    "paper-case1": "Section 4 case 1: circle, paper d(t), q(0) = (0.4, 0.4), omega0 = auto",
    "paper-case2": "case 1 plus a sudden half-sine burst at t = 12 s (the paper gives none; ours)",
    "paper-case1-literal": "case 1 exactly as printed (omega0 = 1): refused, s(0) is outside the envelope",
    "fleet-250": "case 1 at 250 Hz for a fleet: the recommended law's omega_tf and k scaled x4 for dt = 4 ms",
    "panda": "Franka Panda (URDF, 7 joints): sinusoids about home, gravity on (needs the robots extra)",
    "ur5": "Universal Robots UR5 (URDF, 6 joints): sinusoids about home, gravity on (needs the robots extra)",
}
DEFAULT_PRESET = "paper-case1"


class ConfigError(ValueError):
    """A configuration problem, described in one line."""


# Schema: section -> key -> kind. Kinds: "float+", "float>=0", "int+", "str:<a|b>", "bool",
# "joints" (number or list per joint), "joints+" (positive), "joints>=0", "joints+?" (positive or an
# empty list), "auto|joints+", "strlist", "bursts".
SCHEMA: dict[str, dict[str, str]] = {
    "run": {"duration": "float+", "rate_hz": "float+", "startup_timeout_s": "float+"},
    "rt": {"enabled": "bool", "priority": "int+", "cpu": "int>=0", "plant_priority": "int+", "plant_cpu": "int>=0",
           "lock_memory": "bool", "freeze_gc": "bool", "spin_us": "float>=0", "stall_periods": "int+",
           "dma_latency": "bool", "phase_us": "float>=0", "align": "str:stamp|arrival", "apply_phase": "float>=0"},
    "plant": {"model": "str:paper-2dof|panda|ur5", "q0": "joints", "dq0": "joints", "substeps": "int+",
              "torque_limit": "joints+?", "m": "joints+", "l": "joints+", "J": "joints+", "g": "float>=0",
              "friction": "joints>=0", "viscous": "joints>=0", "gravity_comp": "bool", "mass_scale": "joints+",
              "apply_phase": "float>=0",
              "delay_periods": "int>=0",
              "noise_q": "joints>=0", "noise_dq": "joints>=0", "encoder_bits": "int>=0",
              "velocity_filter_hz": "float>=0", "noise_seed": "int>=0"},
    "disturbance": {"base": "str:paper|none", "burst": "bursts"},
    "reference": {"kind": "str:paper-circle|setpoint|sine", "radius": "float>=0", "target": "joints",
                  "offset": "joints", "amplitude": "joints", "freq_hz": "joints", "phase": "joints"},
    "bus": {"kind": "str:zenoh|can|inproc", "robot": "str", "resend_ms": "float+", "run_id": "int>=0",
            "max_seq_jump": "int+"},
    "bus.zenoh": {"mode": "str:peer|client|router", "listen": "strlist", "connect": "strlist",
                  "tls_root_ca": "str", "tls_cert": "str", "tls_key": "str", "auth": "str:auto|none"},
    "bus.can": {"interface": "str", "channel": "str", "fd": "bool", "bitrate": "int+", "data_bitrate": "int>=0",
                "secoc": "bool",
                "secoc_key": "str", "secoc_window_ms": "float+"},
    "telemetry": {"publish": "bool", "publish_listen": "strlist", "publish_connect": "strlist",
                  "history_s": "float>=0", "ring_capacity": "int+"},
    "safety": {"state_timeout_ms": "float+", "command_timeout_ms": "float+", "torque_limit": "joints+?",
               "safe_torque": "joints", "on_singular": "str:zero|hold", "latch": "bool",
               "divergence_ratio": "float>=0", "divergence_ms": "float+", "saturation_ms": "float>=0",
               "max_abs_q": "float+", "max_abs_dq": "float+", "max_abs_tau": "float+", "orphan_hold_s": "float+",
               "on_state_loss": "str:stop|resume", "resume_within_s": "float+"},
    "controller": {"kind": "kind", "k": "joints+", "lambda": "joints+", "omega0": "auto|joints+",
                   "omega_tf": "joints+", "t_f": "joints+", "tau": "joints+", "t_s": "joints+",
                   "gain_max": "auto|joints+", "alpha": "auto|joints+", "gain_margin": "float+",
                   "margin": "float>=0", "design_delay": "auto|float>=0",
                   "pd_gain": "auto|joints+", "ctc_bandwidth": "auto|joints+"},
}
BURST_KEYS = {"t0": "float>=0", "width": "float+", "shape": "str:step|half-sine", "amplitude": "joints"}

DEFAULTS: dict[str, Any] = {
    "run": {"duration": 20.0, "rate_hz": 1000.0, "startup_timeout_s": 15.0},
    "rt": {"enabled": True, "priority": 80, "cpu": 1, "plant_priority": 70, "plant_cpu": 0, "lock_memory": True,
           "freeze_gc": True, "spin_us": 80.0, "stall_periods": 5, "dma_latency": True, "phase_us": 250.0,
           "align": "stamp", "apply_phase": 0.7},
    "plant": {"model": "paper-2dof", "q0": [0.4, 0.4], "dq0": [0.0, 0.0], "substeps": 10, "torque_limit": [],
              "m": [0.5, 1.5], "l": [1.0, 0.8], "J": [5.0, 5.0], "g": 9.8, "friction": [0.5, 0.5], "viscous": 0.0,
              "gravity_comp": False, "mass_scale": 1.0,
              "apply_phase": 0.7, "delay_periods": 0, "noise_q": 0.0, "noise_dq": 0.0, "encoder_bits": 0,
              "velocity_filter_hz": 200.0, "noise_seed": 0},
    "disturbance": {"base": "paper", "burst": []},
    "reference": {"kind": "paper-circle", "radius": 0.8, "target": [0.0], "offset": [0.0],
                  "amplitude": [0.0], "freq_hz": [0.0], "phase": [0.0]},
    "bus": {"kind": "zenoh", "robot": "arm", "resend_ms": 20.0, "run_id": 0, "max_seq_jump": 1000,
            "zenoh": {"mode": "peer", "listen": ["tcp/127.0.0.1:7447"], "connect": [], "tls_root_ca": "",
                      "tls_cert": "", "tls_key": "", "auth": "auto"},
            "can": {"interface": "virtual", "channel": "rtctrl", "fd": False, "bitrate": 1000000, "data_bitrate": 0,
                    "secoc": False,
                    "secoc_key": "", "secoc_window_ms": 1000.0}},
    "telemetry": {"publish": False, "publish_listen": ["tcp/127.0.0.1:7448"], "publish_connect": [],
                  "history_s": 10.0, "ring_capacity": 16384},
    "safety": {"state_timeout_ms": 100.0, "command_timeout_ms": 100.0, "torque_limit": [], "safe_torque": [0.0],
               "on_singular": "zero", "latch": True, "divergence_ratio": 10.0, "divergence_ms": 50.0,
               "saturation_ms": 500.0, "max_abs_q": 1000.0, "max_abs_dq": 10000.0, "max_abs_tau": 1.0e6,
               "orphan_hold_s": 3.0, "on_state_loss": "stop", "resume_within_s": 2.0},
    "controller": {"kind": "recommended", "k": 2.0, "lambda": 20.0, "omega0": 1.0, "omega_tf": 0.03,
                   "t_f": 2.0, "tau": 0.2, "t_s": 2.0, "gain_max": "auto", "alpha": 0.197, "gain_margin": 0.7,
                   "margin": 0.1, "design_delay": "auto",
                   "pd_gain": "auto", "ctc_bandwidth": "auto"},
}

MODEL_JOINTS = {"paper-2dof": 2, "panda": arm.joints_of("panda"), "ur5": arm.joints_of("ur5")}
PAPER_ARM_KEYS = ("m", "l", "J")  # plant keys of the paper's arm only (a URDF robot's links come from its URDF)
# plant and safety keys a URDF robot fills from its description unless the config sets them
ROBOT_FILLED = ("plant.q0", "plant.dq0", "plant.friction", "plant.viscous", "plant.torque_limit", "plant.g",
                "safety.torque_limit")
# Paths of certificates and keys: never written into a log or served to observers (Config.to_toml)
CREDENTIAL_KEYS = ("bus.zenoh.tls_root_ca", "bus.zenoh.tls_cert", "bus.zenoh.tls_key", "bus.can.secoc_key")

# -- bounds (docs/config.md, "Bounds"): every value that could hang a loop, exhaust memory or overflow ----
MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 20_000.0  # the Python loop's whole tick is 15 µs p50 back to back (docs/benchmarks.md)
MAX_TICKS = 10_000_000  # run.duration × run.rate_hz: 2.8 h at 1 kHz; rows in memory 232 B a tick (2.3 GB at the cap)
MAX_SUBSTEPS = 1000  # RK4 steps a period: about 0.5 µs each, 0.5 ms a period at the cap
RING_CAPACITY = (16, 1_048_576)  # telemetry ring rows: 232 B each, 243 MB of shared memory at the top
MAX_MAGNITUDE = 1e12  # any number: |x| <= this (beyond it the law's products overflow float64)
MIN_POSITIVE = 1e-12  # a number that must be positive: >= this (below it a division underflows to 0)
MAX_PERIOD_US = 1e6  # rt.phase_us and rt.spin_us: under 1 s everywhere, under one period for a real-time run
MAX_WAIT_S = 3600.0  # run.startup_timeout_s
MAX_TIMEOUT_MS = 60_000.0  # safety.state_timeout_ms, safety.command_timeout_ms, bus.resend_ms
MAX_SECOC_WINDOW_MS = 60_000.0  # bus.can.secoc_window_ms
MAX_HISTORY_S = 600.0  # telemetry.history_s: the publisher's cache holds rate × this many rows per key
MAX_ORPHAN_HOLD_S = 60.0  # safety.orphan_hold_s: the plant exits within this of losing its controller
PRIORITY_RANGE = (1, 99)  # SCHED_FIFO
MAX_RUN_ID = 2**63 - 1
MAX_SEQ_JUMP = 2**32
MAX_CONFIG_BYTES = 1 << 20  # a config file is read whole, at most 1 MiB
# Zenoh's link protocols; those with host:port addresses are checked in full
ZENOH_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
_HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_HOSTNAME = re.compile(r"(?=.{1,253}$)[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                       r"(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*\.?")


@dataclass
class ControllerCfg:
    kind: str
    k: list[float]
    lam: list[float]
    omega0: list[float] | str
    omega_tf: list[float]
    t_f: list[float]
    tau: list[float]
    t_s: list[float]
    gain_max: list[float]
    margin: float = 0.1  # nfppc-ed: the fraction of ω kept free at the envelope's edge
    # the baselines: pd's K and ctc's K_c (resolved), ctc's nominal model (plant.m, l, J, g, friction) and
    # the [reference] section it takes q̈_d from
    pd_gain: list[float] | None = None
    ctc_bandwidth: list[float] | None = None
    model: dict[str, Any] | None = None
    reference: dict[str, Any] | None = None


@dataclass
class SafetyCfg:
    state_timeout_ms: float
    command_timeout_ms: float
    torque_limit: list[float]
    safe_torque: list[float]
    on_singular: str
    latch: bool
    # divergence watchdog, in ticks of the control rate (0 ticks or ratio 0: that criterion off)
    divergence_ratio: float = 10.0
    divergence_ticks: int = 50
    saturation_ticks: int = 500
    period_ms: float = 1.0


@dataclass
class Config:
    """A validated configuration; `raw` is the merged TOML tree (scalars not yet broadcast)."""

    raw: dict[str, Any]
    n: int
    controller: ControllerCfg
    safety: SafetyCfg
    source: str = "defaults"
    omega0_auto: bool = False
    notes: list[str] = field(default_factory=list)

    def section(self, name: str) -> dict[str, Any]:
        node: Any = self.raw
        for part in name.split("."):
            node = node[part]
        return node

    @property
    def duration(self) -> float:
        return float(self.raw["run"]["duration"])

    @property
    def rate_hz(self) -> float:
        return float(self.raw["run"]["rate_hz"])

    def joints(self, section: str, key: str) -> list[float]:
        return broadcast(self.section(section)[key], self.n, f"{section}.{key}")

    def with_values(self, values: dict[str, Any]) -> Config:
        """A copy with raw values replaced by dotted key (e.g. {"bus.run_id": 7}); not re-validated."""
        new = copy.deepcopy(self)
        for key, value in values.items():
            *path, last = key.split(".")
            node = new.raw
            for part in path:
                node = node[part]
            if last not in node:
                raise KeyError(key)
            node[last] = value
        return new

    def to_toml(self, credentials: bool = False) -> str:
        """The resolved configuration as TOML (what MCAP logs store): the credential paths
        (CREDENTIAL_KEYS) blanked unless `credentials` (the plant's own config file in the run's
        private directory)."""
        raw = copy.deepcopy(self.raw)
        if not credentials:
            for key in CREDENTIAL_KEYS:
                *path, last = key.split(".")
                node = raw
                for part in path:
                    node = node[part]
                node[last] = ""
        if isinstance(self.controller.omega0, list):
            raw["controller"]["omega0"] = self.controller.omega0
        raw["controller"]["kind"] = self.controller.kind
        raw["controller"]["gain_max"] = self.controller.gain_max
        raw["controller"]["pd_gain"] = self.controller.pd_gain
        raw["controller"]["ctc_bandwidth"] = self.controller.ctc_bandwidth
        return dumps_toml(raw)


def design_delay_rule(c: dict[str, Any], rt_apply_phase: float) -> float:
    """`design_delay = "auto"`: the real-time run's latch (rt.apply_phase) plus one period for a command
    that misses its latch, in periods (docs/controllers.md)."""
    return float(rt_apply_phase) + 1.0 if c["design_delay"] == "auto" else float(c["design_delay"])


def alpha_rule(c: dict[str, Any], model: str, n: int) -> list[float]:
    """`alpha = "auto"`: α per joint from the model's mass matrix over the workspace (rt_ctrl.arm.alpha_auto;
    a URDF robot only); else the configured bound, one per joint."""
    if c["alpha"] != "auto":
        return broadcast(c["alpha"], n, "controller.alpha")
    if not arm.is_robot(model):
        raise ConfigError("config: controller.alpha = \"auto\" needs a URDF robot (plant.model = panda or ur5); "
                          "the paper arm's bound is 0.197 (docs/controllers.md)")
    return list(_robot_call(arm.alpha_auto, model))


def _robot_call(fn: Any, *args: Any) -> Any:
    """fn(*args) of rt_ctrl.arm, its RobotError (a missing extra) as a ConfigError."""
    try:
        return fn(*args)
    except arm.RobotError as exc:
        raise ConfigError(f"config: plant.model = {args[0]}: {exc}") from None


def gain_max_rule(c: dict[str, Any], n: int, rate_hz: float, design_delay: float,
                  alpha: list[float] | None = None) -> list[float]:
    """`gain_max = "auto"`: gain_margin · a_max(D) / (α · dt), a fraction of the largest gain for which
    the sampled s-loop with a command delay of D = design_delay periods is stable (α bounds ‖M⁻¹‖,
    the paper's Property 1; rt_ctrl.gains, docs/controllers.md)."""
    if c["gain_max"] == "auto":
        from rt_ctrl.gains import stable_gain_limit

        alpha = broadcast(c["alpha"], n, "controller.alpha") if alpha is None else alpha
        return [float(c["gain_margin"]) * stable_gain_limit(design_delay) * rate_hz / a for a in alpha]
    return broadcast(c["gain_max"], n, "controller.gain_max")


def baseline_gains_rule(c: dict[str, Any], n: int, rate_hz: float, gain_max: list[float]) -> tuple[list[float],
                                                                                                 list[float]]:
    """`pd_gain = "auto"`: the resolved gain_max (the recommended law's cap); `ctc_bandwidth = "auto"`:
    0.1 · rate_hz rad/s, so K_c · dt = 0.1 (no overshoot with up to two periods of delay; docs/controllers.md)."""
    pd = list(gain_max) if c["pd_gain"] == "auto" else broadcast(c["pd_gain"], n, "controller.pd_gain")
    kc = [0.1 * rate_hz] * n if c["ctc_bandwidth"] == "auto" else broadcast(c["ctc_bandwidth"], n,
                                                                           "controller.ctc_bandwidth")
    return pd, kc


def broadcast(value: Any, n: int, name: str) -> list[float]:
    """A scalar or list -> a list of n floats (scalars broadcast to all joints); ConfigError otherwise."""
    return joints.broadcast(value, n, f"config: {name}", ConfigError)


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _finite(x: float) -> bool:
    """math.isfinite, also False for an integer too large for a float (TOML integers have no bound)."""
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def _check(name: str, kind: str, v: Any, n: int) -> None:
    def bad(want: str) -> ConfigError:
        return ConfigError(f"config: {name} must be {want}, got {_short(repr(v))}")

    if kind == "strlist":
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise bad("a list of strings")
    elif kind.startswith("str"):
        if not isinstance(v, str):
            raise bad("a string")
        if ":" in kind:
            allowed = kind.split(":", 1)[1].split("|")
            if v not in allowed:
                raise ConfigError(f"config: {name} = {v!r} is not one of {', '.join(allowed)}")
    elif kind == "kind":
        if not isinstance(v, str):
            raise bad("a string")
        try:
            canonical_kind(v)
        except ValueError as exc:
            raise ConfigError(f"config: {name}: {exc}") from None
    elif kind == "bool":
        if not isinstance(v, bool):
            raise bad("true or false")
    elif kind in ("int+", "int>=0"):
        if not isinstance(v, int) or isinstance(v, bool) or (v <= 0 if kind == "int+" else v < 0):
            raise bad("a positive integer" if kind == "int+" else "an integer >= 0")
    elif kind in ("float+", "float>=0"):
        if not _is_num(v) or not _finite(v) or (v <= 0 if kind == "float+" else v < 0):
            raise bad("a positive number" if kind == "float+" else "a number >= 0")
    elif kind in ("joints", "joints+", "joints+?", "joints>=0"):
        vals = v if isinstance(v, list) else [v]
        if kind == "joints+?" and isinstance(v, list) and not v:
            return
        if not vals or not all(_is_num(x) and _finite(x) for x in vals):
            raise bad("a number or a list of numbers (one per joint)")
        if kind in ("joints+", "joints+?") and not all(x > 0 for x in vals):
            raise bad("positive")
        if kind == "joints>=0" and not all(x >= 0 for x in vals):
            raise bad(">= 0")
        broadcast(v, n, name)
    elif kind == "auto|joints+":
        if v != "auto":
            _check(name, "joints+", v, n)
    elif kind == "auto|float>=0":
        if v != "auto":
            _check(name, "float>=0", v, n)
    elif kind == "bursts":
        if not isinstance(v, list) or not all(isinstance(b, dict) for b in v):
            raise bad("a list of tables ([[disturbance.burst]])")
        for j, b in enumerate(v):
            for key in b:
                if key not in BURST_KEYS:
                    raise ConfigError(f"config: unknown key '{name}[{j}].{key}' (known: {', '.join(BURST_KEYS)})")
            for key, sub in BURST_KEYS.items():
                if key not in b:
                    raise ConfigError(f"config: {name}[{j}] is missing '{key}'")
                _check(f"{name}[{j}].{key}", sub, b[key], n)


def _merge(base: dict[str, Any], over: dict[str, Any], prefix: str = "") -> None:
    for key, val in over.items():
        path = f"{prefix}{key}"
        if key not in base:
            section = prefix.rstrip(".") or "top level"
            known = ", ".join(k for k in base)
            raise ConfigError(f"config: unknown key '{path}' (known in {section}: {known})")
        if isinstance(base[key], dict):
            if not isinstance(val, dict):
                raise ConfigError(f"config: '{path}' must be a table")
            _merge(base[key], val, path + ".")
        else:
            base[key] = val


def _validate(raw: dict[str, Any]) -> int:
    model = raw["plant"]["model"]
    _check("plant.model", SCHEMA["plant"]["model"], model, 0)
    n = MODEL_JOINTS[model]
    for section, keys in SCHEMA.items():
        node: Any = raw
        for part in section.split("."):
            node = node[part]
        for key, kind in keys.items():
            paper_only = section == "plant" and key in PAPER_ARM_KEYS and model != "paper-2dof"
            _check(f"{section}.{key}", kind, node[key], len(node[key]) if paper_only and isinstance(node[key], list)
                   else n)
    return n


def _bad(name: str, v: Any, want: str) -> ConfigError:
    return ConfigError(f"config: {name} = {_show(v)} is out of bounds: {want}")


def _show(v: Any) -> str:
    return _short(f"{v:g}" if isinstance(v, float) else repr(v) if isinstance(v, str) else str(v))


def _short(text: str, limit: int = 80) -> str:
    """A value as shown in an error line: at most `limit` characters."""
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _numbers(v: Any) -> list[Any]:
    return [x for x in (v if isinstance(v, list) else [v]) if _is_num(x)]


def _magnitudes(name: str, kind: str, v: Any) -> None:
    """The bounds every number has: |x| <= MAX_MAGNITUDE, positive kinds >= MIN_POSITIVE; integer keys fit int64."""
    if kind == "bursts":
        for j, b in enumerate(v):
            for key, sub in BURST_KEYS.items():
                _magnitudes(f"{name}[{j}].{key}", sub, b[key])
        return
    for x in _numbers(v):
        if isinstance(x, int) and kind.startswith("int"):  # integer keys: 64 bits, then their own bounds
            if not -MAX_RUN_ID - 1 <= x <= MAX_RUN_ID:
                raise _bad(name, x, "an integer must fit in 64 bits")
            continue
        if abs(x) > MAX_MAGNITUDE:
            raise _bad(name, x, f"|x| <= {MAX_MAGNITUDE:g}")
        if "+" in kind and not kind.startswith("int") and x < MIN_POSITIVE:
            raise _bad(name, x, f"a positive number >= {MIN_POSITIVE:g}")


def _at_most(name: str, v: Any, limit: float, what: str) -> None:
    if not all(abs(x) <= limit for x in _numbers(v)):
        raise _bad(name, v, f"|x| <= {limit:g} ({what})")


def check_key_chunk(value: Any, name: str) -> str:
    """A Zenoh key chunk (the robot name in rt/{robot}/...): non-empty, no / * $ ? #, no spaces, not @..."""
    if (not isinstance(value, str) or not value or len(value) > 128 or any(c in value for c in "/*$?#")
            or value.startswith("@") or not value.isprintable() or any(c.isspace() for c in value)):
        raise ConfigError(f"config: {name} = {value!r} is not a Zenoh key chunk (1-128 printable characters, "
                          f"no spaces and none of / * $ ? #, not starting with @)")
    return value


def parse_endpoint(ep: Any, name: str) -> tuple[str, str, int | None]:
    """A Zenoh endpoint `proto/host:port` (then an optional `?metadata` or `#config`) -> (proto, host, port).

    Protocols without a host:port address (unixsock-stream, serial, ...) give (proto, address, None).
    Raises ConfigError naming what is wrong.
    """
    example = "like 'tcp/127.0.0.1:7447'"
    if not isinstance(ep, str) or not ep or len(ep) > 512 or not ep.isprintable() or any(c.isspace() for c in ep):
        raise ConfigError(f"config: {name}: {ep!r} is not an endpoint {example}")
    proto, sep, rest = ep.partition("/")
    if not sep or proto not in ZENOH_PROTOCOLS:
        raise ConfigError(f"config: {name}: {ep!r} does not start with a Zenoh link protocol "
                          f"({', '.join(ZENOH_PROTOCOLS)}), e.g. 'tcp/127.0.0.1:7447'")
    addr = re.split(r"[?#]", rest, maxsplit=1)[0]
    if not addr:
        raise ConfigError(f"config: {name}: {ep!r} has no address after '{proto}/'")
    if proto not in _HOST_PORT_PROTOCOLS:
        return proto, addr, None
    if addr.startswith("["):
        host, close, tail = addr[1:].partition("]")
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise ConfigError(f"config: {name}: {ep!r}: [{host}] is not an IPv6 address") from None
        if not close or not tail.startswith(":"):
            raise ConfigError(f"config: {name}: {ep!r} needs a port after the address ({example})")
        port_text = tail[1:]
    else:
        host, colon, port_text = addr.rpartition(":")
        if not colon or not host:
            raise ConfigError(f"config: {name}: {ep!r} needs host:port ({example})")
        if ":" in host:
            raise ConfigError(f"config: {name}: {ep!r}: an IPv6 address goes in brackets, e.g. 'tcp/[::1]:7447'")
        if re.fullmatch(r"[0-9.]+", host):
            try:
                ipaddress.IPv4Address(host)
            except ValueError:
                raise ConfigError(f"config: {name}: {ep!r}: {host} is not an IPv4 address") from None
        elif not _HOSTNAME.fullmatch(host):
            raise ConfigError(f"config: {name}: {ep!r}: {host!r} is not a host name or address")
    if not re.fullmatch(r"[0-9]{1,5}", port_text) or not 1 <= int(port_text) <= 65535:
        raise ConfigError(f"config: {name}: {ep!r}: the port must be 1-65535, got {port_text!r}")
    return proto, host, int(port_text)


def _check_bounds(raw: dict[str, Any], n: int) -> None:
    """The bounds of docs/config.md ("Bounds"), checked after the types and before anything is resolved."""
    run, rt, plant, ref, s = raw["run"], raw["rt"], raw["plant"], raw["reference"], raw["safety"]
    rate = float(run["rate_hz"])
    if not MIN_RATE_HZ <= rate <= MAX_RATE_HZ:
        raise _bad("run.rate_hz", rate, f"{MIN_RATE_HZ:g}-{MAX_RATE_HZ:g} Hz (a Python loop's tick costs "
                                        "15-60 µs; docs/config.md, Bounds)")
    ticks = float(run["duration"]) * rate
    if not ticks <= MAX_TICKS:
        raise ConfigError(f"config: run.duration × run.rate_hz = {float(run['duration']):g} s × {rate:g} Hz = "
                          f"{ticks:.3g} ticks, above the cap of {MAX_TICKS:g} ticks (the rows are kept in memory, "
                          f"232 B a tick; docs/config.md, Bounds)")
    if not float(run["startup_timeout_s"]) <= MAX_WAIT_S:
        raise _bad("run.startup_timeout_s", run["startup_timeout_s"], f"at most {MAX_WAIT_S:g} s")
    for key in ("priority", "plant_priority"):
        lo, hi = PRIORITY_RANGE
        if not lo <= rt[key] <= hi:
            raise _bad(f"rt.{key}", rt[key], f"a SCHED_FIFO priority {lo}-{hi}")
    for key in ("phase_us", "spin_us"):
        if not float(rt[key]) < MAX_PERIOD_US:
            raise _bad(f"rt.{key}", rt[key], f"below {MAX_PERIOD_US:g} µs (and below one period in a real-time run)")
    if not plant["substeps"] <= MAX_SUBSTEPS:
        raise _bad("plant.substeps", plant["substeps"], f"1-{MAX_SUBSTEPS} RK4 steps a period")
    lo, hi = RING_CAPACITY
    if not lo <= raw["telemetry"]["ring_capacity"] <= hi:
        raise _bad("telemetry.ring_capacity", raw["telemetry"]["ring_capacity"], f"{lo}-{hi} rows")
    max_q, max_dq, max_tau = float(s["max_abs_q"]), float(s["max_abs_dq"]), float(s["max_abs_tau"])
    _at_most("plant.q0", plant["q0"], max_q, "safety.max_abs_q")
    _at_most("plant.dq0", plant["dq0"], max_dq, "safety.max_abs_dq")
    _at_most("reference.radius", ref["radius"], min(max_q, max_dq), "safety.max_abs_q and max_abs_dq: "
             "the circle's speed is its radius")
    _at_most("reference.target", ref["target"], max_q, "safety.max_abs_q")
    off, amp, freq = (broadcast(ref[k], n, f"reference.{k}") for k in ("offset", "amplitude", "freq_hz"))
    for i in range(n):
        if not abs(off[i]) + abs(amp[i]) <= max_q:
            raise ConfigError(f"config: reference.offset + amplitude on joint {i} = {abs(off[i]) + abs(amp[i]):g} rad "
                              f"is out of bounds: at most safety.max_abs_q = {max_q:g}")
        if not abs(freq[i]) <= rate / 2:
            raise _bad("reference.freq_hz", freq[i], f"at most half the rate, {rate / 2:g} Hz (or it aliases)")
        if not 2 * math.pi * abs(freq[i] * amp[i]) <= max_dq:
            raise ConfigError(f"config: reference.amplitude × 2π freq_hz on joint {i} = "
                              f"{2 * math.pi * abs(freq[i] * amp[i]):g} rad/s is out of bounds: at most "
                              f"safety.max_abs_dq = {max_dq:g}")
    for key in ("state_timeout_ms", "command_timeout_ms"):
        if not float(s[key]) <= MAX_TIMEOUT_MS:
            raise _bad(f"safety.{key}", s[key], f"at most {MAX_TIMEOUT_MS:g} ms")
    if not float(s["orphan_hold_s"]) <= MAX_ORPHAN_HOLD_S:
        raise _bad("safety.orphan_hold_s", s["orphan_hold_s"], f"at most {MAX_ORPHAN_HOLD_S:g} s")
    win = raw["bus"]["can"]["secoc_window_ms"]
    if not float(win) <= MAX_SECOC_WINDOW_MS:  # the freshness value travels as its low 32 bits (µs)
        raise _bad("bus.can.secoc_window_ms", win, f"at most {MAX_SECOC_WINDOW_MS:g} ms (the 32 bits of freshness "
                   "that travel tell apart ±35 min; a wider window would not be checked)")
    if s["torque_limit"] != []:
        _at_most("safety.torque_limit", s["torque_limit"], max_tau, "safety.max_abs_tau, or every command at the "
                 "limit is rejected as implausible")
    _at_most("safety.safe_torque", s["safe_torque"], max_tau, "safety.max_abs_tau")
    b = raw["bus"]
    if not float(b["resend_ms"]) <= MAX_TIMEOUT_MS:
        raise _bad("bus.resend_ms", b["resend_ms"], f"at most {MAX_TIMEOUT_MS:g} ms")
    if not b["max_seq_jump"] <= MAX_SEQ_JUMP:
        raise _bad("bus.max_seq_jump", b["max_seq_jump"], f"at most 2^32 = {MAX_SEQ_JUMP}")
    check_key_chunk(b["robot"], "bus.robot")
    for key in ("listen", "connect"):
        for ep in b["zenoh"][key]:
            parse_endpoint(ep, f"bus.zenoh.{key}")
    for key in ("publish_listen", "publish_connect"):
        for ep in raw["telemetry"][key]:
            parse_endpoint(ep, f"telemetry.{key}")
    if not float(raw["telemetry"]["history_s"]) <= MAX_HISTORY_S:
        raise _bad("telemetry.history_s", raw["telemetry"]["history_s"], f"at most {MAX_HISTORY_S:g} s")
    if not float(s["resume_within_s"]) <= MAX_ORPHAN_HOLD_S:
        raise _bad("safety.resume_within_s", s["resume_within_s"], f"at most {MAX_ORPHAN_HOLD_S:g} s")
    if s["on_state_loss"] == "resume":  # the plant must outwait the controller, or it is gone when states return
        lag_s = max(0.0, float(s["state_timeout_ms"]) - float(s["command_timeout_ms"])) / 1e3
        wait = float(s["resume_within_s"]) + lag_s
        if not float(s["orphan_hold_s"]) > wait:
            raise ConfigError(f"config: safety.on_state_loss = \"resume\" needs safety.orphan_hold_s "
                              f"({s['orphan_hold_s']:g} s) above the controller's wait, resume_within_s + "
                              f"(state_timeout_ms - command_timeout_ms) = {wait:g} s, or the plant has left when "
                              "the states come back")
    c = raw["controller"]
    if c["design_delay"] != "auto" and not float(c["design_delay"]) <= 20.0:
        raise ConfigError(f"config: controller.design_delay must be in [0, 20] periods, got {c['design_delay']}")
    if not float(c["margin"]) < 0.5:
        raise ConfigError(f"config: controller.margin must be in [0, 0.5) (a fraction of omega), got {c['margin']}")
    for sec in ("plant", "rt"):
        if not raw[sec]["apply_phase"] < 1.0:
            raise ConfigError(f"config: {sec}.apply_phase must be in [0, 1) (fraction of the period), "
                              f"got {raw[sec]['apply_phase']!r}")
    for section, keys in SCHEMA.items():  # last: the specific bounds above name the better reason
        node: Any = raw
        for part in section.split("."):
            node = node[part]
        for key, kind in keys.items():
            if kind not in ("bool", "kind", "strlist") and not kind.startswith("str"):
                _magnitudes(f"{section}.{key}", kind, node[key])


def check_realtime(cfg: Config) -> None:
    """The real-time loop's timing against one period (`run`, `ctrl`, `plant --mode paced`): rt.phase_us and
    rt.spin_us below 1/run.rate_hz. `sim` does not read them, so load_config checks only their absolute cap."""
    period_us = 1e6 / cfg.rate_hz
    r = cfg.section("rt")
    for key, why in (("phase_us", "the tick after the plant's publish"), ("spin_us", "the busy-spin before a tick")):
        v = float(r[key])
        if not v < period_us:
            raise ConfigError(f"config: rt.{key} = {v:g} µs ({why}) must be less than one period, {period_us:g} µs "
                              f"at {cfg.rate_hz:g} Hz (lower it with --set rt.{key}=...)")


def read_config_file(source: str) -> str:
    """A config file's text, read without blocking and without bound: a regular file of at most 1 MiB, UTF-8.

    stat first (a FIFO, a device, a directory or a socket is refused before any open), then open with
    O_NONBLOCK and fstat again (the path may have changed in between), then read at most 1 MiB + 1 bytes.
    """
    path = Path(source)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        hint = f" (and not a preset: {', '.join(PRESET_HELP)})" if not path.suffix else ""
        raise ConfigError(f"config: file not found: {source}{hint}") from None
    except OSError as exc:
        raise ConfigError(f"config: cannot read {source}: {exc.strerror or exc}") from None
    _regular(source, st)
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        raise ConfigError(f"config: cannot read {source}: {exc.strerror or exc}") from None
    try:
        _regular(source, os.fstat(fd))
        chunks, left = [], MAX_CONFIG_BYTES + 1
        while left > 0:
            try:
                b = os.read(fd, min(left, 1 << 16))
            except BlockingIOError:  # cannot happen for a regular file; never wait
                break
            except OSError as exc:
                raise ConfigError(f"config: cannot read {source}: {exc.strerror or exc}") from None
            if not b:
                break
            chunks.append(b)
            left -= len(b)
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(f"config: {source} is larger than 1 MiB; a config file is at most 1 MiB")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config: {source} is not a text file (not UTF-8 at byte {exc.start})") from None


_FILE_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
               (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def _regular(source: str, st: os.stat_result) -> None:
    if stat.S_ISREG(st.st_mode):
        if st.st_size > MAX_CONFIG_BYTES:
            raise ConfigError(f"config: {source} is {st.st_size / 2**20:.1f} MiB; a config file is at most 1 MiB")
        return
    what = next((w for test, w in _FILE_KINDS if test(st.st_mode)), "not a regular file")
    raise ConfigError(f"config: {source} is {what}, not a TOML file")


def parse_toml(text: str, origin: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config: {origin}: TOML syntax error: {exc}") from None


def preset_text(name: str) -> str:
    if name not in PRESET_HELP:
        raise ConfigError(f"unknown preset {name!r} (choose from {', '.join(PRESET_HELP)})")
    return resources.files("rt_ctrl").joinpath(f"presets/{name}.toml").read_text()


def parse_override(item: str) -> tuple[list[str], Any]:
    """'a.b=value' -> (['a', 'b'], value); the value is read as TOML, else as a bare string."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected key=value")
    key, _, text = item.partition("=")
    key = key.strip()
    if not key or any(not p for p in key.split(".")):
        raise ConfigError(f"--set {item!r}: bad key")
    try:
        value = tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()
    return key.split("."), value


def load_config(source: str | None = None, overrides: list[str] | None = None,
                controller: str | None = None, duration: float | None = None, preset: bool = False) -> Config:
    """Load a preset name or TOML path (default: the paper-case1 preset), apply overrides, validate.

    With preset=True the source must name a preset.
    """
    if preset and source is not None and source not in PRESET_HELP:
        raise ConfigError(f"unknown preset {source!r} (choose from {', '.join(PRESET_HELP)})")
    raw = copy.deepcopy(DEFAULTS)
    origin = source or DEFAULT_PRESET
    if source is None or source in PRESET_HELP:
        layer = parse_toml(preset_text(origin), f"preset {origin}")
    else:
        layer = parse_toml(read_config_file(source), source)
    _merge(raw, layer)
    tree: dict[str, Any] = {}
    for item in overrides or []:
        keys, value = parse_override(item)
        node = tree
        for part in keys[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item!r}: '{part}' is not a table")
        node[keys[-1]] = value
    _merge(raw, tree)
    if controller is not None:
        raw["controller"]["kind"] = controller
    if duration is not None:
        raw["run"]["duration"] = duration
    model = raw["plant"]["model"]
    if isinstance(model, str) and arm.is_robot(model):
        _fill_robot(raw, model, _dotted(layer) | _dotted(tree))
    elif raw["plant"]["viscous"] != 0.0 or raw["plant"]["gravity_comp"] is not False:
        raise ConfigError("config: plant.viscous and plant.gravity_comp are for the URDF robots (panda, ur5); the "
                          "paper arm's friction is plant.friction (Coulomb)")
    n = _validate(raw)
    _check_bounds(raw, n)
    if arm.is_robot(model):
        _check_robot_limits(raw, model, n)
    c = raw["controller"]
    ctrl = ControllerCfg(kind=canonical_kind(c["kind"]), k=broadcast(c["k"], n, "controller.k"),
                         lam=broadcast(c["lambda"], n, "controller.lambda"),
                         omega0=c["omega0"] if c["omega0"] == "auto" else broadcast(c["omega0"], n, "omega0"),
                         omega_tf=broadcast(c["omega_tf"], n, "controller.omega_tf"),
                         t_f=broadcast(c["t_f"], n, "controller.t_f"), tau=broadcast(c["tau"], n, "tau"),
                         t_s=broadcast(c["t_s"], n, "controller.t_s"),
                         gain_max=gain_max_rule(c, n, float(raw["run"]["rate_hz"]),
                                                design_delay_rule(c, raw["rt"]["apply_phase"]),
                                                alpha_rule(c, model, n)),
                         margin=float(c["margin"]))
    ctrl.pd_gain, ctrl.ctc_bandwidth = baseline_gains_rule(c, n, float(raw["run"]["rate_hz"]), ctrl.gain_max)
    model_keys = ("friction", "viscous") if arm.is_robot(model) else ("m", "l", "J", "friction")
    ctrl.model = {key: broadcast(raw["plant"][key], n, f"plant.{key}") for key in model_keys}
    ctrl.model["g"] = float(raw["plant"]["g"])
    if arm.is_robot(model):
        ctrl.model["robot"] = model
        if raw["plant"]["gravity_comp"]:  # the robot adds its own Ĝ(q): a model-based law leaves gravity out
            ctrl.model["g"] = 0.0
    ctrl.reference = copy.deepcopy(raw["reference"])
    for i in range(n):
        if not 0.0 < ctrl.tau[i] < 0.5:
            raise ConfigError(f"config: controller.tau must satisfy 0 < tau < 0.5 (paper, Theorem 1), "
                              f"got {ctrl.tau[i]}")
        if isinstance(ctrl.omega0, list) and ctrl.omega0[i] <= ctrl.omega_tf[i]:
            raise ConfigError(f"config: controller.omega0 must exceed omega_tf on joint {i} "
                              f"({ctrl.omega0[i]} <= {ctrl.omega_tf[i]})")
    s = raw["safety"]
    lim = broadcast(s["torque_limit"], n, "safety.torque_limit") if s["torque_limit"] != [] else []
    saf = SafetyCfg(state_timeout_ms=float(s["state_timeout_ms"]),
                    command_timeout_ms=float(s["command_timeout_ms"]), torque_limit=lim,
                    safe_torque=broadcast(s["safe_torque"], n, "safety.safe_torque"),
                    on_singular=s["on_singular"], latch=bool(s["latch"]))
    per_ms = float(raw["run"]["rate_hz"]) / 1000.0  # ticks per ms
    saf.divergence_ratio = float(s["divergence_ratio"])
    saf.divergence_ticks = max(1, round(float(s["divergence_ms"]) * per_ms))
    saf.saturation_ticks = max(1, round(float(s["saturation_ms"]) * per_ms)) if s["saturation_ms"] > 0 else 0
    saf.period_ms = 1.0 / per_ms
    rate = float(raw["run"]["rate_hz"])
    if not raw["plant"]["delay_periods"] <= 100:
        raise ConfigError(f"config: plant.delay_periods must be an integer 0-100 (whole periods), "
                          f"got {raw['plant']['delay_periods']!r}")
    if not (raw["plant"]["encoder_bits"] == 0 or 8 <= raw["plant"]["encoder_bits"] <= 32):
        raise ConfigError(f"config: plant.encoder_bits must be 0 (off) or 8-32, got {raw['plant']['encoder_bits']!r}")
    if raw["run"]["duration"] * rate < 1:
        raise ConfigError("config: run.duration is shorter than one control period")
    return Config(raw=raw, n=n, controller=ctrl, safety=saf, source=origin, omega0_auto=c["omega0"] == "auto")


def _dotted(tree: dict[str, Any], prefix: str = "") -> set[str]:
    """The dotted keys a config layer sets ({"plant": {"q0": ...}} -> {"plant.q0"})."""
    out: set[str] = set()
    for key, val in tree.items():
        if isinstance(val, dict):
            out |= _dotted(val, f"{prefix}{key}.")
        else:
            out.add(f"{prefix}{key}")
    return out


def _fill_robot(raw: dict[str, Any], model: str, given: set[str]) -> None:
    """A URDF robot's values for the keys of ROBOT_FILLED the config does not set (rt_ctrl.arm); the paper
    arm's link keys, which a URDF robot does not read, refused."""
    # (a resolved config, as the plant node reads it, carries them at their defaults)
    paper = [f"plant.{k}" for k in PAPER_ARM_KEYS if f"plant.{k}" in given and raw["plant"][k] != DEFAULTS["plant"][k]]
    if paper:
        raise ConfigError(f"config: {', '.join(paper)} {'is' if len(paper) == 1 else 'are'} the paper arm's; a URDF "
                          f"robot ({model}) has its links from its URDF (plant.mass_scale makes a link heavier)")
    coulomb, viscous = arm.ROBOT_FRICTION[model]
    fill: dict[str, Any] = {"plant.q0": arm.home(model), "plant.dq0": 0.0, "plant.friction": coulomb,
                            "plant.viscous": viscous, "plant.g": 9.81}
    if "plant.torque_limit" not in given or "safety.torque_limit" not in given:
        effort = [float(x) for x in _robot_call(arm.limits, model).effort]
        fill["plant.torque_limit"] = fill["safety.torque_limit"] = effort
    for key in ROBOT_FILLED:
        if key not in given:
            section, name = key.split(".")
            raw[section][name] = fill[key]


def _check_robot_limits(raw: dict[str, Any], model: str, n: int) -> None:
    """The start and the reference of a URDF robot inside its joint limits (the URDF's), or one clear line."""
    lim = _robot_call(arm.limits, model)
    lo, hi, names = lim.lower, lim.upper, lim.joints

    def inside(name: str, lows: list[float], highs: list[float]) -> None:
        for i in range(n):
            if not (lo[i] <= lows[i] and highs[i] <= hi[i]):
                raise ConfigError(f"config: {name} leaves joint {i}'s limits [{lo[i]:.4g}, {hi[i]:.4g}] rad "
                                  f"({names[i]} of the {model} URDF): it spans [{lows[i]:.4g}, {highs[i]:.4g}]")

    q0 = broadcast(raw["plant"]["q0"], n, "plant.q0")
    inside("plant.q0", q0, q0)
    r = raw["reference"]
    if r["kind"] == "sine":
        off = broadcast(r["offset"], n, "reference.offset")
        amp = [abs(a) for a in broadcast(r["amplitude"], n, "reference.amplitude")]
        inside("the reference (offset ± amplitude)", [o - a for o, a in zip(off, amp)],
               [o + a for o, a in zip(off, amp)])
    elif r["kind"] == "setpoint":
        target = broadcast(r["target"], n, "reference.target")
        inside("reference.target", target, target)
    else:
        rad = float(r["radius"])
        inside("the reference (the circle, ± radius)", [-rad] * n, [rad] * n)


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_fmt(x)}" for k, x in v.items()) + " }"
    return str(v)


def dumps_toml(tree: dict[str, Any], prefix: str = "") -> str:
    """A minimal TOML writer for config trees (tables, scalars, lists, arrays of tables)."""
    lines: list[str] = []
    tables: list[tuple[str, dict[str, Any]]] = []
    arrays: list[tuple[str, list[dict[str, Any]]]] = []
    for key, val in tree.items():
        if isinstance(val, dict):
            tables.append((key, val))
        elif isinstance(val, list) and val and all(isinstance(x, dict) for x in val):
            arrays.append((key, val))
        else:
            lines.append(f"{key} = {_fmt(val)}")
    out = "\n".join(lines) + ("\n" if lines else "")
    for key, val in tables:
        name = f"{prefix}{key}"
        out += f"\n[{name}]\n" + dumps_toml(val, name + ".")
    for key, items in arrays:
        for item in items:
            out += f"\n[[{prefix}{key}]]\n" + dumps_toml(item, f"{prefix}{key}.")
    return out


def list_presets() -> str:
    """Human-readable list of presets and controller kinds."""
    rows = ["presets:"] + [f"  {k:22s} {v}" for k, v in PRESET_HELP.items()]
    rows += ["controller kinds:"] + [f"  {k:22s} {v}" for k, v in KIND_HELP.items()]
    return "\n".join(rows)
