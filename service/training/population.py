"""The default scan set: registered adult bodies blended from MakeHuman's CC0 targets.

Each body is the base mesh plus (1) macro targets blended multilinearly as `macro.json` defines
(gender, age, muscle, weight, height, proportions, cup size, firmness, and the african/asian/
caucasian mix) and (2) local targets (torso, hip, stomach, buttocks, breast, legs, arms, neck, pelvis)
with random amounts, for local variation that the macro sliders alone do not give.

Stature and mass are calibrated per sex to the ANSUR II survey (Gordon et al. 2014, US Army
Anthropometric Survey 2012, working-age adults): the sampler draws a (stature, mass) target per body
from the survey's bivariate normal and solves the height and weight sliders for it with a few
batched Newton steps (and a final uniform scale for what the sliders cannot reach), the other
sliders and local targets held fixed.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from service.body.assets import BODY_VERTEX_COUNT, TOTAL_VERTEX_COUNT, Assets
from service.body.measure import MeasurementSet

# ANSUR II (2012) summary statistics: stature cm, mass kg, and their correlation.
ANSUR_II = {
    "male": {"stature_mean": 175.6, "stature_sd": 6.9, "mass_mean": 85.5, "mass_sd": 14.2, "corr": 0.50},
    "female": {"stature_mean": 162.9, "stature_sd": 6.4, "mass_mean": 67.8, "mass_sd": 11.3, "corr": 0.48},
}
# MakeHuman age slider: 0.1875 = 11 years, 0.5 = 25 years, 1 = 90 years. Adults 18..65 years.
AGE_RANGE = (0.1875 + 7 / 14 * 0.3125, 0.5 + 40 / 65 * 0.5)
RACES = ("african", "asian", "caucasian")
LOCAL_FAMILIES = ("torso", "hip", "stomach", "buttocks", "breast", "legs", "arms", "neck", "pelvis")
LOCAL_SD = 0.3  # slider amount SD of local targets (clipped at +-0.8): visible but plausible variation
CALIBRATION_STEPS = 5
MASS_STEPS = 6
# MakeHuman's weight slider alone spans only ~12 kg at a fixed stature, far less than the survey's
# spread, so body mass is calibrated along a "build" direction: the weight slider plus these local
# fat/volume targets, each moved by FAT_GAIN per unit of build.
FAT_TARGETS = (
    "torso/torso-scale-depth-incr", "torso/torso-scale-horiz-incr", "torso/measure-waist-circ-incr",
    "hip/hip-scale-depth-incr", "hip/hip-scale-horiz-incr",
    "buttocks/buttocks-volume-incr", "legs/l-upperleg-fat-incr", "legs/measure-thigh-circ-incr",
    "arms/l-upperarm-fat-incr", "arms/measure-upperarm-circ-incr", "legs/l-lowerleg-fat-incr",
)
FAT_GAIN = 0.35
BUILD_RANGE = (-3.0, 3.0)


@dataclass(frozen=True)
class Population:
    """N registered bodies [N, 19158, 3] (metres, Y up, feet at y = 0, facing +Z) and how they were made."""

    vertices: np.ndarray
    sex: np.ndarray  # [N] "male" | "female"
    sliders: dict[str, np.ndarray]  # macro slider values per body
    seed: int


def _breakpoints(parts: list[dict]) -> list[tuple[float, str]]:
    """(slider value, label) at the ends of each part; rounding to 1/16 undoes macro.json's slack."""
    points: list[tuple[float, str]] = []
    for part in parts:
        for key_value, key_label in (("lowest", "low"), ("highest", "high")):
            value = min(max(round(part[key_value] * 16) / 16, 0.0), 1.0)
            if not points or points[-1][0] != value:
                points.append((value, part[key_label]))
    return points


def macro_weights(macro: dict, variable: str, values: np.ndarray) -> dict[str, np.ndarray]:
    """Per label, the linear-interpolation weight [N] of a macro variable at slider `values`."""
    points = _breakpoints(macro["macrotargets"][variable]["parts"])
    xs = np.array([p[0] for p in points])
    out: dict[str, np.ndarray] = {}
    for k, (_, label) in enumerate(points):
        hat = np.zeros(len(points))
        hat[k] = 1.0
        w = np.interp(values, xs, hat)
        if label:
            out[label] = out.get(label, 0) + w
    return out


def _combination_files(macro: dict, sliders: dict[str, np.ndarray], race: dict[str, np.ndarray]):
    """(target name, weight [N]) for every macro combination target, multilinear in its variables."""
    per_var = {v: macro_weights(macro, v, sliders[v]) for v in macro["macrotargets"]}
    per_var["race"] = race
    layouts = {
        "racegenderage": "macrodetails/{race}-{gender}-{age}",
        "genderagemuscleweight": "macrodetails/universal-{gender}-{age}-{muscle}-{weight}",
        "genderagemuscleweightproportions": "macrodetails/proportions/{gender}-{age}-{muscle}-{weight}-{proportions}",
        "genderagemuscleweightheight": "macrodetails/height/{gender}-{age}-{muscle}-{weight}-{height}",
        "genderagemuscleweightcupsizefirmness": "breast/{gender}-{age}-{muscle}-{weight}-{cupsize}-{firmness}",
    }
    for combo, variables in macro["combinations"].items():
        for labels in itertools.product(*(per_var[v].items() for v in variables)):
            name = layouts[combo].format(**{v: lab for v, (lab, _) in zip(variables, labels)})
            weight = np.prod([w for _, w in labels], axis=0)
            yield name, weight


def local_target_pairs(assets: Assets) -> list[tuple[str, str]]:
    """(decr, incr) target pairs of the local families; l-/r- sides share one amount (bodies stay
    near-symmetric), so a pair name is the left one with its right twin applied alongside."""
    names = set(assets.target_names)
    pairs = []
    for n in sorted(names):
        fam = n.split("/")[0]
        if fam not in LOCAL_FAMILIES or "-trans-" in n or "/r-" in n or "nipple" in n or "pregnant" in n:
            continue
        for lo, hi in (("-decr", "-incr"), ("-down", "-up"), ("-in", "-out")):
            if n.endswith(hi) and n[: -len(hi)] + lo in names:
                pairs.append((n[: -len(hi)] + lo, n))
    return pairs


def _mirrored(name: str) -> str | None:
    return name.replace("/l-", "/r-") if "/l-" in name else None


def _sample_sliders(rng: np.random.Generator, n: int) -> tuple[np.ndarray, dict[str, np.ndarray], dict]:
    male = rng.random(n) < 0.5
    sliders = {
        "gender": np.where(male, rng.uniform(0.85, 1.0, n), rng.uniform(0.0, 0.15, n)),
        "age": rng.uniform(*AGE_RANGE, n),
        "muscle": np.clip(rng.normal(0.5, 0.15, n), 0, 1),
        "weight": np.full(n, 0.5),
        "height": np.full(n, 0.5),
        "proportions": rng.uniform(0.3, 1.0, n),
        "cupsize": np.clip(rng.normal(0.5, 0.2, n), 0, 1),
        "firmness": np.clip(rng.normal(0.5, 0.2, n), 0, 1),
    }
    mix = rng.dirichlet(np.ones(len(RACES)) * 0.7, n)
    race = {r: mix[:, i] for i, r in enumerate(RACES)}
    return male, sliders, race


class _Blender:
    """Dense target matrix over the targets a population can touch, so N bodies are one matmul."""

    def __init__(self, assets: Assets, macro: dict, local_pairs: list[tuple[str, str]]):
        probe = {v: np.linspace(0, 1, 33) for v in macro["macrotargets"]}
        probe["age"] = np.linspace(AGE_RANGE[0], AGE_RANGE[1], 33)
        race = {r: np.full(33, 1 / 3) for r in RACES}
        available = set(assets.target_names)
        macro_names = sorted({name for name, w in _combination_files(macro, probe, race)
                              if name in available and np.any(w > 0)})
        local_names = sorted({n for pair in local_pairs for m in pair for n in (m, _mirrored(m)) if n in available})
        self.names = macro_names + local_names
        self.index = {n: i for i, n in enumerate(self.names)}
        self.dense = assets.dense_targets(self.names)  # [T, V*3] float32 metres
        self.base = assets.base_vertices().astype(np.float32).reshape(-1)

    def weights(self, macro: dict, sliders, race, local: np.ndarray, local_pairs) -> np.ndarray:
        """[N, T] blend weights: macro combinations plus signed local amounts (decr below 0)."""
        n = len(sliders["gender"])
        w = np.zeros((n, len(self.names)), dtype=np.float32)
        for name, weight in _combination_files(macro, sliders, race):
            if name in self.index:
                w[:, self.index[name]] += weight
        for k, (decr, incr) in enumerate(local_pairs):
            for target, amount in ((decr, np.maximum(-local[:, k], 0)), (incr, np.maximum(local[:, k], 0))):
                for name in (target, _mirrored(target)):
                    if name in self.index:
                        w[:, self.index[name]] += amount
        return w

    def bodies(self, w: np.ndarray) -> np.ndarray:
        """[N, V, 3] metres, feet on the floor (y = 0)."""
        v = (self.base + w @ self.dense).reshape(len(w), TOTAL_VERTEX_COUNT, 3).astype(np.float64)
        v[..., 1] -= v[:, :BODY_VERTEX_COUNT, 1].min(axis=1)[:, None]
        return v


def _survey_targets(rng: np.random.Generator, male: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    stature, mass = np.zeros(len(male)), np.zeros(len(male))
    for sex, sel in (("male", male), ("female", ~male)):
        s = ANSUR_II[sex]
        cov = [[s["stature_sd"] ** 2, s["corr"] * s["stature_sd"] * s["mass_sd"]],
               [s["corr"] * s["stature_sd"] * s["mass_sd"], s["mass_sd"] ** 2]]
        # Truncated at 2.5 SD: the MakeHuman sliders cannot reach the survey's far tails.
        draw = rng.multivariate_normal([s["stature_mean"], s["mass_mean"]], cov, size=int(sel.sum()))
        lo = np.array([s["stature_mean"], s["mass_mean"]]) - 2.5 * np.sqrt(np.diag(cov))
        hi = np.array([s["stature_mean"], s["mass_mean"]]) + 2.5 * np.sqrt(np.diag(cov))
        draw = np.clip(draw, lo, hi)
        stature[sel], mass[sel] = draw[:, 0], draw[:, 1]
    return stature, mass


def _build_direction(pairs: list[tuple[str, str]]) -> np.ndarray:
    """Local-amount direction [P] of one unit of build."""
    incr = [p[1] for p in pairs]
    return np.array([FAT_GAIN if name in FAT_TARGETS else 0.0 for name in incr])


def _apply_build(sliders: dict, local: np.ndarray, height: np.ndarray, build: np.ndarray, direction: np.ndarray):
    s = dict(sliders)
    s["height"] = np.clip(height, 0.0, 1.0)
    s["weight"] = np.clip(0.5 + 0.5 * build, 0.0, 1.0)
    return s, np.clip(local + build[:, None] * direction, -1.2, 1.2)


def sample_population(assets: Assets, measurements: MeasurementSet, count: int = 1000, seed: int = 0,
                      chunk: int = 250) -> Population:
    """`count` calibrated adult bodies, deterministic for a seed."""
    rng = np.random.default_rng(seed)
    macro = assets.macro()
    pairs = local_target_pairs(assets)
    blender = _Blender(assets, macro, pairs)
    direction = _build_direction(pairs)
    male, sliders, race = _sample_sliders(rng, count)
    local = np.clip(rng.normal(0, LOCAL_SD, (count, len(pairs))), -0.8, 0.8)
    stature, mass = _survey_targets(rng, male)
    height, build, scale = np.full(count, 0.5), np.zeros(count), np.ones(count)
    out = np.zeros((count, TOTAL_VERTEX_COUNT, 3))
    for lo in tqdm(range(0, count, chunk), desc="population", unit="chunk"):
        sl = slice(lo, min(lo + chunk, count))
        part = {k: v[sl] for k, v in sliders.items()}
        part_race = {k: v[sl] for k, v in race.items()}

        def bodies(h, b):
            s, loc = _apply_build(part, local[sl], h, b, direction)
            return blender.bodies(blender.weights(macro, s, part_race, loc, pairs))

        height[sl], build[sl], scale[sl] = _calibrate(bodies, measurements, stature[sl], mass[sl])
        out[sl] = bodies(height[sl], build[sl]) * scale[sl, None, None]
    final, _ = _apply_build(sliders, local, height, build, direction)
    final["build"] = build
    final["scale"] = scale
    return Population(out, np.where(male, "male", "female"), final, seed)


def _calibrate(bodies, ms: MeasurementSet, stature: np.ndarray, mass: np.ndarray):
    """(height slider, build, scale) per body meeting its survey stature and mass.

    Batched Newton steps with a finite-difference 2x2 Jacobian (probes step towards the interior,
    so a clamped slider still has a slope) solve the height slider and build. What the sliders
    cannot reach (the local length targets add up to +-15 cm, and the height slider is clamped) is
    removed by a uniform scale about the floor point, under which the build is re-solved for mass."""
    names = ["height", "weight"]
    goal = np.stack([stature, mass], axis=1)
    x = np.stack([np.full(len(stature), 0.5), np.zeros(len(stature))], axis=1)
    lo, hi = np.array([0.0, BUILD_RANGE[0]]), np.array([1.0, BUILD_RANGE[1]])
    base_step = np.array([0.01, 0.05])
    for _ in range(CALIBRATION_STEPS):
        f0 = ms.evaluate(bodies(x[:, 0], x[:, 1]), names)
        jac = np.zeros((len(stature), 2, 2))
        for j in range(2):
            step = np.where(x[:, j] > (lo[j] + hi[j]) / 2, -base_step[j], base_step[j])
            probe = x.copy()
            probe[:, j] += step
            jac[:, :, j] = (ms.evaluate(bodies(probe[:, 0], probe[:, 1]), names) - f0) / step[:, None]
        delta = np.linalg.solve(jac + 1e-9 * np.eye(2), (goal - f0)[..., None])[..., 0]
        x = np.clip(x + np.clip(delta, -0.5, 0.5), lo, hi)
    scale = np.ones(len(stature))
    for _ in range(MASS_STEPS):
        f0 = ms.evaluate(bodies(x[:, 0], x[:, 1]), names)
        scale = stature / f0[:, 0]
        step = np.where(x[:, 1] > 0, -base_step[1], base_step[1])
        mass0 = f0[:, 1] * scale**3
        mass1 = ms.evaluate(bodies(x[:, 0], x[:, 1] + step), names)[:, 1] * scale**3
        slope = (mass1 - mass0) / step
        x[:, 1] = np.clip(x[:, 1] + np.clip((mass - mass0) / np.where(np.abs(slope) > 1e-6, slope, 1e-6), -0.5, 0.5),
                          lo[1], hi[1])
    f0 = ms.evaluate(bodies(x[:, 0], x[:, 1]), names)
    return x[:, 0], x[:, 1], stature / f0[:, 0]


def summary(pop: Population, measurements: MeasurementSet) -> dict:
    """Per sex: count, and mean/SD of every measurement, with the ANSUR II comparison for stature/mass."""
    values = measurements.evaluate(pop.vertices)
    out = {}
    for sex in ("male", "female"):
        sel = pop.sex == sex
        if not sel.any():
            continue
        v = values[sel]
        row = {"count": int(sel.sum())}
        for k, name in enumerate(measurements.names):
            row[name] = {"mean": float(v[:, k].mean()), "sd": float(v[:, k].std())}
        s = ANSUR_II[sex]
        row["survey"] = {"height": {"mean": s["stature_mean"], "sd": s["stature_sd"]},
                         "weight": {"mean": s["mass_mean"], "sd": s["mass_sd"]}}
        out[sex] = row
    return out


def format_summary(table: dict) -> str:
    lines = ["sex     n     measurement        population mean (sd)   ANSUR II mean (sd)"]
    for sex, row in table.items():
        for name, stats in row.items():
            if name in ("count", "survey"):
                continue
            survey = row["survey"].get(name)
            ref = f"{survey['mean']:7.1f} ({survey['sd']:4.1f})" if survey else ""
            lines.append(f"{sex:7s} {row['count']:5d} {name:18s} {stats['mean']:8.1f} ({stats['sd']:5.1f})       {ref}")
    return "\n".join(lines)
