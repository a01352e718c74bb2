"""Measurement definitions, chosen once, automatically, on a reference mesh (the trainer and the
population use MakeHuman's base mesh, so calibration and product share one tape).

Landmark heights are found from the reference geometry (bust points, narrowest waist, widest hip,
crotch, acromion), and rings are the intersections of a plane with the template's edges, stored as
(edge, fraction) pairs so that the same ring follows every other body of the same topology.

| name | unit | definition | ISO 8559-1 term / ANSUR II measurement |
|---|---|---|---|
| height | cm | top of head to sole, vertical | stature (5.1.1) / stature |
| chest_girth | cm | horizontal convex-hull girth of the torso at the height of the bust points (nipples) | chest girth / bust girth (5.3.4) / chestcircumference |
| waist_girth | cm | horizontal torso girth at the narrowest level between chest and hip (natural waist) | waist girth (5.3.10); no ANSUR counterpart |
| waist_girth_navel | cm | horizontal torso girth at the level of the navel (omphalion) | waist girth at omphalion / waistcircumference |
| hip_girth | cm | horizontal girth at the level of greatest buttock protrusion, arms excluded | hip girth (5.3.13) / buttockcircumference |
| leg_length | cm | crotch point to sole, vertical | inside leg length (5.1.15) / crotchheight |
| shoulder_girth | cm | horizontal girth around both shoulders and upper arms at the level of greatest deltoid protrusion | shoulder girth (5.3.1) / shouldercircumference |
| weight | kg | enclosed volume of the body surface x 1010 kg/m^3 | body mass (5.7.1) / weightkg |
| arm_length | cm | acromion -> radiale -> stylion (left arm) | arm length (5.4.2) / acromionradialelength + radialestylionlength |
| shoulder_width | cm | straight distance between the left and right acromion landmarks | biacromial breadth (5.2.6) / biacromialbreadth |
| neck_girth | cm | girth perpendicular to the neck axis just below the laryngeal prominence | neck girth (5.3.2) / neckcircumference |
| thigh_girth | cm | horizontal girth of the left thigh at the lowest point of the gluteal furrow | thigh girth (5.3.20) / thighcircumference |
| upper_arm_girth | cm | girth of the left upper arm perpendicular to its axis, midway shoulder-elbow | upper arm girth (5.3.16) |

Landmarks the MakeHuman mesh does not mark are found from its geometry, once, on the reference:
- omphalion: the deepest dimple of the front midline profile between hip and natural waist;
- laryngeal prominence: the mean mesh has no distinct Adam's apple, so the tape sits at the deepest
  point of the front-neck midline profile (the throat, just below where the prominence lies);
- acromion: the corner of the shoulder's top outline (frontal view) where it turns down over the
  deltoid (not the highest point above the shoulder joint, which lies on the trapezius slope);
- greatest deltoid protrusion: the point of the left arm's lateral (frontal-plane) profile furthest
  outside the chord from acromion to the elbow;
- gluteal furrow: the sharpest bend (largest curvature) of the left buttock's back profile below its
  most posterior point, at most 1 cm below the crotch (a horizontal plane above it would join both legs);
- radiale / stylion: the lateral elbow surface (away from the upper arm's axis) and the thumb-side
  wrist surface (towards the thumb's base), each the mean of a few extreme surface vertices.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from service.body.measure import Measurement, MeasurementSet, girth_value
from service.body.template import Template

UP = np.array([0.0, 1.0, 0.0])
ARM_BONES = tuple(f"{b}_{s}" for s in "lr" for b in (
    "upperarm", "lowerarm", "hand", "thumb_01", "thumb_02", "thumb_03", "index_01", "index_02", "index_03",
    "middle_01", "middle_02", "middle_03", "ring_01", "ring_02", "ring_03", "pinky_01", "pinky_02", "pinky_03"))
HAND_BONES = tuple(b for b in ARM_BONES if not b.startswith(("upperarm", "lowerarm")))


def face_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique edges [E, 2] of a mesh's faces [F, n] (quads, triangles) and, per face, the ids of
    its n edges [F, n]."""
    n = faces.shape[1]
    e = np.stack([faces[:, [k, (k + 1) % n]] for k in range(n)], axis=1)
    unique, inverse = np.unique(np.sort(e.reshape(-1, 2), axis=1), axis=0, return_inverse=True)
    return unique, inverse.reshape(-1, n)


def _edges(template: Template) -> tuple[np.ndarray, np.ndarray]:
    """Unique body edges [E, 2] and, per quad, the ids of its four edges [Q, 4]."""
    return face_edges(template.quads)


def plane_axes(normal: np.ndarray) -> np.ndarray:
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
    pairs, t, pts, labels = section(ref, edges, point, normal)
    a, b = pairs.T
    keep = np.zeros(len(t), dtype=bool)
    if select == "near":
        centres = np.array([pts[labels == k].mean(axis=0) for k in range(labels.max() + 1)])
        keep = labels == np.argmin(np.linalg.norm(centres - point, axis=1))
    else:
        for k in range(labels.max() + 1):
            member = labels == k
            touched = np.concatenate([a[member], b[member]])
            keep |= member & (exclude is None or not exclude[touched].any())
    if keep.sum() < 3:
        raise ValueError("measurement ring cuts fewer than 3 edges: the reference mesh does not fit the template")
    return pairs[keep].astype(np.int32), np.stack([1 - t[keep], t[keep]], axis=1)


def section(ref: np.ndarray, edges: tuple[np.ndarray, np.ndarray], point: np.ndarray, normal: np.ndarray):
    """A plane section of a mesh: the crossing edges' vertex pairs [P, 2], their fractions [P]
    (0 at the first vertex), the points [P, 3] and the closed contour of each [P]."""
    unique, quad_edges = edges
    s = (ref - point) @ (normal / np.linalg.norm(normal))
    a, b = unique[:, 0], unique[:, 1]
    crossing = s[a] * s[b] < 0
    ids = np.flatnonzero(crossing)
    t = s[a[ids]] / (s[a[ids]] - s[b[ids]])
    pts = ref[a[ids]] * (1 - t)[:, None] + ref[b[ids]] * t[:, None]
    return unique[ids], t, pts, _contours(ids, quad_edges, crossing)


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
    return Measurement(name, "girth", "cm", description, iso, idx, w, axes=plane_axes(normal))


def _landmark(idx: list[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    idx = np.asarray(idx, dtype=np.int32)
    return idx, np.full(len(idx), 1.0 / len(idx))


def _scan_level(ref, edges, centre, lo, hi, pick, select="near", exclude=None) -> float:
    """Height in [lo, hi] whose horizontal girth is smallest (pick=argmin) or largest (pick=argmax)."""
    levels = np.linspace(lo, hi, 41)
    values = []
    for y in levels:
        idx, w = ring(ref, edges, np.array([centre[0], y, centre[2]]), UP, select, exclude)
        m = Measurement("scan", "girth", "cm", "", "", idx, w, axes=plane_axes(UP))
        values.append(girth_value(m, ref))
    return float(levels[int(pick(values))])


def _profile(points: np.ndarray, along: int, across: int, pick, bin_m: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """A silhouette profile: per `bin_m` bin of coordinate `along`, the extreme (`pick`) of `across`."""
    bins = np.round(points[:, along] / bin_m).astype(int)
    levels = np.unique(bins)
    return levels * bin_m, np.array([pick(points[bins == b, across]) for b in levels])


def _navel_level(body: np.ndarray, lo: float, hi: float, front_of: float) -> float:
    """Omphalion height: the front-midline vertex in [lo, hi] sunk deepest below its neighbours
    2-4 cm above and below (the navel is a dimple in an otherwise smooth profile)."""
    x, y, z = body.T
    mid = np.flatnonzero((np.abs(x) < 0.002) & (z > front_of) & (y > lo - 0.05) & (y < hi + 0.05))
    ys, zs = _profile(body[mid], 1, 2, np.max)
    depth = np.full(len(ys), -np.inf)
    for k, level in enumerate(ys):
        ring_ = (np.abs(ys - level) > 0.02) & (np.abs(ys - level) < 0.04)
        if lo <= level <= hi and ring_.any():
            depth[k] = zs[ring_].mean() - zs[k]
    return float(ys[np.argmax(depth)])


def _throat(body: np.ndarray, neck: np.ndarray, front_of: float) -> np.ndarray:
    """The deepest point of the front-neck midline profile (the neck segment's front)."""
    cand = np.flatnonzero(neck & (np.abs(body[:, 0]) < 0.006) & (body[:, 2] > front_of))
    return body[cand[np.argmin(body[cand, 2])]]


def _section(body: np.ndarray, edges, y: float, near: np.ndarray, select: str = "near",
             exclude: np.ndarray | None = None) -> np.ndarray:
    """Points [P, 3] of the horizontal section at height y (a continuous outline, unlike vertices)."""
    idx, w = ring(body, edges, np.array([near[0], y, near[2]]), UP, select, exclude)
    return np.einsum("pkc,pk->pc", body[idx], w)


def _acromion(body: np.ndarray, joint: np.ndarray) -> int:
    """Acromion vertex: the corner of the shoulder's top outline (frontal view, in a slab through the
    shoulder joint) where the flat top turns down over the deltoid, i.e. the outline point furthest
    above the chord from 6 cm medial to 9 cm lateral of the joint. (The highest vertex above the
    joint sits on the outline's medial end, some 3 cm inside the acromion on each side.)"""
    side = np.sign(joint[0])
    u, y = side * body[:, 0], body[:, 1]
    cand = np.flatnonzero((np.abs(body[:, 2] - joint[2]) < 0.03) & (u > side * joint[0] - 0.06)
                          & (u < side * joint[0] + 0.09) & (y > joint[1] - 0.05) & (y < joint[1] + 0.1))
    bins = np.round(u[cand] / 0.005).astype(int)
    top = np.array([cand[bins == b][np.argmax(y[cand[bins == b]])] for b in np.unique(bins)])
    chord = np.array([u[top[-1]] - u[top[0]], y[top[-1]] - y[top[0]]])
    chord /= np.linalg.norm(chord)
    above = (y[top] - y[top[0]]) * chord[0] - (u[top] - u[top[0]]) * chord[1]
    return int(top[np.argmax(above)])


def _deltoid_level(body: np.ndarray, edges, hands: np.ndarray, acromion: np.ndarray, elbow: np.ndarray) -> float:
    """Height of greatest deltoid protrusion: on the left side's lateral profile (the outermost x of
    each horizontal section), the level furthest outside the chord from the acromion to the elbow."""
    ys = np.linspace(elbow[1], acromion[1] - 0.005, 40)
    xs = np.array([_section(body, edges, h, acromion, "all", hands)[:, 0].max() for h in ys])
    a, b = acromion[:2], np.array([xs[0], ys[0]])
    chord = (b - a) / np.linalg.norm(b - a)
    outside = (ys - a[1]) * chord[0] - (xs - a[0]) * chord[1]  # along the chord's outward normal
    return float(ys[np.argmax(outside)])


def _gluteal_furrow(body: np.ndarray, edges, hip_joint: np.ndarray, crotch_y: float) -> float:
    """Height of the gluteal furrow: below the buttock's most posterior point, where the back
    profile (the rearmost z of each section near the left hip joint's x) bends most sharply."""
    ys = np.arange(crotch_y - 0.12, hip_joint[1] + 0.05, 0.005)
    zs = []
    for h in ys:
        p = _section(body, edges, h, hip_joint, "all")
        zs.append(p[np.abs(p[:, 0] - hip_joint[0]) < 0.03, 2].min())
    zs = np.array(zs)
    apex = ys[np.argmin(zs)]
    bend = np.full(len(ys), -np.inf)
    bend[2:-2] = zs[4:] - 2 * zs[2:-2] + zs[:-4]  # second difference over 1 cm: the fold is a peak
    bend[(ys > apex - 0.03) | (ys < apex - 0.12)] = -np.inf
    return float(min(ys[np.argmax(bend)], crotch_y - 0.01))


def _extreme_surface(body: np.ndarray, joint: np.ndarray, direction: np.ndarray, near: int = 48, k: int = 3):
    """The k of the `near` surface vertices around a joint furthest along `direction`."""
    around = np.argsort(np.linalg.norm(body - joint, axis=1))[:near]
    return around[np.argsort(-(body[around] - joint) @ direction)[:k]]


def _across(direction: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """`direction` made perpendicular to a limb `axis`, unit length."""
    a = axis / np.linalg.norm(axis)
    d = direction - a * (direction @ a)
    return d / np.linalg.norm(d)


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
    x, y, _ = body.T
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
    navel_y = _navel_level(body, hip_y + 0.02 * stature, waist_y + 0.01 * stature, spine[2])

    acr_l, acr_r = (_acromion(body, centre(f"joint-{side}-shoulder")) for side in "lr")
    neck_base, head = centre("joint-neck"), centre("joint-head")
    shoulder, elbow, wrist = centre("joint-l-shoulder"), centre("joint-l-elbow"), centre("joint-l-hand")
    # Radiale on the elbow's lateral side (away from the body, across the upper arm); stylion on
    # the wrist's thumb side (towards the thumb's base, across the forearm).
    radiale = _extreme_surface(body, elbow, _across(np.array([1.0, 0.0, 0.0]), elbow - shoulder))
    stylion = _extreme_surface(body, wrist, _across(centre("joint-l-finger-1-1") - wrist, wrist - elbow))
    deltoid_y = _deltoid_level(body, edges, hands, body[acr_l], elbow)
    furrow_y = _gluteal_furrow(body, edges, centre("joint-l-upper-leg"), y[crotch])
    throat = _throat(body, template.segment_mask("neck_01"), neck_base[2])
    body_tris = template.triangles

    ms = [
        Measurement("height", "vertical", "cm", "top of head to sole, vertical", "stature",
                    np.stack([np.arange(nb), np.arange(nb)]).astype(np.int32), -np.ones((2, nb))),
        _girth("chest_girth", "horizontal convex-hull girth of the torso at the height of the bust points (nipples)",
               "chest girth / bust girth", body, edges, axis(bust_y), UP),
        _girth("waist_girth", "horizontal torso girth at the narrowest level between chest and hip (natural waist)",
               "waist girth (natural waist)", body, edges, axis(waist_y), UP),
        _girth("hip_girth", "horizontal girth at the level of greatest buttock protrusion, arms excluded",
               "hip girth", body, edges, axis(hip_y), UP, select="all", exclude=arms),
        Measurement("leg_length", "vertical", "cm", "crotch point to sole, vertical", "inside leg length",
                    np.stack([np.full(nb, crotch), np.arange(nb)]).astype(np.int32),
                    np.stack([np.full(nb, 1.0 / nb), -np.ones(nb)])),
        _girth("shoulder_girth", "horizontal girth around both shoulders and upper arms at the level of greatest "
               "deltoid protrusion", "shoulder girth", body, edges, axis(deltoid_y), UP, select="all", exclude=hands),
        Measurement("weight", "mass", "kg", "enclosed volume of the body surface x 1010 kg/m^3", "body mass",
                    np.zeros((1, 1), dtype=np.int32), np.ones((1, 1)), triangles=body_tris),
        Measurement("arm_length", "path", "cm", "left acromion to radiale (lateral elbow) to stylion (thumb-side "
                    "wrist)", "arm length (acromion-radiale + radiale-stylion)",
                    *_stack_points([[acr_l], radiale, stylion])),
        Measurement("shoulder_width", "path", "cm", "distance between left and right acromion landmarks",
                    "shoulder width (biacromial)", *_stack_points([[acr_l], [acr_r]])),
        _girth("neck_girth", "girth perpendicular to the neck axis just below the laryngeal prominence (through "
               "the throat, the deepest point of the front-neck profile)", "neck girth", body, edges,
               throat + np.array([0.0, 0.0, -0.04]), head - neck_base),
        _girth("thigh_girth", "horizontal girth of the left thigh at the lowest point of the gluteal furrow",
               "thigh girth", body, edges, np.array([centre("joint-l-upper-leg")[0], furrow_y, spine[2]]), UP),
        _girth("upper_arm_girth", "girth of the left upper arm perpendicular to its axis, midway shoulder-elbow",
               "upper arm girth", body, edges, (shoulder + elbow) / 2, elbow - shoulder),
        _girth("waist_girth_navel", "horizontal torso girth at the level of the navel (omphalion)",
               "waist girth at omphalion", body, edges, axis(navel_y), UP),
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
