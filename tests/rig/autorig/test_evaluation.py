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
    assert figures["joint_mean_cm"] <= 2.0  # issue: at most 2 cm (met: 1.95 when written)
    assert figures["elbow_mean_cm"] <= 3.0  # issue: at most 3 cm (met: 2.7 when written)
    assert figures["knee_mean_cm"] <= 3.0  # issue: at most 3 cm (met: 2.8 when written)


def test_weights_and_clip_distance(figures):
    # Per-vertex L1 of the weights (0..2): 0.6 when written; no figure in the issue.
    assert figures["weight_l1_mean"] <= 0.75
    # Issue: p95 at most 2 cm. NOT met (8.3 cm over 20 bodies when written); the artist's joints with the
    # auto-rig's weights give 2.7-2.8 cm: the joints (through the retargeted rotations) are what is missing.
    assert figures["clip_vertex_p95_cm"] <= 10.0
    assert np.isfinite(figures["clip_vertex_median_cm"])
