"""Rolling timing statistics for the control tick (ms)."""

from __future__ import annotations

from collections import deque

import numpy as np


class Rolling:
    """The last ``size`` samples; summaries as median / p95 / p99 / max."""

    def __init__(self, size: int = 600) -> None:
        self._values: deque[float] = deque(maxlen=size)
        self.last: float | None = None

    def add(self, value: float) -> None:
        self._values.append(float(value))
        self.last = float(value)

    def __len__(self) -> int:
        return len(self._values)

    def summary(self) -> dict[str, float | None]:
        if not self._values:
            return {"median": None, "p95": None, "p99": None, "max": None}
        arr = np.fromiter(self._values, float)
        return {"median": float(np.median(arr)), "p95": float(np.percentile(arr, 95)),
                "p99": float(np.percentile(arr, 99)), "max": float(arr.max())}
