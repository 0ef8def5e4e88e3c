"""The 3D region-of-interest map of localised control (paper, "Localized Control").

Per concept with control vertices: the self-attention rows of the control vertices' pixels,
averaged over layers, give a 2D ROI R_m per view; P^-1 splats R_m onto the vertices and the
splats accumulate over iterations into V_R; min-max normalising and thresholding (0.8) gives the
3D mask, which is rasterised back into every view (R'_m) to mask that concept's cross-attention.

An optional proximity prior (``ROIAccumulator.set_prior``, built by ``proximity_prior``) multiplies
V_R by a geodesic falloff around the control vertices. It is off for IF/SD (the paper has none) and
on for the bundled model, whose self-attention is not local: measured on icosphere renders, the
mean attention that control pixels give to their own region over what they give to the rest of the
object is 0.8-1.2 at every layer and timestep, so V_R alone is flat over the visible surface.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.sparse.csgraph import dijkstra

from meshup_nb.mesh import edge_length_graph
from meshup_nb.render import Cameras, rasterize_vertex_field, splat_to_vertices

__all__ = ["ROIConfig", "ROIAccumulator", "roi_from_attention_rows", "proximity_prior"]


@dataclass
class ROIConfig:
    threshold: float = 0.8  # paper: th = 0.8
    # "sum" is the paper's V_R = sum_m P^-1(R_m); "mean" divides by how often each vertex was
    # seen, so vertices that face the camera more often are not favoured.
    reduction: str = "mean"
    roi_resolution: int = 32  # least size R_m is formed at before splatting; finer captured grids raise it (here)

    def __post_init__(self) -> None:
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"ROI threshold must be in (0, 1), got {self.threshold}")
        if self.reduction not in ("sum", "mean"):
            raise ValueError(f"ROI reduction must be 'sum' or 'mean', got {self.reduction!r}")


def roi_from_attention_rows(rows: dict[str, torch.Tensor], resolution: int) -> torch.Tensor:
    """Average captured self-attention rows over control pixels and layers into one 2D map per view.

    rows : {layer name: (B, K, h*w)} rows of the K control pixels at that layer (each row sums to 1);
           layers may have different h*w (square maps). Returns (B, resolution, resolution).
    """
    if not rows:
        raise ValueError("no self-attention rows were captured; check the capture layers")
    maps = []
    for name, r in rows.items():
        side = int(round(r.shape[-1] ** 0.5))
        if side * side != r.shape[-1]:
            raise ValueError(f"layer {name}: attention row length {r.shape[-1]} is not a square map")
        m = r.float().mean(dim=1).view(-1, 1, side, side)
        # rows sum to 1 over h*w: rescale so maps of different resolutions weigh the same
        m = F.interpolate(m * (side * side), size=(resolution, resolution), mode="bilinear", align_corners=False)
        maps.append(m[:, 0])
    return torch.stack(maps).mean(dim=0)


class ROIAccumulator:
    """V_R for C concepts over N vertices: sums (C,N) and visibility counts (C,N)."""

    def __init__(self, n_vertices: int, n_concepts: int, config: ROIConfig | None = None, device=None):
        self.config = config or ROIConfig()
        self.sums = torch.zeros(n_concepts, n_vertices, dtype=torch.float64, device=device)
        self.counts = torch.zeros_like(self.sums)
        self.updates = torch.zeros(n_concepts, dtype=torch.long, device=device)
        self.priors = torch.ones_like(self.sums)

    def set_prior(self, concept: int, prior) -> None:
        """Multiply concept's V_R by a fixed per-vertex prior (N,) in [0, 1] (see proximity_prior)."""
        self._check_concept(concept)
        prior = torch.as_tensor(prior, dtype=self.priors.dtype, device=self.priors.device)
        if prior.shape != self.priors.shape[1:]:
            raise ValueError(f"ROI prior has shape {tuple(prior.shape)}, expected ({self.priors.shape[1]},): one value per vertex")
        self.priors[concept] = prior

    @property
    def n_concepts(self) -> int:
        return self.sums.shape[0]

    def add(self, concept: int, roi_maps: torch.Tensor, V: torch.Tensor, faces: torch.Tensor, cameras: Cameras) -> None:
        """Splat per-view 2D ROI maps (B,h,w) of one concept onto the vertices and accumulate."""
        self._check_concept(concept)
        sums, counts = splat_to_vertices(roi_maps.detach(), V.detach(), faces, cameras)
        self.sums[concept] += sums.to(self.sums)
        self.counts[concept] += counts.to(self.counts)
        self.updates[concept] += 1

    def raw(self, concept: int) -> torch.Tensor:
        """(N,) V_R before normalisation (per the configured reduction)."""
        self._check_concept(concept)
        v = self.sums[concept] if self.config.reduction == "sum" else self.sums[concept] / self.counts[concept].clamp(min=1)
        return v * self.priors[concept]

    def normalized(self, concept: int) -> torch.Tensor:
        """(N,) min-max normalised V_R in [0, 1]; all zeros before the first update.

        The min and max are taken over the vertices seen at least once: a never-seen vertex (raw 0)
        would otherwise set the minimum and lift every seen vertex of a flat map over the threshold.
        Never-seen vertices map to 0."""
        v = self.raw(concept)
        seen = self.counts[concept] > 0
        if not bool(seen.any()):
            return torch.zeros_like(v)
        lo, hi = v[seen].min(), v[seen].max()
        if float(hi - lo) <= 0:
            return seen.to(v.dtype)
        return torch.where(seen, (v - lo) / (hi - lo), torch.zeros_like(v)).clamp_(0.0, 1.0)

    def vertex_mask(self, concept: int) -> torch.Tensor:
        """(N,) bool: vertices whose normalised ROI reaches the threshold."""
        if int(self.updates[concept]) == 0:
            raise RuntimeError(f"the ROI map of concept {concept} has no updates yet; run some steps first")
        return self.normalized(concept) >= self.config.threshold

    def face_mask(self, concept: int, faces: torch.Tensor) -> torch.Tensor:
        """(F,) bool: faces whose mean vertex ROI reaches the threshold (for the masked re-solve)."""
        if int(self.updates[concept]) == 0:
            raise RuntimeError(f"the ROI map of concept {concept} has no updates yet; run some steps first")
        return self.normalized(concept)[faces].mean(dim=1) >= self.config.threshold

    def view_masks(self, concept: int, V: torch.Tensor, faces: torch.Tensor, cameras: Cameras, resolution: int) -> torch.Tensor:
        """(B,res,res) the 3D mask rasterised into each view (R'_m), consistent across views."""
        field = self.vertex_mask(concept).to(V.dtype)
        return rasterize_vertex_field(field, V.detach(), faces, cameras, resolution).clamp_(0.0, 1.0)

    def state_dict(self) -> dict:
        return {"sums": self.sums.clone(), "counts": self.counts.clone(), "updates": self.updates.clone(),
                "priors": self.priors.clone()}

    def load_state_dict(self, state: dict) -> None:
        for key in ("sums", "counts", "updates", "priors"):
            if key == "priors" and key not in state:
                continue  # saved before priors existed: keep the ones set from the config
            if state[key].shape != getattr(self, key).shape:
                raise ValueError(f"ROI state {key} has shape {tuple(state[key].shape)}, expected "
                                 f"{tuple(getattr(self, key).shape)}: was it saved for another mesh?")
            getattr(self, key).copy_(state[key])

    def _check_concept(self, concept: int) -> None:
        if not 0 <= concept < self.n_concepts:
            raise IndexError(f"concept index {concept} out of range for {self.n_concepts} concepts")


def proximity_prior(vertices: np.ndarray, faces: np.ndarray, control, radius: float) -> np.ndarray:
    """(N,) exp(-d^2 / (2 radius^2)) with d the geodesic distance (along mesh edges) to the nearest
    control vertex: 1 on the control vertices, 0 on components without one.

    vertices (N,3), faces (F,3), control : vertex ids, radius > 0 in the vertices' units."""
    if radius <= 0:
        raise ValueError(f"ROI proximity radius must be > 0, got {radius}")
    control = np.asarray(control, dtype=np.int64)
    if control.size == 0:
        raise ValueError("ROI proximity prior needs at least one control vertex")
    d = dijkstra(edge_length_graph(vertices, faces), directed=False, indices=np.unique(control), min_only=True)
    return np.exp(-0.5 * (d / radius) ** 2)  # inf -> 0
