"""Write the test corpus: the built-in walk and jump clips in four skeleton conventions.

Run from the repository root: `python tests/data/bvh/make_corpus.py` (deterministic; rewrites
the `.bvh` files beside this script). The conventions and the converter are in
`tests/motion/conventions.py`; see README.md here.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parents[2]), str(HERE.parents[1])]

from motion.conventions import CONVENTIONS, convert  # noqa: E402
from service.motion import synth  # noqa: E402
from service.motion.io.bvh_write import write_bvh  # noqa: E402

CLIPS = {"walk": synth.walk, "jump": synth.jump}


def main() -> None:
    for clip, make in CLIPS.items():
        motion = make()
        for name, convention in CONVENTIONS.items():
            out = convert(motion, "synth", convention)
            text = write_bvh(out, order=convention.order, units=convention.units, up=convention.up)
            (HERE / f"{name}_{clip}.bvh").write_text(text, encoding="utf-8")
            print(f"{name}_{clip}.bvh: {out.num_joints} joints, {out.num_frames} frames, {len(text) // 1024} KiB")


if __name__ == "__main__":
    main()
