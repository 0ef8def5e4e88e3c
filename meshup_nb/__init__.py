"""meshup_nb: MeshUp (Blended Score Distillation mesh deformation) for Jupyter and the command line.

The public names load lazily, so ``import meshup_nb`` (and the CLI's start) stays fast.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "Mesh": "meshup_nb.mesh",
    "MeshError": "meshup_nb.mesh",
    "icosphere": "meshup_nb.mesh",
    "PoissonSolver": "meshup_nb.solver",
    "Cameras": "meshup_nb.render",
    "CameraConfig": "meshup_nb.render",
    "RenderConfig": "meshup_nb.render",
    "render": "meshup_nb.render",
    "sample_cameras": "meshup_nb.render",
    "ring_cameras": "meshup_nb.render",
    "Denoiser": "meshup_nb.guidance",
    "load_denoiser": "meshup_nb.registry",
    "register_loader": "meshup_nb.registry",
    "LoaderOptions": "meshup_nb.backend",
    "ModelProfile": "meshup_nb.backend",
    "GuidanceConfig": "meshup_nb.guidance",
    "BlendedScoreDistillation": "meshup_nb.guidance",
    "ROIAccumulator": "meshup_nb.roi",
    "ROIConfig": "meshup_nb.roi",
    "Localizer": "meshup_nb.roi",
    "Concept": "meshup_nb.concepts",
    "Deformer": "meshup_nb.deform",
    "DeformConfig": "meshup_nb.deform",
    "KeyframeSet": "meshup_nb.keyframes",
    "BlendSpace": "meshup_nb.keyframes",
    "simplex_grid": "meshup_nb.keyframes",
    "BernsteinField": "meshup_nb.blendfield",
    "ConstantJacobians": "meshup_nb.blendfield",
    "WeightSchedule": "meshup_nb.blendfield",
    "ShapePath": "meshup_nb.blendfield",
    "save_field": "meshup_nb.blendfield",
    "load_field": "meshup_nb.blendfield",
    "BlendField": "meshup_nb.blendfield",
    "FieldConfig": "meshup_nb.blendfield",
    "export_field_samples": "meshup_nb.field_export",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'meshup_nb' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
