"""Guidance: one denoiser interface, attention processors, SDS and Blended Score Distillation."""
from meshup_nb.guidance.attention import (
    AttentionControl,
    ControlledAttnProcessor,
    attention_layers,
    average_attention_rows,
    controlled_attention,
)
from meshup_nb.guidance.bsd import (
    BlendedScoreDistillation,
    BranchPredictions,
    GuidanceConfig,
    GuidanceOutput,
    validate_weights,
)
from meshup_nb.guidance.denoiser import (
    MODEL_IDS,
    CLIPTextEncoder,
    Denoiser,
    T5TextEncoder,
    TextEncoder,
    WeightsNotFoundError,
    load_denoiser,
)

__all__ = [
    "AttentionControl",
    "BlendedScoreDistillation",
    "BranchPredictions",
    "CLIPTextEncoder",
    "ControlledAttnProcessor",
    "Denoiser",
    "GuidanceConfig",
    "GuidanceOutput",
    "MODEL_IDS",
    "T5TextEncoder",
    "TextEncoder",
    "WeightsNotFoundError",
    "attention_layers",
    "average_attention_rows",
    "controlled_attention",
    "load_denoiser",
    "validate_weights",
]
