"""Contact sheets of the auto-rigging evaluation (matplotlib, PNG under docs/figures/)."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _skeleton(ax, heads: np.ndarray, parents: np.ndarray, keep: np.ndarray, style: str, label: str) -> None:
    for j in np.flatnonzero(keep):
        p = parents[j]
        if p >= 0 and keep[p]:
            ax.plot(heads[[p, j], 0], heads[[p, j], 1], style, lw=1.2)
    ax.plot(heads[keep, 0], heads[keep, 1], style[0] + "o", ms=2.5, label=label)


def population_sheet(bodies: np.ndarray, scores: list, path: Path) -> None:
    """Front views: surface points coloured by the auto-rig's dominant bone, artist joints (black)
    against auto-rig joints (red), each body's mean joint error in the title."""
    from service.rig.rig import load_rig

    rig = load_rig("game_engine")
    fig, axes = plt.subplots(1, len(bodies), figsize=(2.6 * len(bodies), 5.2))
    for ax, v, s in zip(np.atleast_1d(axes), bodies, scores):
        body = v[:13380]
        ax.scatter(body[::3, 0], body[::3, 1], s=0.3, c=s.rigged.skin_joints[::3, 0] % 10, cmap="tab10", alpha=0.5)
        keep = rig.deforming & (np.arange(rig.joint_count) < rig.joint_count)
        fingers = np.array([any(b.startswith(k) for k in ("index", "middle", "ring", "pinky", "thumb")) for b in rig.bones])
        keep = keep & ~fingers
        _skeleton(ax, rig.heads(v), rig.parents, keep, "k-", "artist")
        _skeleton(ax, s.rigged.heads, rig.parents, keep, "r-", "auto")
        ax.set_title(f"mean {s.joint_error_m.mean() * 100:.1f} cm", fontsize=9)
        ax.set_aspect("equal")
        ax.axis("off")
    np.atleast_1d(axes)[0].legend(loc="lower left", fontsize=7)
    fig.suptitle("auto-rig (red) vs MakeHuman game_engine (black) on population bodies; colour: auto skin's main bone")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def remesh_sheet(vertices: np.ndarray, faces: np.ndarray, rigged, bvh: bytes, path: Path) -> None:
    """The ~8k-vertex remesh: its skin and skeleton at rest, then frames of the CMU clip."""
    from service.assembly.animate import AnimationOptions
    from service.assembly.autorigged import animate_rigged

    npz = np.load(io.BytesIO(animate_rigged(vertices, faces, rigged, bvh, AnimationOptions(format="npz", end=4.0)).data))
    frames = npz["vertices"]
    picks = np.linspace(0, len(frames) - 1, 5).astype(int)
    fig, axes = plt.subplots(1, 1 + len(picks), figsize=(2.6 * (1 + len(picks)), 5.2))
    axes[0].scatter(vertices[:, 0], vertices[:, 1], s=0.3, c=rigged.skin_joints[:, 0] % 10, cmap="tab10")
    keep = np.zeros(len(rigged.bones), dtype=bool)
    keep[np.unique(rigged.skin_joints)] = True
    _skeleton(axes[0], rigged.heads, rigged.parents, keep, "r-", "auto")
    axes[0].set_title(f"{len(vertices)} vertices, rest", fontsize=9)
    for ax, k in zip(axes[1:], picks):
        ax.scatter(frames[k][:, 0], frames[k][:, 1], s=0.3, c=rigged.skin_joints[:, 0] % 10, cmap="tab10")
        ax.set_title(f"t = {npz['times'][k]:.1f} s", fontsize=9)
    for ax in axes:
        ax.set_aspect("equal")
        ax.axis("off")
    fig.suptitle("template remeshed to another topology, auto-rigged (game_engine), CMU 01_01")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
