"""The command line as a newcomer meets it: help texts, options per command, pipes, bus errors."""

from __future__ import annotations

import subprocess

import pytest
from _procs import rt_ctrl, run_cli

from rt_ctrl.cli import build_parser

COMMANDS = ("run", "sim", "plant", "ctrl", "router", "record", "replay", "audit", "presets", "certs")


def _help_text(cmd: str) -> str:
    ap = build_parser()
    sub = next(a for a in ap._actions if a.dest == "cmd")
    return sub.choices[cmd].format_help()


@pytest.mark.parametrize("cmd", COMMANDS)
def test_every_subcommand_says_what_it_does(cmd: str) -> None:
    text = _help_text(cmd)
    usage, _, rest = text.partition("\n\n")
    description = rest.split("\n\n", 1)[0].strip()
    assert description and not description.startswith(("options:", "positional")), text
    assert description[0].isupper() and description.rstrip().endswith("."), description


def test_plant_help_lists_only_what_applies_to_the_plant() -> None:
    text = _help_text("plant")
    for opt in ("--config", "--preset", "--set", "--bus", "--mode"):
        assert opt in text
    for opt in ("--rerun", "--out", "--force", "--no-log", "--controller", "--rrd", "--quiet"):
        assert opt not in text, opt
    with pytest.raises(SystemExit):
        build_parser().parse_args(["plant", "--rerun", "save"])


def test_a_closed_pipe_ends_quietly(tmp_path) -> None:
    # `rt-ctrl sim | head -1`: the reader goes away after one line
    p = subprocess.Popen([rt_ctrl(), "sim", "--duration", "0.2", "--no-log", "--quiet"], cwd=tmp_path,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert p.stdout is not None and p.stderr is not None
    p.stdout.close()  # nobody reads: the first write fails with EPIPE
    err = p.stderr.read().decode()
    rc = p.wait(timeout=120)
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert rc == 141, (rc, err)


def test_a_bus_that_cannot_open_is_one_line_and_exit_2(tmp_path) -> None:
    r = run_cli(["run", "--no-log", "--duration", "1", "--bus", "can", "--set", "bus.can.interface=no_such_interface"],
                tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and lines[0].startswith("rt-ctrl: error: CAN: unknown interface 'no_such_interface'"), \
        r.stderr
    assert "socketcan" in lines[0] and "virtual" in lines[0]  # what python-can has instead


@pytest.mark.parametrize("cmd", ("run", "sim", "ctrl", "record"))
def test_the_commands_that_log_take_force(cmd: str) -> None:
    text = _help_text(cmd)
    assert "--force" in text and "--out" in text
    a = build_parser().parse_args([cmd, "--out", "x.mcap", "--force"])
    assert a.force and a.out == "x.mcap"


def test_certs_help_names_its_options() -> None:
    text = _help_text("certs")
    for opt in ("DIR", "--force", "--days", "--host"):
        assert opt in text, opt
    a = build_parser().parse_args(["certs", "d", "--days", "30", "--host", "a", "--host", "10.0.0.2"])
    assert (a.dir, a.days, a.hosts, a.force) == ("d", 30, ["a", "10.0.0.2"], False)
