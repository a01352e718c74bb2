"""What the service image keeps of the trained model and the asset cache (called by the Dockerfile's
build stage): a server reads neither the morph targets (~90 MB of the cache, for training only) nor
the PCA components past the `components` the model uses (the trainer stores all of them, 330 for
the default model: 67 MB). The kept rows are byte-identical, so answers are unchanged and
`model_version` still names the trained model; the manifest says what was cut.

    python tools/serving_data.py MODEL_DIR CACHE_NPZ OUT_CACHE_NPZ
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from service.body.assets import TRAINING_ONLY_ARRAYS


def trim_model(model: Path) -> dict:
    """Cut `pca_components.npy` and `pca_sd.npy` to the components used, in place; the manifest records it."""
    manifest = json.loads((model / "manifest.json").read_text())
    k, stored = manifest["components"], manifest["components_stored"]
    for name in ("pca_components.npy", "pca_sd.npy"):
        kept = np.load(model / name)[:k]
        np.save(model / name, np.ascontiguousarray(kept))
    manifest["components_stored"] = k
    manifest["serving_copy"] = {"components_stored_in_training": stored,
                                "note": "PCA rows past `components` removed for serving; the rest is as trained"}
    (model / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return {"components": k, "dropped": stored - k}


def serving_cache(source: Path, dest: Path) -> int:
    """The asset cache without the training-only arrays; the bytes left out."""
    with np.load(source, allow_pickle=False) as z:
        arrays = {n: z[n] for n in z.files if n not in TRAINING_ONLY_ARRAYS}
        dropped = sum(z[n].nbytes for n in z.files if n in TRAINING_ONLY_ARRAYS)
    dest.parent.mkdir(parents=True, exist_ok=True)
    with open(dest, "wb") as f:
        np.savez(f, **arrays)
    return dropped


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model", type=Path)
    p.add_argument("cache", type=Path)
    p.add_argument("out_cache", type=Path)
    args = p.parse_args()
    trimmed = trim_model(args.model)
    dropped = serving_cache(args.cache, args.out_cache)
    print(f"serving data: {trimmed['dropped']} PCA components cut (kept {trimmed['components']}); "
          f"{dropped / 1e6:.1f} MB of morph targets left out of the cache")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
