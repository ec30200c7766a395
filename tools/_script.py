"""Shared by the scripts in tools/ that write figures and a Markdown page: their common options and the
check, before a long run, that the plotting extra is installed."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable
from pathlib import Path


def parser(doc: str, *, out: str | None = None, quick: str | None = None,
           json: str | None = "print the results as JSON") -> argparse.ArgumentParser:
    """A script's parser: the first line of its docstring, and the options it has of --quick (what it does),
    --json (what it prints) and --out (what goes in the folder; default docs)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    if quick is not None:
        ap.add_argument("--quick", action="store_true", help=quick)
    if json is not None:
        ap.add_argument("--json", action="store_true", help=json)
    if out is not None:
        ap.add_argument("--out", default="docs", help=f"folder for {out} (default docs)")
    return ap


def plots_missing(script: str, what: str) -> bool:
    """True, after one line `SCRIPT: error: WHAT need matplotlib: ...` on stderr, when the figures cannot be
    drawn here (no matplotlib: the `plots` extra); False when they can."""
    from telemetry import plots

    try:
        plots.require(what)
    except plots.PlotsUnavailableError as exc:
        print(f"{script}: error: {exc}", file=sys.stderr)
        return True
    return False


def write_page(path: Path, lines: list[str], figures: Iterable[tuple[str, str]] = ()) -> Path:
    """Write a Markdown page: its lines, then each figure (alt text, PNG file beside the page) as an image line
    and a blank line; return its path."""
    for alt, png in figures:
        lines += [f"![{alt}]({png})", ""]
    path.write_text("\n".join(lines))
    return path
