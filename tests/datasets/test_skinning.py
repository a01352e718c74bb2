"""The one-product skinnings (datasets: float32; baked animations: float64) against the definition."""

from __future__ import annotations

import numpy as np

from service.assembly.animate import skin_vertices
from service.body.assets import BODY_VERTEX_COUNT
from service.datasets.encode import npz_parts, png
from service.datasets.skinning import skin
from service.motion.skinning import rest_matrix
from service.rig.rig import load_rig


def _reference_lbs(rest, joints, weights, heads, quats, positions):
    """v' = sum_k w_k (p_jk + R_jk (v - h_jk)), influence by influence: the definition, in float64."""
    from service.geometry import quat

    r = quat.to_matrix(quats)  # [F, J, 3, 3]
    out = np.zeros((len(quats), len(rest), 3))
    for k in range(joints.shape[1]):
        j = joints[:, k]
        local = rest - heads[j]  # [V, 3]
        out += weights[None, :, k, None] * (np.einsum("fvab,vb->fva", r[:, j], local) + positions[:, j])
    return out


def test_both_skinnings_match_the_definition():
    """The datasets' float32 product and the animations' float64 one (`skin_vertices`) against
    linear blend skinning written out influence by influence."""
    rig = load_rig("game_engine")
    rng = np.random.default_rng(3)
    joints = np.asarray(rig.skin_joints[:BODY_VERTEX_COUNT])
    weights = np.asarray(rig.skin_weights[:BODY_VERTEX_COUNT])
    rest = rng.uniform(-1, 1, (BODY_VERTEX_COUNT, 3))
    heads = rng.uniform(-1, 1, (rig.joint_count, 3))
    frames = 37  # not a multiple of either chunk
    quats = rng.standard_normal((frames, rig.joint_count, 4))
    quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
    positions = rng.uniform(-1, 1, (frames, rig.joint_count, 3))
    expected = _reference_lbs(rest, joints, weights, heads, quats, positions)
    service = skin_vertices(rest, joints, weights, heads, quats, positions)
    assert service.dtype == np.float32 and service.shape == (frames, BODY_VERTEX_COUNT, 3)
    np.testing.assert_allclose(service, expected, atol=1e-6)  # float32 rounding of values up to ~4
    got = skin(rest_matrix(rest, joints, weights, rig.joint_count), heads, quats, positions)
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, atol=2e-5)
    half = skin(rest_matrix(rest, joints, weights, rig.joint_count), heads, quats, positions, "float16")
    assert half.dtype == np.float16 and np.abs(half - expected).max() < 2e-3


def test_rest_matrix_skips_zero_influences_without_changing_a_bit():
    """The stored matrix leaves out zero-weight influences and merges a joint repeated in a row; the
    skinned vertices are bit for bit those of the matrix built from every (vertex, influence) entry."""
    import scipy.sparse as sp

    rig = load_rig("game_engine")
    rng = np.random.default_rng(5)
    joints = np.array(rig.skin_joints[:BODY_VERTEX_COUNT])
    weights = np.array(rig.skin_weights[:BODY_VERTEX_COUNT])
    joints[:50, 1] = joints[:50, 0]  # a joint twice with nonzero weights: one stored element
    weights[:50, 1] = np.where(weights[:50, 1] > 0, weights[:50, 1], 0.25)
    weights /= weights.sum(axis=1, keepdims=True)
    rest = rng.uniform(-1, 1, (BODY_VERTEX_COUNT, 3))
    homogeneous = np.concatenate([rest, np.ones((BODY_VERTEX_COUNT, 1))], axis=1)
    values = (weights[:, :, None] * homogeneous[:, None, :]).astype(np.float32).ravel()
    columns = (joints[:, :, None] * 4 + np.arange(4)).ravel()
    rows = np.repeat(np.arange(BODY_VERTEX_COUNT), 16)
    every = sp.csr_matrix((values, (rows, columns)), shape=(BODY_VERTEX_COUNT, rig.joint_count * 4))
    every.sum_duplicates()
    stored = rest_matrix(rest, joints, weights, rig.joint_count)
    assert stored.nnz == 4 * np.count_nonzero(weights) - 4 * 50 < every.nnz
    heads = rng.uniform(-1, 1, (rig.joint_count, 3))
    quats = rng.standard_normal((20, rig.joint_count, 4))
    quats /= np.linalg.norm(quats, axis=-1, keepdims=True)
    positions = rng.uniform(-1, 1, (20, rig.joint_count, 3))
    for dtype in ("float32", "float16"):
        assert (skin(stored, heads, quats, positions, dtype).tobytes()
                == skin(every, heads, quats, positions, dtype).tobytes())


def test_npz_and_png_encoders_round_trip():
    import io

    from PIL import Image

    arrays = {"a": np.arange(12, dtype=np.float32).reshape(4, 3), "b": np.array([True, False]),
              "c": np.ones((2, 2, 2), np.float16), "d": np.arange(7, dtype=np.uint8)}
    data = b"".join(npz_parts(arrays))
    with np.load(io.BytesIO(data)) as z:
        for name, value in arrays.items():
            assert z[name].dtype == value.dtype and np.array_equal(z[name], value)
    assert b"".join(npz_parts(arrays)) == data
    rng = np.random.default_rng(0)
    for image in (rng.integers(0, 65535, (5, 7), dtype=np.uint16), rng.integers(0, 255, (5, 7), dtype=np.uint8),
                  rng.integers(0, 255, (5, 7, 3), dtype=np.uint8)):
        assert np.array_equal(np.array(Image.open(io.BytesIO(png(image)))), image)


def test_the_shard_file_writes_every_piece_in_order_through_short_writes(tmp_path, monkeypatch):
    """The shard sink batches pieces into writev calls; a call the kernel cuts short resumes mid-piece."""
    import hashlib
    import os
    import tarfile

    from service.datasets.encode import TarWriter
    from service.datasets.worker import _HashingFile

    rng = np.random.default_rng(3)
    pieces = [rng.integers(0, 255, n, dtype=np.uint8).tobytes() for n in rng.integers(1, 300_000, 40)]
    real = os.writev
    monkeypatch.setattr(os, "writev", lambda fd, views: real(fd, [memoryview(b"".join(views))[:70_001]]))
    path = tmp_path / "shard.tar"
    with open(path, "wb", buffering=0) as raw:
        sink = _HashingFile(raw.fileno())
        tar = TarWriter(sink)
        tar.add("0.npz", pieces[:3])
        for i, piece in enumerate(pieces[3:]):
            tar.add(f"{i}.bin", piece)
        tar.close()
        sink.flush()
    data = path.read_bytes()
    assert len(data) == sink.size and hashlib.sha256(data).hexdigest() == sink.sha.hexdigest()
    with tarfile.open(path) as t:
        assert t.extractfile("0.npz").read() == b"".join(pieces[:3])
        assert [t.extractfile(f"{i}.bin").read() for i in range(len(pieces) - 3)] == pieces[3:]
