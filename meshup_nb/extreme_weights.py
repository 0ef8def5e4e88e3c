"""The paper's extreme-weight rule, for numbers and pixel by pixel.

Paper supplement (localisation details): when one weight is extreme, 1 - max(w) < 0.2, the
low-weight targets' localised cross-attention gets almost no signal and the blend turns unstable,
so those targets get the inverse-mask term. With painted weights (meshup_nb.painted) every pixel
has its own weights: the rule is applied at each pixel p with w(p), so a map that is extreme in one
region and even in another gets the term in the first region only.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

# 1 - max(w) < 0.2 (paper); weights given in decimal (0.8) are a few ulps off, so the comparison
# allows for that: (0.8, 0.2) is not extreme, although in floats 1 - 0.8 = 0.19999999999999996
INVERSE_MASK_GAP = 0.2
GAP_TOLERANCE = 1e-9

__all__ = ["INVERSE_MASK_GAP", "GAP_TOLERANCE", "is_extreme", "low_extreme_pixels", "any_partial_low_pixels"]


def is_extreme(weights: Sequence[float]) -> bool:
    """Whether numbers ``weights`` are extreme: 1 - max(w) < 0.2 (strict, as the paper's)."""
    return 1.0 - max(weights) < INVERSE_MASK_GAP - GAP_TOLERANCE


def _stacked(pixel_weights: Sequence[torch.Tensor],
             size: tuple[int, int] | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(w (n,B,h,w) float of per-concept (B,H,W) weights resized to ``size`` (nearest) if given,
    top (B,h,w) the largest weight at each pixel, extreme (B,h,w) bool: 1 - top < 0.2 there)."""
    w = torch.stack([p.float() for p in pixel_weights])
    if size is not None and tuple(w.shape[-2:]) != tuple(size):
        w = F.interpolate(w, size=size, mode="nearest")
    top = w.max(dim=0).values
    return w, top, 1.0 - top < INVERSE_MASK_GAP - GAP_TOLERANCE


def low_extreme_pixels(pixel_weights: Sequence[torch.Tensor], concept: int,
                       size: tuple[int, int] | None = None) -> torch.Tensor:
    """(B,h,w) bool: the pixels where the weights are extreme and ``concept`` is below the largest
    weight there, i.e. where it gets the inverse-mask term. pixel_weights : per concept (B,H,W)."""
    w, top, extreme = _stacked(pixel_weights, size)
    return extreme & (w[concept] < top)


def any_partial_low_pixels(pixel_weights: Sequence[torch.Tensor], concepts) -> bool:
    """Whether some pixel is extreme with one of ``concepts`` weighted above 0 but below the largest
    weight there: the only pixels where the inverse-mask term's source-LoRA map changes a mask."""
    w, top, extreme = _stacked(pixel_weights, None)
    return any(bool((extreme & (w[ci] > 0) & (w[ci] < top)).any()) for ci in concepts)
