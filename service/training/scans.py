"""User scan sets: a folder of registered meshes (same vertex count and order) as training bodies.

Scans registered to MakeHuman's hm08 template (19,158 vertices) train the MakeHuman path. Scans of
any other shared topology also bring their triangles: every file must hold the same faces (the
topology is what carries the measurements, the rig's joints and its skin weights to every body),
and the winding is made outward (positive enclosed volume) on all files at once."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from service.body.assets import BODY_VERTEX_COUNT, TOTAL_VERTEX_COUNT

UNITS = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001}
SUFFIXES = (".obj", ".ply")


class ScanError(ValueError):
    """A scan set that cannot be used; the message names the file."""


def _read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [V, 3], triangles [F, 3]; quads and polygons come triangulated) of one file."""
    import trimesh  # I/O edge only

    try:
        mesh = trimesh.load(path, process=False, maintain_order=True, force="mesh")
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ScanError(f"{path.name}: unreadable mesh ({exc})") from exc
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ScanError(f"{path.name}: no vertices")
    if not np.isfinite(v).all():
        raise ScanError(f"{path.name}: NaN or infinite vertex coordinates")
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    return v, faces


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume (m^3) by the divergence theorem: negative when the winding points inward."""
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("fc,fc->", a, np.cross(b, c)) / 6.0)


def detect_units(vertices: np.ndarray) -> str:
    """The unit that makes the body's vertical extent a human stature (1.0 to 2.5 m)."""
    extent = np.ptp(vertices[:, 1])
    for unit, scale in UNITS.items():
        if 1.0 <= extent * scale <= 2.5:
            return unit
    raise ScanError(f"cannot detect units: vertical extent {extent:g} fits no human height in m, dm, cm or mm")


def procrustes(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """`source` rigidly moved (rotation + translation, no scaling) onto `target` (Kabsch)."""
    cs, ct = source.mean(axis=0), target.mean(axis=0)
    u, _, vt = np.linalg.svd((source - cs).T @ (target - ct))
    d = np.sign(np.linalg.det(u @ vt))
    rot = u @ np.diag([1.0, 1.0, d]) @ vt
    return (source - cs) @ rot + ct


def load_scans(folder: str | Path, units: str | None = None,
               align: bool = False) -> tuple[np.ndarray, list[str], np.ndarray | None]:
    """Bodies [N, V, 3] in metres with feet at y = 0, their file names, and the shared triangles
    [F, 3] of a topology other than MakeHuman's (None for hm08 scans: the template has its own)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ScanError(f"{folder}: not a folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in SUFFIXES)
    if not files:
        raise ScanError(f"{folder}: no .obj or .ply meshes")
    if len(files) < 3:
        raise ScanError(f"{folder}: {len(files)} scans; PCA needs at least 3")
    bodies, faces = [], None
    for path in files:
        v, f = _read_mesh(path)
        if bodies and len(v) != len(bodies[0]):
            raise ScanError(f"{path.name}: {len(v)} vertices, but {files[0].name} has {len(bodies[0])}; "
                            "registered scans share vertex count and order")
        if faces is None:
            faces = f
        elif len(bodies[0]) != TOTAL_VERTEX_COUNT and not np.array_equal(f, faces):
            raise ScanError(f"{path.name}: other faces than {files[0].name}; scans of one topology share "
                            "their triangles")
        bodies.append(v)
    hm08 = len(bodies[0]) == TOTAL_VERTEX_COUNT
    if not hm08 and (len(faces) == 0 or faces.max() >= len(bodies[0])):
        raise ScanError(f"{files[0].name}: {len(bodies[0])} vertices (not MakeHuman's {TOTAL_VERTEX_COUNT}) "
                        "and no valid triangles: a scan set of its own topology needs its faces")
    stack = np.stack(bodies)
    unit = units or detect_units(stack[0])
    if unit not in UNITS:
        raise ScanError(f"unknown unit {unit!r}; use one of {sorted(UNITS)}")
    stack *= UNITS[unit]
    if align:
        stack = np.stack([stack[0]] + [procrustes(b, stack[0]) for b in stack[1:]])
    surface = slice(0, BODY_VERTEX_COUNT if hm08 else None)
    stack[..., 1] -= stack[:, surface, 1].min(axis=1)[:, None]
    if not hm08 and signed_volume(stack[0], faces) < 0:
        faces = faces[:, ::-1].copy()
    return stack, [p.name for p in files], None if hm08 else faces
