"""Write the lock (constraints.txt), or check the newest versions the bounds allow.

    python tools/lock.py            # fresh venv, newest allowed versions, tests, then write constraints.txt
    python tools/lock.py --newest   # fresh venv, newest allowed versions, tests; prints what moved vs the lock
    python tools/lock.py --no-tests # write constraints.txt without running the tests first
    python tools/lock.py --diff-only  # what the running interpreter's packages differ in from the lock

The lock is a pip constraints file: `pip install -c constraints.txt -e '.[test]'` installs exactly
the set the tests passed with. It is made on Linux x86_64 with the Python that runs this script.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import subprocess
import sys
import tempfile
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LOCK = ROOT / "constraints.txt"
EXTRAS = "test"  # test pulls in plots: the lock covers every extra the tests use


def _run(cmd: list[str], **kw) -> subprocess.CompletedProcess:
    print("+", " ".join(cmd), file=sys.stderr, flush=True)
    return subprocess.run(cmd, check=False, **kw)


def _venv(where: Path) -> Path:
    venv.EnvBuilder(with_pip=True, clear=True).create(where)
    py = where / "bin" / "python"
    if _run([str(py), "-m", "pip", "install", "-q", "--upgrade", "pip"]).returncode:
        sys.exit("lock: could not upgrade pip in the fresh venv")
    return py


def _install_newest(py: Path) -> None:
    # --upgrade-strategy eager: every dependency at the newest version the bounds allow
    rc = _run([str(py), "-m", "pip", "install", "-q", "--upgrade", "--upgrade-strategy", "eager",
               "-e", f"{ROOT}[{EXTRAS}]"]).returncode
    if rc:
        sys.exit("lock: pip could not install the newest allowed versions (see above)")


def _freeze(py: Path) -> dict[str, str]:
    out = subprocess.run([str(py), "-m", "pip", "freeze", "--exclude-editable"], check=True,
                         capture_output=True, text=True).stdout
    pins: dict[str, str] = {}
    for line in out.splitlines():
        if "==" in line and not line.startswith(("-e", "#")):
            name, ver = line.split("==", 1)
            pins[name.strip().lower()] = ver.strip()
    return pins


def read_lock(path: Path = LOCK) -> dict[str, str]:
    """name -> version from a constraints file (empty when absent)."""
    pins: dict[str, str] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            line = line.split("#", 1)[0].strip()
            if "==" in line:
                name, ver = line.split("==", 1)
                pins[name.strip().lower()] = ver.strip()
    return pins


def _diff(pins: dict[str, str]) -> dict[str, tuple[str | None, str]]:
    """Print and return the packages whose version differs from the lock."""
    old = read_lock()
    moved = {k: (old.get(k), v) for k, v in pins.items() if old.get(k) != v}
    for k, (was, now) in sorted(moved.items()):
        print(f"  {k}: {was or '(not in the lock)'} -> {now}")
    return moved


def _tests(py: Path) -> int:
    env = {k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"}
    env["PATH"] = f"{py.parent}{os.pathsep}{env.get('PATH', '')}"
    return _run([str(py), "-m", "pytest", "-q"], cwd=ROOT, env=env).returncode


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--newest", action="store_true", help="check the newest allowed versions; do not write the lock")
    ap.add_argument("--no-tests", action="store_true", help="do not run the tests")
    ap.add_argument("--venv", metavar="DIR", help="venv directory to (re)create (default: a temporary one)")
    ap.add_argument("--diff-only", action="store_true", help="compare this interpreter's packages with the lock")
    a = ap.parse_args(argv)
    if a.diff_only:
        moved = _diff(_freeze(Path(sys.executable)))
        print(f"lock: {len(moved)} packages differ from {LOCK.name}")
        return 0
    with tempfile.TemporaryDirectory(prefix="rtctrl-lock-") as tmp:
        py = _venv(Path(a.venv) if a.venv else Path(tmp) / "venv")
        _install_newest(py)
        pins = _freeze(py)
        moved = _diff(pins)
        print(f"lock: {len(pins)} packages, {len(moved)} differ from {LOCK.name}", flush=True)
        rc = 0 if a.no_tests else _tests(py)
        if rc:
            print(f"lock: the tests FAILED with the newest allowed versions (pytest exit {rc})", file=sys.stderr)
            return rc
        if a.newest:
            print("lock: the tests passed with the newest allowed versions" if not a.no_tests else "lock: installed")
            return 0
        stamp = datetime.date.today().isoformat()
        head = [
            "# The exact versions the tests passed with: pip install -c constraints.txt -e '.[test]'",
            f"# Written by `python tools/lock.py` on {stamp}, Python {platform.python_version()} "
            f"on {platform.system()} {platform.machine()}; see docs/dependencies.md.",
        ]
        LOCK.write_text("\n".join(head + [f"{k}=={v}" for k, v in sorted(pins.items())]) + "\n")
        print(f"lock: wrote {LOCK}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
