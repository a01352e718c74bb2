"""Humanoid meshes in: OBJ, PLY or GLB bytes to triangles in metres, Y up, facing +Z, feet on y = 0.

Units, the up axis and the front axis are detected unless given:

* units from the height (the longest extent): 0.5-3 of the unit is a person in metres, likewise
  decimetres, centimetres, millimetres and inches;
* up is the longest axis (a standing person is taller than wide, in an A-pose or a T-pose up to a
  span equal to the height); its sign puts the end where the body splits in two (the feet) down;
* front is the other axis along which the feet do not separate; its sign points the toes forward
  (the lowest slab reaches further forward than the shins).

Vertices are merged by position for rigging (UV seams would otherwise cut the surface the skin
heat flows on); a mesh's texture coordinates are kept beside it (`Texture`: its vertices split at
the seams, each naming its merged vertex), so the rigged GLB keeps them, seam copies skinned alike,
and with a GLB's base colour image (its bytes as they are) the rigged GLB is textured like the input.
Limits: `MAX_FILE_BYTES`, `MAX_TRIANGLES`.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field, replace

import numpy as np
import trimesh
from scipy import ndimage

from service.errors import InputRejected
from service.gltf import BaseColorTexture, base_color_texture

__all__ = ["LoadedMesh", "Texture", "load_mesh", "MESH_FORMATS", "UNITS", "AXES", "MAX_FILE_BYTES", "MAX_TRIANGLES"]

MESH_FORMATS = ("obj", "ply", "glb")
UNITS = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001, "in": 0.0254}
AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
MAX_FILE_BYTES = 64 * 2**20
MAX_TRIANGLES = 500_000
_HEIGHT_M = (0.5, 3.0)


@dataclass(frozen=True)
class Texture:
    """A mesh's texture coordinates over its vertices split at UV seams."""

    uvs: np.ndarray  # [S, 2] glTF convention (origin at the image's top left)
    faces: np.ndarray  # [F, 3] int: triangles of split vertices, row for row the merged mesh's
    vertex: np.ndarray  # [S] int: the merged vertex of each split one
    image: BaseColorTexture | None = None  # a GLB's base colour image, passed through as it is


@dataclass(frozen=True)
class LoadedMesh:
    vertices: np.ndarray  # [V, 3] metres, Y up, facing +Z, feet on y = 0, centred in x and z
    faces: np.ndarray  # [F, 3] int
    units: str
    up: str
    front: str
    notes: tuple[str, ...] = field(default_factory=tuple)
    texture: Texture | None = None  # None: no texture coordinates (none in the file, not on every vertex or
    # finite, or parts of several materials)


def _axis(name: str) -> np.ndarray:
    if name not in AXES:
        raise InputRejected(f"axis must be one of {AXES}, got {name!r}")
    v = np.zeros(3)
    v["xyz".index(name[1])] = 1.0 if name[0] == "+" else -1.0
    return v


def _name(v: np.ndarray) -> str:
    i = int(np.argmax(np.abs(v)))
    return ("+" if v[i] > 0 else "-") + "xyz"[i]


def _parse(data: bytes, fmt: str) -> tuple[trimesh.Trimesh, int]:
    """The file's triangles as one mesh, and how many materials its textured parts use (joining
    parts of several materials packs their texture coordinates into one atlas of trimesh's)."""
    try:
        scene = trimesh.load_scene(io.BytesIO(data), file_type=fmt, process=False)
        loaded = scene.to_mesh()
    except Exception as exc:  # trimesh raises many types for malformed files
        raise InputRejected(f"cannot read the {fmt.upper()} file: {exc}") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InputRejected(f"the {fmt.upper()} file holds no triangle mesh")
    textured = {id(g.visual.material) for g in scene.geometry.values() if getattr(g.visual, "uv", None) is not None}
    return loaded, len(textured)


def _weld(v: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(merged vertices [V, 3], merged faces [F, 3], the merged vertex of each input one): the
    referenced vertices merged by position rounded as trimesh's `merge_vertices` does, in order of
    first appearance (written out because that function keeps no map from old to new vertices)."""
    referenced = np.zeros(len(v), dtype=bool)
    referenced[faces] = True
    digits = trimesh.util.decimal_to_digits(trimesh.tol.merge)
    keys = np.round(v * 10.0**digits).astype(np.int64)
    first, inverse = trimesh.grouping.unique_rows(keys[referenced], keep_order=True)
    vertex = np.zeros(len(v), dtype=np.int64)
    vertex[referenced] = inverse
    return v[np.flatnonzero(referenced)[first]], vertex[faces], vertex


def _texture(mesh: trimesh.Trimesh, faces: np.ndarray, vertex: np.ndarray, keep: np.ndarray) -> Texture | None:
    """The kept triangles' texture coordinates (trimesh's are OpenGL's, origin bottom left), or
    None when the file has none."""
    uv = getattr(mesh.visual, "uv", None)
    if uv is None or len(uv) != len(mesh.vertices) or not np.all(np.isfinite(uv)):
        return None
    split = faces[keep]
    used, split = np.unique(split, return_inverse=True)
    uvs = np.asarray(uv, dtype=np.float64)[used]
    return Texture(uvs=np.stack([uvs[:, 0], 1.0 - uvs[:, 1]], axis=1), faces=split.reshape(-1, 3),
                   vertex=vertex[used])


def _glb_image(data: bytes) -> BaseColorTexture | None:
    """The base colour image of a GLB trimesh has read (None where pygltflib cannot read it)."""
    try:
        return base_color_texture(data)
    except Exception:  # noqa: BLE001 - pygltflib raises many types; the mesh is still rigged, untextured
        return None


def _clusters(points: np.ndarray, cell: float) -> int:
    """Connected blobs of 2D points [N, 2] on an occupancy grid of `cell`."""
    if len(points) == 0:
        return 0
    idx = np.floor((points - points.min(axis=0)) / cell).astype(int)
    grid = np.zeros(idx.max(axis=0) + 1, dtype=bool)
    grid[idx[:, 0], idx[:, 1]] = True
    return int(ndimage.label(grid)[1])


def _end_slab(v: np.ndarray, up: np.ndarray, low: bool, fraction: float) -> np.ndarray:
    h = v @ up
    lo, hi = h.min(), h.max()
    return v[h <= lo + fraction * (hi - lo)] if low else v[h >= hi - fraction * (hi - lo)]


def _detect_up(v: np.ndarray) -> np.ndarray:
    extent = v.max(axis=0) - v.min(axis=0)
    axis = np.eye(3)[int(np.argmax(extent))]
    others = [i for i in range(3) if axis[i] == 0]
    cell = 0.03 * extent.max()
    low = _clusters(_end_slab(v, axis, True, 0.05)[:, others], cell)
    high = _clusters(_end_slab(v, axis, False, 0.05)[:, others], cell)
    return -axis if high > low else axis


def _detect_front(v: np.ndarray, up: np.ndarray) -> np.ndarray:
    others = [np.eye(3)[i] for i in range(3) if up[i] == 0]
    feet = _end_slab(v, up, True, 0.04)
    shins = _end_slab(v, up, True, 0.2)
    shins = shins[(shins @ up) > (v @ up).min() + 0.1 * np.ptp(v @ up)]
    spread = [np.ptp(feet @ a) / max(np.std(feet @ a), 1e-12) for a in others]
    # The feet separate along the lateral axis: their coordinate there is bimodal, with the smaller
    # range over standard deviation (two blobs: about 2; one foot's length, uniform: about 3.5).
    front = others[int(np.argmax(spread))]
    if len(shins) == 0:  # nothing between 10 % and 20 % of the height (a box, a sheet): no toes to tell by
        return front
    reach = np.percentile(feet @ front, 95) - np.percentile(shins @ front, 95)
    return front if reach >= 0 else -front


def load_mesh(data: bytes, fmt: str, units: str | None = None, up: str | None = None,
              front: str | None = None) -> LoadedMesh:
    """Parse and normalise a humanoid mesh (see the module docstring); errors are `InputRejected`."""
    fmt = fmt.lower().lstrip(".")
    if fmt not in MESH_FORMATS:
        raise InputRejected(f"mesh format must be one of {MESH_FORMATS}, got {fmt!r}")
    if len(data) > MAX_FILE_BYTES:
        raise InputRejected(f"mesh file is {len(data) / 2**20:.1f} MiB, over the limit of {MAX_FILE_BYTES // 2**20} MiB")
    if units is not None and units not in UNITS:
        raise InputRejected(f"units must be one of {tuple(UNITS)}, got {units!r}")
    mesh, materials = _parse(data, fmt)
    if len(mesh.faces) > MAX_TRIANGLES:
        raise InputRejected(f"mesh has {len(mesh.faces):,} triangles, over the limit of {MAX_TRIANGLES:,}")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise InputRejected("mesh vertices contain NaN or infinite coordinates")
    split_faces = np.asarray(mesh.faces, dtype=np.int64)
    v, faces, vertex = _weld(v, split_faces)
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    faces = faces[keep]
    texture = _texture(mesh, split_faces, vertex, keep) if materials <= 1 else None
    if texture is not None and fmt == "glb":
        texture = replace(texture, image=_glb_image(data))
    height = float(np.ptp(v, axis=0).max())
    detected = units is None
    if units is None:
        units = next((u for u, s in UNITS.items() if _HEIGHT_M[0] <= height * s <= _HEIGHT_M[1]), None)
        if units is None:
            raise InputRejected(f"cannot tell the units of a mesh {height:.4g} units tall (a person is "
                                f"{_HEIGHT_M[0]}-{_HEIGHT_M[1]} m): give units, one of {tuple(UNITS)}")
    v = v * UNITS[units]
    up_v = _axis(up) if up is not None else _detect_up(v)
    front_v = _axis(front) if front is not None else _detect_front(v, up_v)
    if abs(up_v @ front_v) > 1e-9:
        raise InputRejected(f"up {_name(up_v)} and front {_name(front_v)} must be different axes")
    basis = np.stack([np.cross(up_v, front_v), up_v, front_v])  # rows: new x, y, z in old coordinates
    v = v @ basis.T
    v -= [v[:, 0].mean(), v[:, 1].min(), v[:, 2].mean()]
    notes = (f"units {units}{' (detected)' if detected else ''}, up {_name(up_v)}{' (detected)' if up is None else ''}, "
             f"front {_name(front_v)}{' (detected)' if front is None else ''}",)
    if materials > 1:
        notes += (f"texture coordinates left out: the mesh's textured parts use {materials} materials, and the "
                  "rigged mesh has one",)
    return LoadedMesh(vertices=v, faces=faces, units=units, up=_name(up_v), front=_name(front_v), notes=notes,
                      texture=texture)
