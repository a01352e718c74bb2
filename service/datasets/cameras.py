"""Pinhole cameras in the OpenCV convention and the projection of joints into them.

World: metres, Y up, the body's rest facing +Z. Camera: x right, y down, z forward (OpenCV);
`x_cam = R @ x_world + t`, pixel `(u, v) = (fx x / z + cx, fy y / z + cy)` with pixel centres at
integers (cx = (W - 1) / 2). Each camera of a sequence keeps its direction from the hips
(azimuth 0 in front of the body, elevation above the horizon) and follows the hips frame by frame.
"""

from __future__ import annotations

import numpy as np

UP = np.array([0.0, 1.0, 0.0])


def intrinsics(focal_px: float, width: int, height: int) -> np.ndarray:
    return np.array([[focal_px, 0.0, (width - 1) / 2.0], [0.0, focal_px, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def look_rotation(azimuth_deg: float, elevation_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """World->camera rotation [3, 3] of a camera looking at the target from that direction, and
    the unit offset [3] from the target to the camera."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    offset = np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    forward = -offset
    right = np.cross(forward, UP)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward]), offset


def extrinsics(draws: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R [C, 3, 3] and t [F, C, 3] of cameras `draws` [C, 3] (azimuth, elevation, distance) aimed
    at `targets` [F, 3] (the hips of each frame)."""
    rotations, centres = [], []
    for az, el, dist in draws:
        r, offset = look_rotation(az, el)
        rotations.append(r)
        centres.append(targets + dist * offset)  # [F, 3]
    rotations = np.stack(rotations)  # [C, 3, 3]
    centres = np.stack(centres, axis=1)  # [F, C, 3]
    return rotations, -np.einsum("cab,fcb->fca", rotations, centres)


def project(points: np.ndarray, k: np.ndarray, rotations: np.ndarray, translations: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Pixels [F, C, J, 2] and camera depths [F, C, J] of world points [F, J, 3]."""
    cam = np.einsum("cab,fjb->fcja", rotations, points) + translations[:, :, None, :]
    z = cam[..., 2]
    safe = np.where(z > 1e-9, z, np.nan)
    uv = np.stack([k[0, 0] * cam[..., 0] / safe + k[0, 2], k[1, 1] * cam[..., 1] / safe + k[1, 2]], axis=-1)
    return uv, z


def in_frame(uv: np.ndarray, z: np.ndarray, width: int, height: int, near: float) -> np.ndarray:
    """[F, C, J] bool: in front of the camera and on a pixel of the image."""
    u, v = uv[..., 0], uv[..., 1]
    with np.errstate(invalid="ignore"):
        return (z > near) & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)


__all__ = ["intrinsics", "look_rotation", "extrinsics", "project", "in_frame"]
