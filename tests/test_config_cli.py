"""Config and command line: bad input is one line on stderr, exit 2, no traceback (the real
`rt-ctrl` console script); good input resolves as documented; TOML round trip."""

from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from _procs import run_cli

from rt_ctrl.config import PRESET_HELP, Config, ConfigError, load_config
from rt_ctrl.kinds import KIND_HELP
from rt_ctrl.sim import build, build_plant, simulate

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def burst(**fields: object) -> str:
    """A --set of one burst: t0 = 1 s, 0.1 s wide, a step of 50 N·m, with `fields` changed (None: left out)."""
    b = {"t0": 1.0, "width": 0.1, "shape": "step", "amplitude": 50.0, **fields}
    toml = {k: f'"{v}"' if isinstance(v, str) else str(v) for k, v in b.items() if v is not None}
    return "disturbance.burst=[{" + ", ".join(f"{k}={v}" for k, v in toml.items()) + "}]"


def short(override: str) -> list[str]:
    """--set override on a short run, so that a wrongly accepted case fails fast."""
    return ["--set", override, "--duration", "0.05"]


BURST_OK = burst()

# name -> (a --set override or the argv after "rt-ctrl sim", words the one error line must contain)
BAD: dict[str, tuple[str | list[str], list[str]]] = {
    "unknown-key-top": ("bogus=1", ["unknown key", "'bogus'"]),
    "unknown-key-nested": ("bus.zenoh.bogus=1", ["unknown key", "bus.zenoh.bogus"]),
    "unknown-key-section": ("controller.gain=1", ["unknown key", "controller.gain"]),
    "unknown-key-file": (["--config", "{dir}/unknown.toml"], ["unknown key", "controller.foo"]),
    "unknown-key-burst": (burst(amplitude=5.0, foo=1), ["unknown key", "disturbance.burst[0].foo"]),
    "burst-missing-key": (burst(amplitude=None), ["disturbance.burst[0]", "amplitude"]),
    "burst-bad-shape": (burst(shape="tri", amplitude=5.0), ["disturbance.burst[0].shape", "tri"]),
    "wrong-type-k": ('controller.k="abc"', ["controller.k", "abc"]),
    "wrong-type-rate": ('run.rate_hz="fast"', ["run.rate_hz", "fast"]),
    "wrong-type-substeps": ("plant.substeps=2.5", ["plant.substeps", "integer"]),
    "wrong-type-latch": ("safety.latch=1", ["safety.latch"]),
    "wrong-type-table": ("run=3", ["'run'", "table"]),
    "wrong-type-file": (["--config", "{dir}/wrongtype.toml"], ["run.duration", "long"]),
    "wrong-length-q0": ("plant.q0=[0.1, 0.2, 0.3]", ["plant.q0", "3"]),
    "wrong-length-lambda": ("controller.lambda=[20.0, 20.0, 20.0]", ["controller.lambda", "3"]),
    "wrong-length-burst": (burst(amplitude=[1.0, 2.0, 3.0]), ["disturbance.burst[0].amplitude", "3"]),
    "rate-zero": ("run.rate_hz=0", ["run.rate_hz", "positive"]),
    "rate-negative": ("run.rate_hz=-1000.0", ["run.rate_hz", "positive"]),
    "duration-config-zero": ("run.duration=0", ["run.duration", "positive"]),
    "duration-config-negative": (["--config", "{dir}/negduration.toml"], ["run.duration", "positive"]),
    "duration-opt-zero": (["--duration", "0"], ["--duration"]),
    "duration-opt-negative": (["--duration", "-1"], ["--duration"]),
    "duration-opt-nan": (["--duration", "nan"], ["--duration"]),
    "duration-opt-text": (["--duration", "abc"], ["--duration", "abc"]),
    "duration-below-one-tick": (["--duration", "1e-5"], ["run.duration"]),
    "kind-option": (["--controller", "bogus"], ["unknown controller kind", "bogus"]),
    "kind-set": ('controller.kind="ppc"', ["unknown controller kind", "ppc"]),
    "unknown-preset": (["--preset", "nope"], ["preset", "nope"]),
    "toml-syntax": (["--config", "{dir}/syntax.toml"], ["TOML syntax error", "syntax.toml"]),
    "missing-file": (["--config", "{dir}/missing.toml"], ["not found", "missing.toml"]),
    "directory-config": (["--config", "{dir}"], ["is a directory"]),
    "binary-config": (["--config", "{dir}/binary.toml"], ["binary.toml", "not a text file"]),
    "start-outside": (["--preset", "paper-case1-literal"], ["joint 0", "s(0) = -8", "omega(0) = 1"]),
    "start-outside-joint2": ("controller.omega0=[9.0, 1.0]", ["joint 1", "s(0) = 7.2", "omega(0) = 1"]),
    "set-no-equals": ("controller.k", ["--set", "key=value"]),
    "set-empty-key": ("=3", ["--set", "key"]),
    "set-empty-part": ("controller..k=3", ["--set", "key"]),
    "tau-half": ("controller.tau=0.5", ["controller.tau", "0.5"]),
    "tau-above": ("controller.tau=0.7", ["controller.tau", "0.7"]),
    "tau-zero": ("controller.tau=0.0", ["controller.tau"]),
    "tau-negative": ("controller.tau=-0.1", ["controller.tau"]),
    "omega0-below-omega-tf": ("controller.omega0=0.01", ["omega0", "omega_tf"]),
    # physical parameters and limits whose sign matters (a negative limit inverts the clip)
    "torque-limit-negative-safety": (short("safety.torque_limit=-5.0"), ["safety.torque_limit"]),
    "torque-limit-negative-plant": (short("plant.torque_limit=[-1.0, 10.0]"), ["plant.torque_limit"]),
    "inertia-negative": (short("plant.J=[-5.0, 5.0]"), ["plant.J"]),
    "mass-negative": (short("plant.m=[0.5, -1.5]"), ["plant.m"]),
    "friction-negative": (short("plant.friction=-1.0"), ["plant.friction"]),
    "bus-can-unknown-interface": (["--bus", "can", "--set", "bus.can.interface=no_such_interface"],
                                  ["CAN", "no_such_interface"]),
    # hostile numbers (issue 9): each once hung, never finished or traced back
    "rate-huge": ("run.rate_hz=1e7", ["run.rate_hz", "1-20000 Hz"]),
    "phase-huge": ("rt.phase_us=1e9", ["rt.phase_us", "out of bounds"]),
    "substeps-huge": ("plant.substeps=1000000000", ["plant.substeps", "1-1000"]),
    "duration-opt-huge": (["--duration", "1e12"], ["1e+15 ticks", "cap"]),
    "duration-opt-inf": (["--duration", "inf"], ["--duration"]),
    "q0-huge": ("plant.q0=1e300", ["plant.q0", "safety.max_abs_q"]),
    "ring-huge": ("telemetry.ring_capacity=1000000000000", ["telemetry.ring_capacity"]),
    "robot-not-a-chunk": ("bus.robot=a/b", ["bus.robot", "'a/b'", "key chunk"]),
    "listen-garbage": ('bus.zenoh.listen=["garbage"]', ["bus.zenoh.listen", "'garbage'"]),
    "listen-port-range": ('bus.zenoh.listen=["tcp/127.0.0.1:99999"]', ["bus.zenoh.listen", "1-65535"]),
    "publish-listen-garbage": ('telemetry.publish_listen=["tcp/:7448"]', ["telemetry.publish_listen"]),
    "config-fifo": (["--config", "{dir}/fifo.toml"], ["fifo.toml", "is a FIFO"]),
    "config-dev-zero": (["--config", "/dev/zero"], ["/dev/zero", "character device"]),
    "config-too-big": (["--config", "{dir}/big.toml"], ["big.toml", "at most 1 MiB"]),
    "config-not-utf8": (["--config", "{dir}/latin1.toml"], ["latin1.toml", "not UTF-8"]),
    "config-empty": (["--config", ""], ["--config needs a file name"]),
    "out-empty": (["--out", "", "--duration", "0.01"], ["--out needs a file name"]),
    "out-exists": (["--out", "{dir}/exists.mcap", "--duration", "0.01"], ["exists.mcap", "exists", "--force"]),
    "out-under-a-file": (["--out", "{dir}/afile/x.mcap", "--duration", "0.01"], ["cannot write", "afile"]),
    "out-is-a-directory": (["--out", "{dir}", "--duration", "0.01"], ["cannot write"]),
}
NO_LOG = {name for name in BAD if not name.startswith("out-")}


def _write_inputs(d: Path) -> None:
    (d / "unknown.toml").write_text("[controller]\nfoo = 1\n")
    (d / "wrongtype.toml").write_text('[run]\nduration = "long"\n')
    (d / "negduration.toml").write_text("[run]\nduration = -5.0\n")
    (d / "syntax.toml").write_text("[run]\nduration = = 3\n")
    (d / "binary.toml").write_bytes(b"\xff\xfe\x00\x81")
    (d / "afile").write_text("not a directory\n")
    os.mkfifo(d / "fifo.toml")  # nobody writes it: a read would block for ever
    (d / "big.toml").write_text("# padding\n" * 200_000)  # 2 MB of valid TOML
    (d / "latin1.toml").write_bytes("[run]\nduration = 1.0 # durée\n".encode("latin-1"))
    (d / "exists.mcap").write_bytes(b"an earlier log\n")


@pytest.fixture(scope="module")
def bad_results(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, list[str]]]:
    """Run every bad case once, a few at a time (each is a fresh interpreter)."""
    d = tmp_path_factory.mktemp("cli")
    _write_inputs(d)

    def one(name: str):
        argv, words = BAD[name]
        argv = [a.replace("{dir}", str(d)) for a in (["--set", argv] if isinstance(argv, str) else argv)]
        extra = ["--no-log"] if name in NO_LOG else []
        return name, run_cli(["sim", "--quiet", *extra, *argv], d), [w.replace("{dir}", str(d)) for w in words]

    with ThreadPoolExecutor(max_workers=4) as ex:
        out = {name: (proc, words) for name, proc, words in ex.map(one, BAD)}
    _BAD_DIR.append(d)
    return out


_BAD_DIR: list[Path] = []  # where the bad cases ran (set by the fixture)


@pytest.mark.parametrize("name", list(BAD))
def test_bad_input_is_one_line_exit_2(name: str, bad_results) -> None:
    proc, words = bad_results[name]
    err = proc.stderr
    assert "Traceback" not in err, err
    assert proc.returncode == 2, (proc.returncode, err, proc.stdout)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("rt-ctrl: error:"), err
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert proc.stdout == ""


def test_bad_input_changed_no_file(bad_results) -> None:
    d = _BAD_DIR[-1]
    assert (d / "exists.mcap").read_bytes() == b"an earlier log\n"  # refused, not replaced
    made = sorted(p.name for p in d.iterdir())
    assert made == sorted(["unknown.toml", "wrongtype.toml", "negduration.toml", "syntax.toml", "binary.toml",
                           "afile", "fifo.toml", "big.toml", "latin1.toml", "exists.mcap"]), made  # no log, no runs/


# -- good input ----------------------------------------------------------------------------------


def test_presets_lists_presets_and_kinds(tmp_path) -> None:
    proc = run_cli(["presets"], tmp_path)
    assert proc.returncode == 0 and proc.stderr == ""
    for name in list(PRESET_HELP) + list(KIND_HELP):
        assert name in proc.stdout
    assert "alias of nfppc-ed" in proc.stdout


def test_cli_set_k_and_burst_run(tmp_path) -> None:
    proc = run_cli(["sim", "--quiet", "--no-log", "--duration", "0.05", "--set", "controller.k=3",
                    "--set", burst(t0=0.01)], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "50 ticks" in proc.stdout and "singularities: none" in proc.stdout
    assert not any(tmp_path.iterdir())  # --no-log writes nothing


def test_set_k_resolves() -> None:
    cfg = load_config("paper-case1", ["controller.k=3"])
    assert cfg.controller.k == [3.0, 3.0]
    cfg = load_config("paper-case1", ["controller.k=[3, 4.5]", "controller.lambda=10"])
    assert cfg.controller.k == [3.0, 4.5] and cfg.controller.lam == [10.0, 10.0]


def test_set_burst_resolves_to_plant() -> None:
    cfg = load_config("paper-case1", [BURST_OK])
    assert cfg.section("disturbance")["burst"] == [{"t0": 1.0, "width": 0.1, "shape": "step", "amplitude": 50.0}]
    plant = build_plant(cfg)
    assert plant.dist.bursts.tolist() == [[1.0, 0.1, 0.0]]
    assert plant.dist.amplitude.tolist() == [[50.0, 50.0]]  # a scalar broadcasts to both joints
    # --set replaces the preset's burst list rather than appending to it
    cfg2 = load_config("paper-case2", [BURST_OK])
    assert len(cfg2.section("disturbance")["burst"]) == 1


def test_overrides_and_options_precedence() -> None:
    cfg = load_config("paper-case1", ['controller.kind="tppc"', "run.duration=3.0"], controller="nfppc", duration=1.5)
    assert cfg.controller.kind == "nfppc" and cfg.duration == 1.5
    assert load_config("paper-case1", controller="recommended").controller.kind == "nfppc-ed"
    # a bare string after '=' is taken as a string
    assert load_config("paper-case1", ["controller.kind=tppc"]).controller.kind == "tppc"


def s0_hand(q0, dq0, lam: float = 20.0) -> list[float]:
    # paper circle at t = 0: q_d = (0.8, 0), q̇_d = (0, 0.8)
    qd, dqd = (0.8, 0.0), (0.0, 0.8)
    return [(dq0[i] - dqd[i]) + lam * (q0[i] - qd[i]) for i in range(2)]


def test_omega0_auto_rule() -> None:
    cfg = load_config("paper-case1")
    assert cfg.omega0_auto and cfg.controller.omega0 == "auto"
    build(cfg)
    s0 = s0_hand((0.4, 0.4), (0.0, 0.0))
    assert s0 == pytest.approx([-8.0, 7.2])
    assert cfg.controller.omega0 == pytest.approx([2 * abs(s) + 0.03 for s in s0], rel=1e-14)
    assert any("auto" in n for n in cfg.notes)
    cfg = load_config("paper-case1", ["plant.q0=[0.7, -0.1]", "plant.dq0=[0.5, 0.2]", "controller.omega_tf=0.05"])
    build(cfg)
    s0 = s0_hand((0.7, -0.1), (0.5, 0.2))
    assert cfg.controller.omega0 == pytest.approx([2 * abs(s) + 0.05 for s in s0], rel=1e-14)


def test_omega0_auto_accepts_start_on_reference() -> None:
    """s(0) = 0 exactly (a start on the reference): the auto rule gives ω0 = ω_Tf, a constant
    envelope, and |s(0)| < ω(0) holds, so the run must not be refused."""
    cfg = load_config("paper-case1", ["plant.q0=[0.8, 0.0]", "plant.dq0=[0.0, 0.8]"])
    run = build(cfg)
    assert cfg.controller.omega0 == pytest.approx([0.03, 0.03], abs=1e-15)  # omega_tf: s(0) = 0 on both joints
    res = simulate(run, stop=100)
    assert not res.fault


def test_start_outside_refused_in_process() -> None:
    cfg = load_config("paper-case1-literal")
    with pytest.raises(ConfigError, match=r"joint 0: s\(0\) = -8 but omega\(0\) = 1"):
        build(cfg)
    # on the reference exactly: s(0) = 0, omega0 = 1 is fine
    cfg = load_config("paper-case1-literal", ["plant.q0=[0.8, 0.0]", "plant.dq0=[0.0, 0.8]"])
    run = build(cfg)
    assert run.ctrl.kind == "nfppc" and cfg.controller.omega0 == [1.0, 1.0]


def _resolved_equal(a: Config, b: Config) -> None:
    assert a.controller == b.controller
    assert a.safety == b.safety
    assert a.n == b.n and a.duration == b.duration and a.rate_hz == b.rate_hz
    for sec in ("run", "plant", "disturbance", "reference", "bus", "safety"):
        assert a.section(sec) == b.section(sec), sec


@pytest.mark.parametrize("preset", ["paper-case1", "paper-case2"])
def test_toml_round_trip(preset: str, tmp_path) -> None:
    over = [
        "controller.k=[3.0, 2.5]",
        "safety.torque_limit=[100.0, 90.0]",
        "plant.substeps=4",
        'safety.on_singular="hold"',
        'bus.zenoh.connect=["tcp/10.0.0.2:7447"]',
    ]
    cfg = load_config(preset, over)
    # unresolved: "auto" survives the trip
    p0 = tmp_path / "unresolved.toml"
    p0.write_text(cfg.to_toml())
    again = load_config(str(p0))
    assert again.controller.omega0 == "auto" and again.omega0_auto
    _resolved_equal(cfg, again)
    # resolved: the numbers written are the numbers run
    build(cfg)
    text = cfg.to_toml()
    assert tomllib.loads(text)["controller"]["omega0"] == cfg.controller.omega0
    p1 = tmp_path / "resolved.toml"
    p1.write_text(text)
    back = load_config(str(p1))
    build(back)
    _resolved_equal(cfg, back)
    assert back.to_toml() == text
    assert back.section("disturbance")["burst"] == cfg.section("disturbance")["burst"]


def test_load_config_errors_in_process(tmp_path) -> None:
    with pytest.raises(ConfigError, match="file not found"):
        load_config(str(tmp_path / "nope.toml"))
    with pytest.raises(ConfigError, match="unknown key 'plant.mass'"):
        load_config("paper-case1", ["plant.mass=3"])
    with pytest.raises(ConfigError, match="'controller' is not a table"):
        load_config("paper-case1", ["controller=1", "controller.k=2"])


def test_logged_config_never_carries_credential_paths() -> None:
    from rt_ctrl.config import CREDENTIAL_KEYS, load_config

    secret = {"bus.zenoh.tls_root_ca": "/k/ca.pem", "bus.zenoh.tls_cert": "/k/plant.pem",
              "bus.zenoh.tls_key": "/k/plant.key", "bus.can.secoc_key": "/k/secoc.key"}
    cfg = load_config().with_values(secret)
    assert set(secret) == set(CREDENTIAL_KEYS)
    logged = cfg.to_toml()
    assert "/k/" not in logged and 'tls_key = ""' in logged and 'secoc_key = ""' in logged
    own = cfg.to_toml(credentials=True)  # the plant's private config file keeps them
    assert all(v in own for v in secret.values())
