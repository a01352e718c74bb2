"""Import one GLB into an empty Blender scene (bpy, headless) and print what a game-engine user
would check, as one JSON line: armature and bones, skin weights, size, and whether the action plays.
Run by test_blender.py in a subprocess: `python blender_check.py FILE.glb`."""

import json
import sys

import bpy
import numpy as np


def main(path: str) -> dict:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=path)
    armatures = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    meshes = [o for o in bpy.data.objects if o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers)]
    mesh = max(meshes, key=lambda o: len(o.data.vertices))  # the importer may add bone-shape meshes
    sums = np.zeros(len(mesh.data.vertices))
    for v in mesh.data.vertices:
        sums[v.index] = sum(g.weight for g in v.groups)
    scene = bpy.context.scene
    action = bpy.data.actions[0] if bpy.data.actions else None
    if action is not None:
        start, end = (int(f) for f in action.frame_range)
    else:
        start, end = scene.frame_start, scene.frame_end
    info = {"version": bpy.app.version_string, "armatures": len(armatures), "skinned_meshes": len(meshes),
            "bones": len(armatures[0].data.bones) if armatures else 0,
            "armature_modifier": any(m.type == "ARMATURE" for m in mesh.modifiers),
            "vertices": len(mesh.data.vertices), "weighted_fraction": float((sums > 0).mean()),
            "weight_sum_min": float(sums.min()), "weight_sum_max": float(sums.max()),
            "height_m": float(max((mesh.matrix_world @ v.co).z for v in mesh.data.vertices)
                              - min((mesh.matrix_world @ v.co).z for v in mesh.data.vertices)),
            "actions": len(bpy.data.actions), "frame_start": start, "frame_end": end}
    info.update(_motion(armatures[0], mesh, start, end) if action is not None else {})
    return info


def _pose(armature, mesh, frame: int):
    bpy.context.scene.frame_set(frame)
    bones = np.array([(armature.matrix_world @ b.head) for b in armature.pose.bones])
    evaluated = mesh.evaluated_get(bpy.context.evaluated_depsgraph_get())
    verts = np.array([(evaluated.matrix_world @ v.co) for v in evaluated.data.vertices])
    return bones, verts


def _motion(armature, mesh, start: int, end: int) -> dict:
    """The largest bone-head and skinned-vertex displacement between the first and a middle frame."""
    bones0, verts0 = _pose(armature, mesh, start)
    bones1, verts1 = _pose(armature, mesh, (start + end) // 2)
    return {"bone_motion": float(np.linalg.norm(bones1 - bones0, axis=1).max()),
            "mesh_motion": float(np.linalg.norm(verts1 - verts0, axis=1).max())}


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1])))
