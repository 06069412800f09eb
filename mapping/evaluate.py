"""Compare an ortho map from the camera path with the simulator's analytic ortho image.

Metrics (``occ`` = height above ``occ_threshold``):

* ``height_rmse_m``: RMS height error on cells occupied in both maps (the surface height where both agree
  there is something); ``height_rmse_truth_occupied_m``: on every known cell the truth calls occupied
  (footprint misses at box edges count here, at full box height);
* ``occupancy_iou``: |occ_map & occ_truth| / |occ_map | occ_truth| (unknown map cells count as free);
* ``colour_error``: mean absolute RGB difference (0-255) on known cells, also on occupied cells only;
* ``known_fraction`` and ``occupied_known_fraction`` (truth-occupied cells the map knows).
"""

from __future__ import annotations

import numpy as np

from vbm.mapping.orthomap import OrthoMap

OCC_THRESHOLD = 0.05  # m


def compare_maps(
    est: OrthoMap, truth: OrthoMap, occ_threshold: float = OCC_THRESHOLD, region: np.ndarray | None = None
) -> dict:
    """Metrics of ``est`` against ``truth``, on the cells where ``region`` is True (default: all)."""
    if est.height.shape != truth.height.shape:
        raise ValueError(f"map shapes differ: {est.height.shape} vs {truth.height.shape}")
    reg = np.ones(est.height.shape, bool) if region is None else np.asarray(region, bool)
    known = est.known & truth.known & reg
    occ_e = est.known & (est.height > occ_threshold) & reg
    occ_t = (truth.height > occ_threshold) & reg
    both = occ_e & occ_t
    union = occ_e | occ_t
    err = est.height.astype(np.float64) - truth.height
    t_known = occ_t & est.known
    cdiff = np.abs(est.rgb.astype(np.int16) - truth.rgb.astype(np.int16)).mean(-1)
    return {
        "height_rmse_m": float(np.sqrt(np.mean(err[both] ** 2))) if both.any() else float("nan"),
        "height_rmse_truth_occupied_m": float(np.sqrt(np.mean(err[t_known] ** 2))) if t_known.any() else float("nan"),
        "height_median_abs_err_m": float(np.median(np.abs(err[both]))) if both.any() else float("nan"),
        "floor_rmse_m": float(np.sqrt(np.mean(err[known & ~occ_t] ** 2))) if (known & ~occ_t).any() else float("nan"),
        "occupancy_iou": float(both.sum() / union.sum()) if union.any() else 1.0,
        "occupancy_false_cells": int((occ_e & ~occ_t).sum()),
        "occupancy_missed_cells": int((occ_t & ~occ_e).sum()),
        "colour_error": float(cdiff[known].mean()) if known.any() else float("nan"),
        "colour_error_occupied": float(cdiff[both].mean()) if both.any() else float("nan"),
        "known_fraction": float(est.known[reg].mean()),
        "occupied_known_fraction": float(t_known.sum() / max(occ_t.sum(), 1)),
    }
