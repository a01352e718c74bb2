"""A scan set of its own topology: the mean scan auto-rigged once, the measurements carried over.

`rig_topology` embeds the skeleton in the mean scan once (`service.rig.autorig`), places each of our
rigs on it and skins it by bone heat, and stores every joint as a fixed combination of surface
vertices (`service.rig.surface_rig`), so every body of the model carries its skeleton and the
shared topology carries the weights. `measure_topology` transfers MakeHuman's measurement
definitions onto the mean scan (`service.assembly.measure_transfer`). The model folder then holds
`faces.npy`, `surface_rigs.npz` and these measurements; the manifest's `topology` says so.

`scan_topology` is what `bodies train` hands the trainer (`service.training.train.train`'s
`topology`): the trainer cannot import the rigs (training and rig are sibling layers).
"""

from __future__ import annotations

import time

import numpy as np

from service.body.assets import load_assets
from service.body.definitions import define_measurements
from service.body.measure import MeasurementSet
from service.body.model import SURFACE_RIGS_FILE
from service.body.template import load_template
from service.rig.autorig import embed_human
from service.rig.autorig.heat import bone_heat
from service.rig.autorig.pipeline import AutoRig, place_rig
from service.rig.autorig.specs import AUTORIG_RIGS, rig_spec
from service.rig.rig import load_rig
from service.rig.surface_rig import SurfaceRig, save_surface_rigs
from service.assembly.measure_transfer import transfer_measurements

__all__ = ["rig_topology", "measure_topology", "scan_topology", "limb_warnings", "MEASURE_RIG"]

MEASURE_RIG = "game_engine"  # the rig whose MakeHuman weights pose the base mesh onto the scan
LIMB_BONES = tuple(f"{b}_{s}" for b in ("thigh", "calf") for s in "lr")
# Leg bone lengths over the stature, against MakeHuman's rig on its base mesh: outside this range
# the embedding missed (a crotch found 15 cm low shortens the thighs to 0.3-0.78 of the artist's;
# well-rigged remeshed bodies stay within it). Arms are not checked: the auto-rig's upper arms are
# 1.25-1.32 of the artist's on well-rigged bodies too (where the two rigs put the shoulder differs).
LIMB_RATIO = (0.8, 1.25)


def rig_topology(mean: np.ndarray, faces: np.ndarray) -> tuple[dict[str, SurfaceRig], dict]:
    """Our rigs on the mean scan `mean` [V, 3], `faces` [F, 3]: {rig: SurfaceRig}, and what it took
    (stage seconds, embedding penalty)."""
    embedded = embed_human(mean, faces)
    rigs, timings = {}, dict(embedded.timings)
    for name in AUTORIG_RIGS:
        clock = time.perf_counter()
        spec = rig_spec(name)
        heads, tails = place_rig(spec, embedded.joints, embedded.frame)
        skinned = np.flatnonzero(spec.skinned)
        joints, weights = bone_heat(mean, faces, heads[skinned], tails[skinned], embedded.volume)
        rigged = AutoRig(name=name, bones=spec.bones, parents=spec.parents, heads=heads, tails=tails,
                         skin_joints=skinned[joints].astype(np.int32), skin_weights=weights,
                         simple=embedded.joints, penalty=embedded.embedding.penalty, timings={})
        rigs[name] = SurfaceRig.from_autorig(mean, faces, rigged, spec.head_floor, spec.tail_floor)
        timings[f"rig_{name}"] = time.perf_counter() - clock
    return rigs, {"timings_s": {k: round(v, 3) for k, v in timings.items()},
                  "penalty": round(float(embedded.embedding.penalty), 4)}


def limb_warnings(bones: tuple[str, ...], heads: np.ndarray, tails: np.ndarray, stature: float) -> list[str]:
    """Limb bones (`LIMB_BONES`) whose length over the stature is outside `LIMB_RATIO` of MakeHuman's
    `game_engine` rig on its base mesh: a sign that the auto-rigger misplaced the mean scan's joints."""
    artist, base = load_rig(MEASURE_RIG), load_assets().standing_base_vertices()
    reference = np.linalg.norm(artist.tails(base) - artist.heads(base), axis=1) / np.ptp(base[:, 1])
    out = []
    for bone in LIMB_BONES:
        j = bones.index(bone)
        ratio = np.linalg.norm(tails[j] - heads[j]) / stature / reference[artist.index(bone)]
        if not LIMB_RATIO[0] <= ratio <= LIMB_RATIO[1]:
            out.append(f"{bone} is {ratio:.2f} of MakeHuman's length for the stature: the auto-rig of the mean scan "
                       "is probably wrong (check a body's GLB)")
    return out


def measure_topology(mean: np.ndarray, faces: np.ndarray, rigs: dict[str, SurfaceRig]) -> MeasurementSet:
    """MakeHuman's measurements (defined on its base mesh) on the mean scan."""
    template, assets = load_template(), load_assets()
    reference = assets.standing_base_vertices()
    ms = define_measurements(template, reference)
    rig = rigs[MEASURE_RIG]
    return transfer_measurements(ms, template, reference, load_rig(MEASURE_RIG), mean, faces, rig.heads(mean),
                                 rig.tails(mean))


def scan_topology(mean: np.ndarray, faces: np.ndarray) -> tuple[dict[str, dict[str, np.ndarray]], MeasurementSet, dict]:
    """The trainer's topology step: (model files {name: arrays}, measurements, info) of a mean scan;
    `info["warnings"]` names limb bones of implausible length (`limb_warnings`)."""
    rigs, info = rig_topology(mean, faces)
    files = {SURFACE_RIGS_FILE: save_surface_rigs(rigs)}
    rig = rigs[MEASURE_RIG]
    warnings = limb_warnings(rig.bones, rig.heads(mean), rig.tails(mean), float(np.ptp(mean[:, 1])))
    return files, measure_topology(mean, faces, rigs), {**info, "rigs": sorted(rigs), "warnings": warnings}
