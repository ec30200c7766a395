"""The tests import the shared helpers of tools/ (tools/_hostnet.py and the tools under test)."""

import sys
from pathlib import Path

TOOLS = str(Path(__file__).resolve().parents[1] / "tools")
if TOOLS not in sys.path:
    sys.path.insert(0, TOOLS)
