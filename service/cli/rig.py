"""`bodies rig MESH --rig game_engine -o rigged.glb [--animate CLIP.bvh]`: auto-rig any humanoid mesh.

OBJ, PLY or GLB in (any topology; units and axes detected unless given), a skinned GLB out with
one of our rigs (keeping the mesh's texture coordinates), optionally playing a BVH clip. Input
errors print one line and exit 2.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from service.assembly.animate import AnimationOptions
from service.assembly.autorigged import AUTORIG_RIGS, animate_rigged, rig_mesh, rigged_glb
from service.assembly.mesh_input import AXES, MAX_FILE_BYTES, MESH_FORMATS, UNITS, load_mesh
from service.errors import InputRejected


def add_rig_command(sub) -> None:
    rg = sub.add_parser("rig", help="auto-rig a humanoid mesh of any topology (OBJ, PLY, GLB) into a skinned GLB")
    rg.add_argument("mesh", help=f"the mesh ({', '.join(MESH_FORMATS)}; at most {MAX_FILE_BYTES // 2**20} MiB)")
    rg.add_argument("--rig", choices=AUTORIG_RIGS, default="game_engine")
    rg.add_argument("--units", choices=tuple(UNITS), help="mesh units (default: detected from the height)")
    rg.add_argument("--up", choices=AXES, help="the mesh's up axis (default: detected)")
    rg.add_argument("--front", choices=AXES, help="the axis the mesh faces (default: detected)")
    rg.add_argument("--animate", metavar="CLIP.bvh", help="also play this BVH clip in the GLB")
    rg.add_argument("-o", "--output", required=True, help="rigged.glb")
    rg.set_defaults(fn=cmd_rig)


def cmd_rig(args) -> int:
    path = Path(args.mesh)
    try:
        if not path.is_file():
            raise InputRejected(f"{path}: no such file")
        if path.stat().st_size > MAX_FILE_BYTES:
            raise InputRejected(f"{path}: {path.stat().st_size / 2**20:.1f} MiB, over the limit of {MAX_FILE_BYTES // 2**20} MiB")
        mesh = load_mesh(path.read_bytes(), path.suffix, units=args.units, up=args.up, front=args.front)
        rigged = rig_mesh(mesh.vertices, mesh.faces, args.rig)
        extras = {"autorig": {"rig": args.rig, "units": mesh.units, "up": mesh.up, "front": mesh.front,
                              "penalty": round(rigged.penalty, 4)}}
        if args.animate:
            data = animate_rigged(mesh.vertices, mesh.faces, rigged, Path(args.animate).read_bytes(), AnimationOptions(),
                                  mesh.texture).data
        else:
            data = rigged_glb(mesh.vertices, mesh.faces, rigged, mesh.texture, extras=extras)
    except InputRejected as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    Path(args.output).write_bytes(data)
    stages = {k: round(v, 3) for k, v in rigged.timings.items()}
    print(json.dumps({"output": args.output, "vertices": len(mesh.vertices), "triangles": len(mesh.faces),
                      "rig": args.rig, "units": mesh.units, "up": mesh.up, "front": mesh.front,
                      "texture_coordinates": mesh.texture is not None, "notes": list(mesh.notes), "stages_s": stages}))
    return 0
