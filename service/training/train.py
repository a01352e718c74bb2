"""`bodies train`: population (or scans) -> PCA -> measured samples -> forests -> ONNX -> report.

Every stage is cached under `<out>/.stages/` by a hash of its inputs, so an interrupted or repeated
run resumes where it stopped and a changed parameter recomputes only what depends on it.
"""

from __future__ import annotations

import hashlib
import json
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import onnxruntime
from scipy.stats import chi2
from tqdm import tqdm

from service.body.assets import ANNY_SHA256, load_assets
from service.body.definitions import define_measurements
from service.body.measure import HULL_DIRECTIONS, MeasurementSet
from service.body.model import CONDITIONED, FACES_FILE
from service.body.prior import SEXES, JointGaussian, fit_gaussians, save_gaussians
from service.body.reduced import ReducedMeasurements, volume_polynomial
from service.body.template import load_template
from service.training.baseline import constant_leaf_weights
from service.training.forest import ForestParams, fit_forest, fit_linear
from service.training.input_sets import FOREST_SET, INPUT_SETS
from service.training.onnx_export import forest_to_onnx, linear_to_onnx
from service.training.pca import ShapeSpace, fit_pca
from service.training.population import AGE_YEARS, sample_population
from service.training.report import write_report
from service.training.scans import ScanError, load_scans
from service.training.survey import load_survey

SAMPLE_CHUNK = 500
PIPELINE_VERSION = 3
FAR_QUANTILE = 0.99  # Mahalanobis beyond this quantile of the prior: met, but flagged as far out
DEBIAS_STEPS = 2


@dataclass(frozen=True)
class TrainConfig:
    population: int = 1000
    scans: str | None = None
    units: str | None = None
    align: bool = False
    components: int = 25
    samples: int = 10000
    test_targets: int = 1000
    trees: int = 50
    depth: int = 15
    split_trials: int = 13
    min_leaf: int = 30
    seed: int = 0
    jobs: int = 2
    report: bool = True


#: `(mean [V, 3], faces [F, 3]) -> (model files {name: arrays}, measurements, info)`: rigs and
#: measurements of a scan set of its own topology (`service.assembly.scan_topology.scan_topology`).
TopologyBuilder = Callable[[np.ndarray, np.ndarray], tuple[dict[str, dict[str, np.ndarray]], MeasurementSet, dict]]


class Stages:
    """Content-addressed stage cache: `run(name, key_parts, fn)` returns fn()'s arrays, cached."""

    def __init__(self, root: Path):
        self.root = root / ".stages"
        self.root.mkdir(parents=True, exist_ok=True)
        self.timings: dict[str, float] = {}
        self.keys: dict[str, str] = {}

    def run(self, name: str, parts: dict, fn) -> dict[str, np.ndarray]:
        key = hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]
        self.keys[name] = key
        path = self.root / f"{name}-{key}.npz"
        start = time.perf_counter()
        if path.exists():
            with np.load(path, allow_pickle=False) as z:
                out = {k: z[k] for k in z.files}
            tqdm.write(f"[{name}] cached ({path.name})")
        else:
            out = fn()
            tmp = path.with_suffix(".part.npz")
            np.savez(tmp, **out)
            tmp.replace(path)
        self.timings[name] = time.perf_counter() - start
        return out


def _bodies(cfg: TrainConfig, stages: Stages) -> dict[str, np.ndarray]:
    if cfg.scans:
        def load():
            bodies, names, faces = load_scans(cfg.scans, cfg.units, cfg.align)
            return {"vertices": bodies.astype(np.float32), "names": np.array(names),
                    **({} if faces is None else {"faces": faces.astype(np.int32)})}

        files = sorted(str(p.stat().st_mtime_ns) + p.name for p in Path(cfg.scans).iterdir())
        return stages.run("population", {"scans": files, "units": cfg.units, "align": cfg.align}, load)

    def sample():
        assets = load_assets()
        reference = define_measurements(load_template(), assets.standing_base_vertices())
        pop = sample_population(assets, reference, cfg.population, cfg.seed)
        return {"vertices": pop.vertices.astype(np.float32), "sex": pop.sex, "age_years": pop.age,
                "targets": pop.targets, "measured": pop.measured, "local": pop.local,
                **{f"slider_{k}": v for k, v in pop.sliders.items()}}

    return stages.run("population", {"n": cfg.population, "seed": cfg.seed, "assets": ANNY_SHA256,
                                     "v": PIPELINE_VERSION}, sample)


def _topology(pop: dict[str, np.ndarray], space: ShapeSpace, stages: Stages, builder: TopologyBuilder | None) -> dict:
    """The mean scan's rigs and measurements (cached): {"faces", "files", "ms", "info"}."""
    if builder is None:
        raise ScanError(f"{pop['vertices'].shape[1]} vertices per scan (not MakeHuman's): a scan set of its own "
                        "topology is trained with its rigs and measurements built by `bodies train`'s topology step")
    faces = pop["faces"].astype(np.int64)
    mean = space.mean.reshape(-1, 3).astype(np.float64)

    def build():
        files, ms, info = builder(mean, faces)
        return {**{f"file__{name}__{k}": v for name, arrays in files.items() for k, v in arrays.items()},
                **{f"ms__{k}": v for k, v in ms.to_arrays().items()}, "info": np.array(json.dumps(info))}

    arrays = stages.run("topology", {"pca": stages.keys["pca"], "v": PIPELINE_VERSION,
                                     "builder": f"{builder.__module__}.{builder.__qualname__}"}, build)
    info = json.loads(str(arrays["info"]))
    for warning in info.get("warnings", []):
        tqdm.write(f"[topology] warning: {warning}")
    files: dict[str, dict[str, np.ndarray]] = {}
    for key, value in arrays.items():
        if key.startswith("file__"):
            name, field = key[6:].split("__", 1)
            files.setdefault(name, {})[field] = value
    return {"faces": faces, "files": files, "info": info,
            "ms": MeasurementSet.from_arrays({k[4:]: v for k, v in arrays.items() if k.startswith("ms__")})}


def _digest(ms: MeasurementSet) -> str:
    """Content hash of the measurement definitions, so changed definitions invalidate the samples."""
    h = hashlib.sha256()
    for key, value in sorted(ms.to_arrays().items()):
        h.update(key.encode())
        h.update(np.ascontiguousarray(value).tobytes())
    return h.hexdigest()[:16]


def sample_weights(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    """Weights [n, k] ~ N(0, 1) truncated at 3 SD per component.

    Truncated normal rather than uniform: a uniform 25-D box puts nearly all samples in its corners
    (typical Mahalanobis norm ~ sqrt(25 * 3) = 8.7), far from any real body, while the truncated normal
    covers the same +-3 sigma range with the density of the shape space itself."""
    w = rng.standard_normal((n, k))
    bad = np.abs(w) > 3
    while bad.any():
        w[bad] = rng.standard_normal(int(bad.sum()))
        bad = np.abs(w) > 3
    return w


def measure_weights(space: ShapeSpace, ms: MeasurementSet, weights: np.ndarray, desc: str) -> np.ndarray:
    """Measurements [n, M] of decoded bodies, decoded in chunks so memory stays bounded."""
    out = np.zeros((len(weights), len(ms.names)))
    for lo in tqdm(range(0, len(weights), SAMPLE_CHUNK), desc=desc, unit="chunk"):
        out[lo : lo + SAMPLE_CHUNK] = ms.evaluate(space.decode(weights[lo : lo + SAMPLE_CHUNK]))
    return out


def train(out: str | Path, cfg: TrainConfig = TrainConfig(), topology: TopologyBuilder | None = None) -> dict:
    """Run (or resume) every stage and write the model folder; returns the manifest. `topology`
    rigs and measures scans of a topology other than MakeHuman's (the CLI passes it)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stages = Stages(out)
    t0 = time.perf_counter()
    stages.run("assets", {"sha": ANNY_SHA256}, lambda: {"sha256": np.array(ANNY_SHA256)})
    load_assets()
    pop = _bodies(cfg, stages)
    pca = stages.run("pca", {"pop": stages.keys["population"]}, lambda: fit_pca(pop["vertices"]).to_arrays())
    space = ShapeSpace.from_arrays(pca)
    k = min(cfg.components, len(space.sd))
    # One tape for the population's calibration and the model: defined on MakeHuman's base mesh,
    # so the measurements the population was solved for are the ones the product reports. A scan
    # set of its own topology gets that tape transferred to its mean, and its rigs.
    topology = _topology(pop, space, stages, topology) if "faces" in pop else None
    ms = topology["ms"] if topology else define_measurements(load_template(), load_assets().standing_base_vertices())

    def samples():
        rng = np.random.default_rng(cfg.seed + 1)
        w = sample_weights(rng, cfg.samples + cfg.test_targets, k)
        return {"weights": w, "values": measure_weights(space, ms, w, "measure samples")}

    smp = stages.run("samples", {"pca": stages.keys["pca"], "k": k, "n": cfg.samples, "test": cfg.test_targets,
                                 "seed": cfg.seed, "v": PIPELINE_VERSION, "measurements": _digest(ms),
                                 "hull_directions": HULL_DIRECTIONS}, samples)
    w_all, m_all = smp["weights"], smp["values"]
    w_train, m_train = w_all[: cfg.samples], m_all[: cfg.samples]
    params = ForestParams(cfg.trees, cfg.depth, cfg.split_trials, cfg.min_leaf, seed=cfg.seed, n_jobs=cfg.jobs)

    basis = (space.components[:k].astype(np.float64) * space.sd[:k, None]).reshape(k, -1, 3)
    mean = space.mean.reshape(-1, 3).astype(np.float64)
    poly = stages.run("mass_poly", {"pca": stages.keys["pca"], "k": k},
                      lambda: {f"c{i}": c for i, c in enumerate(volume_polynomial(mean, basis, ms["weight"].triangles))})
    reduced = ReducedMeasurements(ms, mean, basis, [poly[f"c{i}"] for i in range(4)])

    gaussians = _gaussians(pop, space, k, stages)
    labelled = _labelled_samples(cfg, space, ms, gaussians, stages) if gaussians else None

    def forests():
        arrays = {}
        for name, inputs in tqdm(INPUT_SETS.items(), desc="forests", unit="forest"):
            cols = [ms.names.index(i) for i in inputs]
            arrays.update(_maps(name, reduced, inputs, m_train[:, cols], w_train, params))
            if labelled is not None:
                x = np.concatenate([labelled["values"][:, cols], labelled["conditions"]], axis=1)
                arrays.update(_maps(f"{name}_{CONDITIONED}", reduced, inputs, x, labelled["weights"], params))
        return arrays

    maps = stages.run("forest", {"samples": stages.keys["samples"], "params": asdict(params),
                                 "labelled": stages.keys.get("labelled"), "sets": INPUT_SETS,
                                 "debias": DEBIAS_STEPS}, forests)
    start_export = time.perf_counter()
    manifest = _write_model(out, cfg, space, k, ms, (w_train, m_train), maps, poly, gaussians, labelled, topology)
    stages.timings["export"] = time.perf_counter() - start_export
    if cfg.report and topology:
        tqdm.write("[report] skipped: its figures and realism checks render MakeHuman's topology")
    elif cfg.report:
        start_report = time.perf_counter()
        cols = [ms.names.index(i) for i in INPUT_SETS[FOREST_SET]]
        m_test = m_all[cfg.samples :]
        baseline = constant_leaf_weights(m_train[:, cols], w_train, m_test[:, cols], params)
        write_report(out, m_test, stages.timings, {"sklearn_forest": baseline}, pop)
        stages.timings["report"] = time.perf_counter() - start_report
    stages.timings["total"] = time.perf_counter() - t0
    (out / "timings.json").write_text(json.dumps(stages.timings, indent=2))
    return manifest


def _maps(name: str, reduced: ReducedMeasurements, inputs: list[str], x: np.ndarray, w: np.ndarray,
          params: ForestParams) -> dict[str, np.ndarray]:
    """The ONNX forest and linear map of one input set; the forest is refitted on debiased targets.
    Columns of `x` beyond `inputs` (sex, age) are conditions: inputs of the maps, not measurements."""
    first = fit_forest(x, w, params)
    targets = debiased_targets(reduced, inputs, x[:, : len(inputs)], first.predict(x))
    forest = fit_forest(x, targets, params)
    return {f"forest_{name}": np.frombuffer(forest_to_onnx(forest), dtype=np.uint8),
            f"linear_{name}": np.frombuffer(linear_to_onnx(fit_linear(x, w)), dtype=np.uint8)}


def _gaussians(pop: dict[str, np.ndarray], space: ShapeSpace, k: int, stages: Stages) -> dict[str, JointGaussian]:
    """The population's Gaussians over (weights, age), pooled and per sex; {} for unlabelled scans."""
    if "sex" not in pop:
        return {}

    def fit():
        weights = np.concatenate([space.encode(pop["vertices"][lo : lo + SAMPLE_CHUNK], k)
                                  for lo in range(0, len(pop["vertices"]), SAMPLE_CHUNK)])
        gaussians = fit_gaussians(weights, pop["sex"], pop["age_years"].astype(np.float64))
        return {f"{n}_{f}": getattr(g, f) for n, g in gaussians.items() for f in ("mean", "cov")}

    arrays = stages.run("prior", {"pca": stages.keys["pca"], "k": k}, fit)
    names = {key.rsplit("_", 1)[0] for key in arrays}
    return {n: JointGaussian(arrays[f"{n}_mean"], arrays[f"{n}_cov"]) for n in names}


def _labelled_samples(cfg: TrainConfig, space: ShapeSpace, ms: MeasurementSet,
                      gaussians: dict[str, JointGaussian], stages: Stages) -> dict[str, np.ndarray]:
    """Training samples labelled with sex and age: half per sex, (weights, age) drawn from the sex's
    Gaussian truncated at 3 SD in its whitened coordinates, so the conditioned maps learn each
    sex's bodies (the sex-blind samples are drawn from the pooled N(0, I))."""

    def draw():
        rng = np.random.default_rng(cfg.seed + 2)
        weights, conditions = [], []
        for s in SEXES:
            g = gaussians[s]
            x = g.mean + sample_weights(rng, cfg.samples // 2, g.k + 1) @ np.linalg.cholesky(g.cov).T
            weights.append(x[:, : g.k])
            conditions.append(np.stack([np.full(len(x), float(s == "male")), np.clip(x[:, g.k], *AGE_YEARS)], 1))
        w = np.concatenate(weights)
        return {"weights": w, "conditions": np.concatenate(conditions),
                "values": measure_weights(space, ms, w, "measure labelled samples")}

    return stages.run("labelled", {"prior": stages.keys["prior"], "n": cfg.samples, "seed": cfg.seed,
                                   "measurements": _digest(ms), "v": PIPELINE_VERSION}, draw)


def debiased_targets(reduced: ReducedMeasurements, inputs: list[str], x: np.ndarray, w0: np.ndarray) -> np.ndarray:
    """Forest training targets whose bodies measure exactly their inputs.

    A forest fitted to the sampled weights predicts their conditional mean E[w | x]; girths (hull
    perimeters) and stature (a max) are convex in the vertices, so the body at the mean weights
    measures systematically smaller than x (Jensen). Each target is therefore moved from the first
    forest's prediction by minimum-norm Gauss-Newton steps onto the set of bodies that measure x,
    and the forest is refitted on those targets: it then learns "a plausible body with these
    measurements" instead of "the average of such bodies"."""
    out = w0.copy()
    for i in range(len(x)):
        w = out[i]
        for _ in range(DEBIAS_STEPS):
            m, jac = reduced.evaluate(w, inputs)
            w = w + jac.T @ np.linalg.solve(jac @ jac.T + 1e-9 * np.eye(len(inputs)), x[i] - m)
        out[i] = w
    return out


def admitted_ranges(names: list[str], m: np.ndarray) -> dict[str, list[float]]:
    """The valid range of each measurement: the samples' 0.5-99.5 percentiles, widened to the
    survey's minimum and maximum over both sexes, so that every measured adult is admitted (values
    beyond what the model's bodies reach get the closest plausible body and a warning)."""
    survey = load_survey()
    out = {}
    for i, name in enumerate(names):
        lo, hi = float(np.percentile(m[:, i], 0.5)), float(np.percentile(m[:, i], 99.5))
        if name in survey.names:
            j = survey.names.index(name)
            lo = min(lo, *(float(s.minimum[j]) for s in survey.by_sex.values()))
            hi = max(hi, *(float(s.maximum[j]) for s in survey.by_sex.values()))
        out[name] = [round(lo, 2), round(hi, 2)]
    return out


def _joint_stats(w: np.ndarray, m: np.ndarray, prefix: str = "") -> dict[str, np.ndarray]:
    """Means and covariances of the samples' weights [n, K] and measurements [n, M]."""
    k = w.shape[1]
    cov = np.cov(np.concatenate([w, m], axis=1), rowvar=False)
    return {f"{prefix}mean_w": w.mean(axis=0), f"{prefix}mean_m": m.mean(axis=0), f"{prefix}cov_wm": cov[:k, k:],
            f"{prefix}cov_mm": cov[k:, k:]}


def _write_model(out: Path, cfg: TrainConfig, space: ShapeSpace, k: int, ms: MeasurementSet,
                 samples: tuple[np.ndarray, np.ndarray], maps: dict[str, np.ndarray], poly: dict[str, np.ndarray],
                 gaussians: dict[str, JointGaussian], labelled: dict[str, np.ndarray] | None,
                 topology: dict | None) -> dict:
    w, m = samples
    np.save(out / "pca_mean.npy", space.mean)
    np.save(out / "pca_components.npy", space.components)
    np.save(out / "pca_sd.npy", space.sd)
    np.save(out / "pca_explained_variance_ratio.npy", space.explained_variance_ratio)
    ms.save(out / "measurements.npz")
    if topology:
        np.save(out / FACES_FILE, topology["faces"].astype(np.int32))
        for name, arrays in topology["files"].items():
            np.savez(out / name, **arrays)
    np.savez(out / "mass_poly.npz", **poly)
    for name, blob in maps.items():
        (out / f"{name}.onnx").write_bytes(blob.tobytes())
    stats = _joint_stats(w, m)
    if gaussians:
        save_gaussians(out / "prior.npz", gaussians)
        for s in SEXES:  # age is the last measurement column of the per-sex statistics
            sel = labelled["conditions"][:, 0] == float(s == "male")
            values = np.concatenate([labelled["values"][sel], labelled["conditions"][sel, 1:]], axis=1)
            stats.update(_joint_stats(labelled["weights"][sel], values, f"{s}_"))
    np.savez(out / "stats.npz", **stats, mean_body_m=ms.evaluate(space.mean.reshape(-1, 3).astype(np.float64)))
    ranges = admitted_ranges(ms.names, m)
    manifest = {
        "measurements": [{"name": d["name"], "unit": d["unit"], "description": d["definition"],
                          "iso_8559_1": d["iso_8559_1"]} for d in ms.table()],
        "units": {"length": "cm", "mass": "kg", "mesh": "m"},
        "ranges": ranges,
        "input_sets": INPUT_SETS,
        "components": k,
        "components_stored": int(len(space.sd)),
        "explained_variance_ratio": [float(x) for x in space.explained_variance_ratio[:k]],
        "template_vertex_count": space.vertex_count,
        "plausible_radius": float(np.sqrt(chi2.ppf(0.999, k))),
        "far_radius": float(np.sqrt(chi2.ppf(FAR_QUANTILE, k))),
        "conditions": {"sex": list(SEXES), "age": list(AGE_YEARS)} if gaussians else {},
        "training": {**asdict(cfg), "sample_distribution": "normal truncated at 3 SD"},
        "libraries": {"numpy": np.__version__, "onnxruntime": onnxruntime.__version__,
                      "python": platform.python_version()},
        "assets": {"anny": "0.6.2", "sha256": ANNY_SHA256, "license": "CC0 (MakeHuman)"},
    }
    if topology:
        manifest["topology"] = {"source": "scans", "vertices": space.vertex_count, "faces": len(topology["faces"]),
                                "measurements": "MakeHuman's definitions transferred to the mean scan",
                                **topology["info"]}
    digest = hashlib.sha256()
    for f in sorted(out.glob("*")):
        if f.is_file() and f.suffix in (".npy", ".npz", ".onnx"):
            digest.update(f.name.encode())
            digest.update(f.read_bytes())
    digest.update(json.dumps(manifest, sort_keys=True).encode())
    manifest["model_version"] = digest.hexdigest()[:16]
    tmp = out / "manifest.json.part"
    tmp.write_text(json.dumps(manifest, indent=2))
    tmp.replace(out / "manifest.json")
    return manifest
