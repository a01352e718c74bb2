"""The measurement sets the forests are trained on (shared by the trainer and its report)."""

from __future__ import annotations

REFERENCE_SIX = ["height", "chest_girth", "waist_girth", "hip_girth", "leg_length", "shoulder_girth"]
INPUT_SETS = {"reference6": REFERENCE_SIX, "reference6_weight": REFERENCE_SIX + ["weight"]}
FOREST_SET = "reference6"  # the reference's inputs for the forest and linear tables
REFINE_SET = "reference6_weight"  # refinement targets: the six plus weight

__all__ = ["REFERENCE_SIX", "INPUT_SETS", "FOREST_SET", "REFINE_SET"]
