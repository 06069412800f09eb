"""Summary statistics of timings (pure numpy): the one place the latency tables' numbers are computed."""

from __future__ import annotations

import numpy as np


def latency_stats(values, scale: float = 1.0, suffix: str = "") -> dict:
    """Median, 90th percentile (numpy's linear interpolation), maximum and count of (N,) latencies (N >= 1).

    ``scale``: the values are multiplied by it first (1000.0: seconds -> milliseconds); ``suffix`` is appended
    to the names of the three statistics (e.g. ``"_ms"``). Returns ``{"median", "p90", "max", "n"}`` (floats,
    ``n`` an int), in that order."""
    a = np.asarray(values)
    if scale != 1.0:
        a = a * scale
    return {
        f"median{suffix}": float(np.median(a)),
        f"p90{suffix}": float(np.percentile(a, 90)),
        f"max{suffix}": float(a.max()),
        "n": len(values),
    }
