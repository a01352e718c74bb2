"""The `bodies` command line: make, measure, population preview, match, clips."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


def _bodies(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=300)


@pytest.mark.slow
@pytest.mark.parametrize("suffix", ["glb", "ply", "obj"])
def test_make_then_measure_round_trips(small_model_dir, tmp_path, suffix):
    out = tmp_path / f"body.{suffix}"
    made = _bodies("make", "--model", str(small_model_dir), "--measurements", '{"height": 172, "waist_girth": 85}',
                   "-o", str(out))
    assert made.returncode == 0, made.stderr
    report = json.loads(made.stdout)
    assert abs(report["residuals"]["height"]) < 0.2 and not report["warnings"]
    measured = _bodies("measure", str(out), "--model", str(small_model_dir))
    assert measured.returncode == 0, measured.stderr
    values = json.loads(measured.stdout)
    for name in ("height", "waist_girth", "hip_girth", "weight"):
        assert values[name] == pytest.approx(report["achieved"][name], abs=0.05), name


def test_make_with_sex_and_age(small_model_dir, tmp_path):
    out = tmp_path / "b.ply"
    made = _bodies("make", "--model", str(small_model_dir), "--measurements", '{"height": 165, "weight": 60}',
                   "--sex", "female", "--age", "35", "-o", str(out))
    assert made.returncode == 0, made.stderr
    report = json.loads(made.stdout)
    assert (report["sex"], report["age"], report["plausibility"]["prior"]) == ("female", 35.0, "female") and out.exists()
    bad = _bodies("make", "--model", str(small_model_dir), "--measurements", "{}", "--age", "10", "-o", str(out))
    assert bad.returncode == 2 and "years is outside the valid range" in bad.stderr


def test_make_rejects_bad_measurements(small_model_dir, tmp_path):
    bad = _bodies("make", "--model", str(small_model_dir), "--measurements", '{"height": 999}', "-o",
                  str(tmp_path / "b.ply"))
    assert bad.returncode == 2
    assert "outside the valid range" in bad.stderr and not (tmp_path / "b.ply").exists()


def test_make_strict_refuses_an_unmeetable_body(small_model, small_model_dir, tmp_path):
    (h_lo, _), (_, w_hi) = small_model.ranges["height"], small_model.ranges["waist_girth"]
    request = json.dumps({"height": h_lo, "waist_girth": w_hi, "hip_girth": small_model.ranges["hip_girth"][0]})
    out = tmp_path / "b.ply"
    lenient = _bodies("make", "--model", str(small_model_dir), "--measurements", request, "-o", str(out))
    assert lenient.returncode == 0 and json.loads(lenient.stdout)["warnings"]
    out.unlink()
    strict = _bodies("make", "--model", str(small_model_dir), "--measurements", request, "--strict", "-o", str(out))
    assert strict.returncode == 3 and "not met" in strict.stderr and not out.exists()


def test_measure_rejects_other_topology(small_model_dir, tmp_path):
    mesh = tmp_path / "cube.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    proc = _bodies("measure", str(mesh), "--model", str(small_model_dir))
    assert proc.returncode == 2 and "4 vertices" in proc.stderr


@pytest.mark.slow
def test_population_preview(tmp_path):
    png = tmp_path / "p.png"
    proc = _bodies("population", "--count", "4", "--seed", "1", "--preview", str(png))
    assert proc.returncode == 0, proc.stderr
    assert png.stat().st_size > 10_000 and "ANSUR II" in proc.stdout


def test_match_prints_the_mapping(mocap_dir):
    proc = _bodies("match", str(mocap_dir / "cmu_131_01.bvh"), "--rig", "game_engine")
    assert proc.returncode == 0, proc.stderr
    assert "thigh_l" in proc.stdout and "LeftHip" in proc.stdout


def test_clips_build_and_list(tmp_path):
    library = tmp_path / "clips"
    assert _bodies("clips", "build", "--library", str(library)).returncode == 0
    listed = _bodies("clips", "list", "--library", str(library))
    assert listed.returncode == 0 and "walk" in listed.stdout
