"""The one function that wraps angles: radians to [-π, π)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


def wrap(x: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles (rad) to [-π, π)."""
    x = np.asarray(x, dtype=float)
    return (x + np.pi) % (2.0 * np.pi) - np.pi
