"""Depth, part labels and a shaded image of a triangle mesh seen by an OpenCV pinhole camera.

One draw per camera writes two colour attachments: RGBA8 (Lambert shading under a head light,
from screen-space derivatives, so no normals are uploaded) and RG32F (camera-space depth in
metres, part label). The OpenCV camera (x right, y down, z forward; pixel centres at integers) is
turned into a clip-space transform directly, with the image's top row written to the
framebuffer's first row, so the read-back needs no flip and a projected point (u, v) lands in
pixel (round(u), round(v)) exactly as `project` in the datasets computes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NEAR, FAR = 0.05, 100.0  # metres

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
layout(location = 0) out vec4 shaded;
layout(location = 1) out vec2 depth_label;
void main() {
    vec3 n = normalize(cross(dFdx(cam), dFdy(cam)));
    float lambert = abs(dot(n, normalize(cam)));
    shaded = vec4(albedo * (0.25 + 0.75 * lambert), 1.0);
    depth_label = vec2(cam.z, part);
}
"""


@dataclass(frozen=True)
class Render:
    depth: np.ndarray  # [H, W] float32 metres along the optical axis, 0 where no surface
    labels: np.ndarray  # [H, W] uint8 part label, 0 background
    rgb: np.ndarray  # [H, W, 3] uint8


class Rasterizer:
    """A headless GL context with the mesh topology uploaded once; `render` per pose and camera.

    `backend` "egl" needs no display (Mesa's surfaceless EGL platform on CPU)."""

    def __init__(self, width: int, height: int, triangles: np.ndarray, labels: np.ndarray,
                 albedo: tuple[float, float, float], backend: str = "egl"):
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
        index = self.ctx.buffer(np.asarray(triangles, dtype=np.uint32).tobytes())
        self.vao = self.ctx.vertex_array(self.program, [(self.positions, "3f", "position"),
                                                        (self.label_buffer, "1f", "label")], index_buffer=index,
                                         index_element_size=4)
        self.colour = self.ctx.renderbuffer((width, height), components=4)
        self.depth_label = self.ctx.renderbuffer((width, height), components=2, dtype="f4")
        self.fbo = self.ctx.framebuffer([self.colour, self.depth_label], self.ctx.depth_renderbuffer((width, height)))

    def render(self, vertices: np.ndarray, cameras: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> list[Render]:
        """One `Render` per camera (K [3, 3], R [3, 3] world->camera, t [3]) of `vertices` [V, 3]."""
        self.positions.write(np.ascontiguousarray(vertices, dtype=np.float32).tobytes())
        self.fbo.use()
        out = []
        for k, r, t in cameras:
            self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)  # every attachment: black, depth 0, label 0
            self.program["R"].write(np.asarray(r, dtype=np.float32).T.tobytes())  # GLSL is column-major
            self.program["t"].value = tuple(float(x) for x in t)
            self.program["intrinsics"].value = (float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))
            self.vao.render()
            out.append(self._read())
        return out

    def _read(self) -> Render:
        h, w = self.height, self.width
        rgb = np.frombuffer(self.fbo.read(components=3, attachment=0), dtype=np.uint8).reshape(h, w, 3)
        dl = np.frombuffer(self.fbo.read(components=2, attachment=1, dtype="f4"), dtype=np.float32).reshape(h, w, 2)
        return Render(np.ascontiguousarray(dl[..., 0]), np.rint(dl[..., 1]).astype(np.uint8), rgb)

    def release(self) -> None:
        self.ctx.release()


__all__ = ["Rasterizer", "Render", "NEAR", "FAR"]
