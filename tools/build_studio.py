"""Copy the Studio's and the docs' third-party files from node_modules into service/api/studio/vendor/
(generated, not committed), then print the gzipped size of what the Studio page loads.

three.js ships ES modules: the page loads them through an import map, so copying them is the whole
bundling step (no bundler needed). Run by `make studio` (and so by `make run` and `make test`)."""

from __future__ import annotations

import gzip
import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
NODE = REPO / "node_modules"
STUDIO = REPO / "service" / "api" / "studio"
VENDOR = STUDIO / "vendor"
THREE = "three/examples/jsm"
# vendor path -> node_modules path
FILES = {
    "three/three.module.min.js": "three/build/three.module.min.js",
    "three/addons/controls/OrbitControls.js": f"{THREE}/controls/OrbitControls.js",
    "three/addons/loaders/GLTFLoader.js": f"{THREE}/loaders/GLTFLoader.js",
    "three/addons/utils/BufferGeometryUtils.js": f"{THREE}/utils/BufferGeometryUtils.js",
    "three/LICENSE": "three/LICENSE",
    "swagger-ui/swagger-ui-bundle.js": "swagger-ui-dist/swagger-ui-bundle.js",
    "swagger-ui/swagger-ui.css": "swagger-ui-dist/swagger-ui.css",
    "swagger-ui/favicon-32x32.png": "swagger-ui-dist/favicon-32x32.png",
    "swagger-ui/LICENSE": "swagger-ui-dist/LICENSE",
}
PAGE = ["index.html", "studio.js", "api.js", "studio.css", *(f for f in FILES if f.startswith("three/") and f.endswith(".js"))]


def build() -> None:
    """Copy every file of FILES (fails naming the file when node_modules lacks it)."""
    missing = [src for src in FILES.values() if not (NODE / src).is_file()]
    if missing:
        sys.exit(f"build_studio: missing in node_modules: {', '.join(missing)} (run `npm install`)")
    if VENDOR.exists():
        shutil.rmtree(VENDOR)
    for dest, src in FILES.items():
        (VENDOR / dest).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(NODE / src, VENDOR / dest)


def page_sizes() -> dict[str, tuple[int, int]]:
    """Each file the Studio page loads -> (bytes, gzipped bytes)."""
    sizes = {}
    for name in PAGE:
        data = (STUDIO / VENDOR / name if name.startswith("three/") else STUDIO / name).read_bytes()
        sizes[name] = (len(data), len(gzip.compress(data, 9)))
    return sizes


def main() -> None:
    build()
    sizes = page_sizes()
    raw, packed = (sum(s[i] for s in sizes.values()) for i in (0, 1))
    print(f"studio: {len(FILES)} files vendored into {VENDOR.relative_to(REPO)}; the page loads "
          f"{raw / 1024:.0f} KiB ({packed / 1024:.0f} KiB gzipped)")


if __name__ == "__main__":
    main()
