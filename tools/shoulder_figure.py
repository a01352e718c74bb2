"""docs/figures/shoulder_hump.png: the left shoulder with the arm lowered to hanging, MakeHuman's
skin weights against the shoulder-corrected ones (`service.rig.shoulders`), front view, vertices
coloured by how far they rose (mm). Run: `python tools/shoulder_figure.py`."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from service.body.assets import BODY_VERTEX_COUNT, load_assets  # noqa: E402
from service.rig.rig import load_rig  # noqa: E402
from service.rig.shoulders import corrected_weights, hump, lowered  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "docs" / "figures" / "shoulder_hump.png"


def main() -> None:
    rig = load_rig("game_engine")
    vertices = load_assets().standing_base_vertices()
    rest = vertices[:BODY_VERTEX_COUNT]
    head = rig.heads(vertices)[rig.index("upperarm_l")]
    box = (np.abs(rest[:, 0] - head[0] + 0.05) < 0.22) & (np.abs(rest[:, 1] - head[1] + 0.05) < 0.22)
    box &= rest[:, 2] > -0.02  # the front half
    fixed = corrected_weights(rig)
    fig, axes = plt.subplots(1, 2, figsize=(10, 5.4), sharey=True)
    for ax, (title, (j, w)) in zip(axes, (("MakeHuman weights", (rig.skin_joints, rig.skin_weights)),
                                           ("shoulder-corrected weights", fixed))):
        posed = lowered(rig, j, w, vertices)
        rise = (posed[:, 1] - rest[:, 1]) * 1e3
        order = np.argsort(posed[box, 2])  # front vertices drawn last
        dots = ax.scatter(posed[box, 0][order], posed[box, 1][order], c=np.clip(rise[box][order], -10, 10), s=4,
                          cmap="coolwarm", vmin=-10, vmax=10)
        ax.axhline(head[1], color="k", lw=0.6, ls="--")
        ax.set_title(f"{title}: hump {hump(rig, j, w)['l'] * 1e3:.1f} mm")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    fig.colorbar(dots, ax=axes, label="vertical motion of the vertex (mm), clipped to +-10")
    fig.suptitle("left arm lowered from the rest A-pose to hanging (linear blend skinning), front view")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=110)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
