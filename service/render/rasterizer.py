"""Depth, part labels and a shaded image of a triangle mesh seen by OpenCV pinhole cameras.

All cameras of a pose go into one framebuffer, camera c in tile c of a grid (its own viewport), so
a pose costs one clear and one read-back per attachment whatever the camera count.
A draw writes two colour attachments in the form the encoders take: RGBA8 (Lambert shading under a
head light, from screen-space derivatives so no normals are uploaded; the part label in alpha) and
R16UI (camera-space depth in millimetres, 0 = no surface). The OpenCV camera (x right, y down,
z forward; pixel centres at integers) is turned into a clip-space transform directly, with the
image's top row written to the framebuffer's first row, so the read-back needs no flip and a
projected point (u, v) lands in pixel (round(u), round(v)) exactly as `project` in the datasets
computes it.

Mesa's llvmpipe (the CPU renderer) starts one rasteriser thread per CPU by default; a dataset
worker is one core, so unless LP_NUM_THREADS is set it rasterises on the calling thread (measured
5-12 % less CPU a frame than one helper thread, and no oversubscription with a worker per core).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.settings import single_thread_llvmpipe

NEAR, FAR = 0.05, 100.0  # metres
DEPTH_MAX_MM = 65535  # depth beyond 65.535 m is written as this
_MAX_SIDE = 4096  # pixels: the tiled framebuffer stays well inside GL's limits and 200 MB

_VERTEX = """
#version 330
uniform mat3 R;
uniform vec3 t;
uniform vec4 intrinsics;  // fx, fy, cx, cy
uniform vec2 size;
in vec3 position;
in float label;
out vec3 cam;
flat out float part;
void main() {
    cam = R * position + t;
    float z = cam.z;
    float x = 2.0 * (intrinsics.x * cam.x + (intrinsics.z + 0.5) * z) / size.x - z;
    float y = 2.0 * (intrinsics.y * cam.y + (intrinsics.w + 0.5) * z) / size.y - z;
    float zc = ((%(far)f + %(near)f) * z - 2.0 * %(far)f * %(near)f) / (%(far)f - %(near)f);
    gl_Position = vec4(x, y, zc, z);
    part = label;
}
""" % {"near": NEAR, "far": FAR}

_FRAGMENT = """
#version 330
uniform vec3 albedo;
in vec3 cam;
flat in float part;
layout(location = 0) out vec4 shaded_label;
layout(location = 1) out uint depth_mm;
void main() {
    vec3 n = normalize(cross(dFdx(cam), dFdy(cam)));
    float lambert = abs(dot(n, normalize(cam)));
    shaded_label = vec4(albedo * (0.25 + 0.75 * lambert), part / 255.0);
    depth_mm = uint(min(floor(cam.z * 1000.0 + 0.5), %(max_mm)d.0));
}
""" % {"max_mm": DEPTH_MAX_MM}


@dataclass(frozen=True)
class Render:
    """Views into the pose's read-back (strided: a tile of the grid)."""

    depth_mm: np.ndarray  # [H, W] uint16 millimetres along the optical axis, 0 where no surface
    labels: np.ndarray  # [H, W] uint8 part label, 0 background
    rgb: np.ndarray  # [H, W, 3] uint8


class Rasterizer:
    """A headless GL context with the mesh topology uploaded once and a framebuffer for
    `cameras` tiles kept; `render` per pose uploads only the vertex positions. `backend` "egl"
    needs no display (Mesa's surfaceless EGL platform on CPU)."""

    def __init__(self, width: int, height: int, triangles: np.ndarray, labels: np.ndarray,
                 albedo: tuple[float, float, float], backend: str = "egl", cameras: int = 1):
        single_thread_llvmpipe()
        import moderngl  # loaded only where something is rendered

        self.width, self.height = int(width), int(height)
        self.ctx = moderngl.create_standalone_context(backend=backend)
        # Back faces of the closed body are never seen: culling them skips about half the
        # rasterisation (identical images). The image's top row is the framebuffer's first, which
        # mirrors the picture vertically, so the outward (counter-clockwise) faces arrive clockwise.
        self.ctx.enable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        self.ctx.front_face = "cw"
        self.program = self.ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        self.program["albedo"].value = tuple(float(a) for a in albedo)
        self.program["size"].value = (float(width), float(height))
        count = int(np.max(triangles)) + 1
        self.positions = self.ctx.buffer(reserve=count * 12)
        self.label_buffer = self.ctx.buffer(np.asarray(labels, dtype=np.float32).tobytes())
        small = count <= 1 << 16  # 16-bit indices: 5-10 % faster in llvmpipe's vertex fetch
        index = self.ctx.buffer(np.asarray(triangles, dtype=np.uint16 if small else np.uint32).tobytes())
        self.vao = self.ctx.vertex_array(self.program, [(self.positions, "3f", "position"),
                                                        (self.label_buffer, "1f", "label")], index_buffer=index,
                                         index_element_size=2 if small else 4)
        self._framebuffer(cameras)

    def _framebuffer(self, cameras: int) -> None:
        """A grid for `cameras` tiles, as square as it goes, at most `_MAX_SIDE` pixels a side
        (more cameras than it holds are drawn in turns)."""
        self.columns = max(1, min(math.ceil(math.sqrt(cameras)), _MAX_SIDE // self.width))
        self.rows = max(1, min(math.ceil(cameras / self.columns), _MAX_SIDE // self.height))
        size = (self.columns * self.width, self.rows * self.height)
        self.fbo = self.ctx.framebuffer([self.ctx.renderbuffer(size, components=4),
                                         self.ctx.renderbuffer(size, components=1, dtype="u2")],
                                        self.ctx.depth_renderbuffer(size))

    def render(self, vertices: np.ndarray, cameras: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> list[Render]:
        """One `Render` per camera (K [3, 3], R [3, 3] world->camera, t [3]) of `vertices` [V, 3]."""
        self.positions.write(np.ascontiguousarray(vertices, dtype=np.float32))
        tiles = self.columns * self.rows
        return [r for lo in range(0, len(cameras), tiles) for r in self._tiles(cameras[lo:lo + tiles])]

    def _tiles(self, cameras: list) -> list[Render]:
        fbo, w, h = self.fbo, self.width, self.height
        fbo.use()
        fbo.viewport = (0, 0) + fbo.size
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)  # every attachment: black, label 0, depth 0
        for c, (k, r, t) in enumerate(cameras):
            # clipping to the view volume keeps a triangle that leaves the view out of the next tile
            fbo.viewport = ((c % self.columns) * w, (c // self.columns) * h, w, h)
            self.program["R"].write(np.asarray(r, dtype=np.float32).T.tobytes())  # GLSL is column-major
            self.program["t"].value = tuple(float(x) for x in t)
            self.program["intrinsics"].value = (float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))
            self.vao.render()
        side_w, side_h = fbo.size
        colour = np.frombuffer(fbo.read(components=4, attachment=0), dtype=np.uint8).reshape(side_h, side_w, 4)
        depth = np.frombuffer(fbo.read(components=1, attachment=1, dtype="u2"), dtype=np.uint16).reshape(side_h, side_w)
        out = []
        for c in range(len(cameras)):
            y, x = (c // self.columns) * h, (c % self.columns) * w
            tile = colour[y:y + h, x:x + w]
            out.append(Render(depth[y:y + h, x:x + w], tile[..., 3], tile[..., :3]))
        return out

    def release(self) -> None:
        self.ctx.release()


__all__ = ["Rasterizer", "Render", "NEAR", "FAR", "DEPTH_MAX_MM"]
