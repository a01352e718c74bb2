"""MakeHuman's measurement definitions carried onto a scan set of another topology.

The definitions (`service.body.definitions`) find their landmarks and levels on MakeHuman's base
mesh; most of those searches need hm08's exact midline and landmark vertices. They are therefore
made once on the base mesh, as always, and transferred to the mean scan:

1. the base mesh is posed onto the mean scan's skeleton: linear blend skinning with MakeHuman's
   `game_engine` weights, each bone rotated from its direction on the base mesh to its direction
   in the scan's auto-rig and moved to its head there (limb lengths, arm angles and proportions
   now match; what is left is the difference in shape), then snapped onto the scan's surface:
   `SNAPS` times, each body vertex moves halfway to its closest scan point and halfway by the pull
   of the scan vertices it is nearest to (a point-to-point term both ways, so protrusions are
   reached too), the moves smoothed over MakeHuman's mesh (`SMOOTHING` Jacobi steps of the
   umbrella operator), so it wraps the scan without folding;
2. landmarks (the crotch, acromion, radiale, stylion) go to their closest surface point of the
   mean scan: three vertices with barycentric weights;
3. each ring (girth) is cut again on the scan, so the tape is an exact plane section of its
   surface: the plane through the transferred ring points' centre (horizontal rings stay
   horizontal; a tilted one turns its normal with the ring's best rotation from the base mesh to
   the posed mesh: a least-squares plane of the points tilts with every bump), keeping the section's
   contours that lie on the transferred ring (median distance within `RING_MATCH_M` of the best
   contour's), so the torso
   alone at the chest and the torso with both arms at the shoulders as on MakeHuman;
4. stature and the sole become extremes over all of the scan's vertices, the mass the volume
   enclosed by its triangles.

Every measurement is again a fixed combination of the shared topology's vertices, so the forests,
the refinement and the reports work unchanged on every body of the scan model.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from service.body.assets import BODY_VERTEX_COUNT
from service.body.definitions import face_edges, plane_axes, section
from service.body.measure import Measurement, MeasurementSet
from service.body.template import Template
from service.geometry import quat
from service.rig.rig import Rig
from service.rig.surface_rig import closest_points

__all__ = ["pose_onto_skeleton", "snap_onto", "transfer_measurements", "RING_MATCH_M"]

RING_MATCH_M = 0.02
SNAPS = 10
SMOOTHING = 10
UP = np.array([0.0, 1.0, 0.0])


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Matrices [B, 3, 3] of the smallest rotations taking directions a [B, 3] to b [B, 3]."""
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    axis = np.cross(a, b)
    sin, cos = np.linalg.norm(axis, axis=1), np.einsum("bc,bc->b", a, b)
    half = 0.5 * np.arctan2(sin, cos)
    unit = axis / np.maximum(sin, 1e-12)[:, None]
    q = np.concatenate([np.sin(half)[:, None] * unit, np.cos(half)[:, None]], axis=1)  # (x, y, z, w)
    return quat.to_matrix(q)


def pose_onto_skeleton(reference: np.ndarray, rig: Rig, heads: np.ndarray, tails: np.ndarray) -> np.ndarray:
    """The MakeHuman mesh `reference` [19158, 3] skinned onto another skeleton of `rig`'s bones
    (`heads`, `tails` [B, 3]): v' = sum_k w_k (R_k (v - h_k) + h'_k)."""
    h0, t0 = rig.heads(reference), rig.tails(reference)
    rot = _rotation_between(t0 - h0, tails - heads)  # [B, 3, 3]
    out = np.zeros_like(reference)
    for k in range(rig.skin_joints.shape[1]):
        j, w = rig.skin_joints[:, k], rig.skin_weights[:, k]
        moved = np.einsum("vab,vb->va", rot[j], reference - h0[j]) + heads[j]
        out += w[:, None] * moved
    return out


def _umbrella(quads: np.ndarray) -> sp.csr_matrix:
    """The mean-of-neighbours operator [V, V] of the body quads."""
    rows = np.concatenate([quads[:, k] for k in range(4)])
    cols = np.concatenate([quads[:, (k + 1) % 4] for k in range(4)])
    adjacency = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(BODY_VERTEX_COUNT,) * 2).tocsr()
    adjacency = ((adjacency + adjacency.T) > 0).astype(np.float64)
    return sp.diags(1.0 / np.asarray(adjacency.sum(axis=1)).ravel()) @ adjacency


def snap_onto(posed: np.ndarray, template: Template, target: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The MakeHuman body of `posed` [19158, 3] wrapped onto the surface `target`, `faces` by
    smoothed closest-point moves both ways (helpers and joint cubes stay where they are)."""
    out = posed.copy()
    smooth = _umbrella(template.quads)
    body = slice(0, BODY_VERTEX_COUNT)
    for _ in range(SNAPS):
        tri, bary = closest_points(target, faces, out[body])
        forward = np.einsum("pkc,pk->pc", target[tri], bary) - out[body]
        _, nearest = cKDTree(out[body]).query(target)  # each scan vertex pulls its nearest body vertex
        pull = np.zeros_like(forward)
        np.add.at(pull, nearest, target - out[nearest])
        count = np.bincount(nearest, minlength=BODY_VERTEX_COUNT)[:, None]
        move = np.where(count > 0, 0.5 * forward + 0.5 * pull / np.maximum(count, 1), forward)
        for _ in range(SMOOTHING):
            move = 0.5 * move + 0.5 * (smooth @ move)
        out[body] += move
    return out


def _vertical(m: Measurement, posed: np.ndarray, target: np.ndarray, faces: np.ndarray) -> Measurement:
    """Rows that are extremes take all of the scan's vertices; landmark rows its closest point."""
    count = len(target)
    idx, w = np.zeros((2, count), np.int32), np.zeros((2, count))
    for row in range(2):
        if m.w[row, 0] < 0:
            idx[row], w[row] = np.arange(count), -1.0
        else:
            tri, bary = closest_points(target, faces, (posed[m.idx[row]] * m.w[row, :, None]).sum(axis=0)[None])
            idx[row] = tri[0, 0]  # padding with weight 0
            idx[row, :3], w[row, :3] = tri[0], bary[0]
    return Measurement(m.name, m.kind, m.unit, m.description, m.iso_term, idx, w)


def _ring(m: Measurement, posed: np.ndarray, target: np.ndarray, faces: np.ndarray, edges) -> Measurement:
    """A girth on the scan (see the module docstring): a horizontal ring is cut again, a tilted one
    (perpendicular to a limb or the neck) is glued to the surface point by point."""
    tri, bary = closest_points(target, faces, m.points(posed))
    if abs(np.cross(m.axes[0], m.axes[1]) @ UP) < 0.999:
        return Measurement(m.name, m.kind, m.unit, m.description, m.iso_term, tri.astype(np.int32), bary, axes=m.axes)
    on = np.einsum("pkc,pk->pc", target[tri], bary)
    pairs, t, pts, labels = section(target, edges, on.mean(axis=0), UP)
    gaps = np.array([np.median(np.linalg.norm(pts[labels == k][:, None] - on[None], axis=2).min(axis=1))
                     for k in range(labels.max() + 1 if len(labels) else 0)])
    keep = np.isin(labels, np.flatnonzero(gaps < gaps.min() + RING_MATCH_M)) if len(gaps) else labels < 0
    if keep.sum() < 3:
        raise ValueError(f"{m.name}: the transferred ring matches no section of the mean scan")
    return Measurement(m.name, m.kind, m.unit, m.description, m.iso_term, pairs[keep].astype(np.int32),
                       np.stack([1 - t[keep], t[keep]], axis=1), axes=plane_axes(UP))


def transfer_measurements(ms: MeasurementSet, template: Template, reference: np.ndarray, rig: Rig,
                          target: np.ndarray, faces: np.ndarray, heads: np.ndarray, tails: np.ndarray) -> MeasurementSet:
    """`ms` (defined on MakeHuman's `reference` [19158, 3], `rig` its game_engine rig) on the mean
    scan `target` [V, 3] with triangles `faces` [F, 3] and its auto-rig's game_engine `heads`,
    `tails` [B, 3]."""
    posed = snap_onto(pose_onto_skeleton(reference, rig, heads, tails), template, target, faces)
    edges = face_edges(faces)
    out = []
    for m in ms.measurements:
        if m.kind == "mass":
            out.append(Measurement(m.name, m.kind, m.unit, m.description, m.iso_term, m.idx, m.w,
                                   triangles=np.asarray(faces, np.int32)))
        elif m.kind == "vertical":
            out.append(_vertical(m, posed, target, faces))
        elif m.kind == "path":
            tri, bary = closest_points(target, faces, m.points(posed))
            out.append(Measurement(m.name, m.kind, m.unit, m.description, m.iso_term, tri.astype(np.int32), bary))
        else:
            out.append(_ring(m, posed, target, faces, edges))
    return MeasurementSet(tuple(out), vertex_count=len(target))
