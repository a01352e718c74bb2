"""Byte-exact encoders for the shard members: PNG, NPZ, JSON and the WebDataset tar.

Each is deterministic (no timestamps, fixed compression settings, sorted keys) so that the same
sample always gives the same bytes, which is what makes shards comparable across executors.
PNG is written here (filter 0 rows + zlib, ~20 lines) rather than through Pillow: Pillow is not a
dependency of the service, and this encoder is byte-stable across library versions.
"""

from __future__ import annotations

import io
import json
import struct
import tarfile
import zipfile
import zlib

import numpy as np

PNG_LEVEL = 3  # zlib level: ~2x faster than the default 6 on these images, a few % larger
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png(image: np.ndarray) -> bytes:
    """A PNG of a [H, W] uint8 / uint16 (grey) or [H, W, 3] uint8 (RGB) image."""
    image = np.asarray(image)
    if image.dtype == np.uint16:
        depth, colour, rows = 16, 0, image.astype(">u2")
    elif image.dtype == np.uint8:
        depth, colour, rows = 8, 2 if image.ndim == 3 else 0, image
    else:
        raise ValueError(f"PNG of {image.dtype} is not supported")
    h, w = image.shape[:2]
    raw = np.zeros((h, rows[0].nbytes + 1), dtype=np.uint8)  # filter byte 0 (None) per row
    raw[:, 1:] = np.ascontiguousarray(rows).view(np.uint8).reshape(h, -1)
    header = struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(raw.tobytes(), PNG_LEVEL))
            + _chunk(b"IEND", b""))


def npz(arrays: dict[str, np.ndarray]) -> bytes:
    """An uncompressed .npz (what `np.load` reads) with fixed member dates, members in the given order."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_STORED) as zf:
        for name, array in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(array), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue())
    return buffer.getvalue()


def canonical_json(value: object) -> bytes:
    return (json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False) + "\n").encode()


class TarWriter:
    """A WebDataset shard: members `<key>.<ext>` of each sample, consecutively, fixed metadata."""

    def __init__(self, stream: io.BufferedIOBase):
        self.tar = tarfile.open(fileobj=stream, mode="w", format=tarfile.USTAR_FORMAT)

    def add(self, name: str, data: bytes) -> None:
        info = tarfile.TarInfo(name)
        info.size, info.mtime, info.mode = len(data), 0, 0o644
        info.uname = info.gname = ""
        self.tar.addfile(info, io.BytesIO(data))

    def close(self) -> None:
        self.tar.close()


__all__ = ["png", "npz", "canonical_json", "TarWriter", "PNG_LEVEL"]
