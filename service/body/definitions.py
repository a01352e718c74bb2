"""Measurement definitions, chosen once, automatically, on a reference mesh (the model's mean body).

Landmark heights are found from the reference geometry (bust points, narrowest waist, widest hip,
crotch, acromion), and rings are the intersections of a plane with the template's edges, stored as
(edge, fraction) pairs so that the same ring follows every other body of the same topology.

| name | unit | definition | ISO 8559-1 term |
|---|---|---|---|
| height | cm | top of head to sole, vertical | stature (5.1.1) |
| chest_girth | cm | horizontal convex-hull girth of the torso at the height of the bust points (nipples) | chest girth / bust girth (5.3.4) |
| waist_girth | cm | horizontal torso girth at the narrowest level between chest and hip | waist girth (5.3.10) |
| hip_girth | cm | horizontal girth at the level of greatest buttock protrusion, arms excluded | hip girth (5.3.13) |
| leg_length | cm | crotch point to sole, vertical | inside leg length (5.1.15) |
| shoulder_girth | cm | horizontal girth around both shoulders and upper arms at the level of the shoulder joints | shoulder girth (5.3.1) |
| weight | kg | enclosed volume of the body surface x 1010 kg/m^3 | body mass (5.7.1) |
| arm_length | cm | acromion to elbow centre to wrist centre (left) | arm length (5.4.2) |
| shoulder_width | cm | straight distance between the left and right acromion landmarks | biacromial breadth / shoulder width (5.2.6) |
| neck_girth | cm | girth perpendicular to the neck axis, midway between neck base and head joint | neck girth (5.3.2) |
| thigh_girth | cm | horizontal girth of the left thigh 3 cm below the crotch | thigh girth (5.3.20) |
| upper_arm_girth | cm | girth of the left upper arm perpendicular to its axis, midway shoulder-elbow | upper arm girth (5.3.16) |
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from service.body.measure import Measurement, MeasurementSet, girth_value
from service.body.template import Template

UP = np.array([0.0, 1.0, 0.0])
SURFACE_RING = 16  # body vertices whose centroid stands for a joint centre
ARM_BONES = tuple(f"{b}_{s}" for s in "lr" for b in (
    "upperarm", "lowerarm", "hand", "thumb_01", "thumb_02", "thumb_03", "index_01", "index_02", "index_03",
    "middle_01", "middle_02", "middle_03", "ring_01", "ring_02", "ring_03", "pinky_01", "pinky_02", "pinky_03"))
HAND_BONES = tuple(b for b in ARM_BONES if not b.startswith(("upperarm", "lowerarm")))
TORSO_BONES = ("pelvis", "spine_01", "spine_02", "spine_03", "clavicle_l", "clavicle_r", "Root")


def _edges(template: Template) -> tuple[np.ndarray, np.ndarray]:
    """Unique body edges [E, 2] and, per quad, the ids of its four edges [Q, 4]."""
    q = template.quads
    e = np.stack([q[:, [0, 1]], q[:, [1, 2]], q[:, [2, 3]], q[:, [3, 0]]], axis=1)
    unique, inverse = np.unique(np.sort(e.reshape(-1, 2), axis=1), axis=0, return_inverse=True)
    return unique, inverse.reshape(-1, 4)


def _plane_axes(normal: np.ndarray) -> np.ndarray:
    """Two unit axes spanning the plane; for a horizontal plane, x and z (the tape's view from above)."""
    n = normal / np.linalg.norm(normal)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    a = helper - n * (helper @ n)
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(n, a)])


def ring(ref: np.ndarray, edges: tuple[np.ndarray, np.ndarray], point: np.ndarray, normal: np.ndarray,
         select: str = "near", exclude: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(edge vertex pairs [P, 2], fractions [P, 2]) of a plane section of the reference mesh.

    The section falls apart into closed contours (torso, arms, legs); `select="near"` keeps the
    contour whose centre is nearest to `point` (the torso at the chest, one thigh), `"all"` keeps
    every contour that touches no `exclude` vertex (both shoulders and arms, hands excluded)."""
    unique, quad_edges = edges
    n = normal / np.linalg.norm(normal)
    s = (ref - point) @ n
    a, b = unique[:, 0], unique[:, 1]
    crossing = s[a] * s[b] < 0
    ids = np.flatnonzero(crossing)
    t = s[a[ids]] / (s[a[ids]] - s[b[ids]])
    pts = ref[a[ids]] * (1 - t)[:, None] + ref[b[ids]] * t[:, None]
    labels = _contours(ids, quad_edges, crossing)
    keep = np.zeros(len(ids), dtype=bool)
    if select == "near":
        centres = np.array([pts[labels == k].mean(axis=0) for k in range(labels.max() + 1)])
        keep = labels == np.argmin(np.linalg.norm(centres - point, axis=1))
    else:
        for k in range(labels.max() + 1):
            member = labels == k
            touched = np.concatenate([a[ids[member]], b[ids[member]]])
            keep |= member & (exclude is None or not exclude[touched].any())
    if keep.sum() < 3:
        raise ValueError("measurement ring cuts fewer than 3 edges: the reference mesh does not fit the template")
    return np.stack([a[ids[keep]], b[ids[keep]]], axis=1).astype(np.int32), np.stack([1 - t[keep], t[keep]], axis=1)


def _contours(ids: np.ndarray, quad_edges: np.ndarray, crossing: np.ndarray) -> np.ndarray:
    """Connected contour label of each crossing edge: two crossing edges of one quad are neighbours."""
    position = np.full(len(crossing), -1)
    position[ids] = np.arange(len(ids))
    cq = crossing[quad_edges]
    rows, cols = [], []
    for quad in np.flatnonzero(cq.sum(axis=1) >= 2):
        members = position[quad_edges[quad][cq[quad]]]
        rows.extend(members[:-1])
        cols.extend(members[1:])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(ids), len(ids)))
    return connected_components(graph, directed=False)[1]


def _girth(name, description, iso, ref, edges, point, normal, select="near", exclude=None) -> Measurement:
    idx, w = ring(ref, edges, point, normal, select, exclude)
    return Measurement(name, "girth", "cm", description, iso, idx, w, axes=_plane_axes(normal))


def _landmark(idx: list[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    idx = np.asarray(idx, dtype=np.int32)
    return idx, np.full(len(idx), 1.0 / len(idx))


def _scan_level(ref, edges, centre, lo, hi, pick, select="near", exclude=None) -> float:
    """Height in [lo, hi] whose horizontal girth is smallest (pick=argmin) or largest (pick=argmax)."""
    levels = np.linspace(lo, hi, 41)
    values = []
    for y in levels:
        idx, w = ring(ref, edges, np.array([centre[0], y, centre[2]]), UP, select, exclude)
        m = Measurement("scan", "girth", "cm", "", "", idx, w, axes=_plane_axes(UP))
        values.append(girth_value(m, ref))
    return float(levels[int(pick(values))])


def define_measurements(template: Template, reference: np.ndarray) -> MeasurementSet:
    """All measurement definitions from a reference mesh [V, 3] (metres, Y up, facing +Z)."""
    body = reference[: template.body_vertex_count]
    edges = _edges(template)
    floor, top = body[:, 1].min(), body[:, 1].max()
    stature = top - floor
    nb = template.body_vertex_count

    def centre(name: str) -> np.ndarray:
        return reference[template.joint_groups[name]].mean(axis=0)

    hands = template.segment_mask(*HAND_BONES)
    arms = template.segment_mask(*ARM_BONES)
    torso = template.segment_mask(*TORSO_BONES)
    x, y, z = body.T
    spine = centre("joint-spine-2")
    axis = lambda h: np.array([0.0, h, spine[2]])  # noqa: E731  (torso axis point at height h)

    # Bust level: the height of the nipple landmarks (ISO's bust points). Neither the most forward
    # torso point (on a mean body with a belly, the belly) nor the largest girth (it grows into the
    # armpits) finds it.
    bust_y = float(body[template.nipples, 1].mean())
    waist_y = _scan_level(body, edges, axis(0), floor + 0.56 * stature, bust_y - 0.06 * stature, np.argmin)
    crotch_band = (np.abs(x) < 0.004) & (y > floor + 0.35 * stature) & (y < floor + 0.6 * stature)
    crotch = np.flatnonzero(crotch_band)[np.argmin(y[crotch_band])]
    hip_y = _scan_level(body, edges, axis(0), y[crotch] + 0.02 * stature, waist_y - 0.02 * stature, np.argmax,
                        select="all", exclude=arms)

    def acromion(side: str) -> int:
        c = centre(f"joint-{side}-shoulder")
        near = (np.abs(x - c[0]) < 0.015) & (np.abs(z - c[2]) < 0.025) & (y > c[1])
        return int(np.flatnonzero(near)[np.argmax(y[near])])

    acr_l, acr_r = acromion("l"), acromion("r")
    def surface_centre(joint: str) -> np.ndarray:
        """The body-surface vertices nearest a joint centre: their centroid stands for the joint, and
        unlike the joint cube it can be re-measured on an exported mesh (which has no helpers)."""
        return np.argsort(np.linalg.norm(body - centre(joint), axis=1))[:SURFACE_RING]

    el_l, wr_l = surface_centre("joint-l-elbow"), surface_centre("joint-l-hand")
    neck_base, head = centre("joint-neck"), centre("joint-head")
    shoulder, elbow = centre("joint-l-shoulder"), centre("joint-l-elbow")
    body_tris = template.triangles

    ms = [
        Measurement("height", "vertical", "cm", "top of head to sole, vertical", "stature",
                    np.stack([np.arange(nb), np.arange(nb)]).astype(np.int32), -np.ones((2, nb))),
        _girth("chest_girth", "horizontal convex-hull girth of the torso at the height of the bust points (nipples)",
               "chest girth / bust girth", body, edges, axis(bust_y), UP),
        _girth("waist_girth", "horizontal torso girth at the narrowest level between chest and hip",
               "waist girth", body, edges, axis(waist_y), UP),
        _girth("hip_girth", "horizontal girth at the level of greatest buttock protrusion, arms excluded",
               "hip girth", body, edges, axis(hip_y), UP, select="all", exclude=arms),
        Measurement("leg_length", "vertical", "cm", "crotch point to sole, vertical", "inside leg length",
                    np.stack([np.full(nb, crotch), np.arange(nb)]).astype(np.int32),
                    np.stack([np.full(nb, 1.0 / nb), -np.ones(nb)])),
        _girth("shoulder_girth", "horizontal girth around both shoulders and upper arms at shoulder-joint level",
               "shoulder girth", body, edges, axis(shoulder[1]), UP, select="all", exclude=hands),
        Measurement("weight", "mass", "kg", "enclosed volume of the body surface x 1010 kg/m^3", "body mass",
                    np.zeros((1, 1), dtype=np.int32), np.ones((1, 1)), triangles=body_tris),
        Measurement("arm_length", "path", "cm", "left acromion to elbow centre to wrist centre (centres from "
                    "the surface around each joint)", "arm length",
                    *_stack_points([[acr_l], el_l, wr_l])),
        Measurement("shoulder_width", "path", "cm", "distance between left and right acromion landmarks",
                    "shoulder width (biacromial)", *_stack_points([[acr_l], [acr_r]])),
        _girth("neck_girth", "girth perpendicular to the neck axis, midway between neck base and head joint",
               "neck girth", body, edges, (neck_base + head) / 2, head - neck_base),
        _girth("thigh_girth", "horizontal girth of the left thigh 3 cm below the crotch", "thigh girth",
               body, edges, np.array([centre("joint-l-upper-leg")[0], y[crotch] - 0.03, spine[2]]), UP),
        _girth("upper_arm_girth", "girth of the left upper arm perpendicular to its axis, midway shoulder-elbow",
               "upper arm girth", body, edges, (shoulder + elbow) / 2, elbow - shoulder),
    ]
    return MeasurementSet(tuple(ms), vertex_count=reference.shape[0])


def _stack_points(groups: list) -> tuple[np.ndarray, np.ndarray]:
    """Landmarks of unequal vertex counts padded into [P, K] with zero weights."""
    k = max(len(g) for g in groups)
    idx = np.zeros((len(groups), k), dtype=np.int32)
    w = np.zeros((len(groups), k))
    for i, g in enumerate(groups):
        gi, gw = _landmark(g)
        idx[i, : len(gi)], w[i, : len(gi)] = gi, gw
        idx[i, len(gi):] = gi[0]
    return idx, w
