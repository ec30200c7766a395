"""rt-ctrl: non-fragile prescribed performance control of robot manipulators."""

__version__ = "0.1.0"
