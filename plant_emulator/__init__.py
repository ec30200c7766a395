"""Plant emulator: robot arm models, disturbances and a fixed-step RK4 integrator."""

from pathlib import Path as _Path

from plant_emulator.kernel_cache import guard as _guard

_guard(_Path(__file__).parent)
