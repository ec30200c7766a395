"""rt-ctrl: non-fragile prescribed performance control of robot manipulators."""

from pathlib import Path as _Path

import plant_emulator as _plant
from plant_emulator.kernel_cache import guard as _guard

__version__ = "0.1.0"

# rt_ctrl's kernels inline plant_emulator's (ctc's nominal model): a change in either recompiles them
_guard(_Path(__file__).parent, [_Path(_plant.__file__).parent])
