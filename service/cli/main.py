"""`bodies`: the command-line edge of the project (assets, population, measure, train, make, serve,
match, clips, dataset, rig). Defaults come from `Settings` (the environment), flags override them."""

from __future__ import annotations

import argparse
import sys

from pydantic import ValidationError

from service.body.assets import RIG_NAMES
from service.body.model import SOLVERS
from service.body.prior import AGE_RANGE, SEXES
from service.cli import body, motion
from service.cli.dataset import add_dataset_commands
from service.cli.rig import add_rig_command
from service.settings import Settings

DEFAULT_RIG = "game_engine"


def _add_body_commands(sub) -> None:
    sub.add_parser("assets", help="fetch and cache the MakeHuman CC0 assets").set_defaults(fn=body.cmd_assets)
    pop = sub.add_parser("population", help="sample and summarise a population of registered bodies")
    pop.add_argument("--count", type=int, default=1000)
    pop.add_argument("--seed", type=int, default=0)
    pop.add_argument("--preview", help="write a contact sheet PNG")
    pop.add_argument("--out", help="write the bodies as .npz")
    pop.set_defaults(fn=body.cmd_population)
    me = sub.add_parser("measure", help="print the measurements of a mesh (cm, kg) as JSON")
    me.add_argument("mesh")
    me.add_argument("--model", default=None, help="model folder (default: its definitions if trained, else "
                                                   "those of the MakeHuman base mesh)")
    me.set_defaults(fn=body.cmd_measure)
    mk = sub.add_parser("make", help="make one body from measurements")
    mk.add_argument("--measurements", required=True, help='JSON, e.g. \'{"height": 180}\' (cm, kg)')
    mk.add_argument("--sex", choices=SEXES, help="the body's sex (default: either, the pooled population)")
    mk.add_argument("--age", type=float, help=f"age in years ({AGE_RANGE[0]:g}-{AGE_RANGE[1]:g}; default: any adult age)")
    mk.add_argument("--solver", choices=SOLVERS, default=SOLVERS[0])
    mk.add_argument("--model", help="model folder (default $BODIES_MODEL or model_store/default)")
    mk.add_argument("--rig", choices=RIG_NAMES, default=DEFAULT_RIG)
    mk.add_argument("--strict", action="store_true", help="fail (exit 3, no file) when a measurement is not met")
    mk.add_argument("-o", "--output", required=True, help="body.ply | body.obj | body.glb")
    mk.set_defaults(fn=body.cmd_make)


def _add_train(sub) -> None:
    tr = sub.add_parser("train", help="train a body model")
    src = tr.add_mutually_exclusive_group()
    src.add_argument("--scans", help="folder of registered OBJ/PLY scans")
    src.add_argument("--population", type=int, default=1000)
    tr.add_argument("--units", choices=["m", "dm", "cm", "mm"])
    tr.add_argument("--align", action="store_true", help="rigidly align scans to the first one")
    tr.add_argument("--components", type=int, default=25)
    tr.add_argument("--samples", type=int, default=10000)
    tr.add_argument("--test-targets", type=int, default=1000)
    tr.add_argument("--trees", type=int, default=50)
    tr.add_argument("--depth", type=int, default=15)
    tr.add_argument("--split-trials", type=int, default=13)
    tr.add_argument("--min-leaf", type=int, default=30)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--jobs", type=int, default=2)
    tr.add_argument("--no-report", action="store_true")
    tr.add_argument("--out", help="model folder (default $BODIES_MODEL or model_store/default)")
    tr.set_defaults(fn=body.cmd_train)


def _add_motion_commands(sub) -> None:
    ma = sub.add_parser("match", help="print how a BVH skeleton maps onto a rig")
    ma.add_argument("bvh")
    ma.add_argument("--rig", default=DEFAULT_RIG, choices=RIG_NAMES)
    ma.set_defaults(fn=motion.cmd_match)
    cl = sub.add_parser("clips", help="the clip library: build the built-in clips, import BVH files, list")
    cl.add_argument("action", choices=["build", "import", "list"])
    cl.add_argument("directory", nargs="?", help="folder of BVH files (import)")
    cl.add_argument("--library", help="library folder (default $BODIES_CLIPS or $BODIES_DATA/clips)")
    cl.set_defaults(fn=motion.cmd_clips)


def _add_serve(sub) -> None:
    sv = sub.add_parser("serve", help="serve the REST API with uvicorn")
    sv.add_argument("--host", default="127.0.0.1")
    sv.add_argument("--port", type=int, default=8000)
    sv.add_argument("--workers", type=int, default=1)
    sv.add_argument("--model", help="model folder (default $BODIES_MODEL or model_store/default)")
    sv.set_defaults(fn=_cmd_serve)


def _cmd_serve(args) -> int:
    from service.api.server import serve  # the web stack loads only for this command

    return serve(args.host, args.port, args.workers, args.model or args.settings.model)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bodies", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    _add_body_commands(sub)
    _add_train(sub)
    _add_serve(sub)
    _add_motion_commands(sub)
    add_dataset_commands(sub)
    add_rig_command(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.settings = Settings()
    except ValidationError as exc:
        print(f"error: invalid BODIES_* setting in the environment:\n{exc}", file=sys.stderr)
        return 2
    return int(args.fn(args) or 0)
