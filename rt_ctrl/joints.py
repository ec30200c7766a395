"""Per-joint values: a scalar or one value per joint, as n floats (the one broadcasting rule of rt_ctrl)."""

from __future__ import annotations

from typing import Any

import numpy as np


def broadcast(value: Any, n: int, name: str, error: type[Exception] = ValueError) -> list[float]:
    """A scalar, or a sequence (or array) of 1 or n numbers -> a list of n floats (one value goes to every joint).

    Raises `error` (one line naming `name`) for any other number of values.
    """
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size == 1:
        arr = np.full(n, arr[0])
    if arr.size != n:
        raise error(f"{name} needs 1 or {n} values (one per joint), got {arr.size}")
    return [float(x) for x in arr]
