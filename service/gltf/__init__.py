"""glTF 2.0 (GLB) export of skinned, animated bodies, and a small reader for checks."""

from service.gltf.reader import base_color_texture, forward_kinematics_glb, read_glb_skinned, sample_local_pose
from service.gltf.writer import Animation, BaseColorTexture, SkinnedMesh, quantize_weights, write_glb

__all__ = [
    "Animation",
    "BaseColorTexture",
    "SkinnedMesh",
    "base_color_texture",
    "forward_kinematics_glb",
    "quantize_weights",
    "read_glb_skinned",
    "sample_local_pose",
    "write_glb",
]
