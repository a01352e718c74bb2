"""Skeletons fitted to any registered body: MakeHuman's rigs as weighted vertex combinations.

A MakeHuman rig places every bone end from the mesh itself (`strategy` CUBE: centroid of a
`joint-*` cube; MEAN: mean of listed vertices; VERTEX: one vertex). All three are a weighted
combination of vertices, so a `Rig` stores each head and tail as K (vertex index, weight) pairs
and `rig.heads(vertices)` is one gather and one einsum, batched over any leading axes. Because
the joint cubes are part of every body (the morph targets move them too), the skeleton follows
the body's shape with no fitting step.

Floor root. The glTF skeleton has its root on the floor between the feet, so a root translation
moves the whole body and the rest of the skeleton hangs below one joint:

* the floor point is (mean x/z of the `joint-l-ankle` and `joint-r-ankle` cubes, y = 0), bodies
  standing on y = 0 (the project's convention);
* a floor root points forward along the floor, to the point between the balls of the feet (the
  `joint-*-foot-1` cubes, y = 0), so its tail gives a usable bone direction;
* if the rig's own root head is at the floor point on the base mesh (within `FLOOR_TOLERANCE_M`
  vertically and `FLOOR_RADIUS_M` horizontally) the rig already has a floor root and it is kept,
  but re-placed by the rule above: `game_engine`'s `Root` is defined by two vertices of the
  `joint-ground` cube, which the morph targets do not keep on the floor (on 60 population bodies
  its head ranged from -3.8 to +5.0 cm in y and sat 2.4 to 5.5 cm behind the ankles);
* otherwise (`mixamo`, `cmu_mb`, `default`: their roots are at the hips) a synthetic joint
  `root` (`floor_root` where the rig already has a bone called `root`, as `default` does) is added
  as parent of the rig's root, with no skin weights and roll 0.

Skinning weights. glTF's JOINTS_0/WEIGHTS_0 hold four influences: each vertex keeps its four
largest weights (ties: lower joint index first), renormalised to sum 1, padded with weight 0
(joint 0). Checks on the weights files (all four rigs): every weights bone is a rig bone and every
rig bone has a weights entry (no name mismatch; a weights bone missing from the rig would be an
error, never silently dropped); some bones carry no weight on the body (game_engine: `Root`;
default: 39 face/tongue/special bones), which is fine: they are non-deforming. Every vertex is
weighted. `mixamo`'s per-vertex sums are not normalised (0.2 to 2.0 on ~10k of 19,158 vertices),
which the renormalisation fixes; the other rigs sum to 1 within 1e-4.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from service.body.assets import BODY_VERTEX_COUNT, RIG_NAMES, TOTAL_VERTEX_COUNT, Assets, load_assets

__all__ = ["RIG_NAMES", "Rig", "load_rig", "SYNTHETIC_ROOT", "FLOOR_TOLERANCE_M", "FLOOR_RADIUS_M"]

INFLUENCES = 4
SYNTHETIC_ROOT = "root"
SYNTHETIC_ROOT_FALLBACK = "floor_root"
# A rig root counts as a floor root when its head is this close to the floor point (base mesh).
FLOOR_TOLERANCE_M = 0.01
FLOOR_RADIUS_M = 0.05
_ANKLE_CUBES = ("joint-l-ankle", "joint-r-ankle")
_BALL_CUBES = ("joint-l-foot-1", "joint-r-foot-1")


@dataclass(frozen=True, eq=False)
class Rig:
    """A joint hierarchy placed from mesh vertices, with 4-influence skinning weights.

    `bones` are topologically ordered (parents first, depth-first), one root at index 0.
    Head/tail of joint j: sum_k w[j, k] * vertices[idx[j, k]] (padding: weight 0), then y = 0
    where `head_floor`/`tail_floor` is set (floor roots). `skin_joints`/`skin_weights` cover all
    19,158 vertices (helpers and joint cubes included) and index `bones`.
    """

    name: str
    bones: tuple[str, ...]
    parents: np.ndarray  # [J] int, -1 for the root
    head_idx: np.ndarray  # [J, K] int vertex indices
    head_w: np.ndarray  # [J, K] float weights, rows sum to 1
    tail_idx: np.ndarray  # [J, K]
    tail_w: np.ndarray  # [J, K]
    skin_joints: np.ndarray  # [V_all, 4] int indices into bones
    skin_weights: np.ndarray  # [V_all, 4] float, rows sum to 1, descending
    roll: np.ndarray  # [J] float, Blender bone roll (radians) from the rig file, 0 for a synthetic root
    head_floor: np.ndarray  # [J] bool: head y pinned to the floor (y = 0)
    tail_floor: np.ndarray  # [J] bool
    synthetic_root: bool  # bones[0] was added (not in the rig file)
    deforming: np.ndarray  # [J] bool: bone has a skin weight on some body vertex
    notes: tuple[str, ...]  # what the checks on the rig and weights files found

    @property
    def joint_count(self) -> int:
        return len(self.bones)

    def index(self, bone: str) -> int:
        return self.bones.index(bone)

    def heads(self, vertices: np.ndarray) -> np.ndarray:
        """Joint head positions [..., J, 3] of bodies [..., 19158, 3]."""
        return _place(vertices, self.head_idx, self.head_w, self.head_floor)

    def tails(self, vertices: np.ndarray) -> np.ndarray:
        """Bone tail positions [..., J, 3] of bodies [..., 19158, 3]."""
        return _place(vertices, self.tail_idx, self.tail_w, self.tail_floor)


def _place(vertices: np.ndarray, idx: np.ndarray, w: np.ndarray, floor: np.ndarray) -> np.ndarray:
    vertices = np.asarray(vertices)
    if vertices.shape[-2:] != (TOTAL_VERTEX_COUNT, 3):
        raise ValueError(f"bodies must be [..., {TOTAL_VERTEX_COUNT}, 3] (joint cubes included), got {vertices.shape}")
    points = np.einsum("...jkc,jk->...jc", vertices[..., idx, :], w)
    points[..., floor, 1] = 0.0
    return points


def _joint_cubes(assets: Assets) -> dict[str, np.ndarray]:
    names, offsets, members = (assets[k] for k in ("joint_group_names", "joint_group_offsets", "joint_group_vertices"))
    return {str(n): members[offsets[i] : offsets[i + 1]] for i, n in enumerate(names)}


def _combination(spec: dict, cubes: dict[str, np.ndarray]) -> np.ndarray:
    """Vertex indices of one head/tail placement (weights: equal)."""
    strategy = spec["strategy"]
    if strategy == "CUBE":
        return np.asarray(cubes[spec["cube_name"]])
    if strategy == "MEAN":
        return np.asarray(spec["vertex_indices"])
    if strategy == "VERTEX":
        return np.asarray([spec["vertex_index"]])
    raise ValueError(f"unknown placement strategy {strategy!r}")


def _pack(groups: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """[J, K] indices and equal weights, rows padded with (vertex 0, weight 0)."""
    width = max(len(g) for g in groups)
    idx = np.zeros((len(groups), width), dtype=np.int32)
    w = np.zeros((len(groups), width), dtype=np.float64)
    for j, g in enumerate(groups):
        idx[j, : len(g)] = g
        w[j, : len(g)] = 1.0 / len(g)
    return idx, w


def _depth_first(bones: dict[str, dict]) -> list[str]:
    """Bone names parents first (pre-order, children alphabetical); exactly one root."""
    roots = sorted(n for n, b in bones.items() if not b.get("parent"))
    if len(roots) != 1:
        raise ValueError(f"rig must have one root bone, found {roots}")
    missing = sorted({b["parent"] for b in bones.values() if b.get("parent")} - set(bones))
    if missing:
        raise ValueError(f"rig bones name parents that do not exist: {missing}")
    children: dict[str, list[str]] = {}
    for n, b in bones.items():
        if b.get("parent"):
            children.setdefault(b["parent"], []).append(n)
    order, stack = [], roots
    while stack:
        n = stack.pop()
        order.append(n)
        stack.extend(sorted(children.get(n, []), reverse=True))
    if len(order) != len(bones):
        raise ValueError("rig hierarchy has a cycle")
    return order


def _skin(
    assets: Assets, rig: str, bones: tuple[str, ...], synthetic: tuple[str, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Top-4 renormalised influences per vertex, the deforming mask and findings."""
    file_bones = [str(b) for b in assets[f"weights_{rig}_bones"]]
    unknown = sorted(set(file_bones) - set(bones))
    if unknown:
        raise ValueError(f"weights.{rig}.json weights bones that are not in the rig: {unknown}")
    to_joint = np.array([bones.index(b) for b in file_bones], dtype=np.int64)
    vertex = assets[f"weights_{rig}_vertex"].astype(np.int64)
    joint = to_joint[assets[f"weights_{rig}_bone"]]
    weight = assets[f"weights_{rig}_weight"].astype(np.float64)
    notes = []
    no_entry = [b for b in bones if b not in file_bones and b not in synthetic]
    if no_entry:
        notes.append(f"rig bones without a weights entry: {no_entry}")
    pairs = vertex * len(bones) + joint
    if len(np.unique(pairs)) != len(pairs):
        raise ValueError(f"weights.{rig}.json lists a (vertex, bone) pair twice")
    totals = np.bincount(vertex, weights=weight, minlength=TOTAL_VERTEX_COUNT)
    if np.any(totals <= 0):
        raise ValueError(f"weights.{rig}.json leaves {int(np.sum(totals <= 0))} vertices unweighted")
    if np.abs(totals - 1).max() > 1e-3:
        notes.append(
            f"per-vertex weight sums range {totals.min():.3g}..{totals.max():.3g} "
            f"({int(np.sum(np.abs(totals - 1) > 1e-3))} vertices off by > 1e-3): renormalised"
        )
    # Rank influences within each vertex: by vertex, weight descending, joint ascending.
    order = np.lexsort((joint, -weight, vertex))
    vertex, joint, weight = vertex[order], joint[order], weight[order]
    first = np.searchsorted(vertex, np.arange(TOTAL_VERTEX_COUNT))
    rank = np.arange(len(vertex)) - first[vertex]
    keep = rank < INFLUENCES
    skin_joints = np.zeros((TOTAL_VERTEX_COUNT, INFLUENCES), dtype=np.int32)
    skin_weights = np.zeros((TOTAL_VERTEX_COUNT, INFLUENCES), dtype=np.float64)
    skin_joints[vertex[keep], rank[keep]] = joint[keep]
    skin_weights[vertex[keep], rank[keep]] = weight[keep]
    kept = skin_weights.sum(axis=1)
    dropped = 1.0 - kept / totals
    body = slice(0, BODY_VERTEX_COUNT)
    notes.append(
        f"{int(np.sum(np.bincount(vertex) > INFLUENCES))} vertices have more than {INFLUENCES} influences; "
        f"dropped weight fraction max {dropped[body].max():.3f}, mean {dropped[body].mean():.4f} on the body"
    )
    skin_weights /= kept[:, None]
    deforming = np.zeros(len(bones), dtype=bool)
    on_body = vertex < BODY_VERTEX_COUNT
    deforming[np.unique(joint[on_body])] = True
    idle = [b for b, d in zip(bones, deforming) if not d]
    if idle:
        notes.append(f"bones with no weight on the body (non-deforming): {idle}")
    return skin_joints, skin_weights, deforming, notes


def build_rig(name: str, assets: Assets) -> Rig:
    """Rig `name` (one of RIG_NAMES) from the asset cache; see the module docstring."""
    if name not in RIG_NAMES:
        raise ValueError(f"unknown rig {name!r}; expected one of {RIG_NAMES}")
    data = assets.rig_json(name)
    bones_json = data["bones"] if "bones" in data and isinstance(data["bones"], dict) else data
    cubes = _joint_cubes(assets)
    order = _depth_first(bones_json)
    heads = [_combination(bones_json[b]["head"], cubes) for b in order]
    tails = [_combination(bones_json[b]["tail"], cubes) for b in order]
    parents = [order.index(bones_json[b]["parent"]) if bones_json[b].get("parent") else -1 for b in order]
    roll = [float(bones_json[b].get("roll", 0.0)) for b in order]
    head_floor = [False] * len(order)
    tail_floor = [False] * len(order)

    floor_head = np.concatenate([cubes[c] for c in _ANKLE_CUBES])
    floor_tail = np.concatenate([cubes[c] for c in _BALL_CUBES])
    base = assets.standing_base_vertices()
    floor_point = base[floor_head].mean(axis=0) * [1.0, 0.0, 1.0]
    root_head = base[heads[0]].mean(axis=0)
    offset = root_head - floor_point
    at_floor = abs(offset[1]) < FLOOR_TOLERANCE_M and np.hypot(offset[0], offset[2]) < FLOOR_RADIUS_M
    notes = [f"rig root {order[0]!r} head on the base mesh is {np.round(offset, 4).tolist()} m from the floor point"]
    if at_floor:
        heads[0], tails[0] = floor_head, floor_tail
        head_floor[0] = tail_floor[0] = True
        notes.append(f"kept {order[0]!r} as the floor root, re-placed at the floor point")
    else:
        root = SYNTHETIC_ROOT if SYNTHETIC_ROOT not in bones_json else SYNTHETIC_ROOT_FALLBACK
        order = [root] + order
        heads, tails = [floor_head] + heads, [floor_tail] + tails
        parents = [-1] + [p + 1 for p in parents]
        roll = [0.0] + roll
        head_floor, tail_floor = [True] + head_floor, [True] + tail_floor
        notes.append(f"added synthetic floor root {root!r} above {order[1]!r}")
    bones = tuple(order)
    skin_joints, skin_weights, deforming, skin_notes = _skin(assets, name, bones, () if at_floor else bones[:1])
    head_idx, head_w = _pack(heads)
    tail_idx, tail_w = _pack(tails)
    arrays = dict(
        parents=np.asarray(parents, dtype=np.int32),
        head_idx=head_idx,
        head_w=head_w,
        tail_idx=tail_idx,
        tail_w=tail_w,
        skin_joints=skin_joints,
        skin_weights=skin_weights,
        roll=np.asarray(roll, dtype=np.float64),
        head_floor=np.asarray(head_floor),
        tail_floor=np.asarray(tail_floor),
        deforming=deforming,
    )
    for array in arrays.values():
        array.setflags(write=False)
    return Rig(name=name, bones=bones, synthetic_root=not at_floor, notes=tuple(notes + skin_notes), **arrays)


@lru_cache(maxsize=None)
def _cached(name: str, assets: Assets) -> Rig:
    return build_rig(name, assets)


def load_rig(name: str = "game_engine", assets: Assets | None = None) -> Rig:
    """Rig `name`, built once per process (per assets object)."""
    return _cached(name, load_assets() if assets is None else assets)
