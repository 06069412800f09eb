"""Stage-1 segmentation metrics: the paper's Table II (IoU, Dice, precision, recall) from per-scene counts."""

from __future__ import annotations

import numpy as np


def summarise(c: np.ndarray) -> dict:
    """(N, 3) per-scene (true pos, predicted pos, target pos) -> mean per-scene metrics (+ pooled ones).

    A scene with an empty target and an empty prediction scores 1 on every metric; an empty prediction
    against a non-empty target has precision 0 (and recall 0).
    """
    c = np.asarray(c, dtype=np.float64).reshape(-1, 3)
    tp, pp, tt = c[:, 0], c[:, 1], c[:, 2]
    union = pp + tt - tp
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, tp / union, 1.0)
        dice = np.where(pp + tt > 0, 2 * tp / (pp + tt), 1.0)
        prec = np.where(pp > 0, tp / pp, np.where(tt > 0, 0.0, 1.0))
        rec = np.where(tt > 0, tp / tt, 1.0)
    T, P, G = tp.sum(), pp.sum(), tt.sum()
    return {
        "iou": float(iou.mean()),
        "dice": float(dice.mean()),
        "precision": float(prec.mean()),
        "recall": float(rec.mean()),
        "pooled": {
            "iou": float(T / max(P + G - T, 1)),
            "dice": float(2 * T / max(P + G, 1)),
            "precision": float(T / max(P, 1)),
            "recall": float(T / max(G, 1)),
        },
    }
