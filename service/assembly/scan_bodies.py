"""Bodies of a model trained on scans of its own topology: GLBs and animation inputs.

Such a model folder holds the shared triangles (`faces.npy`) and our rigs as surface-vertex
combinations (`surface_rigs.npz`, `service.rig.surface_rig`); every body decoded from the model
places its joints from its own vertices and keeps the mean scan's bone-heat skin. The GLB is
written by the auto-rigged mesh writer (`service.assembly.autorigged`), and an animation is a
rigged-mesh job: the body and its placed rig as `rig.npz`, animated by the same worker code as
`POST /rigs/{id}/animations`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.assembly.autorigged import rig_npz, rigged_glb
from service.body.model import FACES_FILE, SURFACE_RIGS_FILE
from service.rig.surface_rig import SurfaceRig, load_surface_rigs

__all__ = ["ScanTopology", "load_scan_topology", "ScanShapeGlb"]


@dataclass(frozen=True)
class ScanTopology:
    """The shared triangles [F, 3] of a scan model and its rigs by name."""

    faces: np.ndarray
    rigs: dict[str, SurfaceRig]

    def rig(self, name: str) -> SurfaceRig:
        return self.rigs[name]

    def rig_npz(self, vertices: np.ndarray, rig: str) -> bytes:
        """One body [V, 3] with rig `rig` placed on it, as a rig job's result (`rig.npz`)."""
        return rig_npz(vertices, self.faces, self.rigs[rig].autorig(vertices))


def load_scan_topology(model_dir: str | Path) -> ScanTopology | None:
    """The topology of a scan model folder; None for a MakeHuman model (no `faces.npy`)."""
    model_dir = Path(model_dir)
    if not (model_dir / FACES_FILE).is_file():
        return None
    return ScanTopology(np.load(model_dir / FACES_FILE).astype(np.int64),
                        load_surface_rigs(model_dir / SURFACE_RIGS_FILE))


class ScanShapeGlb:
    """GLBs of one scan model's shape space (mean [V*3], basis [K, V*3]) with one of its rigs: the
    counterpart of `ShapeGlb` for topologies other than MakeHuman's."""

    def __init__(self, mean: np.ndarray, basis: np.ndarray, topology: ScanTopology, rig: str):
        self._mean = np.asarray(mean, dtype=np.float64).reshape(-1)
        self._basis = np.asarray(basis, dtype=np.float64).reshape(len(basis), -1)
        self.topology, self.rig = topology, topology.rig(rig)

    def vertices(self, weights: np.ndarray) -> np.ndarray:
        return (self._mean + np.asarray(weights, dtype=np.float64) @ self._basis).reshape(-1, 3)

    def glb(self, weights: np.ndarray, extras: dict | None = None) -> bytes:
        """The static rigged GLB of weights [K]."""
        vertices = self.vertices(weights)
        return rigged_glb(vertices, self.topology.faces, self.rig.autorig(vertices), extras=extras)
