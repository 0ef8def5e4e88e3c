"""The first-generation bundled model's ModelProfile: its word tokenizer's adapter and the
deformation, textual-inversion and LoRA defaults measured on it (MODEL_CARD.md)."""
from __future__ import annotations

from meshup_nb.backend import ModelProfile

__all__ = ["TINY_V1_DEFORM", "TINY_V1_PROFILE", "WordTokenizerAdapter"]


class WordTokenizerAdapter:
    """The bundled models' WordTokenizer: a fixed vocabulary whose reserved ``<conceptK>`` words
    are the slots learned tokens take (nothing is ever added to it)."""

    def __init__(self, text_encoder):
        self.tokenizer = text_encoder.tokenizer
        self.reserved = tuple(self.tokenizer.reserved_tokens)

    def ids(self, text: str, *, special: bool = True) -> list[int]:
        # encode pads to max_length, as the text encoder reads it; the padding id is 0
        ids = [int(i) for i in self.tokenizer.encode(text)]
        return ids if special else [i for i in ids if i != 0]

    def token_id(self, token: str) -> int:
        return self.tokenizer.index[token]

    def knows(self, token: str) -> bool:
        return token in self.tokenizer.index

    def add_token(self, token: str) -> int:
        if token not in self.reserved:
            raise ValueError(f"the bundled model can only learn its reserved tokens {self.reserved[0]} ... "
                             f"{self.reserved[-1]}, got {token!r}")
        return self.token_id(token)


# measured on the first generation; the second changes what was measured on it (models/tiny2/profile.py)
TINY_V1_DEFORM = {
    # official code's; measured here (icosphere -> "a cube", weights at 1.5k steps): lr 0.0025
    # still improving at 150 steps (rel. Chamfer 0.73); lr 0.005 collapsed to another shape by 150
    "lr": 0.0025,
    # 450 with the view curriculum below (MODEL_CARD.md: the cube reaches 0.523 at 450, 0.848 at 300)
    "iterations": 450,
    "reg_weight": 500.0,  # the official ratio; smooth, uncrumpled results at 32 px (measured)
    # the model's training views (elevation 0-60) first, then only views from above (30-60, the
    # profile's late_elevation): from a sphere, views from above reach the cube and side views the
    # cone, and this order reaches both (12500-step weights, 1280 faces: cube 0.523, cone 0.586; MODEL_CARD.md)
    "late_camera_from": 1 / 3,
    # its self-attention is not local (roi.py), so V_R gets a geodesic prior; 0.15 keeps
    # a flat V_R's mask within ~0.1 of the control vertices (threshold 0.8)
    "roi.proximity": 0.15,
    "grad_accum": 1,  # every bundled-model default here was measured with 8 renders per Adam step
    # measured here (icosphere 1280 faces -> "a cube", 150 steps, seed 0): "per_step" rel. Chamfer
    # 1.011, mean displacement 0.1202; "per_view" 0.8535, 0.1573. One short seed: kept, as every
    # other bundled default (450 steps, the view curriculum) was measured with one t per step
    "guidance.timesteps": "per_step",
    # the reduction every bundled-model ROI measurement here (proximity 0.15 above, MODEL_CARD.md)
    # was taken with; "sum" favours the vertices the top-biased cameras see most often
    "roi.reduction": "mean",
}

# the loader fills in camera, the training views of the weights it loads (config.json)
TINY_V1_PROFILE = ModelProfile(
    "tiny-v1", TINY_V1_DEFORM,
    inversion_steps=400,  # measured here: held-out loss flat after ~100
    lora_iterations=150,  # the paper's source-LoRA count
    lora_lr=1e-3,  # here, untuned: loss 0.015 -> 0.010 in 60 iterations
    late_elevation=(30.0, 60.0), tokenizer=WordTokenizerAdapter, bundled=True,
    summary="the first-generation bundled model: defaults measured on it (models/tiny/MODEL_CARD.md)")
