"""Continuous refinement of the embedded joints (Pinocchio's third step, in closed form).

Pinocchio refines the discrete embedding by minimising its penalties over continuous joint
positions. Here the terms that matter for an artist-like placement are solved directly:

* the hips, hip-joint and shoulders heights from landmarks of the volume (the crotch, the top of
  the shoulders), which the medial graph's branch nodes and leg paths only roughly find (3-4 cm
  apart between bodies);
* leaves (head top, hand and toe tips) move from their sphere centre (the graph stops where the
  grid cannot resolve fingers and toes) to the mesh: the surface point farthest along the chain's
  last direction among the vertices owned by the chain's last third (each vertex owned by its
  nearest node on the embedded paths), pulled back by `TIP_INSET`; the toe tip at the front of the
  foot along its long axis, the ball on the line from the ankle to it;
* degree-2 joints are re-placed along the chain's path extended to the moved leaf, at the
  skeleton's arc-length proportions (a smoothed path, so the zig-zag between spheres does not
  stretch one bone more than another); the spine and the neck on the straight line between their
  ends: the trunk's medial surface is wide, and a path across it tilts the short spine bones by
  20 degrees and more from one body to the next, which a retargeted clip turns into a lean;
* the ankles at the skeleton's height over the floor (4.3% of the stature; the artist's varies by
  0.4 cm over 20 bodies, the graph's path put it 3-7 cm high), the knees at the skeleton's
  proportion between hip joint and ankle (not along a path that runs on to the toes);
* limb joints (elbows, wrists, knees, ankles) are centred in the mesh's cross-section across the
  limb (segments of the plane section within `SECTION_RADIUS` sphere radii of the joint), and
  midline joints (hips to head) moved onto the symmetry plane, midway between the body's front
  and back there (the embedding's branch nodes sit anywhere on the trunk's wide medial surface;
  a whole trunk section's centre is pulled by the hanging arms);
* left/right pairs mirrored and averaged across the symmetry plane (`symmetrise`, Pinocchio's
  symmetry penalty made exact): the medial graph of a symmetric body is not symmetric on the grid,
  and single joints came out 2-3 cm to one side (both hip joints shifted the same way, one knee
  3 cm lower than the other), which turned each leg's knee hinge differently in a retargeted clip.
  A pair whose limb is posed differently on the two sides (mirror images more than
  `SYMMETRY_TOLERANCE` apart anywhere on it) is left as found.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from service.rig.autorig.embed import Embedding, Frame, along
from service.rig.autorig.medial import InteriorGraph
from service.rig.autorig.skeleton import Skeleton, compressed
from service.rig.autorig.volume import Volume

__all__ = ["refine_joints", "CENTRED", "landmarks", "symmetrise"]

# Skeleton metres from the crotch up to the pelvis joint (8.7-9.2 cm on 6 population bodies) and
# to the hip joints (7.2-8.3 cm on 8 bodies, where the path through the leg's top varies by 3 cm).
CROTCH_TO_HIPS = 0.09
CROTCH_TO_THIGHS = 0.078
# From the top of the shoulders (highest interior cell 9-11% of the height off the symmetry plane,
# outside the neck, above the hanging arms) down to the shoulders joint (the clavicles' and the
# neck's heights from it vary by about 1 cm between bodies, the branch node's by 2.6 cm).
SHOULDER_TOP_TO_SHOULDERS = -0.04
_SHOULDER_BAND = (0.09, 0.11)

TIP_INSET = {"head_top": 0.009, "hand_tip": 0.012, "toe": 0.02}  # skeleton metres inside the surface
CENTRED = ("elbow", "wrist", "knee", "ankle")
STRAIGHT = ("shoulders", "head_top")  # chains placed on the straight line between their ends
MIDLINE = ("hips", "spine1", "spine2", "spine3", "shoulders", "neck", "head")
SECTION_RADIUS = 2.5
SYMMETRY_TOLERANCE = 0.1  # skeleton metres between a joint and its counterpart's mirror image
_SMOOTHING = 3


def _leaves(skeleton: Skeleton) -> set[int]:
    """Leaf joints (no children)."""
    return set(range(len(skeleton.names))) - set(skeleton.parents.tolist())


def _smooth(polyline: np.ndarray, iterations: int = _SMOOTHING) -> np.ndarray:
    p = polyline.copy()
    for _ in range(iterations):
        if len(p) > 2:
            p[1:-1] = 0.25 * p[:-2] + 0.5 * p[1:-1] + 0.25 * p[2:]
    return p


def _tip(vertices: np.ndarray, owner: np.ndarray, path: np.ndarray, graph: InteriorGraph, inset: float) -> np.ndarray:
    """The leaf on the surface: farthest owned vertex along the last direction, less `inset`."""
    tail = path[-max(2, len(path) // 3):]
    base = graph.nodes[tail[0]]
    direction = graph.nodes[path[-1]] - base
    direction /= max(np.linalg.norm(direction), 1e-12)
    mine = np.isin(owner, tail)
    if not mine.any():
        return graph.nodes[path[-1]]
    pts = vertices[mine]
    reach = (pts - base) @ direction
    far = pts[reach >= reach.max() - 0.25 * inset]
    return far.mean(axis=0) - inset * direction


def _toe_tip(vertices: np.ndarray, ankle: np.ndarray, toward: np.ndarray, centre_x: float,
             inset: float) -> np.ndarray | None:
    """The toe tip: the front of the foot (the vertices below the ankle on its side) along the
    foot's horizontal long axis, less `inset` (the medial graph stops short of the toes, and the
    farthest points along the embedded foot's direction, up to 15 degrees to the side, are the
    outer toes); `toward` [3] orients the axis; None when there is no such foot."""
    foot = vertices[(vertices[:, 1] < ankle[1]) & ((vertices[:, 0] - centre_x) * (ankle[0] - centre_x) > 0)]
    if len(foot) < 3:
        return None
    flat = foot[:, [0, 2]] - foot[:, [0, 2]].mean(axis=0)
    axis = np.linalg.eigh(flat.T @ flat)[1][:, -1]
    axis = np.array([axis[0], 0.0, axis[1]]) * (1.0 if axis @ toward[[0, 2]] >= 0 else -1.0)
    reach = foot @ axis
    far = foot[reach >= reach.max() - 0.25 * inset]
    return far.mean(axis=0) - inset * axis


def _centre(point: np.ndarray, normal: np.ndarray, radius: float, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Centroid of the plane section (length-weighted segment midpoints) near `point`."""
    tri = vertices[faces]
    d = (tri - point) @ normal  # [F, 3]
    near = np.all(np.linalg.norm(tri - point, axis=2) < 2 * radius, axis=1)
    crosses = near & (d.min(axis=1) < 0) & (d.max(axis=1) > 0)
    if crosses.sum() < 3:
        return point
    t, dd = tri[crosses], d[crosses]
    mids, lengths = [], []
    ends = []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        cut = (dd[:, a] * dd[:, b]) < 0
        s = dd[:, a] / np.where(cut, dd[:, a] - dd[:, b], 1.0)
        ends.append((cut, t[:, a] + s[:, None] * (t[:, b] - t[:, a])))
    # Each crossing triangle has exactly two cut edges: its segment joins them.
    cuts = np.stack([c for c, _ in ends], axis=1)
    pts = np.stack([p for _, p in ends], axis=1)
    two = cuts.sum(axis=1) == 2
    first = np.argmax(cuts, axis=1)
    last = 2 - np.argmax(cuts[:, ::-1], axis=1)
    rows = np.flatnonzero(two)
    p0, p1 = pts[rows, first[rows]], pts[rows, last[rows]]
    mids, lengths = 0.5 * (p0 + p1), np.linalg.norm(p1 - p0, axis=1)
    keep = np.linalg.norm(mids - point, axis=1) < radius
    if lengths[keep].sum() <= 0:
        return point
    centre = (mids[keep] * lengths[keep, None]).sum(axis=0) / lengths[keep].sum()
    return centre - ((centre - point) @ normal) * normal


def landmarks(volume: Volume, frame: Frame) -> dict[str, float]:
    """The crotch height (lowest trunk cell on the symmetry plane above a fifth of the body's
    height), when the legs are apart below it (else the plane is inside down to the feet), and the
    top of the shoulders."""
    height = frame.scale * 1.666
    ys = volume.origin[1] + volume.spacing * np.arange(volume.distance.shape[1])
    xs = volume.origin[0] + volume.spacing * np.arange(volume.distance.shape[0])
    found = {}
    column = (volume.distance[int(np.argmin(np.abs(xs - frame.centre_x)))] > 0).any(axis=1)
    low = column & (ys > frame.floor + 0.2 * height)
    shins = (ys > frame.floor + 0.1 * height) & (ys < frame.floor + 0.2 * height)
    if low.any() and not column[shins].all():
        found["crotch"] = float(ys[np.argmax(low)])
    side = np.abs(xs - frame.centre_x)
    band = (side > _SHOULDER_BAND[0] * height) & (side < _SHOULDER_BAND[1] * height)
    rows = np.flatnonzero((volume.distance[band] > 0).any(axis=(0, 2)))
    if len(rows):
        found["shoulder_top"] = float(ys[rows.max()])
    return found


def _midline_depth(volume: Volume, x: float, point: np.ndarray) -> float:
    """Middle between the front and the back of the body on the symmetry plane at the point's height
    (the point's own depth where the plane is outside there)."""
    i, j = np.rint((np.array([x, point[1]]) - volume.origin[:2]) / volume.spacing).astype(int)
    if not (0 <= i < volume.distance.shape[0] and 0 <= j < volume.distance.shape[1]):
        return float(point[2])
    inside = np.flatnonzero(volume.distance[i, j] > 0)
    if len(inside) == 0:
        return float(point[2])
    return float(volume.origin[2] + volume.spacing * 0.5 * (inside.min() + inside.max()))


def refine_joints(embedding: Embedding, graph: InteriorGraph, volume: Volume, skeleton: Skeleton,
                  frame: Frame, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Refined joint positions [J, 3] (see the module docstring)."""
    positions = embedding.positions.copy()
    # Each vertex owned by its nearest node on the embedded paths: by the nearest of all nodes, a
    # hand's vertices go to small spheres off the arm's path, and its tip stayed at the wrist.
    on_path = np.unique(np.concatenate(list(embedding.paths.values())))
    owner = on_path[cKDTree(graph.nodes[on_path]).query(vertices)[1]]
    kept, chains = compressed(skeleton)
    marks = landmarks(volume, frame)
    if "crotch" in marks:
        positions[skeleton.index("hips"), 1] = marks["crotch"] + CROTCH_TO_HIPS * frame.scale
    if "shoulder_top" in marks:
        positions[skeleton.index("shoulders"), 1] = marks["shoulder_top"] + SHOULDER_TOP_TO_SHOULDERS * frame.scale
    for chain in chains:
        leaf = chain[-1]
        path = embedding.paths[leaf]
        name = skeleton.names[leaf]
        key = name[:-2] if name[-2:] in ("_l", "_r") else name
        polyline = _smooth(graph.nodes[path])
        polyline[0] = positions[skeleton.parents[chain[0]]]
        if name in STRAIGHT:
            polyline = polyline[[0, -1]]
        if leaf in kept and leaf not in _leaves(skeleton):
            polyline[-1] = positions[leaf]
        if key in TIP_INSET:
            positions[leaf] = _tip(vertices, owner, path, graph, TIP_INSET[key] * frame.scale)
            if key == "toe":
                ankle = positions[skeleton.index("ankle" + name[-2:])]
                toe = _toe_tip(vertices, ankle, positions[leaf] - ankle, frame.centre_x, TIP_INSET[key] * frame.scale)
                positions[leaf] = positions[leaf] if toe is None else toe
            polyline = np.vstack([polyline, positions[leaf]])
        ref = skeleton.positions[[skeleton.parents[chain[0]]] + chain]
        fractions = np.cumsum(np.linalg.norm(np.diff(ref, axis=0), axis=1))
        positions[chain[:-1]] = along(polyline, fractions[:-1] / fractions[-1])
    if "crotch" in marks:
        for thigh in ("thigh_l", "thigh_r"):
            positions[skeleton.index(thigh), 1] = marks["crotch"] + CROTCH_TO_THIGHS * frame.scale
    for side in ("_l", "_r"):
        thigh, knee, ankle = (skeleton.index(n + side) for n in ("thigh", "knee", "ankle"))
        positions[ankle, 1] = frame.floor + skeleton.positions[ankle, 1] * frame.scale
        ref = np.linalg.norm(np.diff(skeleton.positions[[thigh, knee, ankle]], axis=0), axis=1)
        positions[knee, 1] = positions[thigh, 1] + ref[0] / ref.sum() * (positions[ankle, 1] - positions[thigh, 1])
    for j, name in enumerate(skeleton.names):
        if name in MIDLINE:
            positions[j, 0] = frame.centre_x
            positions[j, 2] = _midline_depth(volume, frame.centre_x, positions[j])
        elif name[:-2] in CENTRED:
            parent, child = skeleton.parents[j], list(skeleton.parents).index(j)
            axis = positions[child] - positions[parent]
            axis /= max(np.linalg.norm(axis), 1e-12)
            radius = SECTION_RADIUS * max(float(volume.sample(positions[j][None])[0]), volume.spacing)
            positions[j] = _centre(positions[j], axis, radius, vertices, faces)
    for side in ("_l", "_r"):  # the ball on the straight line from the centred ankle to the toe tip
        ankle, ball, toe = (skeleton.index(n + side) for n in ("ankle", "ball", "toe"))
        ref = np.linalg.norm(np.diff(skeleton.positions[[ankle, ball, toe]], axis=0), axis=1)
        positions[ball] = positions[ankle] + ref[0] / ref.sum() * (positions[toe] - positions[ankle])
    return symmetrise(positions, skeleton, frame.centre_x, SYMMETRY_TOLERANCE * frame.scale)


def symmetrise(positions: np.ndarray, skeleton: Skeleton, centre_x: float, tolerance: float) -> np.ndarray:
    """Joints [J, 3] with each left/right pair replaced by the mean of one and the other's mirror
    image across x = `centre_x` (midline joints onto the plane), where every pair of its limb is
    within `tolerance` of its mirror image."""
    mirrored = positions[skeleton.mirror] * [-1.0, 1.0, 1.0] + [2.0 * centre_x, 0.0, 0.0]
    ok = np.linalg.norm(positions - mirrored, axis=1) <= tolerance
    midline = skeleton.mirror == np.arange(len(positions))
    for j in range(len(positions) - 1, 0, -1):  # children after parents: one pass up the tree
        ok[skeleton.parents[j]] &= ok[j] or midline[skeleton.parents[j]]
    for j in range(1, len(positions)):  # and down: the whole limb or none of it
        ok[j] &= ok[skeleton.parents[j]] or midline[skeleton.parents[j]]
    ok |= midline
    out = positions.copy()
    out[ok] = 0.5 * (positions[ok] + mirrored[ok])
    return out
