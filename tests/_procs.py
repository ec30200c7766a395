"""Child processes of the tests: the real `rt-ctrl` console script, and Python children that import this tree."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def rt_ctrl() -> str:
    """The `rt-ctrl` console script beside this interpreter (else the one on PATH); fails the test when neither."""
    beside = Path(sys.executable).parent / "rt-ctrl"
    exe = str(beside) if beside.exists() else shutil.which("rt-ctrl")
    assert exe, "the rt-ctrl console script is not installed"
    return exe


def run_cli(args: list, cwd: Path, timeout: float = 120.0) -> subprocess.CompletedProcess:
    """`rt-ctrl ARGS` in cwd, output captured as text; the timeout only guards against a hang (no speed figure)."""
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    return subprocess.run([rt_ctrl(), *map(str, args)], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env=env)


def python_env(**extra: str) -> dict[str, str]:
    """This environment with the repository first on PYTHONPATH (for `python -c CODE` children), plus `extra`."""
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    return dict(os.environ, PYTHONPATH=path, **extra)
