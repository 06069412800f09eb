"""Pictures of ortho maps: the image in world axes, a candidate mask overlay and base poses as arrows."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vbm.mapping.orthomap import OrthoMap

METHOD_COLOURS = {
    "fbp": "tab:red",
    "pbs": "tab:blue",
    "nbs": "tab:green",
    "nbs_astar": "lime",
    "robot": "white",
}


def draw_scene(ax, om: OrthoMap, mask: np.ndarray | None = None, poses: dict | None = None, title: str = "") -> None:
    """Draw an ortho map (world axes, metres) with A_valid (any orientation) in yellow and pose arrows.

    Args:
        mask: (K, H, W) bool or None.
        poses: {label: (x, y, yaw)}; arrow tail at the base centre, pointing along the heading.
    """
    ws = om.workspace
    ext = [ws.x_min, ws.x_max, ws.y_min, ws.y_max]
    ax.imshow(om.rgb, extent=ext, origin="upper", interpolation="nearest")
    if mask is not None:
        overlay = np.zeros((*ws.shape, 4))
        overlay[mask.any(0)] = (1.0, 0.9, 0.0, 0.55)
        ax.imshow(overlay, extent=ext, origin="upper", interpolation="nearest")
    for label, pose in (poses or {}).items():
        if pose is None:
            continue
        x, y, yaw = pose
        colour = METHOD_COLOURS.get(label, "magenta")
        ax.annotate(
            "",
            xy=(x + 0.45 * np.cos(yaw), y + 0.45 * np.sin(yaw)),
            xytext=(x, y),
            arrowprops={"arrowstyle": "-|>", "color": colour, "lw": 2.0},
        )
        ax.plot([x], [y], "o", color=colour, ms=4, label=label)
    ax.set_xlim(ws.x_min, ws.x_max)
    ax.set_ylim(ws.y_min, ws.y_max)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if poses:
        ax.legend(loc="lower left", fontsize=7, framealpha=0.7)
    if title:
        ax.set_title(title, fontsize=9)


def save_scene_plot(path: Path, om: OrthoMap, mask: np.ndarray | None, poses: dict, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 6.5), dpi=110)
    draw_scene(ax, om, mask, poses, title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
