"""Our rigs (`game_engine`, `mixamo`, `cmu_mb`) as auto-rigging targets.

Every head and tail of the MakeHuman rig is a transfer offset from the embedded simple skeleton
(`service.rig.autorig.transfer`), fitted offline on population bodies by `tools/fit_autorig.py`
and shipped as `transfers.json` (rerun the tool when the skeleton or the pipeline changes: a
test checks the file names the current skeleton and rigs). The rig's names, hierarchy and floor root are kept, so the GLB
writer and the retargeter see the same skeleton they see on a generated body. Bones that get heat:
the rig's deforming bones except the fingers (the subtree below the hand: a 7.6 mm grid does not
resolve fingers, so the hand bone takes the whole hand).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from service.rig.autorig.pipeline import RigSpec
from service.rig.autorig.skeleton import HUMAN
from service.rig.autorig.transfer import Transfer
from service.rig.rig import RIG_NAMES, load_rig

__all__ = ["AUTORIG_RIGS", "TRANSFERS", "rig_spec", "load_transfers"]

AUTORIG_RIGS = tuple(r for r in ("game_engine", "mixamo", "cmu_mb") if r in RIG_NAMES)
TRANSFERS = Path(__file__).with_name("transfers.json")


@lru_cache(maxsize=1)
def load_transfers() -> dict:
    """The fitted offsets; checked against the current skeleton."""
    data = json.loads(TRANSFERS.read_text())
    if tuple(data["skeleton"]) != HUMAN.names:
        raise RuntimeError(f"{TRANSFERS.name} was fitted for another skeleton: rerun tools/fit_autorig.py")
    return data


def _fingers(parents: np.ndarray, head_anchor: np.ndarray) -> np.ndarray:
    """[B] bool: bones below either hand (the first bone whose head is anchored at each wrist)."""
    mask = np.zeros(len(parents), dtype=bool)
    for wrist in ("wrist_l", "wrist_r"):
        hand = int(np.flatnonzero(head_anchor == HUMAN.index(wrist))[0])
        for b in range(len(parents)):  # parents come first, so one pass marks the whole subtree
            p = parents[b]
            mask[b] |= p == hand or (p >= 0 and mask[p])
    return mask


@lru_cache(maxsize=None)
def rig_spec(name: str) -> RigSpec:
    """The auto-rigging target for rig `name` (one of AUTORIG_RIGS)."""
    if name not in AUTORIG_RIGS:
        raise ValueError(f"unknown rig {name!r}; expected one of {AUTORIG_RIGS}")
    rig = load_rig(name)
    fitted = load_transfers()["rigs"][name]
    if tuple(fitted["bones"]) != rig.bones:
        raise RuntimeError(f"{TRANSFERS.name} holds other bones for {name!r}: rerun tools/fit_autorig.py")
    head, tail = (Transfer(np.asarray(fitted[e]["anchor"]), np.asarray(fitted[e]["offset"])) for e in ("head", "tail"))
    parents = np.asarray(rig.parents)
    skinned = rig.deforming & ~_fingers(parents, head.anchor) & ~rig.head_floor
    return RigSpec(name=name, bones=rig.bones, parents=parents, head=head, tail=tail,
                   head_floor=np.asarray(rig.head_floor), tail_floor=np.asarray(rig.tail_floor), skinned=skinned)
