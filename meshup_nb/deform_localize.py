"""What a Deformer shows of its Localizer (roi.py): read-only views the Deformer inherits, so the
Deformer class itself holds the optimisation."""
from __future__ import annotations

__all__ = ["LocalizerViews"]


def _localizer_view(name: str, doc: str) -> property:
    """A read-only property forwarding to the Localizer's attribute ``name``."""
    return property(lambda self: getattr(self.localizer, name), doc=doc)


class LocalizerViews:
    """Localisation state of :class:`meshup_nb.deform.Deformer`, as its Localizer holds it."""

    source_lora = _localizer_view("source_lora", "The attached source LoRA the ROI's rows are captured from, or "
                                                 "None.")
    localized = _localizer_view("localized", "Indices (list[int]) of the concepts with control vertices.")
    roi = _localizer_view("roi", "V_R of every concept (the Localizer's ROIAccumulator).")
    uses_final_masked_solve = _localizer_view("uses_final_masked_solve", "Whether the result is re-solved with J "
                                              "outside the 3D mask reset to I (a single localised target).")
    uses_attention_masks = _localizer_view("uses_attention_masks", "Whether the guidance's cross-attention is "
                                           "masked by the concepts' R'_m.")
    uses_inverse_mask = _localizer_view("uses_inverse_mask", "Whether this step's weights are extreme, 1 - max(w) "
                                        "< 0.2, so the low-weight targets get the inverse-mask term (paper supplement).")
