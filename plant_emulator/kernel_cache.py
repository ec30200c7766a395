"""numba's on-disk cache kept in step with the sources it compiled.

numba keys a cached kernel on its own file's time stamp only. A kernel that calls into another
module (the plant's RK4 into `rigid`, ctc into `models`) is compiled with that module's code and
constants inlined, so after an edit of the other module alone the cache would go on serving the old
code. `guard` hashes a package's sources (and those of the packages it inlines) and, when the hash
has changed since the cache was written, removes the package's cached kernels; numba then compiles
them again. Used at package import (plant_emulator, rt_ctrl); nothing here runs per tick.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from pathlib import Path

STAMP = "kernel-sources.sha256"


def sources_digest(dirs: Sequence[Path]) -> str:
    """SHA-256 of every .py file's name and bytes in dirs (not recursive), in a fixed order."""
    h = hashlib.sha256()
    for d in dirs:
        for f in sorted(Path(d).glob("*.py")):
            h.update(f"{Path(d).name}/{f.name}\0".encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def guard(package_dir: Path, inlined: Sequence[Path] = ()) -> bool:
    """Remove package_dir's cached numba kernels if its sources or `inlined` packages' changed since they
    were cached, and stamp the cache with the sources; True if it removed any. A cache it cannot read or
    write is left alone (never raises)."""
    cache = Path(package_dir) / "__pycache__"
    stamp = cache / STAMP
    try:
        digest = sources_digest([Path(package_dir), *inlined])
        if stamp.is_file() and stamp.read_text().strip() == digest:
            return False
        removed = False
        if cache.is_dir():
            for f in [*cache.glob("*.nbi"), *cache.glob("*.nbc")]:
                f.unlink()
                removed = True
        else:  # a fresh tree: stamp it now, so that the kernels numba is about to cache are never taken for stale
            cache.mkdir()
        tmp = cache / f".{STAMP}.{os.getpid()}"
        tmp.write_text(digest + "\n")
        os.replace(tmp, stamp)
        return removed
    except OSError:
        return False
