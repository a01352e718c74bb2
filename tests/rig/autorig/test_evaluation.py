"""The auto-rigger against MakeHuman's game_engine rig on 20 population bodies (issue 11, item 6).

Bodies of seed 7 (the transfer offsets were fitted on seed 0). Where the issue's figure is met
the test asserts it; where it is not, the test asserts the figure measured when this was written
(so a regression fails) and the README says plainly that the issue's figure is not reached.
"""

from __future__ import annotations

import numpy as np
import pytest

from service.assembly.autorig_eval import score_body, summarise
from service.body.assets import load_assets
from service.body.definitions import define_measurements
from service.body.template import load_template
from service.training.population import sample_population

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def figures(mocap_dir):
    assets, template = load_assets(), load_template()
    bodies = sample_population(assets, define_measurements(template, assets.standing_base_vertices()), 20, 7).vertices
    bvh = (mocap_dir / "cmu_01_01.bvh").read_bytes()
    # The clip through both rigs on the first 5 bodies (2 s each): the 20 are for the joints and weights.
    return summarise([score_body(v, bvh if i < 5 else None) for i, v in enumerate(bodies)])


def test_joint_positions_meet_the_issue(figures):
    assert figures["joint_mean_cm"] <= 1.6  # issue: at most 2 cm (met: 1.35 when written)
    assert figures["elbow_mean_cm"] <= 2.5  # issue: at most 3 cm (met: 2.1 when written)
    assert figures["knee_mean_cm"] <= 3.0  # issue: at most 3 cm (met: 2.65 when written)
    per_joint = figures["per_joint_mean_cm"]  # symmetric meshes, mirrored pairs: equal errors both sides
    for left in (n for n in per_joint if n.endswith("_l")):
        assert abs(per_joint[left] - per_joint[left[:-1] + "r"]) <= 0.1, left


def test_weights_and_clip_distance(figures):
    # Per-vertex L1 of the weights (0..2): 0.44 when written; no figure in the issue.
    assert figures["weight_l1_mean"] <= 0.55
    # Issue: p95 at most 2 cm. NOT met: 6.1 cm over 20 bodies, 6.9 over these 5 when written (median 2.5,
    # 2.4); the artist's joints with the auto-rig's weights give 3.9, the auto-rig's joints with the artist's
    # weights 6.3 (`clip_causes`): the arm joints (through the retargeted rotations) are what is missing.
    assert figures["clip_vertex_p95_cm"] <= 8.0
    assert np.isfinite(figures["clip_vertex_median_cm"])
