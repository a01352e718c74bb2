"""The skeleton given to the embedder: Pinocchio's simple human, as a joint tree with rest positions.

Positions are metres, Y up, facing +Z, the body's left at +x, feet on y = 0; they are the joint
heads of MakeHuman's `game_engine` rig on its base mesh (rounded to a millimetre), plus the tips
of the head, hands and feet, so the embedded joints mean the same as the rig's. The embedder only
uses the tree, the bone directions and the proportions (the mesh sets the scale). Joints of degree
2 are placed along the chains of the compressed skeleton (`compressed`), as in Pinocchio.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Skeleton", "HUMAN", "compressed"]


@dataclass(frozen=True)
class Skeleton:
    """`names` [J] with `parents` [J] (-1: root, parents first), rest `positions` [J, 3];
    `mirror[j]` the joint's left/right counterpart (itself on the midline); `fat` joints sit in
    thick parts of the body (hips, shoulders: Pinocchio's fat-bone hint); `feet` touch the floor."""

    names: tuple[str, ...]
    parents: np.ndarray
    positions: np.ndarray
    mirror: np.ndarray
    fat: frozenset[str]
    feet: frozenset[str]

    @property
    def height(self) -> float:
        return float(self.positions[:, 1].max() - min(self.positions[:, 1].min(), 0.0))

    def index(self, name: str) -> int:
        return self.names.index(name)


_MIDLINE = [  # name, parent, position
    ("hips", None, (0.0, 0.889, 0.014)),
    ("spine1", "hips", (0.0, 0.935, -0.010)),
    ("spine2", "spine1", (0.0, 1.003, 0.015)),
    ("spine3", "spine2", (0.0, 1.096, 0.026)),
    ("shoulders", "spine3", (0.0, 1.360, 0.020)),
    ("neck", "shoulders", (0.0, 1.406, 0.007)),
    ("head", "neck", (0.0, 1.514, 0.016)),
    ("head_top", "head", (0.0, 1.657, 0.008)),
]
_LEFT = [
    ("upperarm_l", "shoulders", (0.168, 1.341, 0.015)),
    ("elbow_l", "upperarm_l", (0.313, 1.166, 0.013)),
    ("wrist_l", "elbow_l", (0.431, 1.062, 0.176)),
    ("hand_tip_l", "wrist_l", (0.478, 0.947, 0.301)),
    ("thigh_l", "hips", (0.110, 0.865, 0.012)),
    ("knee_l", "thigh_l", (0.158, 0.447, 0.032)),
    ("ankle_l", "knee_l", (0.220, 0.072, -0.001)),
    ("ball_l", "ankle_l", (0.220, 0.007, 0.121)),
    ("toe_l", "ball_l", (0.216, 0.016, 0.192)),
]


def _human() -> Skeleton:
    right = [(n[:-1] + "r", p if p in ("shoulders", "hips") else p[:-1] + "r", (-x, y, z)) for n, p, (x, y, z) in _LEFT]
    rows = _MIDLINE + _LEFT + right
    names = tuple(r[0] for r in rows)
    parents = np.array([-1 if p is None else names.index(p) for _, p, _ in rows])
    mirror = np.array([names.index(n[:-1] + ("r" if n.endswith("_l") else "l")) if n[-2:] in ("_l", "_r") else i
                       for i, n in enumerate(names)])
    positions = np.array([r[2] for r in rows], dtype=np.float64)
    return Skeleton(names, parents, positions, mirror, frozenset({"hips", "shoulders"}), frozenset({"toe_l", "toe_r"}))


HUMAN = _human()


def compressed(skeleton: Skeleton) -> tuple[list[int], list[list[int]]]:
    """Joints of degree other than 2 (root first, parents before children) and, for each of them but
    the root, the chain of joints from its compressed parent (exclusive) down to it (inclusive)."""
    degree = np.bincount(skeleton.parents[skeleton.parents >= 0], minlength=len(skeleton.names))
    degree[1:] += 1  # the edge to the parent
    degree[0] = max(degree[0], 3)  # the root always stays
    kept = [j for j in range(len(skeleton.names)) if degree[j] != 2]
    chains = []
    for j in kept[1:]:
        chain, k = [j], skeleton.parents[j]
        while k not in kept:
            chain.append(k)
            k = skeleton.parents[k]
        chains.append(chain[::-1])
    return kept, chains
