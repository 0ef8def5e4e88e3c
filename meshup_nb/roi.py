"""The 3D region-of-interest map of localised control (paper, "Localized Control"): ``Localizer``
owns a run's localisation from control vertices to masks; ``ROIAccumulator`` holds V_R.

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

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from meshup_nb.config import check_fields
from meshup_nb.extreme_weights import any_partial_low_pixels, is_extreme, low_extreme_pixels
from meshup_nb.geodesic import GeodesicMethod, SurfaceDistance
from meshup_nb.render import (
    Cameras,
    Fragments,
    fine_enough_for_visibility,
    rasterize_vertex_field,
    splat_to_vertices,
    vertex_pixel_map,
)

__all__ = ["ROIConfig", "ROIAccumulator", "CaptureTargets", "LocalizePlan", "Localizer", "roi_from_attention_rows",
           "proximity_prior"]


@dataclass(frozen=True)
class ROIConfig:
    """Localised control (paper, "Localized Control"): the 3D ROI map V_R and how it masks."""

    threshold: float = 0.8  # paper: th = 0.8
    # "sum" is the paper's V_R = sum_m P^-1(R_m); "mean" divides by how often each vertex was
    # seen, so vertices that face the camera more often are not favoured. None: the denoiser's
    # default (IF/SD "sum": paper; bundled model "mean": deform_config.denoiser_defaults)
    reduction: Literal["sum", "mean"] | None = None
    # what masks the cross-attention: "3d" the accumulated 3D map rasterised into each view (R'_m,
    # paper); "2d" each view's own 2D ROI R_m, thresholded (the paper's 3D-ROI ablation, supplement)
    mask_source: Literal["3d", "2d"] = "3d"
    # R'_m's edges: "soft" interpolates the 0/1 vertex mask across the faces on its border (values
    # in between; here, so the mask does not jump by whole faces between steps); "binary" rounds it (paper)
    mask_edges: Literal["soft", "binary"] = "soft"
    roi_resolution: int = 32  # least size R_m is formed at (to splat, or as a "2d" mask); finer captured grids raise it
    # geodesic falloff (sigma, in units of the normalised mesh's longest side) multiplied into V_R
    # around the control vertices; 0: off (paper). None: the denoiser's default (deform_config.denoiser_defaults)
    proximity: float | None = None
    # how that distance is measured (meshup_nb.geodesic): "heat" follows the surface, "edges" (edge
    # Dijkstra, the measurements behind proximity=0.15 were made with it) overestimates by 5-10%
    proximity_geodesic: Literal["heat", "exact", "edges"] = "heat"
    warmup: float = 0.25  # fraction of iterations V_R accumulates before masks are applied: here
    inverse_mask_weight: float = 0.8  # paper supplement (w_lora); 0: off. See Localizer.cross_attention_mask
    final_masked_solve: Literal["auto", "always", "never"] = "auto"  # "auto": single localised target (paper)
    # outside the mask: "fixed" holds the vertices at the source exactly (measured drift 0); "identity"
    # is the paper's J = I re-solve in least squares (outside/inside displacement 0.41 measured)
    masked_solve_outside: Literal["fixed", "identity"] = "fixed"

    def __post_init__(self) -> None:
        check_fields(self)
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"ROI threshold must be in (0, 1), got {self.threshold}")
        if self.roi_resolution < 1:
            raise ValueError(f"roi_resolution must be >= 1, got {self.roi_resolution}")
        if not 0.0 <= self.inverse_mask_weight <= 1.0:
            raise ValueError(f"inverse_mask_weight must be in [0, 1] (0: off), got {self.inverse_mask_weight}")
        if self.proximity is not None and self.proximity < 0:
            raise ValueError(f"proximity must be >= 0 (0: off), got {self.proximity}")
        if not 0.0 <= self.warmup < 1.0:
            raise ValueError(f"warmup is a fraction of the iterations in [0, 1), got {self.warmup}")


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
        self.config = config or ROIConfig(reduction="mean")  # the default before it became per denoiser
        self.sums = torch.zeros(n_concepts, n_vertices, dtype=torch.float64, device=device)
        self.counts = torch.zeros_like(self.sums)
        self.updates = torch.zeros(n_concepts, dtype=torch.long, device=device)
        self.priors = torch.ones_like(self.sums)

    def set_prior(self, concept: int, prior) -> None:
        """Multiply concept's V_R by a fixed per-vertex prior (N,) in [0, 1] (see proximity_prior)."""
        self._check_concept(concept)
        prior = torch.as_tensor(prior, dtype=self.priors.dtype, device=self.priors.device)
        if prior.shape != self.priors.shape[1:]:
            raise ValueError(f"ROI prior has shape {tuple(prior.shape)}, expected ({self.priors.shape[1]},): "
                             "one value per vertex")
        self.priors[concept] = prior

    @property
    def n_concepts(self) -> int:
        return self.sums.shape[0]

    def add(self, concept: int, roi_maps: torch.Tensor, V: torch.Tensor, faces: torch.Tensor, cameras: Cameras,
            fragments: Fragments | None = None) -> None:
        """Splat per-view 2D ROI maps (B,h,w) of one concept onto the vertices and accumulate.
        fragments : these views' render, reused for visibility (see render.splat_to_vertices)."""
        self._check_concept(concept)
        sums, counts = splat_to_vertices(roi_maps.detach(), V.detach(), faces, cameras, fragments)
        self.sums[concept] += sums.to(self.sums)
        self.counts[concept] += counts.to(self.counts)
        self.updates[concept] += 1

    def has_updates(self, concept: int) -> bool:
        """Whether concept's V_R has had an update (a step that saw its control vertices)."""
        return int(self.updates[concept]) > 0

    def raw(self, concept: int) -> torch.Tensor:
        """(N,) V_R before normalisation (per the configured reduction)."""
        self._check_concept(concept)
        if self.config.reduction is None:
            raise ValueError("ROIConfig.reduction is None (the denoiser's default): resolve the config first "
                             "(deform_config.denoiser_defaults), or give 'sum' or 'mean'")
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
        return self._updated_map(concept) >= self.config.threshold

    def face_mask(self, concept: int, faces: torch.Tensor) -> torch.Tensor:
        """(F,) bool: faces whose mean vertex ROI reaches the threshold (for the masked re-solve)."""
        return self._updated_map(concept)[faces].mean(dim=1) >= self.config.threshold

    def _updated_map(self, concept: int) -> torch.Tensor:
        """normalized(concept); RuntimeError before its first update, when it has no mask."""
        if not self.has_updates(concept):
            raise RuntimeError(f"the ROI map of concept {concept} has no updates yet; run some steps first")
        return self.normalized(concept)

    def view_masks(self, concept: int, V: torch.Tensor, faces: torch.Tensor, cameras: Cameras, resolution: int,
                   fragments: Fragments | None = None) -> torch.Tensor:
        """(B,res,res) the 3D mask rasterised into each view (R'_m), consistent across views.
        fragments : these views' render (reused where its size is a multiple of ``resolution``)."""
        field = self.vertex_mask(concept).to(V.dtype)
        with torch.no_grad():
            mask = rasterize_vertex_field(field, V.detach(), faces, cameras, resolution,
                                          fragments=fragments).clamp_(0.0, 1.0)
        return (mask >= 0.5).to(mask.dtype) if self.config.mask_edges == "binary" else mask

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


@dataclass
class CaptureTargets:
    """The pixels whose self-attention rows one step captures, for every localised concept.

    pixels : (B,K) long flat indices into the UNet input grid (resolution^2), -1 where the control
    vertex is hidden; slices : {concept: its columns of ``pixels``} (its control vertices, in order)."""

    pixels: torch.Tensor
    slices: dict[int, slice]


@dataclass
class LocalizePlan:
    """What localisation gives one step's guidance call (``Localizer.before_guidance``), and keeps
    for ``Localizer.after_guidance``.

    masks : per concept its cross-attention mask R'_m (B,res,res) or None, or None when no mask
    applies at this step; capture_pixels : (B,K) the pixels whose self-attention rows the guidance
    call captures, or None (nothing is localised, or the rows come from a pass of their own);
    binary_masks : the masks are binary regions (``roi.mask_edges="binary"``). The rest is the
    step's own: its capture targets (None: no concept is localised), rows captured before the
    call, and the vertices, cameras, fragments, renders and (t, noise) draw they belong to."""

    masks: list[torch.Tensor | None] | None = None
    capture_pixels: torch.Tensor | None = None
    binary_masks: bool = False
    capture: CaptureTargets | None = None
    rows: dict[str, torch.Tensor] | None = None
    V: torch.Tensor | None = None
    cameras: Cameras | None = None
    fragments: Fragments | None = None
    images: torch.Tensor | None = None
    draw: tuple | None = None


class Localizer:
    """Localised control of one run (paper, "Localized Control"), from control vertices to masks.

    Per step, two calls around the guidance call: ``before_guidance`` maps the localised concepts'
    control vertices to pixels (P, ``capture_targets``), runs the passes that must precede the
    call (the 2D-ROI ablation's rows, the source LoRA's cross-attention map) and, once the warm-up
    is over, renders each concept's 3D mask into the views (R'_m, ``attention_masks``, with the
    inverse-mask term for a low-weight target); ``after_guidance`` takes the captured
    self-attention rows (the guidance call's, or the source LoRA's) and ``accumulate`` weights
    them by visibility, averages them into one 2D ROI R_m per view and splats it into V_R (P^-1).
    With one localised target, ``final_face_mask`` selects the faces the final masked solve keeps.
    Given the step's fragments, P, the masks and (where fine enough) the splat reuse them instead
    of rasterising again.

    vertices (N,3), faces (F,3) : the normalised source mesh; controls : per concept None or its
    control vertex ids; weights : the run's blend weights (validated); config : a resolved
    ROIConfig (``proximity`` not None); resolution : the UNet input grid (Denoiser.model_resolution);
    iterations : the run's planned steps (the warm-up is a fraction of them); passes : the run's
    ``meshup_nb.localize_passes.LocalizePasses`` (the source LoRA, if any, is theirs), needed by
    ``before_guidance`` / ``after_guidance`` only.
    """

    def __init__(self, vertices: np.ndarray, faces: torch.Tensor, controls: Sequence[np.ndarray | None],
                 weights: Sequence[float], config: ROIConfig, *, resolution: int, device=None,
                 iterations: int | None = None, passes=None):
        if config.proximity is None:
            raise ValueError("ROIConfig.proximity is None (the denoiser's default): resolve the config first "
                             "(deform_config.denoiser_defaults), or give a value (0: off)")
        if config.reduction is None:
            raise ValueError("ROIConfig.reduction is None (the denoiser's default): resolve the config first "
                             "(deform_config.denoiser_defaults), or give 'sum' or 'mean'")
        if len(weights) != len(controls):
            raise ValueError(f"got {len(weights)} weights for {len(controls)} concepts")
        self.config = config
        self.faces = faces
        self.weights = [float(w) for w in weights]
        self.resolution = int(resolution)
        self.pixel_weights: list[torch.Tensor] | None = None  # this step's, set by before_guidance
        self.controls = [None if c is None else torch.as_tensor(np.asarray(c), dtype=torch.long, device=device)
                         for c in controls]
        self.localized = [i for i, c in enumerate(self.controls) if c is not None]
        self.iterations, self.passes = iterations, passes
        self.roi = ROIAccumulator(len(vertices), len(controls), config, device=device)
        if config.proximity > 0:
            for ci in self.localized:
                self.roi.set_prior(ci, proximity_prior(vertices, faces.cpu().numpy(), controls[ci], config.proximity,
                                                       method=config.proximity_geodesic))

    @property
    def n_concepts(self) -> int:
        return len(self.controls)

    @property
    def mapped(self) -> list[int]:
        """The localised concepts whose V_R has had an update (they have a 3D mask)."""
        return [ci for ci in self.localized if self.roi.has_updates(ci)]

    def map_masks(self, step: int) -> dict[int, torch.Tensor]:
        """{concept: (N,) float 0/1 its thresholded 3D mask (ROIAccumulator.vertex_mask)} for the
        localised concepts that have one at ``step``: past the warm-up, with a V_R update. A painted
        map is multiplied by it (meshup_nb.painted); empty during the warm-up."""
        if self.iterations is None or step < int(self.config.warmup * self.iterations):
            return {}
        return {ci: self.roi.vertex_mask(ci).float() for ci in self.mapped}

    @property
    def source_lora(self):
        """The source LoRA the ROI's rows are captured from (paper: sharper maps), or None."""
        return None if self.passes is None else self.passes.source_lora

    def set_weights(self, weights: Sequence[float]) -> None:
        """The blend weights of the coming step (a blend field trains each step at its own w): the
        inverse-mask condition, which targets get its term, and the passes' blending branch read them."""
        self.weights = [float(w) for w in weights]
        if self.passes is not None:
            self.passes.weights = list(self.weights)

    # ---- one step ---------------------------------------------------------------------------------
    def before_guidance(self, V: torch.Tensor, cameras: Cameras, fragments: Fragments | None, images: torch.Tensor,
                        draw, step: int, pixel_weights: Sequence[torch.Tensor] | None = None) -> LocalizePlan:
        """What step ``step``'s guidance call needs: V (N,3) its vertices, cameras and fragments
        its render, images (B,3,H,W) the renders, draw its (t, noise) (BlendedScoreDistillation.draw),
        which every pass here shares. pixel_weights : a painted step's per-concept (B,res,res)
        weights (None: the numbers ``weights``); the inverse-mask rule then holds per pixel."""
        self.pixel_weights = None if pixel_weights is None else list(pixel_weights)
        V = V.detach()
        capture = self.capture_targets(V, cameras, fragments)  # control vertices -> pixels (P)
        if capture is None:
            return LocalizePlan()
        if self.passes is None or self.iterations is None:
            raise ValueError("before_guidance needs the run's passes= and iterations= (give them to Localizer)")
        active = self.masks_active(step, self.iterations)
        # "2d": this step's own R_m mask its call, so their rows come from a pass before it
        rows = self.passes.pre_rows(images, draw, capture.pixels) if active and self.masks_need_rows else None
        source_maps = None
        if self.source_lora is not None and active and self._source_maps_matter(capture):
            source_maps = self.passes.source_maps(images, draw)  # for the paper's inverse-mask term
        masks = self._masks(V, cameras, fragments, rows, capture, source_maps) if active else None
        in_call = rows is None and self.source_lora is None
        return LocalizePlan(masks, capture.pixels if in_call else None, self.config.mask_edges == "binary", capture,
                            rows, V, cameras, fragments, images, draw)

    def after_guidance(self, plan: LocalizePlan, result) -> None:
        """V_R += P^-1(R_m) from the step's rows: those captured before the call, the source
        LoRA's, or the guidance call's own (``result.attention_rows``, a GuidanceOutput's)."""
        if plan.capture is None:
            return
        rows = plan.rows
        if rows is None:
            rows = (self.passes.source_rows(plan.images, plan.draw, plan.capture.pixels)
                    if self.source_lora is not None else result.attention_rows)
        if rows:
            self.accumulate(rows, plan.capture, plan.V, plan.cameras, plan.fragments)

    @property
    def uses_attention_masks(self) -> bool:
        """Several targets, some localised: each localised target's cross-attention is masked."""
        return self.n_concepts > 1 and bool(self.localized)

    @property
    def uses_final_masked_solve(self) -> bool:
        """One localised target (paper; ``final_masked_solve="auto"``): J outside the mask is reset."""
        mode = self.config.final_masked_solve
        if mode == "auto":
            return self.n_concepts == 1 and bool(self.localized)
        return mode == "always" and bool(self.localized)

    @property
    def uses_inverse_mask(self) -> bool:
        """Whether this step's weights are extreme, 1 - max(w) < 0.2, so the low-weight targets get
        the inverse-mask term (paper supplement; strict, meshup_nb.extreme_weights); painted: at a pixel."""
        if self.config.inverse_mask_weight <= 0:
            return False
        if self.pixel_weights is not None:  # painted: the rule per pixel (meshup_nb.extreme_weights)
            return any(low_extreme_pixels(self.pixel_weights, ci).any() for ci in range(self.n_concepts))
        return is_extreme(self.weights)

    def masks_active(self, step: int, iterations: int) -> bool:
        """Whether ``step`` is past the warm-up in which V_R accumulates without masking."""
        return self.uses_attention_masks and step >= int(self.config.warmup * iterations)

    def capture_targets(self, V: torch.Tensor, cameras: Cameras, fragments: Fragments | None = None) -> CaptureTargets | None:
        """P of every localised concept's control vertices, or None when no concept is localised.

        V : (N,3) the step's vertices; fragments : the step's render of them (reused for visibility
        instead of rasterising again)."""
        if not self.localized:
            return None
        P = vertex_pixel_map(V.detach(), self.faces, cameras, self.resolution, fragments=fragments)
        parts, slices, start = [], {}, 0
        for ci in self.localized:
            ids = self.controls[ci]
            parts.append(P[:, ids])
            slices[ci] = slice(start, start + len(ids))
            start += len(ids)
        return CaptureTargets(torch.cat(parts, dim=1), slices)

    @property
    def masks_need_rows(self) -> bool:
        """Whether masks come from this step's own 2D ROIs (``mask_source="2d"``): the step's
        self-attention rows must then be captured before the masked guidance call."""
        return self.config.mask_source == "2d" and self.uses_attention_masks

    def needs_source_maps(self, step: int, iterations: int, capture: CaptureTargets | None = None) -> bool:
        """Whether this step's masks read the source LoRA's cross-attention map (the inverse-mask
        term, cross_attention_mask): past the warm-up, for a target below the largest weight that
        has a weight (a target at 0 is not run) and gets a mask this step (a V_R, or with
        ``mask_source="2d"`` a place in ``capture``). Otherwise its UNet pass would be wasted."""
        return self.masks_active(step, iterations) and self._source_maps_matter(capture)

    def _source_maps_matter(self, capture: CaptureTargets | None) -> bool:
        """needs_source_maps past the warm-up."""
        if not self.uses_inverse_mask:
            return False
        if self.config.mask_source == "2d":
            masked = set() if capture is None else set(capture.slices)
        else:
            masked = set(self.mapped)
        if self.pixel_weights is not None:
            return any_partial_low_pixels(self.pixel_weights, sorted(masked))
        top = max(self.weights)
        return any(0.0 < self.weights[ci] < top for ci in masked)

    def attention_masks(self, step: int, iterations: int, V: torch.Tensor, cameras: Cameras,
                        fragments: Fragments | None = None, *, rows: dict[str, torch.Tensor] | None = None,
                        capture: CaptureTargets | None = None,
                        source_maps: torch.Tensor | None = None) -> list[torch.Tensor | None] | None:
        """Per concept its cross-attention mask (B,res,res) or None (not localised, or V_R still
        empty); None for the whole list when no mask applies at this step (one target, warm-up).
        fragments : the step's render, reused for every concept's mask (see view_masks).
        rows, capture : this step's captured self-attention rows {layer: (B,K,h,w)} and their
        targets, required with ``mask_source="2d"`` (masks_need_rows), where they give the masks.
        source_maps : (B,res,res) the source LoRA's cross-attention map of its token
        (localize_passes.source_cross_attention), for the paper's inverse-mask term (cross_attention_mask)."""
        if not self.masks_active(step, iterations):
            return None
        return self._masks(V, cameras, fragments, rows, capture, source_maps)

    def _masks(self, V, cameras, fragments, rows, capture, source_maps) -> list[torch.Tensor | None]:
        """attention_masks past the warm-up."""
        if self.config.mask_source == "2d":
            if rows is None or capture is None:
                raise ValueError("roi.mask_source='2d' masks with this step's own 2D ROIs: pass rows= and capture= "
                                 "(the step's captured self-attention rows)")
            return [self.cross_attention_mask(ci, V, cameras, fragments, rows=rows, capture=capture,
                                              source_maps=source_maps)
                    if ci in capture.slices else None for ci in range(self.n_concepts)]
        mapped = self.mapped
        return [self.cross_attention_mask(ci, V, cameras, fragments, source_maps=source_maps)
                if ci in mapped else None for ci in range(self.n_concepts)]

    def view_roi_masks(self, concept: int, rows: dict[str, torch.Tensor], capture: CaptureTargets) -> torch.Tensor:
        """(B,res,res) the per-view 2D ROI R_m of one concept, min-max normalised per view and
        thresholded (the paper's ablation without the 3D ROI); zeros in views where none of its
        control vertices is visible. rows : {layer: (B,K,h,w)} captured for ``capture``."""
        per_layer, views = self._visible_rows(concept, rows, capture)
        maps = roi_from_attention_rows(per_layer, self._roi_resolution(rows))  # (B,r,r)
        flat = maps.flatten(1)
        lo, hi = flat.min(1, keepdim=True).values, flat.max(1, keepdim=True).values
        normalized = ((flat - lo) / (hi - lo).clamp(min=1e-12)).view_as(maps)
        mask = (normalized >= self.config.threshold).float() * views.float()[:, None, None].to(maps.device)
        return F.interpolate(mask[:, None], size=(self.resolution, self.resolution), mode="nearest")[:, 0]

    def cross_attention_mask(self, concept: int, V: torch.Tensor, cameras: Cameras,
                             fragments: Fragments | None = None, *, rows: dict[str, torch.Tensor] | None = None,
                             capture: CaptureTargets | None = None,
                             source_maps: torch.Tensor | None = None) -> torch.Tensor:
        """(B,h,w) R'_m of one concept, plus the stabilising inverse-mask term where it applies.
        With ``rows`` and ``capture`` (``mask_source="2d"``) the base mask is the per-view R_m
        (view_roi_masks) instead of the rasterised 3D mask.

        The inverse-mask term (paper supplement; when 1 - max(w) < 0.2, for the targets below the
        largest weight): with ``source_maps`` A (B,res,res), the cross-attention map of the UNet
        fine-tuned on the source (the source LoRA), the mask becomes R'_m + w_lora (~R'_m) A, as
        the paper adds w_lora x the ~R'_m-masked cross-attention of that UNet. Without a source
        LoRA (fallback, this project's): R'_m + w_lora (~R'_m), i.e. outside its ROI the target
        keeps w_lora of its own attention; on IF's joint softmax that barely suppresses it."""
        if rows is not None:
            mask = self.view_roi_masks(concept, rows, capture).to(V.device)
        else:
            mask = self.roi.view_masks(concept, V, self.faces, cameras, self.resolution, fragments)
        if self.pixel_weights is not None:  # painted: where this concept is low at an extreme pixel
            where = low_extreme_pixels(self.pixel_weights, concept, tuple(mask.shape[-2:])).to(mask)
            applies = bool(where.any())
        else:
            where, applies = 1.0, self.uses_inverse_mask and self.weights[concept] < max(self.weights)
        if self.config.inverse_mask_weight > 0 and applies:
            outside = 1.0 - mask
            if source_maps is not None:
                outside = outside * source_maps.to(mask)
            mask = mask + self.config.inverse_mask_weight * where * outside
        return mask

    @staticmethod
    def _visible_rows(concept: int, rows: dict[str, torch.Tensor], capture: CaptureTargets):
        """({layer: (B,K,h*w)} one concept's rows, (B,) bool views where one of its control
        vertices is visible). A hidden control vertex contributes nothing in a view; the visible
        ones are reweighted to keep the view's total."""
        sl = capture.slices[concept]
        visible = capture.pixels[:, sl] >= 0  # (B,K)
        weights = visible.float() / visible.float().sum(1, keepdim=True).clamp(min=1)
        per_layer = {name: r[:, sl].flatten(2).float() * weights[:, :, None].to(r.device) * weights.shape[1]
                     for name, r in rows.items()}
        return per_layer, visible.any(dim=1)

    def _roi_resolution(self, rows: dict[str, torch.Tensor]) -> int:
        """The side R_m is formed at: the finest captured grid at least (SD-1.5's self-attention
        runs at 64x64 latent pixels, and forming R_m coarser would average its finest layers away),
        and ``roi.roi_resolution`` at least. rows : {layer: (B,K,h,w)}."""
        return max([self.config.roi_resolution] + [int(round(r[0, 0].numel() ** 0.5)) for r in rows.values()])

    def accumulate(self, rows: dict[str, torch.Tensor], capture: CaptureTargets, V: torch.Tensor, cameras: Cameras,
                   fragments: Fragments | None = None) -> None:
        """V_R += P^-1(R_m) for every localised concept seen this step.

        rows : {layer: (B,K,h,w)} the captured self-attention rows of ``capture.pixels``. A control
        vertex hidden in a view contributes nothing there; the visible ones of a view are reweighted
        to keep the view's total, and views where none is visible are skipped. fragments : the
        step's render, reused for the splat's visibility where it is as fine as the splat's own."""
        resolution = self._roi_resolution(rows)
        if fragments is not None and not fine_enough_for_visibility(fragments, resolution):
            fragments = None
        for ci in capture.slices:
            per_layer, views = self._visible_rows(ci, rows, capture)
            if not bool(views.any()):
                continue  # no control vertex of this concept seen in any view this step
            maps = roi_from_attention_rows({name: r[views.to(r.device)] for name, r in per_layer.items()}, resolution)
            seen = views.nonzero()[:, 0]
            self.roi.add(ci, maps, V.detach(), self.faces, cameras[seen],
                         None if fragments is None else fragments.select(seen))

    def final_face_mask(self) -> torch.Tensor | None:
        """(F,) bool faces the final masked solve keeps (the union of the localised concepts' 3D
        masks), or None when the run has no final masked solve or no V_R has an update yet.

        A localised concept whose V_R never had an update (its control vertices were hidden in
        every view so far) has no mask: it is left out of the union with a RuntimeWarning."""
        if not self.uses_final_masked_solve:
            return None
        seen = self.mapped
        unseen = [ci for ci in self.localized if ci not in seen]
        if unseen and seen:
            warnings.warn(f"concepts {unseen} have no ROI yet (their control vertices were never visible): the "
                          f"final masked solve keeps the masks of concepts {seen} only; run more steps, or "
                          f"pick control vertices the cameras see", RuntimeWarning, stacklevel=2)
        if not seen:
            return None
        keep = torch.zeros(len(self.faces), dtype=torch.bool, device=self.faces.device)
        for ci in seen:
            keep |= self.roi.face_mask(ci, self.faces)
        return keep

    def final_solve(self, solver, J: torch.Tensor) -> torch.Tensor | None:
        """(N,3) the final masked solve of J (F,3,3) by ``solver`` (a PoissonSolver): outside the
        kept faces (final_face_mask) the vertices stay at the source ("fixed") or J is reset to I
        and re-solved ("identity", paper); None where the run has no masked solve (yet)."""
        keep = self.final_face_mask()
        if keep is None:
            return None
        if self.config.masked_solve_outside == "fixed":
            return solver.solve_fixed_outside(J, keep)
        return solver.solve(J, keep=keep)

    def roi_map(self, concept, names: Sequence[str]) -> torch.Tensor:
        """(N,) the normalised V_R of ``concept``; ValueError for an index that names no concept
        or a concept without control vertices (names : the concepts' names, for the message)."""
        n = self.n_concepts
        if isinstance(concept, bool) or not isinstance(concept, (int, np.integer)) or not 0 <= concept < n:
            raise ValueError(f"roi_map({concept!r}): give a concept index 0..{n - 1}")
        if concept not in self.localized:
            where = f"localised: {self.localized}" if self.localized else "none is localised"
            raise ValueError(f"roi_map({concept}): concept {concept} ({names[concept]!r}) has no control "
                             f"vertices, so it acts everywhere and has no ROI map ({where}); localise it with "
                             f"control={{{concept}: vertex_ids}}")
        return self.roi.normalized(concept)

    def state_dict(self) -> dict:
        return self.roi.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.roi.load_state_dict(state)


def proximity_prior(vertices: np.ndarray, faces: np.ndarray, control, radius: float,
                    method: GeodesicMethod = "heat") -> np.ndarray:
    """(N,) exp(-d^2 / (2 radius^2)) with d the surface distance (``meshup_nb.geodesic``, by
    ``method``) to the nearest control vertex: 1 on the control vertices, 0 on components without one.

    vertices (N,3), faces (F,3), control : vertex ids, radius > 0 in the vertices' units."""
    if radius <= 0:
        raise ValueError(f"ROI proximity radius must be > 0, got {radius}")
    control = np.asarray(control, dtype=np.int64)
    if control.size == 0:
        raise ValueError("ROI proximity prior needs at least one control vertex")
    d = SurfaceDistance(vertices, faces, method)(control)
    return np.exp(-0.5 * (d / radius) ** 2)  # inf -> 0
