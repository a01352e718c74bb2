"""Byte-exact encoders for the shard members: PNG, NPZ, JSON and the WebDataset tar.

Each is deterministic (no timestamps, fixed compression settings, sorted keys) so that the same
sample always gives the same bytes, which is what makes shards comparable across executors.
PNG is written here (one filter for every row + zlib, ~20 lines) rather than through Pillow: Pillow
is not a dependency of the service, and this encoder is byte-stable across library versions.
"""

from __future__ import annotations

import struct
import zlib
from functools import lru_cache

import numpy as np
import orjson

PNG_LEVEL = 1  # zlib level: 40 % faster than level 3 on these images (mostly background), 2-10 % larger
#: zlib's run-length strategy: on part labels and depth it is 5-10 % faster than the default and
#: as small or smaller (labels are runs; depth is runs after the Up filter); on shaded RGB it
#: doubles the size, so RGB keeps the default.
RLE = zlib.Z_RLE
_DOS_DATE = (0 << 9) | (1 << 5) | 1  # 1980-01-01, the zip format's earliest date


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png(image: np.ndarray, up: bool = False, strategy: int = zlib.Z_DEFAULT_STRATEGY) -> bytes:
    """A PNG of a [H, W] uint8 / uint16 (grey) or [H, W, 3] uint8 (RGB) image, every row with
    filter None or, with `up`, Up (the byte difference from the row above: smooth depth becomes
    small numbers: a third smaller compressed, and no slower)."""
    image = np.asarray(image)
    if image.dtype == np.uint16:
        depth, colour, source = 16, 0, image.astype(">u2").view(np.uint8)
    elif image.dtype == np.uint8:
        depth, colour, source = 8, 2 if image.ndim == 3 else 0, image
    else:
        raise ValueError(f"PNG of {image.dtype} is not supported")
    h, w = image.shape[:2]
    source = source.reshape(h, w, -1)  # bytes of each pixel (a view, strided or not)
    raw = np.empty((h, w * source.shape[2] + 1), dtype=np.uint8)
    pixels = raw[:, 1:].reshape(source.shape)
    raw[:, 0] = 2 if up else 0
    if up:
        pixels[0] = source[0]
        np.subtract(source[1:], source[:-1], out=pixels[1:])
    elif source.flags.c_contiguous:
        pixels[...] = source
    else:  # channel by channel: numpy's copy of a strided view with a 3-wide inner loop is 6x slower
        for c in range(source.shape[2]):
            pixels[..., c] = source[..., c]
    header = struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0)
    packer = zlib.compressobj(PNG_LEVEL, zlib.DEFLATED, 15, 8, strategy)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", packer.compress(raw) + packer.flush())
            + _chunk(b"IEND", b""))


@lru_cache(maxsize=256)
def _npy_header(dtype: np.dtype, shape: tuple[int, ...]) -> bytes:
    """The .npy version 1.0 header of a C-contiguous array (a sequence's frames share each one)."""
    text = repr(shape) if len(shape) != 1 else f"({shape[0]},)"
    header = f"{{'descr': {np.lib.format.dtype_to_descr(dtype)!r}, 'fortran_order': False, 'shape': {text}, }}"
    header = header.encode("latin1").ljust(-(-(len(header) + 11) // 64) * 64 - 10) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header


def npz_parts(arrays: dict[str, np.ndarray]) -> list[bytes | memoryview]:
    """An uncompressed .npz (what `np.load` reads) as consecutive pieces, members in the given
    order, fixed dates; the arrays' buffers are pieces themselves, not copied (the writer takes
    pieces: a frame's vertices are 80 kB).

    The zip container is written here (local headers, central directory, end record: ~25 lines)
    because `zipfile` + `np.save` per member took more time a frame than the skinning."""
    parts, central, offset = [], [], 0
    for name, array in arrays.items():
        array = np.ascontiguousarray(array)
        header, data = _npy_header(array.dtype, array.shape), memoryview(array).cast("B")
        size = len(header) + len(data)
        crc = zlib.crc32(data, zlib.crc32(header))
        raw = f"{name}.npy".encode()
        local = struct.pack("<4s5H3L2H", b"PK\x03\x04", 20, 0, 0, 0, _DOS_DATE, crc, size, size, len(raw), 0) + raw
        central.append(struct.pack("<4s6H3L5H2L", b"PK\x01\x02", 20, 20, 0, 0, 0, _DOS_DATE, crc, size, size,
                                   len(raw), 0, 0, 0, 0, 0o644 << 16, offset) + raw)
        parts += [local + header, data]
        offset += len(local) + size
    directory = b"".join(central)
    end = struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, len(central), len(central), len(directory), offset, 0)
    return [*parts, directory + end]


def canonical_json(value: object) -> bytes:
    """Sorted keys, no spaces, UTF-8, one line (orjson: a tenth of `json.dumps`' time a sample)."""
    return orjson.dumps(value, option=orjson.OPT_SORT_KEYS) + b"\n"


_BLOCK, _RECORD = 512, 10240
_ZEROS = bytes(_BLOCK)


def _ustar_template() -> tuple[bytes, int]:
    """A POSIX ustar header with an empty name and size: mode 0644, uid/gid 0, mtime 0, a regular
    file; and the sum of its bytes (the checksum counts its own field as spaces)."""
    fields = [b"\0" * 100, b"0000644\0", b"0000000\0", b"0000000\0", b"\0" * 12,
              b"00000000000\0", b" " * 8, b"0", b"\0" * 100, b"ustar\x0000", b"\0" * 32, b"\0" * 32,
              b"0000000\0", b"0000000\0", b"\0" * 155]
    header = b"".join(fields).ljust(_BLOCK, b"\0")
    return header, sum(header)


_USTAR, _USTAR_SUM = _ustar_template()


def _ustar_header(name: str, size: int) -> bytes:
    raw = name.encode()
    if len(raw) > 100:
        raise ValueError(f"member name over 100 bytes: {name}")
    digits = b"%011o\0" % size
    header = bytearray(_USTAR)
    header[:len(raw)] = raw
    header[124:136] = digits
    header[148:156] = b"%06o\0 " % (_USTAR_SUM + sum(raw) + sum(digits))
    return bytes(header)


class TarWriter:
    """A WebDataset shard: members `<key>.<ext>` of each sample, consecutively, fixed metadata.

    Written directly (header, data, zero padding) rather than through `tarfile`, whose per-member
    machinery cost 0.3 ms a frame, more than the skinning; the output is plain ustar that
    `tarfile`, GNU tar and webdataset read."""

    def __init__(self, stream):
        self.stream, self.offset = stream, 0

    def add(self, name: str, data: bytes | list[bytes | memoryview]) -> None:
        """Member `name` holding `data`, or the concatenation of its pieces (written one by one)."""
        pieces = [data] if isinstance(data, (bytes, bytearray, memoryview)) else data
        size = sum(len(p) for p in pieces)
        pad = -size % _BLOCK
        self.stream.write(_ustar_header(name, size))
        for piece in pieces:
            self.stream.write(piece)
        self.stream.write(_ZEROS[:pad])
        self.offset += _BLOCK + size + pad

    def close(self) -> None:
        end = self.offset + 2 * _BLOCK
        self.stream.write(b"\0" * (2 * _BLOCK + (-end % _RECORD)))


__all__ = ["png", "npz_parts", "canonical_json", "TarWriter", "PNG_LEVEL"]
