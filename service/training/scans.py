"""User scan sets: a folder of registered meshes (same vertex count and order) as training bodies."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from service.body.assets import BODY_VERTEX_COUNT, TOTAL_VERTEX_COUNT

UNITS = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001}
SUFFIXES = (".obj", ".ply")


class ScanError(ValueError):
    """A scan set that cannot be used; the message names the file."""


def _read_vertices(path: Path) -> np.ndarray:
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
    return v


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


def load_scans(folder: str | Path, units: str | None = None, align: bool = False) -> tuple[np.ndarray, list[str]]:
    """Bodies [N, V, 3] in metres with feet at y = 0, and their file names."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ScanError(f"{folder}: not a folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in SUFFIXES)
    if not files:
        raise ScanError(f"{folder}: no .obj or .ply meshes")
    if len(files) < 3:
        raise ScanError(f"{folder}: {len(files)} scans; PCA needs at least 3")
    bodies = []
    for path in files:
        v = _read_vertices(path)
        if bodies and len(v) != len(bodies[0]):
            raise ScanError(f"{path.name}: {len(v)} vertices, but {files[0].name} has {len(bodies[0])}; "
                            "registered scans share vertex count and order")
        bodies.append(v)
    if len(bodies[0]) != TOTAL_VERTEX_COUNT:
        raise ScanError(f"{files[0].name}: {len(bodies[0])} vertices; scans must be registered to the "
                        f"MakeHuman hm08 template ({TOTAL_VERTEX_COUNT} vertices, helpers and joint cubes included)")
    stack = np.stack(bodies)
    unit = units or detect_units(stack[0])
    if unit not in UNITS:
        raise ScanError(f"unknown unit {unit!r}; use one of {sorted(UNITS)}")
    stack *= UNITS[unit]
    if align:
        stack = np.stack([stack[0]] + [procrustes(b, stack[0]) for b in stack[1:]])
    stack[..., 1] -= stack[:, :BODY_VERTEX_COUNT, 1].min(axis=1)[:, None]
    return stack, [p.name for p in files]
