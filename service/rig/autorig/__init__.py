"""Auto-rigging of any humanoid mesh (Pinocchio: Baran and Popovic 2007), one pure function a stage.

volume (signed distance grid) -> medial (interior graph) -> embed (discrete embedding, branch and
bound) -> refine (continuous refinement) -> transfer (a full rig's joints) -> heat (bone-heat skin);
`pipeline` chains them, `specs` holds our rigs as targets.
"""

from service.rig.autorig.embed import NotHumanoid
from service.rig.autorig.medial import NoInterior
from service.rig.autorig.pipeline import AutoRig, RigSpec, autorig, embed_human

__all__ = ["AutoRig", "RigSpec", "autorig", "embed_human", "NotHumanoid", "NoInterior"]
