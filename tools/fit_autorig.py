"""Fit the auto-rigger's transfer offsets (`service/rig/autorig/transfers.json`) on population bodies.

Each body is auto-rigged (its own rig unused), and every head and tail of each of our rigs placed on
it is expressed in the embedded simple skeleton's joint frames; the offsets are averaged over the
bodies. The evaluation (`bench/autorig.py`, tests/rig/autorig) uses bodies of another seed.

    python tools/fit_autorig.py [--bodies 12] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.body.assets import BODY_VERTEX_COUNT, load_assets  # noqa: E402
from service.body.definitions import define_measurements  # noqa: E402
from service.body.template import load_template  # noqa: E402
from service.rig.autorig.pipeline import embed_human  # noqa: E402
from service.rig.autorig.skeleton import HUMAN  # noqa: E402
from service.rig.autorig.specs import AUTORIG_RIGS, TRANSFERS  # noqa: E402
from service.rig.autorig.transfer import fit_transfer  # noqa: E402
from service.rig.rig import load_rig  # noqa: E402
from service.training.population import sample_population  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bodies", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    assets, template = load_assets(), load_template()
    base = assets.standing_base_vertices()
    bodies = sample_population(assets, define_measurements(template, base), args.bodies, args.seed).vertices
    embedded = [embed_human(v[:BODY_VERTEX_COUNT], template.triangles) for v in bodies]
    simple = np.stack([e.joints for e in embedded])
    scale = np.array([e.frame.scale for e in embedded])
    out = {"skeleton": list(HUMAN.names), "bodies": args.bodies, "seed": args.seed, "rigs": {}}
    for name in AUTORIG_RIGS:
        rig = load_rig(name)
        fitted = {}
        for end, place in (("head", rig.heads), ("tail", rig.tails)):
            t = fit_transfer(simple, HUMAN, scale, np.stack([place(v) for v in bodies]))
            fitted[end] = {"anchor": t.anchor.tolist(), "offset": np.round(t.offset, 5).tolist()}
        out["rigs"][name] = {"bones": list(rig.bones), **fitted}
    TRANSFERS.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {TRANSFERS} ({args.bodies} bodies, seed {args.seed})")


if __name__ == "__main__":
    main()
