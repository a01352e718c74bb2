"""Re-emit a skinned GLB with a new body shape without rebuilding its structure.

Every body of a rig shares indices, UVs, joints, weights, material and node names; only vertex
positions, normals, joint offsets (node translations), inverse bind matrices, the POSITION bounds
and the scene extras change. `write_glb` builds the whole document with pygltflib (about 5 ms per
body); patching a prepared template copies one buffer and rewrites those few fields (well under
1 ms), which is what makes the service's per-body budget reachable. The template itself comes from
`write_glb`, so both paths describe exactly the same structure.
"""

from __future__ import annotations

import json
import operator
import re
import struct
from dataclasses import dataclass

import numpy as np
import orjson

from service.gltf.writer import rest_offsets

_MAGIC, _VERSION = 0x46546C67, 2
_JSON, _BIN = 0x4E4F534A, 0x004E4942
_PLACEHOLDER = "@@%s@@"


def split_glb(data: bytes) -> tuple[dict, bytes]:
    """(JSON document, BIN chunk) of a GLB."""
    magic, version, _ = struct.unpack_from("<III", data, 0)
    if magic != _MAGIC or version != _VERSION:
        raise ValueError("not a glTF 2.0 binary")
    json_len, json_type = struct.unpack_from("<II", data, 12)
    doc = json.loads(data[20 : 20 + json_len])
    bin_start = 20 + json_len
    bin_len, bin_type = struct.unpack_from("<II", data, bin_start)
    if json_type != _JSON or bin_type != _BIN:
        raise ValueError("unexpected GLB chunk layout")
    return doc, data[bin_start + 8 : bin_start + 8 + bin_len]


def _numbers(values: list[float]) -> str:
    """A JSON array of floats: float repr is what json.dumps writes, at a tenth of its cost."""
    return "[" + ",".join(map(repr, values)) + "]"


def _rows(values: np.ndarray) -> list[str]:
    """The numbers of each row of a [J, 3] float array, comma-separated, without brackets (the
    template has them): orjson formats all rows at once (shortest round-trip floats, as
    `_numbers`; 5x faster for the 53 joints of a rig)."""
    return orjson.dumps(values.tolist()).decode()[2:-2].split("],[")


def _ancestry(parents: np.ndarray) -> np.ndarray:
    """[J, J] with A[j, i] = 1 where i is j or one of its ancestors: world = A @ local offsets."""
    a = np.eye(len(parents))
    for joint, parent in enumerate(parents):
        if parent >= 0:
            a[joint] += a[parent]  # parents precede children
    return a


def _write(target: np.ndarray, values: np.ndarray) -> None:
    """target[...] = values. Rows of a transposed array (the server's [3, V] columns seen as [V, 3])
    go one column at a time: contiguous reads, a sixth of the time numpy takes to transpose
    them in one assignment (measured: 17 against 113 us per 14,517 vertices)."""
    if values.ndim == 2 and not values.flags.c_contiguous and values.T.flags.c_contiguous:
        for column in range(values.shape[1]):
            target[:, column] = values[:, column]
    else:
        target[...] = values


@dataclass(frozen=True)
class _Slot:
    start: int
    length: int


class SkinnedGlbTemplate:
    """A static (un-animated) skinned GLB made by `write_glb`, ready to take new shapes.

    The JSON chunk is pre-serialised around placeholders for the few values that change (POSITION
    bounds, joint translations, scene extras), so a body fills in numbers instead of serialising
    the whole document again."""

    def __init__(self, reference: bytes, parents: np.ndarray):
        self.doc, self.blob = split_glb(reference)
        self.parents = np.asarray(parents)
        attributes = self.doc["meshes"][0]["primitives"][0]["attributes"]
        self.position_accessor = attributes["POSITION"]
        self.slots = {name: self._slot(attributes[name]) for name in ("POSITION", "NORMAL")}
        self.slots["IBM"] = self._slot(self.doc["skins"][0]["inverseBindMatrices"])
        self.joint_nodes = self.doc["skins"][0]["joints"]
        self._json_format = self._json_template()
        self._ancestry = _ancestry(self.parents)
        self._identity = np.tile(np.eye(4, dtype="<f4").reshape(16), (len(self.parents), 1))

    def _slot(self, accessor: int) -> _Slot:
        acc = self.doc["accessors"][accessor]
        view = self.doc["bufferViews"][acc["bufferView"]]
        return _Slot(view.get("byteOffset", 0) + acc.get("byteOffset", 0), view["byteLength"])

    def _json_template(self) -> tuple[str, operator.itemgetter]:
        """The document's JSON as a %-format with one %s per quoted placeholder, and the getter that
        orders [min, max, extras, t0, ..., tJ-1] as the placeholders come (one C-level format
        instead of joining a hundred parts: a third of the JSON's time, measured)."""
        doc = json.loads(json.dumps(self.doc))
        acc = doc["accessors"][self.position_accessor]
        acc["min"], acc["max"] = _PLACEHOLDER % "min", _PLACEHOLDER % "max"
        for joint, node in enumerate(self.joint_nodes):
            doc["nodes"][node]["translation"] = _PLACEHOLDER % f"t{joint}"
        doc["scenes"][0]["extras"] = _PLACEHOLDER % "extras"
        parts = re.split(r'"@@([a-z0-9]+)@@"', json.dumps(doc, separators=(",", ":"), sort_keys=True))
        index = {"min": 0, "max": 1, "extras": 2} | {f"t{j}": 3 + j for j in range(len(self.joint_nodes))}
        fields = ["[%s]" if key.startswith("t") else "%s" for key in parts[1::2]]  # a translation's brackets
        literals = [part.replace("%", "%%") for part in parts[::2]]
        fmt = "".join(literal + field for literal, field in zip(literals, fields + [""]))
        return fmt, operator.itemgetter(*(index[key] for key in parts[1::2]))

    def render(self, positions: np.ndarray, normals: np.ndarray, joint_positions: np.ndarray,
               extras: dict | None = None) -> bytearray:
        """GLB of this template with another body: positions and unit normals [V, 3] (any strides),
        joint heads [J, 3]. Written into one buffer: the headers and JSON, then the template's BIN
        chunk appended (no zero-filled buffer first: 30 % less time for this step, measured), the
        body's arrays cast straight into their slots (a bytearray, which is what the server sends)."""
        offsets = rest_offsets(joint_positions, self.parents)
        text = self._json(positions, offsets, extras)
        text += b" " * (-len(text) % 4)
        base = 28 + len(text)
        out = bytearray(base)
        out[20 : 20 + len(text)] = text
        out += self.blob  # the template's BIN chunk is 4-byte aligned already
        struct.pack_into("<IIIII", out, 0, _MAGIC, _VERSION, len(out), len(text), _JSON)
        struct.pack_into("<II", out, base - 8, len(self.blob), _BIN)
        for name, values in (("POSITION", positions), ("NORMAL", normals), ("IBM", self._inverse_binds(offsets))):
            slot = self.slots[name]
            if np.size(values) * 4 != slot.length:
                raise ValueError(f"{name}: {np.size(values) * 4} bytes do not fit the template's {slot.length}")
            view = np.frombuffer(out, dtype="<f4", count=slot.length // 4, offset=base + slot.start)
            _write(view.reshape(np.shape(values)), values)
        return out

    def _json(self, positions: np.ndarray, offsets: np.ndarray, extras: dict | None) -> bytes:
        """The JSON chunk: the pre-serialised document with this body's bounds, joints and extras."""
        columns = np.ascontiguousarray(np.asarray(positions, dtype=np.float32).T)  # per-axis min/max: 25x faster
        values = [_numbers(columns.min(axis=1).tolist()), _numbers(columns.max(axis=1).tolist()),
                  orjson.dumps(extras or {}, option=orjson.OPT_SORT_KEYS | orjson.OPT_SERIALIZE_NUMPY).decode()]
        values += _rows(offsets)
        fmt, order = self._json_format
        return (fmt % order(values)).encode()

    def _inverse_binds(self, offsets: np.ndarray) -> np.ndarray:
        """What `inverse_bind_matrices` computes, with the world positions as one product."""
        matrices = self._identity.copy()
        matrices[:, 12:15] = -(self._ancestry @ offsets)
        return matrices
