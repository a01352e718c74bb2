"""The motion commands of `bodies`: match (how a BVH maps onto a rig) and clips (the library)."""

from __future__ import annotations

import sys
from pathlib import Path

from service.motion.bvh import BvhError
from service.motion.clips import clips_command
from service.motion.match import MatchError, match_command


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
