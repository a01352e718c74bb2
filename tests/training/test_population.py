"""Population sampler, PCA and scan loading."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from service.body.assets import BODY_VERTEX_COUNT, TOTAL_VERTEX_COUNT, load_assets
from service.body.definitions import define_measurements
from service.body.template import load_template
from service.training.pca import fit_pca
from service.training.population import (AGE_YEARS, age_slider, combination_files, macro_weights,
                                         reachable_combinations, sample_population)
from service.training.survey import load_survey
from service.training.scans import ScanError, load_scans


@pytest.fixture(scope="module")
def pop():
    assets = load_assets()
    return sample_population(assets, define_measurements(load_template(), assets.standing_base_vertices()),
                             count=24, seed=3)


def test_population_shape_units_and_floor(pop):
    assert pop.vertices.shape == (24, TOTAL_VERTEX_COUNT, 3)
    assert np.allclose(pop.vertices[:, :BODY_VERTEX_COUNT, 1].min(axis=1), 0.0)
    heights = np.ptp(pop.vertices[:, :BODY_VERTEX_COUNT, 1], axis=1)
    assert np.all((heights > 1.4) & (heights < 2.1))
    assert set(pop.sex) == {"male", "female"}
    nose_forward = pop.vertices[:, :BODY_VERTEX_COUNT, 2].max(axis=1) > 0  # toes/face point to +Z
    assert nose_forward.all()


def test_population_meets_its_survey_targets(pop):
    """Each body was solved for a survey vector; most measurements land within 1 cm (1 kg)."""
    names = load_survey().names
    assert pop.targets.shape == pop.measured.shape == (24, len(names))
    err = np.abs(pop.measured - pop.targets)
    assert np.median(err) < 0.5
    assert np.mean(err <= 1.0) > 0.8
    assert np.all((pop.age >= AGE_YEARS[0]) & (pop.age <= AGE_YEARS[1]))
    np.testing.assert_allclose(pop.sliders["age"], age_slider(pop.age))
    female = pop.sex == "female"
    hip, shoulder = names.index("hip_girth"), names.index("shoulder_girth")
    ratio = pop.measured[:, hip] / pop.measured[:, shoulder]
    assert ratio[female].mean() > ratio[~female].mean()  # women: hips wide relative to shoulders


def test_age_slider_follows_makehuman():
    np.testing.assert_allclose(age_slider(np.array([11.0, 25.0, 90.0, 57.5])), [0.1875, 0.5, 1.0, 0.75])


@pytest.mark.slow
def test_population_is_deterministic_and_varied(pop):
    assets = load_assets()
    again = sample_population(assets, define_measurements(load_template(), assets.standing_base_vertices()),
                              count=24, seed=3)
    np.testing.assert_array_equal(again.vertices, pop.vertices)
    assert np.std(pop.vertices, axis=0).max() > 0.01


def test_macro_weights_interpolate():
    macro = load_assets().macro()
    w = macro_weights(macro, "age", np.array([0.5, 0.75, 1.0]))
    np.testing.assert_allclose(w["young"], [1, 0.5, 0])
    np.testing.assert_allclose(w["old"], [0, 0.5, 1])
    h = macro_weights(macro, "height", np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(h["minheight"], [1, 0, 0])
    np.testing.assert_allclose(h["maxheight"], [0, 0, 1])


def test_blend_holds_every_combination_a_body_weights():
    """Off-diagonal corners too (max muscle at min weight, max weight at min height): a joint sweep
    of all sliders once missed 310 of the 504 combination targets."""
    assets = load_assets()
    macro = assets.macro()
    rng = np.random.default_rng(0)
    n = 200
    sliders = {v: rng.choice([0.0, 0.25, 0.5, 0.75, 1.0], n) for v in macro["macrotargets"]}
    sliders["age"] = age_slider(rng.uniform(*AGE_YEARS, n))
    race = {r: np.full(n, 1 / 3) for r in ("african", "asian", "caucasian")}
    weighted = {name for name, w in combination_files(macro, sliders, race) if np.any(w > 0)}
    assert weighted & set(assets.target_names) <= reachable_combinations(macro)
    assert "macrodetails/universal-male-young-maxmuscle-minweight" in reachable_combinations(macro)


def test_pca_reconstructs_exactly(pop):
    space = fit_pca(pop.vertices)
    weights = space.encode(pop.vertices.astype(np.float64))
    recon = space.decode(weights)
    assert np.abs(recon - pop.vertices).max() < 1e-5
    assert np.all(np.diff(space.sd) <= 1e-6)
    assert space.explained_variance_ratio.sum() == pytest.approx(1.0)


def _write_scans(folder, bodies, scale=1.0):
    template = load_template()
    faces = template.triangles
    for i, b in enumerate(bodies):
        trimesh.Trimesh(b * scale, faces, process=False).export(folder / f"scan_{i:02d}.ply")


def test_scans_load_with_unit_detection_and_alignment(pop, tmp_path):
    _write_scans(tmp_path, pop.vertices[:4], scale=100.0)
    bodies, names, faces = load_scans(tmp_path, align=True)
    assert faces is None  # hm08 scans: the template's topology
    assert names[0] == "scan_00.ply" and bodies.shape == (4, TOTAL_VERTEX_COUNT, 3)
    np.testing.assert_allclose(bodies[0], pop.vertices[0], atol=1e-5)


@pytest.mark.parametrize("problem", ["count", "nan", "empty", "few", "unreadable"])
def test_scan_errors_name_the_file(pop, tmp_path, problem):
    if problem == "empty":
        with pytest.raises(ScanError, match="no .obj or .ply"):
            load_scans(tmp_path)
        return
    _write_scans(tmp_path, pop.vertices[: 2 if problem == "few" else 3])
    if problem == "count":
        trimesh.Trimesh(pop.vertices[0][:100], [[0, 1, 2]], process=False).export(tmp_path / "scan_09.ply")
        match = r"scan_09.ply: 100 vertices, but scan_00.ply has 19158"
    elif problem == "nan":
        (tmp_path / "scan_09.obj").write_text("v nan 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\n")
        match = "scan_09.obj"
    elif problem == "few":
        match = "at least 3"
    else:
        (tmp_path / "scan_09.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n")
        match = "scan_09.ply"
    with pytest.raises(ScanError, match=match):
        load_scans(tmp_path)
