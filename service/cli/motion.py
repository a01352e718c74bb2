"""The motion commands' text: `bodies match FILE.bvh --rig RIG` and `bodies clips build|import|list`.

`service.cli.main` parses the arguments; these functions do the work and write what a person
reads. The clip library folder always comes from the caller (`Settings().clips_dir` by default).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TextIO

from service.body.assets import load_assets
from service.motion.anatomy import MatchError
from service.motion.io.bvh_read import BvhError, parse_bvh
from service.motion.library import ClipLibrary, CorruptIndexError
from service.motion.match import match_skeleton
from service.rig.rig import load_rig


def match_command(path: str, rig: str) -> str:
    """Text for `bodies match FILE.bvh --rig RIG`: the mapping onto the rig on MakeHuman's base
    mesh (standing on the floor, the rigs' own reference body)."""
    motion = parse_bvh(Path(path).read_bytes())
    skeleton = load_rig(rig)
    vertices = load_assets().standing_base_vertices()
    heads, tails = skeleton.heads(vertices), skeleton.tails(vertices)
    mapping = match_skeleton(motion, skeleton.bones, skeleton.parents, heads, tails)
    header = (
        f"{Path(path).name}: {motion.num_joints} joints, {motion.num_frames} frames at "
        f"{1.0 / motion.frame_time:.4g} fps, units {motion.source_units}, up {motion.up_axis}, "
        f"forward {motion.forward_axis}\n{reference_line(motion)}\nrig {rig}: {skeleton.joint_count} joints\n"
    )
    return header + str(mapping)


def reference_line(motion) -> str:
    """Which pose the skeleton's geometry was read from (`service.motion.reference`)."""
    if motion.reference_frame is None:
        return "reference pose: the file's rest pose"
    return f"reference pose: frame {motion.reference_frame}, the most standing one ({motion.reference_reason})"


def _print_list(lib: ClipLibrary, out: TextIO) -> None:
    for e in lib.list():
        kind = "built-in" if e["builtin"] else "imported"
        print(f"{e['id']:<24} {e['duration_s']:7.2f} s {e['fps']:6.1f} fps {e['joints']:4d} joints "
              f"{e['frames']:6d} frames  {kind}", file=out)


def clips_command(action: str, directory: str | None, library_dir: str) -> int:
    """`bodies clips build` (write the built-in clips), `bodies clips import DIR`, `bodies clips list`.
    0 on success; 1 when some imported files were invalid (each reported on stderr); 2 on usage
    errors and when the library cannot be written or its index is corrupt."""
    lib = ClipLibrary(library_dir, auto_build=action != "build")
    try:
        if action == "build":
            return _build(lib)
        if action == "import":
            return _import(lib, directory)
        if action == "list":
            _print_list(lib, sys.stdout)
            return 0
    except CorruptIndexError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"error: unknown clips action {action!r} (expected build, import or list)", file=sys.stderr)
    return 2


def _build(lib: ClipLibrary) -> int:
    try:
        entries = lib.build()
    except OSError as exc:
        print(f"error: cannot write the clip library at {lib.dir}: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(entries)} built-in clips to {lib.dir}")
    _print_list(lib, sys.stdout)
    return 0


def _import(lib: ClipLibrary, directory: str | None) -> int:
    if not directory:
        print("error: `clips import` needs a folder of .bvh files", file=sys.stderr)
        return 2
    try:
        reports = lib.import_dir(directory)
    except OSError as exc:  # NotADirectoryError included
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for r in reports:
        if r["status"] == "invalid":
            print(f"invalid: {r['file']}: {r['error']}", file=sys.stderr)
        else:
            print(f"{r['status']}: {r['file']} -> {r['id']}")
    if not reports:
        print(f"no .bvh files in {directory}", file=sys.stderr)
        return 1
    bad = sum(r["status"] == "invalid" for r in reports)
    print(f"{len(reports) - bad} of {len(reports)} files in the library at {lib.dir}")
    return 1 if bad else 0


def cmd_match(args) -> int:
    try:
        print(match_command(args.bvh, args.rig))
    except (BvhError, MatchError, OSError) as exc:
        print(f"error: {args.bvh}: {exc}", file=sys.stderr)
        return 2
    return 0


def cmd_clips(args) -> int:
    library = Path(args.library) if args.library else args.settings.clips_dir
    return clips_command(args.action, args.directory, str(library))


__all__ = ["match_command", "clips_command", "cmd_match", "cmd_clips"]
