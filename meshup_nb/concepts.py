"""Concepts a mesh is deformed towards: text now; images and meshes become text tokens.

A concept is what a target branch of Blended Score Distillation is conditioned on. An image
concept (textual inversion) and a mesh concept (DreamBooth-LoRA) both end up as a prompt holding a
learned token, so the Deformer only ever sees prompts plus, for mesh concepts, adapters to load.
Weights are not part of a concept: the same concepts are blended at many weights (keyframes).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Concept", "as_concepts"]


@dataclass
class Concept:
    """One target of the blend.

    prompt : the text the target branch is conditioned on ("a cube", "a <concept0>").
    control : (K,) int vertex ids where this concept should appear (None: everywhere).
    kind : "text" | "image" | "mesh" (how the prompt's token was obtained).
    name : short label for plots and file names.
    """

    prompt: str
    control: np.ndarray | None = None
    kind: str = "text"
    name: str = ""
    extras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.prompt, str) or not self.prompt.strip():
            raise ValueError(f"a concept needs a non-empty prompt, got {self.prompt!r}")
        if self.kind not in ("text", "image", "mesh"):
            raise ValueError(f"concept kind must be 'text', 'image' or 'mesh', got {self.kind!r}")
        if self.control is not None:
            control = np.unique(np.asarray(self.control).astype(np.int64).ravel())
            if control.size == 0:
                raise ValueError(f"concept {self.prompt!r}: the control vertex set is empty; pass None for global")
            self.control = control
        if not self.name:
            self.name = self.prompt.removeprefix("a ").removeprefix("an ")

    @property
    def localized(self) -> bool:
        return self.control is not None

    def check_control(self, n_vertices: int) -> None:
        if self.control is not None and (self.control.min() < 0 or self.control.max() >= n_vertices):
            bad = self.control[(self.control < 0) | (self.control >= n_vertices)]
            raise ValueError(
                f"concept {self.prompt!r}: control vertex ids {bad[:5].tolist()} are out of range for a "
                f"mesh with {n_vertices} vertices (valid ids are 0..{n_vertices - 1})"
            )


def as_concepts(items) -> list[Concept]:
    """Accept Concept objects or plain prompt strings."""
    if isinstance(items, (str, Concept)):
        items = [items]
    concepts = [c if isinstance(c, Concept) else Concept(str(c)) for c in items]
    if not concepts:
        raise ValueError("at least one concept is needed")
    return concepts
