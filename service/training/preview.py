"""Contact sheets of bodies (front and side silhouettes) for people to look at populations and reports."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402


def _draw(ax, vertices: np.ndarray, triangles: np.ndarray, axis: int) -> None:
    """Flat-shaded orthographic view: x (front) or z (side) against height, painter-sorted by depth."""
    depth_axis = 2 if axis == 0 else 0
    tri = vertices[triangles]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    view = np.zeros(3)
    view[depth_axis] = 1.0 if axis == 0 else -1.0
    facing = normal @ view > 0
    order = np.argsort(tri[facing, :, depth_axis].mean(axis=1) * view[depth_axis])
    faces = tri[facing][order][:, :, [axis, 1]]
    shade = 0.35 + 0.6 * np.clip((normal[facing][order] @ (view + np.array([0.3, 0.5, 0]))) / 1.2, 0, 1)
    colours = np.stack([shade * 0.93, shade * 0.75, shade * 0.62, np.ones_like(shade)], axis=1)
    ax.add_collection(PolyCollection(faces, facecolors=colours, edgecolors=colours, linewidths=0.3))
    ax.set_xlim(vertices[:, axis].min() - 0.05, vertices[:, axis].max() + 0.05)
    ax.set_ylim(-0.02, 2.1)
    ax.set_aspect("equal")
    ax.axis("off")


def contact_sheet(bodies: np.ndarray, triangles: np.ndarray, labels: list[str], path: str | Path,
                  columns: int = 6) -> Path:
    """One front and one side view per body, labelled; bodies [N, V, 3] metres, Y up, facing +Z."""
    n = len(bodies)
    rows = int(np.ceil(n / columns))
    fig, axes = plt.subplots(rows, columns * 2, figsize=(columns * 2.4, rows * 3.6), squeeze=False,
                             gridspec_kw={"width_ratios": [1.4, 0.8] * columns})
    for ax in axes.ravel():
        ax.axis("off")
    for i, body in enumerate(bodies):
        r, c = divmod(i, columns)
        _draw(axes[r, 2 * c], body, triangles, axis=0)
        _draw(axes[r, 2 * c + 1], body, triangles, axis=2)
        axes[r, 2 * c].set_title(labels[i], fontsize=7, loc="left")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)
