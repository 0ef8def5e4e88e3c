"""Guidance: one denoiser interface, attention processors, SDS and Blended Score Distillation."""
from meshup_nb.guidance.attention import (
    BLEND_POINTS,
    AttentionControl,
    BlendPoint,
    controlled_attention,
    install_attention,
)
from meshup_nb.guidance.attention_variants import (
    ATTENTION_VARIANTS,
    AttentionRecorder,
    ControlledAttnAddedKVProcessor2_0,
    ControlledAttnProcessor,
    ControlledAttnProcessor2_0,
    UnsupportedAttentionError,
    attention_layers,
    attention_variant,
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
    load_pretrained,
)

__all__ = [
    "ATTENTION_VARIANTS",
    "AttentionControl",
    "AttentionRecorder",
    "BLEND_POINTS",
    "BlendPoint",
    "BlendedScoreDistillation",
    "BranchPredictions",
    "CLIPTextEncoder",
    "ControlledAttnAddedKVProcessor2_0",
    "ControlledAttnProcessor",
    "ControlledAttnProcessor2_0",
    "Denoiser",
    "GuidanceConfig",
    "GuidanceOutput",
    "MODEL_IDS",
    "T5TextEncoder",
    "TextEncoder",
    "UnsupportedAttentionError",
    "WeightsNotFoundError",
    "attention_layers",
    "attention_variant",
    "controlled_attention",
    "install_attention",
    "load_denoiser",
    "load_pretrained",
    "validate_weights",
]


def __getattr__(name: str):
    # load_denoiser's home is meshup_nb.registry, above guidance and the models it loads; the old
    # import path `from meshup_nb.guidance import load_denoiser` resolves to it on first use
    if name == "load_denoiser":
        from meshup_nb.registry import load_denoiser

        return load_denoiser
    raise AttributeError(f"module 'meshup_nb.guidance' has no attribute {name!r}")
