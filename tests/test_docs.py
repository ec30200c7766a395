"""The docs match the code: config defaults, the README's Python, no references outside the repository."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from rt_ctrl.config import DEFAULTS, SCHEMA

ROOT = Path(__file__).resolve().parent.parent
if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

# Rows whose default is words, not a value: key -> the words.
PROSE = {"disturbance.burst": "none"}


def _flat(d: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def _split_top(cell: str) -> list[str]:
    """Split a table cell on commas outside brackets and quotes."""
    parts, depth, cur, quote = [], 0, "", False
    for ch in cell:
        if ch == '"':
            quote = not quote
        elif not quote and ch == "[":
            depth += 1
        elif not quote and ch == "]":
            depth -= 1
        if ch == "," and depth == 0 and not quote:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    parts.append(cur.strip())
    return parts


def _config_table() -> dict[str, str]:
    """docs/config.md table: full dotted key -> its default cell (one value)."""
    rows: dict[str, str] = {}
    for line in (ROOT / "docs" / "config.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 3 or not cells[0].startswith("`"):
            continue
        keys = re.findall(r"`([^`]+)`", cells[0])
        if keys[0].startswith("[["):  # [[disturbance.burst]]
            rows["disturbance.burst"] = cells[1]
            continue
        section = keys[0].rsplit(".", 1)[0]
        full = [k if "." in k else f"{section}.{k}" for k in keys]
        if full[0].endswith(".*"):
            continue  # a whole sub-table, described in words
        values = _split_top(cells[1]) if len(full) > 1 else [cells[1]]
        assert len(values) == len(full), f"docs/config.md: {cells[0]} has {len(full)} keys but {len(values)} defaults"
        rows.update(zip(full, values))
    return rows


def _value(cell: str) -> object:
    cell = cell.strip().strip("`")
    cell = re.sub(r"\s*\(.*\)$", "", cell)  # a remark in brackets after the value
    return tomllib.loads(f"v = {cell}")["v"]


def _same(doc: object, code: object) -> bool:
    if isinstance(code, list) and not isinstance(doc, list):
        return len(code) == 1 and _same(doc, code[0])
    if isinstance(code, list):
        return isinstance(doc, list) and len(doc) == len(code) and all(_same(a, b) for a, b in zip(doc, code))
    if isinstance(code, bool) or isinstance(doc, bool):
        return doc is code
    if isinstance(code, (int, float)):
        return isinstance(doc, (int, float)) and float(doc) == float(code)
    return doc == code


def test_every_config_key_is_documented_with_the_codes_default():
    table = _config_table()
    flat = _flat(DEFAULTS)
    zenoh_can = {k for k in flat if k.startswith(("bus.zenoh.", "bus.can."))}
    missing = [k for k in flat if k not in table and k not in zenoh_can and not k.startswith("reference.")]
    assert not missing, f"docs/config.md does not list {missing}"
    wrong = []
    for key, cell in table.items():
        assert key in flat, f"docs/config.md lists {key}, which is not a config key"
        if key in PROSE:
            assert cell == PROSE[key], f"{key}: the default is described as {cell!r}"
            continue
        try:
            doc = _value(cell)
        except tomllib.TOMLDecodeError:
            wrong.append(f"{key}: cannot read the documented default {cell!r}")
            continue
        if not _same(doc, flat[key]):
            wrong.append(f"{key}: docs say {doc!r}, the code says {flat[key]!r}")
    assert not wrong, "\n".join(wrong)


def test_the_schema_and_the_defaults_name_the_same_keys():
    flat = _flat(DEFAULTS)
    schema = {f"{sec}.{k}" for sec, keys in SCHEMA.items() for k in keys}
    assert schema == set(flat)


def test_other_docs_quote_the_codes_defaults():
    # prose elsewhere that names a default ("`key` (default X)") must agree with the code
    flat = _flat(DEFAULTS)
    seen = 0
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for m in re.finditer(r"`([a-z_]+\.[a-z_.]+)` \(default ([^)]+)\)", path.read_text()):
            key, cell = m.group(1), m.group(2).split(",")[0].strip()  # "(default 0.7, the same …)"
            if key not in flat:
                continue
            seen += 1
            doc = cell.strip("`")
            try:
                value = _value(cell)
            except tomllib.TOMLDecodeError:
                value = doc  # a bare word: a string default
            assert _same(value, flat[key]), f"{path.name}: {m.group(0)} but the code says {flat[key]!r}"
    assert seen >= 3  # the docs do quote defaults in prose; this test must see them


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def test_every_python_block_of_the_readme_runs(tmp_path):
    blocks = _python_blocks((ROOT / "README.md").read_text())
    assert blocks, "the README has no Python example"
    for i, code in enumerate(blocks):
        script = tmp_path / f"readme_{i}.py"
        script.write_text(code)
        r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, f"README block {i} failed:\n{code}\n{r.stderr[-3000:]}"


def test_nothing_refers_outside_the_repository():
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True)
    if tracked.returncode != 0:
        pytest.skip("not a git checkout")
    # spelled in pieces so that this file does not match itself
    pats = [re.compile(p) for p in ("DESI" + r"GN(\.md| §| section|\s+[0-9])", r"\.\./" + "shared",
                                    r"/work" + r"/(main|venv|shared)", "/ro" + "ot/")]
    hits = []
    for name in tracked.stdout.split():
        p = ROOT / name
        if p.suffix in (".png", ".rrd", ".mcap") or not p.is_file():
            continue
        try:
            text = p.read_text()
        except UnicodeDecodeError:
            continue
        for n, line in enumerate(text.splitlines(), 1):
            if any(r.search(line) for r in pats):
                hits.append(f"{name}:{n}: {line.strip()[:100]}")
    assert not hits, "\n".join(hits)
