"""The second-generation bundled model's ModelProfile: the first generation's, with what was
measured again on this model (MODEL_CARD.md)."""
from __future__ import annotations

import dataclasses

from meshup_nb.models.tiny.profile import TINY_V1_DEFORM, TINY_V1_PROFILE

__all__ = ["TINY2_PROFILE"]

# measured on the 10,050-step weights (MODEL_CARD.md, "Deformation at 10,050 steps"): icosphere(4),
# cube / cone / capsule at 300 steps, relative Chamfer 0.717 / 0.873 / 0.814 against 1.513 / 0.777 /
# 0.767 with the first generation's table (the best worst word of 9 settings)
TINY2_DEFORM = {
    **TINY_V1_DEFORM,
    "iterations": 300, "reg_weight": 2000.0, "lr": 0.0075,
    # its self-attention is local enough for the paper's ROI: the top cap as control, 150 steps,
    # no prior: leakage 0.0068, mask IoU 0.8431 (with 0.15: 0.0078, 1.0)
    "roi.proximity": 0.0,
    # measured on the shipped 16,000-step weights (MODEL_CARD.md, "Deformation defaults on the
    # shipped weights"): icosphere(4) -> cube / cone / capsule, 300 steps, rel. Chamfer cube 0.3902,
    # cone 0.1075 with guidance 25 and the training views throughout, against 0.5596, 0.3939 with
    # guidance 10 and tiny-v1's switch to views from above (which leaves the cube's bottom, seen only
    # edge-on, round)
    "guidance.guidance_scale": 25.0,
    "late_camera_from": 1.0,
}

# the loaders fill in camera, the training views of the weights they load (config.json)
TINY2_PROFILE = dataclasses.replace(
    TINY_V1_PROFILE, name="tiny2", deform=TINY2_DEFORM, late_elevation=None,
    summary="the second-generation bundled model: defaults measured on it (models/tiny2/MODEL_CARD.md)")
