"""plant_emulator.kernel_cache: numba's cached kernels go when the sources they inline change."""

from __future__ import annotations

from pathlib import Path

from plant_emulator.kernel_cache import STAMP, guard, sources_digest


def _pkg(root: Path, name: str, text: str) -> Path:
    d = root / name
    (d / "__pycache__").mkdir(parents=True)
    (d / "mod.py").write_text(text)
    return d


def _cached(d: Path) -> list[str]:
    return sorted(p.name for p in (d / "__pycache__").iterdir() if p.suffix in (".nbi", ".nbc"))


def test_cached_kernels_go_when_the_package_or_what_it_inlines_changes(tmp_path: Path) -> None:
    own = _pkg(tmp_path, "own", "X = 1\n")
    other = _pkg(tmp_path, "other", "HEAD = 4\n")
    for f in ("mod.k-1.py311.nbi", "mod.k-1.py311.1.nbc", "mod.cpython-311.pyc"):
        (own / "__pycache__" / f).write_bytes(b"x")
    assert guard(own, [other])  # no stamp yet: whatever is cached is of unknown sources
    assert _cached(own) == [] and (own / "__pycache__" / "mod.cpython-311.pyc").exists()
    assert (own / "__pycache__" / STAMP).read_text().strip() == sources_digest([own, other])
    (own / "__pycache__" / "mod.k-1.py311.nbi").write_bytes(b"x")  # numba caches again
    assert not guard(own, [other]) and _cached(own) == ["mod.k-1.py311.nbi"]  # same sources: kept
    (other / "mod.py").write_text("HEAD = 8\n")  # only the inlined module changes
    assert guard(own, [other]) and _cached(own) == []
    assert not guard(own, [other])


def test_a_fresh_tree_is_stamped_before_anything_is_cached(tmp_path: Path) -> None:
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "mod.py").write_text("X = 1\n")
    assert not guard(bare)  # nothing cached yet, nothing removed ...
    assert (bare / "__pycache__" / STAMP).read_text().strip() == sources_digest([bare])  # ... but stamped
    (bare / "__pycache__" / "mod.k-1.py311.nbi").write_bytes(b"x")
    assert not guard(bare) and _cached(bare) == ["mod.k-1.py311.nbi"]  # what numba caches next is kept


def test_a_place_it_cannot_write_is_left_alone(tmp_path: Path) -> None:
    gone = tmp_path / "nowhere"
    assert not guard(gone)  # its __pycache__ cannot be made: no exception, nothing created
    assert not gone.exists()
