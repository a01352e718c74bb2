"""The default scan set: registered adult bodies blended from MakeHuman's CC0 targets, calibrated
to the ANSUR II survey.

Each body is the base mesh plus (1) macro targets blended multilinearly as `macro.json` defines
(gender, age, muscle, weight, height, proportions, cup size, firmness, and the african/asian/
caucasian mix) and (2) local targets (torso, hip, stomach, buttocks, breast, legs, arms, neck, pelvis).

Calibration, per sex: every body gets a target vector of the survey's 11 measurements drawn from
its joint distribution (`survey.sample_people`: a Gaussian copula, widened to BMI 16-50), and its
height, weight and muscle sliders and local amounts are solved for it (`calibrate.solve`), starting from
and pulled towards a random draw of the sliders. The population's measurements therefore follow the
survey's marginals and correlations, and so does the PCA model trained on it: a refine from height
and weight returns about E[girths | height, weight] of real people, not of MakeHuman's defaults.
Ages are drawn over 18-90 years (the survey has none: the age slider only varies the shape).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from service.body.assets import BODY_VERTEX_COUNT, TOTAL_VERTEX_COUNT, Assets
from service.body.measure import MeasurementSet
from service.training.calibrate import LocalGradient, Unknowns, solve
from service.training.survey import load_survey, sample_people

# MakeHuman age slider: 0.1875 = 11 years, 0.5 = 25 years, 1 = 90 years.
AGE_YEARS = (18.0, 90.0)
RACES = ("african", "asian", "caucasian")
LOCAL_FAMILIES = ("torso", "hip", "stomach", "buttocks", "breast", "legs", "arms", "neck", "pelvis")
LOCAL_SD = 0.3  # slider amount SD of the local draw (clipped at +-0.8): visible but plausible variation
LOCAL_BOX = 1.0  # the solved local amounts stay within MakeHuman's slider range
# Heavier people carry fat on abdomen, hips and thighs together, so the prior of a body whose
# target BMI is high is shifted along this "build" direction (FAT_GAIN per unit of build,
# BUILD_PER_BMI units per BMI point above BUILD_BMI): the solver then meets the targets near a body
# fat in proportion instead of inflating whichever target is cheapest. The upper arm is left to the
# macro sliders (no survey target holds it): with the arm in the build too, arms ran 3-5 cm above
# the NHANES arm circumference at BMI 30-40 and 3 cm below it at BMI 20.
FAT_TARGETS = (
    "torso/torso-scale-depth-incr", "torso/torso-scale-horiz-incr", "torso/measure-waist-circ-incr",
    "hip/hip-scale-depth-incr", "hip/hip-scale-horiz-incr",
    "buttocks/buttocks-volume-incr", "legs/l-upperleg-fat-incr", "legs/measure-thigh-circ-incr",
    "legs/l-lowerleg-fat-incr",
)
FAT_GAIN = 0.35
BUILD_BMI, BUILD_PER_BMI, BUILD_RANGE = 24.0, 0.12, (-1.0, 2.5)
# The macro sliders solved per body: the survey's own axes, and muscle, without which MakeHuman
# has no fat body (at average muscle its max-weight targets add ~6 kg; min muscle and max weight
# make its designed obese shape, fat on belly, hips, thighs and arms together).
SOLVED_MACRO = ("height", "weight", "muscle")
MUSCLE_SD = 0.15  # of the draw, and the solve's prior SD on muscle
CHUNK = 125  # bodies per solve: bounds the vertex-gradient memory (~1 GB)


@dataclass(frozen=True)
class Population:
    """N registered bodies [N, 19158, 3] (metres, Y up, feet at y = 0, facing +Z) and how they were made."""

    vertices: np.ndarray
    sex: np.ndarray  # [N] "male" | "female"
    age: np.ndarray  # [N] years
    sliders: dict[str, np.ndarray]  # macro slider values per body
    local: np.ndarray  # [N, P] solved local amounts
    targets: np.ndarray  # [N, M] the survey vector each body was solved for (survey.names order)
    measured: np.ndarray  # [N, M] what the body measures on those names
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


LAYOUTS = {
    "racegenderage": "macrodetails/{race}-{gender}-{age}",
    "genderagemuscleweight": "macrodetails/universal-{gender}-{age}-{muscle}-{weight}",
    "genderagemuscleweightproportions": "macrodetails/proportions/{gender}-{age}-{muscle}-{weight}-{proportions}",
    "genderagemuscleweightheight": "macrodetails/height/{gender}-{age}-{muscle}-{weight}-{height}",
    "genderagemuscleweightcupsizefirmness": "breast/{gender}-{age}-{muscle}-{weight}-{cupsize}-{firmness}",
}


def combination_files(macro: dict, sliders: dict[str, np.ndarray], race: dict[str, np.ndarray]):
    """(target name, weight [N]) for every macro combination target, multilinear in its variables."""
    per_var = {v: macro_weights(macro, v, sliders[v]) for v in macro["macrotargets"]}
    per_var["race"] = race
    for combo, variables in macro["combinations"].items():
        for labels in itertools.product(*(per_var[v].items() for v in variables)):
            name = LAYOUTS[combo].format(**{v: lab for v, (lab, _) in zip(variables, labels)})
            weight = np.prod([w for _, w in labels], axis=0)
            yield name, weight


def reachable_combinations(macro: dict) -> set[str]:
    """Every combination target some slider setting of the population weights: the product of each
    variable's labels over its own range (a joint sweep of all variables would miss the off-diagonal
    corners, e.g. max weight at min height, and so blend those bodies without them)."""
    probe = {v: np.linspace(0, 1, 33) for v in macro["macrotargets"]}
    probe["age"] = np.linspace(*age_slider(np.array(AGE_YEARS)), 33)
    labels = {v: [lab for lab, w in macro_weights(macro, v, probe[v]).items() if np.any(w > 0)] for v in probe}
    labels["race"] = list(RACES)
    return {LAYOUTS[combo].format(**dict(zip(variables, chosen)))
            for combo, variables in macro["combinations"].items()
            for chosen in itertools.product(*(labels[v] for v in variables))}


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


def age_slider(years: np.ndarray) -> np.ndarray:
    """MakeHuman's age slider for ages in years (piecewise linear: 11 -> 0.1875, 25 -> 0.5, 90 -> 1)."""
    return np.interp(years, [11.0, 25.0, 90.0], [0.1875, 0.5, 1.0])


def _sample_sliders(rng: np.random.Generator, male: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray], dict]:
    """(age in years, macro sliders, race mix) of a random draw; height and weight start mid-range,
    muscle at its draw."""
    n = len(male)
    years = rng.uniform(*AGE_YEARS, n)
    sliders = {
        "gender": np.where(male, rng.uniform(0.85, 1.0, n), rng.uniform(0.0, 0.15, n)),
        "age": age_slider(years),
        "muscle": np.clip(rng.normal(0.5, MUSCLE_SD, n), 0, 1),
        "weight": np.full(n, 0.5),
        "height": np.full(n, 0.5),
        "proportions": rng.uniform(0.3, 1.0, n),
        "cupsize": np.clip(rng.normal(0.5, 0.2, n), 0, 1),
        "firmness": np.clip(rng.normal(0.5, 0.2, n), 0, 1),
    }
    mix = rng.dirichlet(np.ones(len(RACES)) * 0.7, n)
    return years, sliders, {r: mix[:, i] for i, r in enumerate(RACES)}


class _Blender:
    """Dense target matrix over the targets a population can touch, so N bodies are one matmul."""

    def __init__(self, assets: Assets, macro: dict, local_pairs: list[tuple[str, str]]):
        available = set(assets.target_names)
        macro_names = sorted(reachable_combinations(macro) & available)
        local_names = sorted({n for pair in local_pairs for m in pair for n in (m, _mirrored(m)) if n in available})
        self.names = macro_names + local_names
        self.index = {n: i for i, n in enumerate(self.names)}
        self.dense = assets.dense_targets(self.names)  # [T, V*3] float32 metres
        self.base = assets.base_vertices().astype(np.float32).reshape(-1)

    def weights(self, macro: dict, sliders, race, local: np.ndarray, local_pairs) -> np.ndarray:
        """[N, T] blend weights: macro combinations plus signed local amounts (decr below 0)."""
        n = len(sliders["gender"])
        w = np.zeros((n, len(self.names)), dtype=np.float32)
        for name, weight in combination_files(macro, sliders, race):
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


    def pair_deltas(self, pairs: list[tuple[str, str]]) -> tuple[np.ndarray, np.ndarray]:
        """[P, V*3] dense deltas of one unit of each local amount above 0 (incr) and below 0 (decr)."""
        def delta(name: str) -> np.ndarray:
            rows = [self.index[n] for n in (name, _mirrored(name)) if n in self.index]
            return self.dense[rows].sum(axis=0)

        return np.stack([delta(i) for _, i in pairs]), np.stack([delta(d) for d, _ in pairs])


def _build_direction(pairs: list[tuple[str, str]]) -> np.ndarray:
    """Local-amount direction [P] of one unit of build."""
    return np.array([FAT_GAIN if incr in FAT_TARGETS else 0.0 for _, incr in pairs])


def _unknowns(pairs: list[tuple[str, str]]) -> Unknowns:
    """Height and weight sliders in [0, 1] with a weak prior (they are the survey's own axes), muscle
    pulled towards its draw, then the local amounts, pulled towards their draw with its SD."""
    p = len(pairs)
    return Unknowns(macro=len(SOLVED_MACRO), lo=np.r_[0.0, 0.0, 0.0, np.full(p, -LOCAL_BOX)],
                    hi=np.r_[1.0, 1.0, 1.0, np.full(p, LOCAL_BOX)], sd=np.r_[1.0, 1.0, MUSCLE_SD, np.full(p, LOCAL_SD)])


def _targets(rng: np.random.Generator, male: np.ndarray) -> np.ndarray:
    """[N, M] survey vectors drawn per sex (survey.names order)."""
    survey = load_survey()
    out = np.zeros((len(male), len(survey.names)))
    for sex, sel in (("male", male), ("female", ~male)):
        out[sel] = sample_people(survey.by_sex[sex], rng, int(sel.sum()))
    return out


def _prior(rng: np.random.Generator, targets: np.ndarray, muscle: np.ndarray, pairs: list[tuple[str, str]]) -> np.ndarray:
    """x0 [N, 3 + P]: mid height and weight, the drawn muscle, local draw shifted along the build
    direction by target BMI."""
    names = load_survey().names
    h, w = targets[:, names.index("height")], targets[:, names.index("weight")]
    build = np.clip((w / (h / 100) ** 2 - BUILD_BMI) * BUILD_PER_BMI, *BUILD_RANGE)
    local = np.clip(rng.normal(0, LOCAL_SD, (len(targets), len(pairs))), -0.8, 0.8)
    local = np.clip(local + build[:, None] * _build_direction(pairs), -LOCAL_BOX, LOCAL_BOX)
    return np.concatenate([np.full((len(targets), 2), 0.5), muscle[:, None], local], axis=1)


def sample_population(assets: Assets, measurements: MeasurementSet, count: int = 1000, seed: int = 0,
                      chunk: int = CHUNK) -> Population:
    """`count` adult bodies calibrated to the survey, deterministic for a seed. `measurements`
    (defined on a reference body) are the tape the targets are met with."""
    rng = np.random.default_rng(seed)
    macro = assets.macro()
    pairs = local_target_pairs(assets)
    blender = _Blender(assets, macro, pairs)
    male = rng.random(count) < 0.5
    years, sliders, race = _sample_sliders(rng, male)
    targets = _targets(rng, male)
    x0 = _prior(rng, targets, sliders["muscle"], pairs)
    names = list(load_survey().names)
    gradient = LocalGradient(measurements, names, *blender.pair_deltas(pairs), blender.bodies(np.zeros((1, len(blender.names))))[0])
    x, measured = np.zeros_like(x0), np.zeros_like(targets)
    out = np.zeros((count, TOTAL_VERTEX_COUNT, 3))
    for lo in tqdm(range(0, count, chunk), desc="population", unit="chunk"):
        sl = slice(lo, min(lo + chunk, count))
        part = {k: v[sl] for k, v in sliders.items()}
        part_race = {k: v[sl] for k, v in race.items()}

        def bodies(xs: np.ndarray, rows: np.ndarray) -> np.ndarray:
            s = {**{k: v[rows] for k, v in part.items()}, **dict(zip(SOLVED_MACRO, xs.T))}
            mix = {k: v[rows] for k, v in part_race.items()}
            return blender.bodies(blender.weights(macro, s, mix, xs[:, len(SOLVED_MACRO):], pairs))

        x[sl], measured[sl] = solve(bodies, gradient, targets[sl], x0[sl], _unknowns(pairs))
        out[sl] = bodies(x[sl], np.arange(sl.stop - sl.start))
    final = {**sliders, **dict(zip(SOLVED_MACRO, x.T))}
    return Population(out, np.where(male, "male", "female"), years, final, x[:, len(SOLVED_MACRO):], targets,
                      measured, seed)


def summary(pop: Population, measurements: MeasurementSet) -> dict:
    """Per sex: count, and mean/SD of every measurement, with the ANSUR II mean/SD where it has one."""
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
        s = load_survey().by_sex[sex]
        row["survey"] = {n: {"mean": float(m), "sd": float(d)} for n, m, d in zip(s.names, s.mean, s.sd)}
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
